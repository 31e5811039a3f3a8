//! Plan prediction before running: the predicted standard and expanded uncertainty of
//! every component from an IMU noise model, plus the plan's estimated duration.
//!
//! Noise convention: white noise of density n (µg/√Hz) averages to n/√T over T seconds
//! (the Allan-deviation convention; per-sample σ = n·√rate_hz). The bias is a random walk
//! of q µg/√s; its effect on Â − Â0 is q²·∫F² over the plan's own window timeline.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::geometry::{G, TableGeometry, spin_axis_p, w_vector};
use crate::observability::{BlindSpot, Unobservable, analyse, check};
use crate::plan::{ImuLayout, InputError, Plan};
use crate::stats::{coverage_factor, welch_satterthwaite};
pub(crate) use crate::uncertainty::drift_functional;
use crate::uncertainty::{Design, TypeBContext, TypeBInputs, type_b_terms};

/// Accelerometer noise model of the IMU.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct NoiseModel {
    /// IMU output rate, Hz (the sample clock).
    pub rate_hz: f64,
    /// White-noise density, µg/√Hz.
    pub noise_density_ug_rthz: f64,
    /// Bias random walk, µg/√s (bias change over t has σ = q·√t).
    pub bias_random_walk_ug_rts: f64,
}

impl Default for NoiseModel {
    /// A tactical-grade unit at 1000 Hz: 100 µg/√Hz, bias walk 0.1 µg/√s (≈2.5 µg over
    /// the ten minutes of one position). Pass the IMU's own figures where known.
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            noise_density_ug_rthz: 100.0,
            bias_random_walk_ug_rts: 0.1,
        }
    }
}

impl NoiseModel {
    /// Bias random walk from a bias stability σ_A (µg) quoted at averaging time τ (s),
    /// read as a random walk's Allan deviation: σ_A(τ) = q·√(τ/3).
    pub fn random_walk_from_stability(stability_ug: f64, tau_s: f64) -> f64 {
        stability_ug * (3.0 / tau_s).sqrt()
    }

    /// Per-sample white-noise standard deviation, m/s².
    pub fn sample_std_mps2(&self) -> f64 {
        self.noise_density_ug_rthz * 1e-6 * G * self.rate_hz.sqrt()
    }

    /// Random-walk coefficient q, (m/s²)/√s.
    pub fn q_mps2_rts(&self) -> f64 {
        self.bias_random_walk_ug_rts * 1e-6 * G
    }

    pub fn validate(&self) -> Result<(), InputError> {
        for (f, v, pos) in [
            ("noise.rate_hz", self.rate_hz, true),
            (
                "noise.noise_density_ug_rthz",
                self.noise_density_ug_rthz,
                false,
            ),
            (
                "noise.bias_random_walk_ug_rts",
                self.bias_random_walk_ug_rts,
                false,
            ),
        ] {
            if !(v.is_finite() && (v > 0.0 || (!pos && v == 0.0))) {
                return Err(InputError {
                    field: f.into(),
                    message: if pos { "must be > 0" } else { "must be ≥ 0" }.into(),
                });
            }
        }
        Ok(())
    }
}

/// Table motion assumed for the duration estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TableMotion {
    pub move_dps: f64,
    pub accel_dps2: f64,
}

impl Default for TableMotion {
    fn default() -> Self {
        Self {
            move_dps: 30.0,
            accel_dps2: 30.0,
        }
    }
}

pub(crate) fn move_s(deg: f64, m: &TableMotion) -> f64 {
    let d = deg.abs();
    if d == 0.0 {
        return 0.0;
    }
    // Trapezoidal profile (triangular when too short to reach move_dps).
    let d_acc = m.move_dps * m.move_dps / m.accel_dps2;
    if d <= d_acc {
        2.0 * (d / m.accel_dps2).sqrt()
    } else {
        d / m.move_dps + m.move_dps / m.accel_dps2
    }
}

/// Timeline of one position relative to its start: static windows and rotation window (s).
pub(crate) struct PositionTimeline {
    pub statics: Vec<(f64, f64)>,
    pub rotation: (f64, f64),
    pub end_s: f64,
}

