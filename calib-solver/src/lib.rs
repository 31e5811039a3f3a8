//! Lever-arm ("size effect") calibration of an IMU's accelerometers on a three-axis table,
//! built to `shared/spec/calibration-method.md`. Pure computation: no IO, no async.
//!
//! # Method
//! At each plan position k = (γ_k, β_k) the outer axis holds `azimuths` static azimuths
//! and then turns at ω for whole revolutions. Each accelerometer (sensitive vector s·e,
//! position ρ0 from O in the platter frame P) reads
//! A = (ω,se)(ω,ρ0) − (ρ0,se)|ω|² − (g_P, se) + bias + noise. Averaging the static
//! azimuths gives Â0_k; a first-harmonic fit over azimuth removes a tilted outer axis and
//! measures the tilt. Averaging exact revolutions gives Â_k. Then
//! (W_k, ρ0) = Â_k − Â0_k, W_k = (ω_k, se)ω_k − |ω_k|²se, solved per accelerometer by
//! weighted least squares over positions (pseudo-inverse: blind directions are reported,
//! not invented); ρ = ρ0 + ПО.
//!
//! The sensitive vector s·e is estimated from the static constants, Â0_k = g(ω̂_k, se) +
//! bias, whenever the plan's gravity directions span it (the default plan's five do);
//! otherwise the nominal axis is used and a misalignment/scale Type B term is listed.
//! Using the estimate removes the |ω|²|ρ|δ bias a mrad misalignment would leave. Its
//! scale is only as good as the local gravity: it is used when `gravity_std_mps2/g` is
//! below the stated scale-factor uncertainty, otherwise only the direction is taken.
//!
//! # Uncertainty (GUM)
//! Per position, var(Â − Â0) = var(Â0) + var(Â) + drift: var(Â0) from the azimuth means'
//! scatter about the harmonic fit (ν = azimuths − 3), var(Â) from the per-revolution
//! scatter (ν = revolutions − 1), and the bias random walk of the [`NoiseModel`] over the
//! actual window timeline (the windows are at different times, so the scatter alone
//! misses it). These are propagated through the fixed least-squares coefficients
//! (weights from the noise model). If the revolution means show a bias walk
//! significantly stronger than the model's (lag structure of the per-revolution means,
//! pooled over positions and accelerometers), the data's estimate replaces it as a Type A
//! term. Type B terms ([`TypeBInputs`]): table angle (including its effect through the
//! estimated sensitive vector), rate, sensitive axis, axis intersection, revolution
//! gating — each a list of causes propagated to first order through the same solution and
//! listed in the budget; couplings through blind components use `expected_arm_mm`.
//! ν_eff by Welch–Satterthwaite; the coverage factor is t_{95.45 %}(ν_eff), 2 for large
//! ν_eff. Validated by Monte Carlo (`tests/monte_carlo.rs`) and by injecting each Type B
//! cause into synthetic runs (`tests/synthetic.rs`).
//!
//! Unobservable components (a plan that does not span 3-D for an accelerometer, such as
//! the single-axis preset) are reported with `observable: false`, a minimum-norm value
//! and `null` standard/expanded uncertainty; [`observability::check`] refuses such plans
//! before a run, naming the accelerometer and the blind direction.
//!
//! # The error model
//! The same statics and rotations also give each accelerometer's bias, scale factor and
//! axis and each gyro's scale factor, axis and (with the site latitude) bias, with their
//! GUM budget, correlations and per-figure observability: [`model`] (its doc says what the
//! default plan can and cannot separate, and why).
//!
//! # Feeding samples
//! The server discards `window_samples(settle_s, rate_hz)` samples, feeds exactly
//! `window_samples(static_dwell_s, rate_hz)` indices into a [`StaticAccumulator`] per
//! azimuth, and pushes the rotation into a [`RotationGate`] that gates exact revolutions
//! on the sample clock (fractional boundaries by weighting, lost samples counted) until
//! it reports [`Push::Done`]; `push_imu` feeds the gyros as well (the error model needs
//! them). Finished statistics are serde for persistence.

pub mod acceptance;
pub mod accumulate;
pub mod allan;
pub mod compensate;
pub mod design;
pub mod geometry;
pub mod model;
pub mod observability;
pub mod plan;
pub mod predict;
pub mod solve;
pub mod static_fit;
pub mod stats;
pub mod uncertainty;
pub mod units;

pub use accumulate::{
    GatingError, Push, RevolutionStats, RotationGate, RotationStats, StaticAccumulator, StaticStats,
};
pub use compensate::Compensator;
pub use geometry::TableGeometry;
pub use observability::{Observability, Unobservable};
pub use plan::{Accelerometer, ImuLayout, InputError, Plan, PlanError, Position, window_samples};
pub use predict::{NoiseModel, Prediction, predict};
pub use solve::{Calibration, PositionData, SolveError, SolveInput, solve};
pub use uncertainty::TypeBInputs;