pub(crate) fn position_timeline(
    plan: &Plan,
    motion: &TableMotion,
    move_to_position_s: f64,
) -> PositionTimeline {
    let mut t = move_to_position_s;
    let mut statics = Vec::new();
    let step = 360.0 / f64::from(plan.azimuths);
    for n in 0..plan.azimuths {
        // First azimuth: from wherever the last rotation stopped (≤ 180°).
        t += move_s(if n == 0 { 180.0 } else { step }, motion) + plan.settle_s;
        statics.push((t, t + plan.static_dwell_s));
        t += plan.static_dwell_s;
    }
    t += plan.rate_dps / motion.accel_dps2 + plan.settle_s;
    let rot = (t, t + f64::from(plan.revolutions) * plan.revolution_s());
    t = rot.1 + plan.rate_dps / motion.accel_dps2;
    PositionTimeline {
        statics,
        rotation: rot,
        end_s: t,
    }
}

/// Estimated duration of a plan, s, including table moves (at `motion`).
pub fn plan_duration_s(plan: &Plan, motion: &TableMotion) -> f64 {
    let mut total = 0.0;
    let mut prev = (0.0, 0.0);
    for p in &plan.positions {
        let mv = move_s(
            (p.beta_deg - prev.0)
                .abs()
                .max((p.gamma_deg - prev.1).abs()),
            motion,
        ) + plan.settle_s;
        total += position_timeline(plan, motion, mv).end_s;
        prev = (p.beta_deg, p.gamma_deg);
    }
    total
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PredictedAccelerometer {
    pub index: usize,
    /// Predicted standard uncertainty per component, mm; null (`None`) for a component
    /// the plan cannot observe (`observable[j]` false): it has no uncertainty.
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Option<f64>>))]
    pub std_mm: [Option<f64>; 3],
    /// `coverage_factor · std_mm`, mm; null where `std_mm` is.
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Option<f64>>))]
    pub expanded_mm: [Option<f64>; 3],
    pub coverage_factor: f64,
    /// Noise and bias drift only (what repeated runs scatter by); null where `std_mm`
    /// is.
    #[cfg_attr(feature = "openapi", schema(value_type = Vec<Option<f64>>))]
    pub random_std_mm: [Option<f64>; 3],
    /// σ_max / σ_min of the design (null in JSON when infinite: a blind plan).
    #[cfg_attr(feature = "openapi", schema(value_type = Option<f64>))]
    pub condition: f64,
    /// Per component: false when the plan cannot see it (its figures are then null).
    pub observable: [bool; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Prediction {
    pub observable: bool,
    /// Every direction of ρ0 the plan cannot see, per accelerometer (empty when
    /// observable); a component with a part along one has no meaningful uncertainty.
    pub blind: Vec<BlindSpot>,
    pub duration_s: f64,
    pub accelerometers: Vec<PredictedAccelerometer>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PredictError {
    #[error(transparent)]
    Invalid(#[from] InputError),
    #[error(transparent)]
    Unobservable(#[from] Unobservable),
}

/// Predicted uncertainty of the plan (Type A from the noise model with the plan's dof,
/// bias drift over the plan's timeline, Type B at an arm of `type_b.expected_arm_mm`
/// along (1,1,1)/√3; the gating term needs the measured tilt and is left out).
pub fn predict(
    plan: &Plan,
    imu: &ImuLayout,
    geometry: &TableGeometry,
    noise: &NoiseModel,
    type_b: &TypeBInputs,
) -> Result<Prediction, PredictError> {
    plan.validate()?;
    check(plan, imu, geometry)?;
    Ok(predict_allowing_unobservable(
        plan, imu, geometry, noise, type_b,
    )?)
}

/// As [`predict`], but a rank-deficient plan is predicted too (`observable: false`):
/// a blind component has no figures (`None`) — [`Prediction::blind`] names the directions.
pub fn predict_allowing_unobservable(
    plan: &Plan,
    imu: &ImuLayout,
    geometry: &TableGeometry,
    noise: &NoiseModel,
    type_b: &TypeBInputs,
) -> Result<Prediction, InputError> {
    plan.validate()?;
    imu.validate()?;
    noise.validate()?;
    type_b.validate()?;
    let obs = analyse(plan, imu, geometry);
    let motion = TableMotion::default();
    let sigma = noise.sample_std_mps2();
    let q2 = noise.q_mps2_rts().powi(2);
    let fs = noise.rate_hz;
    let n_static = crate::plan::window_samples(plan.static_dwell_s, fs) as f64;
    let rev_samples = fs * plan.revolution_s();
    let rot_samples = rev_samples * f64::from(plan.revolutions);
    let timeline = position_timeline(plan, &motion, 0.0);
    let drift = q2 * drift_functional(&timeline.statics, timeline.rotation);
    let var_static = sigma * sigma / (n_static * f64::from(plan.azimuths));
    let var_rot = sigma * sigma / rot_samples;
    let nu_static = f64::from(plan.azimuths) - 3.0;
    let nu_static = if nu_static >= 1.0 {
        nu_static
    } else {
        f64::INFINITY
    };
    let nu_rot = f64::from(plan.revolutions) - 1.0;
    let omega = plan.rate_dps.to_radians();
    let angles: Vec<(f64, f64)> = plan
        .positions
        .iter()
        .map(|p| (p.beta_deg.to_radians(), p.gamma_deg.to_radians()))
        .collect();
    let k_n = angles.len();
    let rho_assumed = Vector3::repeat(type_b.expected_arm_mm * 1e-3 / 3f64.sqrt());
    // The sensitive vector is estimated when the gravity directions allow it.
    let axes: Vec<Vector3<f64>> = angles.iter().map(|&(b, g)| spin_axis_p(b, g)).collect();
    let mut accelerometers = Vec::new();
    for i in 0..imu.accelerometers.len() {
        let e = imu.axis(i);
        let ws: Vec<_> = axes.iter().map(|a| w_vector(&(a * omega), &e)).collect();
        let vs = vec![var_static + var_rot + drift; k_n];
        let design = Design::new(ws, vs);
        let var_c = vec![var_static + drift; k_n];
        let se_fit = crate::static_fit::estimate_sensitive_vector(
            &axes,
            &vec![0.0; k_n],
            &var_c,
            type_b.gravity_mps2,
        );
        let terms = type_b_terms(
            &design,
            &TypeBContext {
                type_b,
                angles: &angles,
                omega_radps: omega,
                se: e,
                se_fit: se_fit.as_ref(),
                scale_from_gravity: type_b.gravity_std_mps2 / type_b.gravity_mps2
                    <= type_b.scale_factor_ppm * 1e-6,
                rho0: rho_assumed,
                residuals: &vec![0.0; k_n],
                harmonic_mps2: &vec![0.0; k_n],
                gating_fraction: &vec![0.0; k_n],
            },
        );
        let type_b_var: Vector3<f64> = terms.iter().map(|t| t.variance()).sum();
        let mut std_mm = [0.0; 3];
        let mut random_std_mm = [0.0; 3];
        let mut k_max: f64 = 0.0;
        for j in 0..3 {
            let mut parts = Vec::new();
            for k in 0..k_n {
                let c2 = design.coeff(k)[j].powi(2);
                parts.push((c2 * var_static, nu_static));
                parts.push((c2 * var_rot, nu_rot));
                parts.push((c2 * drift, f64::INFINITY));
            }
            let random: f64 = parts.iter().map(|p| p.0).sum();
            parts.push((type_b_var[j], f64::INFINITY));
            let nu = welch_satterthwaite(parts);
            k_max = k_max.max(coverage_factor(nu));
            random_std_mm[j] = random.sqrt() * 1e3;
            std_mm[j] = (random + type_b_var[j]).sqrt() * 1e3;
        }
        // A blind component's figures are not an uncertainty: none is stated.
        let observable = design.observable();
        let seen = |v: [f64; 3]| std::array::from_fn(|j| observable[j].then_some(v[j]));
        accelerometers.push(PredictedAccelerometer {
            index: i + 1,
            std_mm: seen(std_mm),
            expanded_mm: seen(std_mm.map(|s| s * k_max)),
            coverage_factor: k_max,
            random_std_mm: seen(random_std_mm),
            condition: obs.accelerometers[i].condition,
            observable,
        });
    }
    let blind: Vec<BlindSpot> = obs
        .accelerometers
        .iter()
        .flat_map(|a| {
            a.blind_directions.iter().map(|d| BlindSpot {
                accelerometer: a.index,
                direction: *d,
                rank: a.rank,
            })
        })
        .collect();
    Ok(Prediction {
        observable: blind.is_empty(),
        blind,
        duration_s: plan_duration_s(plan, &motion),
        accelerometers,
    })
}
