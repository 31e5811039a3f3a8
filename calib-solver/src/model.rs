//! The IMU's error model from the same run (service-contract.md, "The IMU's whole error
//! model, from the same run"): each accelerometer's bias, scale factor and sensitive axis
//! from the statics, each gyro's scale factor and axis from the rotations and its bias
//! from the statics with Earth's rate, every figure with its GUM budget (Type A and B),
//! the correlations between them, and observability per figure.
//!
//! # Accelerometers (in stages with the lever arms)
//! At rest the specific force is g·up, and up in the platter frame is the spin axis ω̂_k
//! (calibration-method.md, "Frames"). The static constants (the mean over the equally
//! spaced azimuths, which cancels a tilted outer axis to first order) obey
//! c_k = b + g·(ω̂_k, s·e): four unknowns (s·e and b) from the positions' gravity
//! directions, weighted least squares. Scale factor = |s·e| − 1, axis = s·e/|s·e|. The
//! lever arms then use this s·e (`solve`), so the stages share one sensitive vector.
//!
//! **What the default plan can and cannot separate.** Its five positions put gravity at
//! ω̂ = (0, 1, 0) and four directions at 45° from it, (±½√2·cos γ, ½√2, ±½√2·sin γ): all
//! have a positive Y component, so no static ever turns an accelerometer upside down. The
//! design [g·ω̂_k, 1] still has rank 4, so every figure is observable, but how well differs:
//! - X and Z accelerometers see ±g/√2 along their axis: bias and scale factor separate
//!   cleanly (the ± readings' mean is the bias, their difference the scale).
//! - The Y accelerometer sees only +g and +g/√2: its bias and scale factor are told apart
//!   only by the 1 − cos 45° = 0.29 spread of g along its axis, so both are ≈ 3.4× (1/0.29)
//!   more uncertain than with ±g and their correlation is close to −1; the bias walk
//!   between position 1 (early) and the others leaks into that scale factor directly.
//! - The cross-axis tilts of all three are seen through the ±g/√2 horizontal components.
//! - Scale factors are only as good as the local gravity entered (`type_b.gravity_mps2`,
//!   `gravity_std_mps2`, a Type B term common to all accelerometers).
//!
//! A plan with β = ±90° and 180° (gravity along ±X, ±Z and −Y) observes every figure with
//! ±g (`design` adds them for `accelerometer_model`). A plan whose statics see fewer than
//! four independent gravity directions (e.g. the single-axis preset) leaves the figures
//! in the blind subspace `null`, named in `not_observed`.
//!
//! # Gyros
//! With u = s·e of a gyro (its sensitive vector), a gyro reads b + (u, ω + Ω_e). Over
//! whole revolutions about the spin axis (the base's vertical) Earth's horizontal rate
//! averages out and its vertical part Ω_e·sin φ stays along ω̂_k; over the equally spaced
//! static azimuths the same holds. So the static constant is c_k = b + Ω_e·sin φ·(ω̂_k, u)
//! and the rotation mean r_k = b + (ω + Ω_e·sin φ)·(ω̂_k, u): their difference
//! Δ_k = ω·(ω̂_k, u) gives u (scale factor and axis) by least squares with no Earth rate,
//! no bias and no latitude. Then b = Σ w_k (c_k − Ω_e·sin φ·(ω̂_k, u)) (weights = static
//! time) needs the site latitude φ (`--site-latitude-deg`); without it the bias is `null`.
//! **Earth's horizontal rate is cancelled over the azimuths** (it does not enter the
//! bias); north is nevertheless estimated from the gyros' first azimuth harmonics,
//! a = p·X − q·Y, b = q·X + p·Y with p = (u, M_k·x̂), q = (u, M_k·ẑ) and
//! (X, Y) = Ω_e·cos φ·(cos N, sin N), as a check (`north_deg`; the measured horizontal
//! rate is reported beside the expected Ω_e·cos φ).
//!
//! # Uncertainty
//! All figures are linear (to first order) in the position constants c_k and rotation
//! means r_k, so each cause is propagated through the same fixed coefficients into one
//! covariance over all figures (the correlation matrix):
//! - Type A: each position's static scatter about the azimuth harmonic (ν = azimuths − 3)
//!   and per-revolution scatter (ν = revolutions − 1), as for the lever arms.
//! - Accelerometer bias walk over the run's window timeline: each figure's combination of
//!   window means minus, for the bias, the mean over the whole run (the contract's "bias
//!   is the mean over the run"); q² the noise model's or the revolutions' estimate.
//! - Type B: table angle accuracy of every position (shared by all sensors: it turns the
//!   gravity and spin directions), local gravity (accelerometer scale), outer-axis rate
//!   accuracy and IMU sample clock (gyro scale). The site latitude is taken as exact
//!   (0.01° moves a bias by 0.003 °/h), as is the base tilt's second-order effect.
//!
//! ν_eff by Welch–Satterthwaite per figure; one coverage factor per sensor (the largest
//! over its figures, as for the lever arms). `axis_cone95_mrad` is the radius holding
//! 95 % of the 2-D normal of the two tilts, times k/2 for finite ν_eff.
//!
//! # Goodness of fit
//! Each sensor's fit is checked by χ² = rᵀ·C_r⁺·r, C_r = (I − H)·C·(I − H)ᵀ the
//! covariance of its residuals from every term that moves them: white noise (from the
//! windows' own sample variances, thousands of dof, not the few-dof scatter of the
//! means), the bias walk between windows (as the budget counts it) and the table angles;
//! dof = positions − rank. The accelerometers' fit is the statics' (c_k = b + g·(ω̂_k, s·e),
//! positions − 4 dof), the gyros' the rotations' (Δ_k = ω·(ω̂_k, u), positions − 3).

use std::collections::BTreeMap;

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::outer_to_p;
use crate::static_fit::{HarmonicFit, fit_harmonic};
use crate::stats::{coverage_factor, welch_satterthwaite};
use crate::uncertainty::{ARCSEC, TypeBInputs, random_walk_functional};

/// Earth's rotation rate, rad/s (the contract's Ω_e).
pub const EARTH_RATE_RADPS: f64 = 7.292_115e-5;
/// rad/s per °/h.
pub const DPH: f64 = std::f64::consts::PI / 648_000.0;

/// Why a sensor's figure is null, by the figure's member name (absent: observed).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct NotObserved {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias_mps2: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias_dph: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_factor_ppm: Option<String>,
    /// `axis` (and with it `axis_perp`, `axis_std_mrad`, `axis_cone95_mrad`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<String>,
}

impl NotObserved {
    pub fn is_empty(&self) -> bool {
        *self == Self::default()
    }

    fn from_map(m: BTreeMap<String, String>) -> Self {
        let get = |k: &str| m.get(k).cloned();
        Self {
            bias_mps2: get("bias_mps2"),
            bias_dph: get("bias_dph"),
            scale_factor_ppm: get("scale_factor_ppm"),
            axis: get("axis"),
        }
    }
}

/// Why a model-wide figure is null.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ModelNotObserved {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gyros: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub north_deg: Option<String>,
}

/// An accelerometer's bias, m/s² (contract member names).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AccelerometerBias {
    pub bias_mps2: Option<f64>,
    pub bias_std_mps2: Option<f64>,
    pub bias_expanded_mps2: Option<f64>,
}

/// A gyro's bias, °/h (contract member names).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GyroBias {
    pub bias_dph: Option<f64>,
    pub bias_std_dph: Option<f64>,
    pub bias_expanded_dph: Option<f64>,
}

/// The bias members of one kind of sensor: the only figures whose names (their unit)
/// differ between accelerometers and gyros.
pub trait BiasFigure {
    /// The value's member name (`bias_mps2`, `bias_dph`), also its key in `not_observed`.
    const NAME: &'static str;
    /// Its unit as the budget prints it.
    const UNIT: &'static str;
    /// The sensor kind's word in figure names.
    const SENSOR: &'static str;
    /// Reported unit per SI unit (m/s², rad/s).
    const PER_SI: f64;
    fn new(value: Option<f64>, std: Option<f64>, expanded: Option<f64>) -> Self;
    /// (value, standard, expanded) in the reported unit.
    fn figures(&self) -> (Option<f64>, Option<f64>, Option<f64>);
    /// The same in SI (m/s², rad/s).
    fn si(&self) -> (Option<f64>, Option<f64>, Option<f64>) {
        let (v, u, x) = self.figures();
        let f = |o: Option<f64>| o.map(|v| v / Self::PER_SI);
        (f(v), f(u), f(x))
    }
}

impl BiasFigure for AccelerometerBias {
    const NAME: &'static str = "bias_mps2";
    const UNIT: &'static str = "m/s²";
    const SENSOR: &'static str = "accelerometer";
    const PER_SI: f64 = 1.0;
    fn new(
        bias_mps2: Option<f64>,
        bias_std_mps2: Option<f64>,
        bias_expanded_mps2: Option<f64>,
    ) -> Self {
        Self {
            bias_mps2,
            bias_std_mps2,
            bias_expanded_mps2,
        }
    }
    fn figures(&self) -> (Option<f64>, Option<f64>, Option<f64>) {
        (self.bias_mps2, self.bias_std_mps2, self.bias_expanded_mps2)
    }
}

impl BiasFigure for GyroBias {
    const NAME: &'static str = "bias_dph";
    const UNIT: &'static str = "°/h";
    const SENSOR: &'static str = "gyro";
    const PER_SI: f64 = 1.0 / DPH;
    fn new(
        bias_dph: Option<f64>,
        bias_std_dph: Option<f64>,
        bias_expanded_dph: Option<f64>,
    ) -> Self {
        Self {
            bias_dph,
            bias_std_dph,
            bias_expanded_dph,
        }
    }
    fn figures(&self) -> (Option<f64>, Option<f64>, Option<f64>) {
        (self.bias_dph, self.bias_std_dph, self.bias_expanded_dph)
    }
}

/// One sensor's model figures (contract member names): an accelerometer's
/// ([`AccelerometerModel`]) or a gyro's ([`GyroModel`]), told apart by their bias.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SensorModel<B> {
    pub index: usize,
    #[serde(flatten)]
    pub bias: B,
    pub scale_factor_ppm: Option<f64>,
    pub scale_factor_std_ppm: Option<f64>,
    pub scale_factor_expanded_ppm: Option<f64>,
    pub axis: Option<[f64; 3]>,
    pub axis_perp: Option<[[f64; 3]; 2]>,
    pub axis_std_mrad: [Option<f64>; 2],
    pub axis_cone95_mrad: Option<f64>,
    /// The coverage factor of the expanded figures (largest t-factor over them).
    pub coverage_factor: f64,
    /// Why a figure is null, by member name.
    pub not_observed: NotObserved,
}

/// One accelerometer's model figures.
pub type AccelerometerModel = SensorModel<AccelerometerBias>;
/// One gyro's model figures.
pub type GyroModel = SensorModel<GyroBias>;

impl<B: BiasFigure> SensorModel<B> {
    /// A sensor none of whose figures is observed, every one for `reason`.
    fn unobserved(index: usize, reason: &str) -> Self {
        let mut reasons = BTreeMap::new();
        for f in [B::NAME, "scale_factor_ppm", "axis"] {
            reasons.insert(f.to_string(), reason.to_string());
        }
        Self {
            index,
            bias: B::new(None, None, None),
            scale_factor_ppm: None,
            scale_factor_std_ppm: None,
            scale_factor_expanded_ppm: None,
            axis: None,
            axis_perp: None,
            axis_std_mrad: [None, None],
            axis_cone95_mrad: None,
            coverage_factor: 2.0,
            not_observed: NotObserved::from_map(reasons),
        }
    }
}

/// Correlation matrix of the observed figures, in `names` order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Correlation {
    pub names: Vec<String>,
    pub matrix: Vec<Vec<f64>>,
}

/// One term of a figure's budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ModelBudgetTerm {
    pub name: String,
    /// "A" or "B".
    #[serde(rename = "type")]
    pub kind: String,
    /// Standard uncertainty in the figure's unit.
    pub std: f64,
    /// Degrees of freedom (null = infinite).
    pub dof: Option<f64>,
}

/// The GUM budget of one observed figure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FigureBudget {
    /// As in `correlation.names`.
    pub name: String,
    pub unit: String,
    pub std: f64,
    /// Welch–Satterthwaite ν_eff (null = infinite).
    pub dof_eff: Option<f64>,
    pub terms: Vec<ModelBudgetTerm>,
}

/// The goodness of fit of one sensor's model (its residuals against every term that
/// moves them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SensorFit {
    /// "accelerometer" or "gyro".
    pub sensor: String,
    pub index: usize,
    /// What was fitted ("statics: bias and sensitive vector", "rotations: sensitive vector").
    pub fit: String,
    pub chi2: f64,
    pub dof: usize,
    /// Per position: residual, m/s² or rad/s, and its standard uncertainty.
    pub residuals: Vec<f64>,
    pub residual_std: Vec<f64>,
}

/// How Earth's rate entered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EarthRate {
    pub site_latitude_deg: Option<f64>,
    /// "cancelled_over_azimuths": the horizontal rate averages out over the equally
    /// spaced static azimuths and whole revolutions; only Ω_e·sin φ enters the biases.
    pub horizontal: String,
    /// Ω_e·cos φ, °/h (null without the latitude).
    pub expected_horizontal_dph: Option<f64>,
    /// Horizontal rate the gyros' azimuth harmonics measure, °/h, and its uncertainty.
    pub measured_horizontal_dph: Option<f64>,
    pub measured_horizontal_std_dph: Option<f64>,
}

/// The unit's error model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorModel {
    // Inline: both are `SensorModel<B>`, one schema name for two shapes otherwise.
    #[cfg_attr(feature = "openapi", schema(inline))]
    pub accelerometers: Vec<AccelerometerModel>,
    #[cfg_attr(feature = "openapi", schema(inline))]
    pub gyros: Vec<GyroModel>,
    /// Azimuth of north from X_B towards −Z_B, deg (north = (cos, 0, −sin)(north_deg)).
    pub north_deg: Option<f64>,
    pub north_std_deg: Option<f64>,
    pub earth_rate: EarthRate,
    pub correlation: Correlation,
    pub budget: Vec<FigureBudget>,
    pub goodness_of_fit: Vec<SensorFit>,
    pub not_observed: ModelNotObserved,
}

/// What the model needs from the solver's stages (all per position, plan order).
pub(crate) struct ModelInput<'a> {
    pub positions: &'a [crate::solve::PositionData],
    pub spin: &'a [Vector3<f64>],
    pub angles: &'a [(f64, f64)],
    pub az_rad: &'a [f64],
    pub omega: f64,
    /// Accelerometer harmonic fits, `fits[k][i]`.
    pub fits: &'a [Vec<HarmonicFit>],
    /// Weights' variances of the accelerometer static constants (the lever-arm stage's).
    pub static_vars: &'a [f64],
    /// Bias random-walk q² in force, (m/s²)²/s, and its dof.
    pub q2: f64,
    pub q2_nu: f64,
    pub q2_estimated: bool,
    pub type_b: &'a TypeBInputs,
    pub latitude_deg: Option<f64>,
    pub nominal_axes: Vec<Vector3<f64>>,
    /// A prediction ([`predict`]): the gyros' Type A is the white noise the windows'
    /// variances expect (noise-free means have no scatter), as the accelerometers' fits
    /// already carry it.
    pub expected: bool,
}

/// A contribution to the covariance of the raw parameters, in parts with their dof.
struct Contrib {
    name: String,
    kind: &'static str,
    parts: Vec<(DMatrix<f64>, f64)>,
}

/// Figure indices of sensor `s` (0-based over accelerometers then gyros): raw parameters
/// [u_x, u_y, u_z, b] and figures [bias, scale, tilt 1, tilt 2], both at 4·s.
const P: usize = 4;

/// A weighted linear least-squares stage with a pseudo-inverse and its null space.
struct Lsq {
    /// Raw parameters = l · data.
    l: DMatrix<f64>,
    /// Projector onto the blind subspace of the raw parameters (in the scaled space,
    /// mapped back).
    null: DMatrix<f64>,
    rank: usize,
    /// Hat matrix: fitted = h · data.
    h: DMatrix<f64>,
}

/// Weighted LS of y = X·p with variances v; columns scaled to unit norm before the rank
/// test (relative tolerance 1e-4 on singular values, as for the sensitive vector).
fn lsq(x: &DMatrix<f64>, v: &[f64]) -> Lsq {
    let (m, n) = x.shape();
    let scale: Vec<f64> = (0..n)
        .map(|c| {
            let s = x.column(c).norm();
            if s > 0.0 { s } else { 1.0 }
        })
        .collect();
    let xs = DMatrix::from_fn(m, n, |r, c| x[(r, c)] / scale[c] / v[r].sqrt());
    let nrm = xs.transpose() * &xs;
    let eig = nrm.clone().symmetric_eigen();
    let lmax = eig.eigenvalues.max().max(f64::MIN_POSITIVE);
    let mut pinv = DMatrix::zeros(n, n);
    let mut null = DMatrix::zeros(n, n);
    let mut rank = 0;
    for i in 0..n {
        let u = eig.eigenvectors.column(i).into_owned();
        if eig.eigenvalues[i] > lmax * 1e-8 {
            pinv += &u * u.transpose() / eig.eigenvalues[i];
            rank += 1;
        } else {
            null += &u * u.transpose();
        }
    }
    // p_scaled = pinv · xsᵀ · (y/√v); p = p_scaled / scale.
    let ls = &pinv * xs.transpose();
    let l = DMatrix::from_fn(n, m, |r, c| ls[(r, c)] / scale[r] / v[c].sqrt());
    let d = DMatrix::from_diagonal(&DVector::from_vec(scale.clone()));
    let dinv = DMatrix::from_diagonal(&DVector::from_iterator(n, scale.iter().map(|s| 1.0 / s)));
    // A raw direction δp is blind when its scaled image d·δp has a null component.
    let null = &dinv * null * &d;
    let h = x * &l;
    Lsq { l, null, rank, h }
}

/// Whether a raw-space row (a figure's gradient) avoids the blind subspace.
fn observed(lsq: &Lsq, grad: &DVector<f64>) -> bool {
    // The figure is estimable when grad ⟂ null space: gradᵀ·null ≈ 0 relative to |grad|.
    let g = grad.norm();
    g > 0.0 && (lsq.null.transpose() * grad).norm() <= 1e-6 * g
}

/// Weighted mean and Type A variance (per-revolution scatter) of one channel's
/// revolution means.
fn revolution_mean(revs: &[(f64, f64)]) -> (f64, f64, f64) {
    let w: f64 = revs.iter().map(|r| r.0).sum();
    let m = revs.iter().map(|r| r.0 * r.1).sum::<f64>() / w;
    let n = revs.len() as f64;
    if revs.len() < 2 {
        return (m, 0.0, f64::INFINITY);
    }
    let s2 = revs.iter().map(|r| (r.1 - m).powi(2)).sum::<f64>() / (n - 1.0);
    let w2: f64 = revs.iter().map(|r| r.0 * r.0).sum();
    (m, s2 * w2 / (w * w), n - 1.0)
}

/// Radius r with P(|x| ≤ r) = p for x ~ N(0, diag(s1², s2²)).
pub fn cone_radius(s1: f64, s2: f64, p: f64) -> f64 {
    let (a, b) = (s1.max(s2), s1.min(s2));
    if a <= 0.0 {
        return 0.0;
    }
    let prob = |r: f64| -> f64 {
        if b < 1e-9 * a {
            return statrs::function::erf::erf(r / a / std::f64::consts::SQRT_2);
        }
        let n = 720;
        let mut acc = 0.0;
        for i in 0..n {
            let th = (i as f64 + 0.5) / n as f64 * std::f64::consts::TAU;
            let q = th.cos().powi(2) / (a * a) + th.sin().powi(2) / (b * b);
            acc += (1.0 - (-r * r * q / 2.0).exp()) / q;
        }
        acc * std::f64::consts::TAU / n as f64 / (std::f64::consts::TAU * a * b)
    };
    let (mut lo, mut hi) = (0.0, 10.0 * a);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if prob(mid) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Unit vector perpendicular to `e`.
fn any_perp(e: &Vector3<f64>) -> Vector3<f64> {
    let t = if e.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    e.cross(&t).normalize()
}

/// A sensor's axis, perpendiculars and null reasons, formed before its figures.
struct Formed {
    axis: Option<Vector3<f64>>,
    perp: [Vector3<f64>; 2],
    reasons: BTreeMap<String, String>,
}

/// One sensor's stage result, before the figures are formed.
struct Sensor {
    /// 0-based sensor slot (accelerometers, then gyros).
    slot: usize,
    gyro: bool,
    index: usize,
    /// Raw estimate [u, b].
    raw: DVector<f64>,
    /// Raw parameters = l·data (data as the sensor orders them).
    lsq: Lsq,
    /// Whether the bias can be formed at all (gyro: latitude), with the reason.
    bias_reason: Option<String>,
    /// Reason for blind figures.
    blind_reason: String,
    nominal: Vector3<f64>,
    /// Residual χ² inputs: residuals of the fitted data and the data covariance
    /// contributions (in data space).
    fit_name: &'static str,
    residuals: DVector<f64>,
    data_cov: DMatrix<f64>,
    /// Columns of `h` (hat) projected residual test; data count.
    fit_h: DMatrix<f64>,
}

impl Sensor {
    /// (sensor word, reported bias unit per SI, bias member name, bias unit).
    fn bias_members(&self) -> (&'static str, f64, &'static str, &'static str) {
        fn of<B: BiasFigure>() -> (&'static str, f64, &'static str, &'static str) {
            (B::SENSOR, B::PER_SI, B::NAME, B::UNIT)
        }
        if self.gyro {
            of::<GyroBias>()
        } else {
            of::<AccelerometerBias>()
        }
    }
}

pub(crate) fn error_model(inp: &ModelInput) -> ErrorModel {
    let k_n = inp.positions.len();
    let n_acc = inp.nominal_axes.len();
    let n_gyro = 3;
    let n_sens = n_acc + n_gyro;
    let nr = P * n_sens;
    let g = inp.type_b.gravity_mps2;
    let omega_v = inp
        .latitude_deg
        .map(|l| EARTH_RATE_RADPS * l.to_radians().sin());
    let mut contribs: Vec<Contrib> = Vec::new();
    let mut sensors: Vec<Sensor> = Vec::new();
    let mut not_observed_all = BTreeMap::new();

    // Timeline: static window densities per position, and the run's span.
    let fs = |k: usize| inp.positions[k].rotation.rate_hz;
    let windows: Vec<Vec<(f64, f64)>> = (0..k_n)
        .map(|k| {
            inp.positions[k]
                .statics
                .iter()
                .map(|s| {
                    (
                        s.first_index as f64 / fs(k),
                        (s.last_index + 1) as f64 / fs(k),
                    )
                })
                .collect()
        })
        .collect();
    let run_t0 = windows
        .iter()
        .flatten()
        .map(|w| w.0)
        .fold(f64::INFINITY, f64::min);
    let run_t1 = inp
        .positions
        .iter()
        .map(|p| p.rotation.start_index as f64 / p.rotation.rate_hz + p.rotation.duration_s())
        .fold(run_t0, f64::max);
    let density_of = |coef: &[f64]| -> Vec<(f64, f64, f64)> {
        let mut w = Vec::new();
        let mut total = 0.0;
        for (k, ws) in windows.iter().enumerate() {
            let n = ws.len() as f64;
            for &(a, b) in ws {
                w.push((a, b, coef[k] / n / (b - a)));
            }
            total += coef[k];
        }
        if total.abs() > 1e-12 * coef.iter().map(|c| c.abs()).sum::<f64>().max(1e-300) {
            w.push((run_t0, run_t1, -total / (run_t1 - run_t0)));
        }
        w
    };
    // Covariance of the walk's effect on a set of linear combinations of static
    // constants (rows of `a`), per unit q², by polarisation of ∫F².
    let walk_cov = |a: &DMatrix<f64>| -> DMatrix<f64> {
        let r = a.nrows();
        let rows: Vec<Vec<f64>> = (0..r).map(|i| a.row(i).iter().copied().collect()).collect();
        let var: Vec<f64> = rows
            .iter()
            .map(|c| random_walk_functional(&density_of(c)))
            .collect();
        DMatrix::from_fn(r, r, |i, j| {
            if i == j {
                var[i]
            } else {
                let sum: Vec<f64> = rows[i].iter().zip(&rows[j]).map(|(x, y)| x + y).collect();
                0.5 * (random_walk_functional(&density_of(&sum)) - var[i] - var[j])
            }
        })
    };
    // Table angle causes: per position, β then γ, the spin-axis change.
    let du = inp.type_b.table_angle_arcsec * ARCSEC;
    let angle_causes: Vec<(usize, Vector3<f64>)> = (0..k_n)
        .flat_map(|k| {
            let (b, gm) = inp.angles[k];
            [(du, 0.0), (0.0, du)].map(|(db, dg)| {
                (
                    k,
                    crate::geometry::spin_axis_p(b + db, gm + dg) - inp.spin[k],
                )
            })
        })
        .collect();
    let mut angle_effects = vec![DVector::<f64>::zeros(nr); angle_causes.len()];
    let mut gravity_effect = DVector::<f64>::zeros(nr);
    let mut rate_effect = DVector::<f64>::zeros(nr);
    let mut clock_effect = DVector::<f64>::zeros(nr);
    let mut static_a = Contrib {
        name: "static azimuth scatter (Type A)".into(),
        kind: "A",
        parts: Vec::new(),
    };
    let mut rot_a = Contrib {
        name: "per-revolution scatter (Type A)".into(),
        kind: "A",
        parts: Vec::new(),
    };
    let mut walk = Contrib {
        name: if inp.q2_estimated {
            "accelerometer bias walk over the run (estimated from the revolutions)".into()
        } else {
            "accelerometer bias walk over the run (noise model)".into()
        },
        kind: if inp.q2_estimated { "A" } else { "B" },
        parts: Vec::new(),
    };
    let embed = |slot: usize, v: &DVector<f64>| -> DVector<f64> {
        let mut out = DVector::zeros(nr);
        out.rows_mut(P * slot, P).copy_from(v);
        out
    };
    let outer = |v: &DVector<f64>| v * v.transpose();

    // ---- Accelerometers: c_k = b + g·(ω̂_k, s·e).
    for i in 0..n_acc {
        let c = DVector::from_fn(k_n, |k, _| inp.fits[k][i].constant_mps2);
        let x = DMatrix::from_fn(
            k_n,
            4,
            |r, col| {
                if col < 3 { g * inp.spin[r][col] } else { 1.0 }
            },
        );
        let v: Vec<f64> = inp.static_vars.to_vec();
        let fit = lsq(&x, &v);
        let raw = &fit.l * &c;
        for k in 0..k_n {
            let var = inp.fits[k][i].constant_std_mps2.powi(2);
            let e = embed(i, &(fit.l.column(k) * var.sqrt()));
            static_a.parts.push((outer(&e), inp.fits[k][i].dof));
        }
        // Bias walk: raw rows are combinations of the static constants.
        let wc = walk_cov(&fit.l) * inp.q2;
        let mut m = DMatrix::zeros(nr, nr);
        m.view_mut((P * i, P * i), (P, P)).copy_from(&wc);
        walk.parts.push((m, inp.q2_nu));
        // Gravity: s·e scales with g_true/g_local.
        let se = Vector3::new(raw[0], raw[1], raw[2]);
        let rel = inp.type_b.gravity_std_mps2 / g;
        for j in 0..3 {
            gravity_effect[P * i + j] = se[j] * rel;
        }
        // Table angles: δc_k = g·(δω̂_k, s·e).
        for (ci, (k, d)) in angle_causes.iter().enumerate() {
            let dc = g * d.dot(&se);
            let e = fit.l.column(*k) * dc;
            let mut view = angle_effects[ci].rows_mut(P * i, P);
            view += &e;
        }
        // Residual covariance: white noise + walk + table angles, in data space.
        let mut data_cov = DMatrix::from_diagonal(&DVector::from_fn(k_n, |k, _| {
            white_var_of_static_mean(&inp.positions[k].statics, |s| Some(s.var_mps2[i]))
        }));
        data_cov += walk_cov(&DMatrix::identity(k_n, k_n)) * inp.q2;
        for (k, d) in &angle_causes {
            let mut dv = DVector::zeros(k_n);
            dv[*k] = g * d.dot(&se);
            data_cov += &dv * dv.transpose();
        }
        let residuals = &c - &fit.h * &c;
        sensors.push(Sensor {
            slot: i,
            gyro: false,
            index: i + 1,
            raw,
            fit_h: fit.h.clone(),
            lsq: fit,
            bias_reason: None,
            blind_reason: format!(
                "the plan's statics see gravity in too few independent directions to \
                 separate it (bias, scale and axis need gravity along ≥ 4 directions \
                 spanning the axis and its perpendiculars; positions: {k_n})"
            ),
            nominal: inp.nominal_axes[i],
            fit_name: "statics: bias and sensitive vector (c_k = b + g·(ω̂_k, s·e))",
            residuals,
            data_cov,
        });
    }

    // ---- Gyros: Δ_k = r_k − c_k = ω·(ω̂_k, u); b from the statics with Ω_e·sin φ.
    let have_gyro = inp.positions.iter().all(|p| {
        p.statics
            .iter()
            .all(|s| s.gyro_mean_radps.is_some() && s.gyro_var_radps2.is_some())
            && p.rotation
                .revolutions
                .iter()
                .all(|r| r.gyro_mean_radps.is_some())
    });
    let mut gyro_harmonics: Vec<Vec<HarmonicFit>> = Vec::new();
    if have_gyro {
        let t_stat: Vec<f64> = (0..k_n)
            .map(|k| windows[k].iter().map(|w| w.1 - w.0).sum())
            .collect();
        let t_rot: Vec<f64> = inp
            .positions
            .iter()
            .map(|p| p.rotation.duration_s())
            .collect();
        let t_sum: f64 = t_stat.iter().sum();
        let wk: Vec<f64> = t_stat.iter().map(|t| t / t_sum).collect();
        let m_axis: Vector3<f64> = (0..k_n).map(|k| inp.spin[k] * wk[k]).sum();
        for j in 0..n_gyro {
            let slot = n_acc + j;
            let mut hf: Vec<HarmonicFit> = inp
                .positions
                .iter()
                .map(|p| {
                    let means: Vec<f64> = p
                        .statics
                        .iter()
                        .map(|s| s.gyro_mean_radps.unwrap()[j])
                        .collect();
                    let vars: Vec<f64> = p
                        .statics
                        .iter()
                        .map(|s| s.gyro_var_radps2.unwrap()[j] / s.count as f64)
                        .collect();
                    fit_harmonic(j + 1, inp.az_rad, &means, &vars)
                })
                .collect();
            let mut rots: Vec<(f64, f64, f64)> = inp
                .positions
                .iter()
                .map(|p| {
                    let revs: Vec<(f64, f64)> = p
                        .rotation
                        .revolutions
                        .iter()
                        .map(|r| (r.weight, r.gyro_mean_radps.unwrap()[j]))
                        .collect();
                    revolution_mean(&revs)
                })
                .collect();
            if inp.expected {
                for (k, p) in inp.positions.iter().enumerate() {
                    let gv = |v: Option<[f64; 3]>| v.map(|v| v[j]);
                    hf[k].constant_std_mps2 =
                        white_var_of_static_mean(&p.statics, |s| gv(s.gyro_var_radps2)).sqrt();
                    rots[k].1 = white_var_of_rotation_mean(&p.rotation, |r| gv(r.gyro_var_radps2));
                }
            }
            // Data order: [c_1..c_K, r_1..r_K].
            let data = DVector::from_fn(2 * k_n, |e, _| {
                if e < k_n {
                    hf[e].constant_mps2
                } else {
                    rots[e - k_n].0
                }
            });
            let x = DMatrix::from_fn(k_n, 3, |r, col| inp.omega * inp.spin[r][col]);
            let v: Vec<f64> = (0..k_n).map(|k| 1.0 / t_stat[k] + 1.0 / t_rot[k]).collect();
            let fit_u = lsq(&x, &v);
            // Raw [u; b] = l·data.
            let mut l = DMatrix::zeros(4, 2 * k_n);
            for k in 0..k_n {
                for r in 0..3 {
                    l[(r, k)] = -fit_u.l[(r, k)];
                    l[(r, k_n + k)] = fit_u.l[(r, k)];
                }
            }
            let ov = omega_v.unwrap_or(0.0);
            for k in 0..k_n {
                l[(3, k)] = wk[k];
            }
            for e in 0..2 * k_n {
                let du_e = Vector3::new(l[(0, e)], l[(1, e)], l[(2, e)]);
                l[(3, e)] -= ov * m_axis.dot(&du_e);
            }
            let raw = &l * &data;
            let u = Vector3::new(raw[0], raw[1], raw[2]);
            // Type A.
            for k in 0..k_n {
                let var = hf[k].constant_std_mps2.powi(2);
                let e = embed(slot, &(l.column(k) * var.sqrt()));
                static_a.parts.push((outer(&e), hf[k].dof));
                let e = embed(slot, &(l.column(k_n + k) * rots[k].1.sqrt()));
                rot_a.parts.push((outer(&e), rots[k].2));
            }
            // Rate and clock: δr_k = ε·ω·(ω̂_k, u).
            let mut dd = DVector::zeros(2 * k_n);
            for k in 0..k_n {
                dd[k_n + k] = inp.omega * inp.spin[k].dot(&u);
            }
            let e = &l * &dd;
            rate_effect
                .rows_mut(P * slot, P)
                .copy_from(&(&e * (inp.type_b.rate_ppm * 1e-6)));
            clock_effect
                .rows_mut(P * slot, P)
                .copy_from(&(&e * (inp.type_b.imu_clock_ppm * 1e-6)));
            // Table angles: δc_k = Ω_v·(δω̂, u), δr_k = (ω + Ω_v)·(δω̂, u).
            for (ci, (k, d)) in angle_causes.iter().enumerate() {
                let mut dd = DVector::zeros(2 * k_n);
                dd[*k] = ov * d.dot(&u);
                dd[k_n + k] = (inp.omega + ov) * d.dot(&u);
                let e = &l * dd;
                let mut view = angle_effects[ci].rows_mut(P * slot, P);
                view += &e;
            }
            // Residuals of Δ.
            let delta = DVector::from_fn(k_n, |k, _| rots[k].0 - hf[k].constant_mps2);
            let residuals = &delta - &fit_u.h * &delta;
            let mut data_cov = DMatrix::from_diagonal(&DVector::from_fn(k_n, |k, _| {
                let p = &inp.positions[k];
                white_var_of_static_mean(&p.statics, |s| s.gyro_var_radps2.map(|v| v[j]))
                    + white_var_of_rotation_mean(&p.rotation, |r| r.gyro_var_radps2.map(|v| v[j]))
            }));
            for (k, d) in &angle_causes {
                let mut dv = DVector::zeros(k_n);
                dv[*k] = inp.omega * d.dot(&u);
                data_cov += &dv * dv.transpose();
            }
            let null4 = {
                let mut n = DMatrix::zeros(4, 4);
                n.view_mut((0, 0), (3, 3)).copy_from(&fit_u.null);
                n
            };
            let bias_reason = match inp.latitude_deg {
                None => Some(
                    "no site latitude (--site-latitude-deg): Earth's vertical rate \
                     Ω_e·sin φ cannot be told from the bias"
                        .to_string(),
                ),
                Some(_) => {
                    let mn = (fit_u.null.transpose()
                        * DVector::from_column_slice(m_axis.as_slice()))
                    .norm();
                    (ov != 0.0 && mn > 1e-6).then(|| {
                        "the rotations leave part of the sensitive vector blind, and Earth's \
                         vertical rate reads through it"
                            .to_string()
                    })
                }
            };
            sensors.push(Sensor {
                slot,
                gyro: true,
                index: j + 1,
                raw,
                fit_h: fit_u.h.clone(),
                lsq: Lsq {
                    l,
                    null: null4,
                    rank: fit_u.rank,
                    h: fit_u.h,
                },
                bias_reason,
                blind_reason: "the plan's spin axes do not span this direction (the rotations \
                               observe (ω̂_k, u) only along the spin axes)"
                    .into(),
                nominal: Vector3::ith(j, 1.0),
                fit_name: "rotations: sensitive vector (r_k − c_k = ω·(ω̂_k, u))",
                residuals,
                data_cov,
            });
            gyro_harmonics.push(hf);
        }
    } else {
        not_observed_all.insert(
            "gyros".to_string(),
            "the run's steps carry no gyro means (recorded without them)".to_string(),
        );
    }

    contribs.push(static_a);
    if have_gyro {
        contribs.push(rot_a);
    }
    contribs.push(walk);
    let mut shared = |name: &str, effects: Vec<DVector<f64>>| {
        let parts = effects
            .into_iter()
            .map(|e| (&e * e.transpose(), f64::INFINITY))
            .collect();
        contribs.push(Contrib {
            name: name.into(),
            kind: "B",
            parts,
        });
    };
    shared("table angle accuracy", angle_effects);
    shared("local gravity (accelerometer scale)", vec![gravity_effect]);
    if have_gyro {
        shared("outer-axis rate accuracy (gyro scale)", vec![rate_effect]);
        shared("IMU sample clock (gyro scale)", vec![clock_effect]);
    }
    let total_raw: DMatrix<f64> = contribs
        .iter()
        .flat_map(|c| c.parts.iter().map(|p| &p.0))
        .fold(DMatrix::zeros(nr, nr), |a, b| a + b);

    // ---- Figures: per sensor J (4×4) maps raw deviations to [bias, scale, t1, t2].
    let mut jac = DMatrix::zeros(nr, nr);
    let mut fig_ok = vec![false; nr];
    let mut fig_names = vec![String::new(); nr];
    let mut fig_units = vec![""; nr];
    let mut values = vec![0.0; nr];
    let mut formed: Vec<Formed> = Vec::new();
    for s in &sensors {
        let u = Vector3::new(s.raw[0], s.raw[1], s.raw[2]);
        let b0 = P * s.slot;
        let (kind, bias_scale, bias_name, bias_unit) = s.bias_members();
        let mut reasons = BTreeMap::new();
        // Direction used for the figures: the estimate where observed, else nominal.
        let n_u = u.norm();
        let dir = if n_u > 0.5 { u / n_u } else { s.nominal };
        let grad = |v: [f64; 4]| DVector::from_row_slice(&v);
        let g_bias = grad([0.0, 0.0, 0.0, 1.0]);
        let g_scale = grad([dir.x, dir.y, dir.z, 0.0]);
        let scale_ok = observed(&s.lsq, &g_scale) && n_u > 0.5;
        let bias_ok = s.bias_reason.is_none() && observed(&s.lsq, &g_bias);
        // Perpendiculars: the blind one (if any) second; else the tilt covariance's
        // principal directions.
        let p1 = any_perp(&dir);
        let p2 = dir.cross(&p1);
        let tilt_grad = |p: &Vector3<f64>| {
            grad([
                p.x / n_u.max(1e-300),
                p.y / n_u.max(1e-300),
                p.z / n_u.max(1e-300),
                0.0,
            ])
        };
        let blk = |m: &DMatrix<f64>| m.view((b0, b0), (P, P)).into_owned();
        let cov4 = blk(&total_raw);
        let nul = &s.lsq.null;
        let plane = |m: &DMatrix<f64>| {
            let a = tilt_grad(&p1);
            let b = tilt_grad(&p2);
            nalgebra::Matrix2::new(
                (a.transpose() * m * &a)[0],
                (a.transpose() * m * &b)[0],
                (b.transpose() * m * &a)[0],
                (b.transpose() * m * &b)[0],
            )
        };
        let null_plane = plane(&(nul * nul.transpose()));
        let basis_m = if null_plane.trace() > 1e-12 * (1.0 + plane(&cov4).trace()) {
            // Put the blind direction second: eigenvector of the larger null part.
            let e = null_plane.symmetric_eigen();
            let big = if e.eigenvalues[0] >= e.eigenvalues[1] {
                0
            } else {
                1
            };
            let v = e.eigenvectors.column(1 - big).into_owned();
            nalgebra::Matrix2::new(v[0], -v[1], v[1], v[0])
        } else {
            let e = plane(&cov4).symmetric_eigen();
            let big = if e.eigenvalues[0] >= e.eigenvalues[1] {
                0
            } else {
                1
            };
            let v = e.eigenvectors.column(big).into_owned();
            nalgebra::Matrix2::new(v[0], -v[1], v[1], v[0])
        };
        let q1 = (p1 * basis_m[(0, 0)] + p2 * basis_m[(1, 0)]).normalize();
        let q2 = dir.cross(&q1);
        let t_ok = [
            n_u > 0.5 && observed(&s.lsq, &tilt_grad(&q1)),
            n_u > 0.5 && observed(&s.lsq, &tilt_grad(&q2)),
        ];
        let rows = [
            g_bias * bias_scale,
            g_scale * 1e6,
            tilt_grad(&q1) * 1e3,
            tilt_grad(&q2) * 1e3,
        ];
        for (r, row) in rows.iter().enumerate() {
            for c in 0..P {
                jac[(b0 + r, b0 + c)] = row[c];
            }
        }
        fig_ok[b0] = bias_ok;
        fig_ok[b0 + 1] = scale_ok;
        fig_ok[b0 + 2] = t_ok[0];
        fig_ok[b0 + 3] = t_ok[1];
        values[b0] = s.raw[3] * bias_scale;
        values[b0 + 1] = (n_u - 1.0) * 1e6;
        let label = format!("{kind} {}", s.index);
        fig_names[b0] = format!("{label} {bias_name}");
        fig_names[b0 + 1] = format!("{label} scale_factor_ppm");
        fig_names[b0 + 2] = format!("{label} axis tilt towards axis_perp[0], mrad");
        fig_names[b0 + 3] = format!("{label} axis tilt towards axis_perp[1], mrad");
        fig_units[b0] = bias_unit;
        fig_units[b0 + 1] = "ppm";
        fig_units[b0 + 2] = "mrad";
        fig_units[b0 + 3] = "mrad";
        if !bias_ok {
            reasons.insert(
                bias_name.to_string(),
                s.bias_reason
                    .clone()
                    .unwrap_or_else(|| s.blind_reason.clone()),
            );
        }
        if !scale_ok {
            reasons.insert("scale_factor_ppm".into(), s.blind_reason.clone());
        }
        if !(t_ok[0] && t_ok[1]) {
            reasons.insert("axis".into(), s.blind_reason.clone());
        }
        formed.push(Formed {
            axis: (n_u > 0.5).then_some(dir),
            perp: [q1, q2],
            reasons,
        });
    }
    let fig_cov = &jac * &total_raw * jac.transpose();
    let part_var = |m: &DMatrix<f64>, f: usize| -> f64 {
        let r = jac.row(f);
        (r * m * r.transpose())[0]
    };
    let mut budget = Vec::new();
    let mut k_fig = vec![2.0; nr];
    for f in 0..nr {
        if !fig_ok[f] {
            continue;
        }
        let mut terms = Vec::new();
        let mut ws = Vec::new();
        for c in &contribs {
            let mut var = 0.0;
            let mut dof_parts = Vec::new();
            for (m, nu) in &c.parts {
                let v = part_var(m, f);
                var += v;
                dof_parts.push((v, *nu));
                ws.push((v, *nu));
            }
            if var > 0.0 {
                let nu = welch_satterthwaite(dof_parts);
                terms.push(ModelBudgetTerm {
                    name: c.name.clone(),
                    kind: c.kind.into(),
                    std: var.sqrt(),
                    dof: nu.is_finite().then_some(nu),
                });
            }
        }
        let nu = welch_satterthwaite(ws);
        k_fig[f] = coverage_factor(nu);
        budget.push(FigureBudget {
            name: fig_names[f].clone(),
            unit: fig_units[f].into(),
            std: fig_cov[(f, f)].max(0.0).sqrt(),
            dof_eff: nu.is_finite().then_some(nu),
            terms,
        });
    }
    let observed_idx: Vec<usize> = (0..nr).filter(|&f| fig_ok[f]).collect();
    let correlation = Correlation {
        names: observed_idx.iter().map(|&f| fig_names[f].clone()).collect(),
        matrix: observed_idx
            .iter()
            .map(|&a| {
                observed_idx
                    .iter()
                    .map(|&b| {
                        let d = (fig_cov[(a, a)] * fig_cov[(b, b)]).sqrt();
                        if d > 0.0 {
                            fig_cov[(a, b)] / d
                        } else {
                            f64::from(u8::from(a == b))
                        }
                    })
                    .collect()
            })
            .collect(),
    };

    // ---- Assemble per sensor: one path for both kinds, the bias members by kind.
    fn assemble<B: BiasFigure>(
        s: &Sensor,
        fm: Formed,
        fig_ok: &[bool],
        fig_cov: &DMatrix<f64>,
        k_fig: &[f64],
        values: &[f64],
    ) -> SensorModel<B> {
        let b0 = P * s.slot;
        let std = |f: usize| fig_ok[b0 + f].then(|| fig_cov[(b0 + f, b0 + f)].max(0.0).sqrt());
        let k = (0..P)
            .filter(|&f| fig_ok[b0 + f])
            .map(|f| k_fig[b0 + f])
            .fold(0.0, f64::max);
        let k = if k == 0.0 { 2.0 } else { k };
        let val = |f: usize| fig_ok[b0 + f].then_some(values[b0 + f]);
        let both = fig_ok[b0 + 2] && fig_ok[b0 + 3];
        let axis_std = [std(2), std(3)];
        let cone =
            both.then(|| cone_radius(axis_std[0].unwrap(), axis_std[1].unwrap(), 0.95) * k / 2.0);
        SensorModel {
            index: s.index,
            bias: B::new(val(0), std(0), std(0).map(|u| u * k)),
            scale_factor_ppm: val(1),
            scale_factor_std_ppm: std(1),
            scale_factor_expanded_ppm: std(1).map(|u| u * k),
            axis: fm.axis.filter(|_| both).map(|a| a.into()),
            axis_perp: fm
                .axis
                .filter(|_| both)
                .map(|_| [fm.perp[0].into(), fm.perp[1].into()]),
            axis_std_mrad: axis_std,
            axis_cone95_mrad: cone,
            coverage_factor: k,
            not_observed: NotObserved::from_map(fm.reasons),
        }
    }
    let mut accelerometers = Vec::new();
    let mut gyros = Vec::new();
    for (s, fm) in sensors.iter().zip(formed) {
        if s.gyro {
            gyros.push(assemble(s, fm, &fig_ok, &fig_cov, &k_fig, &values));
        } else {
            accelerometers.push(assemble(s, fm, &fig_ok, &fig_cov, &k_fig, &values));
        }
    }
    if !have_gyro {
        gyros.extend((0..n_gyro).map(|j| {
            GyroModel::unobserved(
                j + 1,
                "the run's steps carry no gyro means (recorded without them)",
            )
        }));
    }

    // ---- Goodness of fit per sensor: χ² = rᵀ C_r⁺ r, C_r = (I − H) C (I − H)ᵀ.
    let goodness_of_fit = sensors
        .iter()
        .map(|s| {
            let n = s.residuals.len();
            let ih = DMatrix::<f64>::identity(n, n) - &s.fit_h;
            let cr = &ih * &s.data_cov * ih.transpose();
            let dof = n.saturating_sub(s.lsq.rank);
            let chi2 = pinv_quadratic(&cr, &s.residuals, dof);
            SensorFit {
                sensor: s.bias_members().0.into(),
                index: s.index,
                fit: s.fit_name.into(),
                chi2,
                dof,
                residuals: s.residuals.iter().copied().collect(),
                residual_std: (0..n).map(|k| cr[(k, k)].max(0.0).sqrt()).collect(),
            }
        })
        .collect();

    // ---- North from the gyros' azimuth harmonics.
    let (north_deg, north_std_deg, meas_h, meas_h_std) = if have_gyro && inp.az_rad.len() >= 3 {
        north(inp, &sensors, &gyro_harmonics, n_acc)
    } else {
        (None, None, None, None)
    };
    if north_deg.is_none() {
        not_observed_all.insert(
            "north_deg".into(),
            "Earth's horizontal rate is not resolved above the gyros' noise at the static \
             azimuths (or no gyro means)"
                .into(),
        );
    }
    ErrorModel {
        accelerometers,
        gyros,
        north_deg,
        north_std_deg,
        earth_rate: EarthRate {
            site_latitude_deg: inp.latitude_deg,
            horizontal: "cancelled_over_azimuths".into(),
            expected_horizontal_dph: inp
                .latitude_deg
                .map(|l| EARTH_RATE_RADPS * l.to_radians().cos() / DPH),
            measured_horizontal_dph: meas_h,
            measured_horizontal_std_dph: meas_h_std,
        },
        correlation,
        budget,
        goodness_of_fit,
        not_observed: ModelNotObserved {
            gyros: not_observed_all.get("gyros").cloned(),
            north_deg: not_observed_all.get("north_deg").cloned(),
        },
    }
}

/// What a plan is designed and predicted for (`estimate` of `/api/plan/predict` and
/// `/api/plan/design`): the lever arms (always solved), and optionally the
/// accelerometers' and gyros' error models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Estimate {
    LeverArms,
    AccelerometerModel,
    GyroModel,
}

/// The model figures a plan's prediction leaves null that `estimate` asks for, each as
/// "accelerometer 2 bias_mps2: <why>" (empty: the plan observes everything asked for).
pub fn unobserved(model: &ErrorModel, estimate: &[Estimate]) -> Vec<String> {
    fn of<B: BiasFigure>(sensors: &[SensorModel<B>], out: &mut Vec<String>) {
        for s in sensors {
            let n = &s.not_observed;
            let bias = if B::NAME == "bias_dph" {
                &n.bias_dph
            } else {
                &n.bias_mps2
            };
            for (name, why) in [
                (B::NAME, bias),
                ("scale_factor_ppm", &n.scale_factor_ppm),
                ("axis", &n.axis),
            ] {
                if let Some(why) = why {
                    out.push(format!("{} {} {name}: {why}", B::SENSOR, s.index));
                }
            }
        }
    }
    let mut out = Vec::new();
    if estimate.contains(&Estimate::AccelerometerModel) {
        of(&model.accelerometers, &mut out);
    }
    if estimate.contains(&Estimate::GyroModel) {
        if let Some(why) = &model.not_observed.gyros {
            out.push(format!("gyros: {why}"));
        }
        of(&model.gyros, &mut out);
    }
    out
}

/// The gyro noise a model prediction assumes: white rate noise (angle random walk).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GyroNoise {
    /// Angle random walk, °/√h (ADEV of the rate = ARW/√τ).
    pub arw_deg_rth: f64,
}

impl GyroNoise {
    /// White rate noise density, rad/s/√Hz (°/√h · π/180 / 60).
    pub fn density_rps_rthz(&self) -> f64 {
        self.arw_deg_rth.to_radians() / 60.0
    }
}

/// The error model a plan is expected to give: its synthetic run of a nominal unit (zero
/// biases and scale errors, nominal axes, no lever arm) on the plan's timeline
/// ([`crate::predict::plan_duration_s`]'s moves), every window with the noise model's
/// white variance, goes through the solver's own model (the same design, walk, Type B
/// and ν_eff), its Type A being the white noise the windows expect. So the predicted
/// standard and expanded figures are what `solve` states for such a run; the values
/// are the nominal unit's and the goodness of fit is empty. `latitude_deg` as the
/// station's `--site-latitude-deg` (without it the gyro biases are null, as in a run).
pub fn predict(
    plan: &crate::Plan,
    imu: &crate::ImuLayout,
    noise: &crate::NoiseModel,
    gyro: &GyroNoise,
    type_b: &TypeBInputs,
    latitude_deg: Option<f64>,
) -> Result<ErrorModel, crate::plan::InputError> {
    use crate::accumulate::{RevolutionStats, RotationStats, StaticStats};
    use crate::geometry::spin_axis_p;
    plan.validate()?;
    imu.validate()?;
    noise.validate()?;
    type_b.validate()?;
    if !(gyro.arw_deg_rth.is_finite() && gyro.arw_deg_rth >= 0.0) {
        return Err(crate::plan::InputError {
            field: "gyro_noise.arw_deg_rth".into(),
            message: "must be ≥ 0".into(),
        });
    }
    let fs = noise.rate_hz;
    let g = type_b.gravity_mps2;
    let sigma2 = noise.sample_std_mps2().powi(2);
    let sigma_g2 = gyro.density_rps_rthz().powi(2) * fs;
    let q2 = noise.q_mps2_rts().powi(2);
    let omega = plan.rate_dps.to_radians();
    let omega_v = latitude_deg.map_or(0.0, |l| EARTH_RATE_RADPS * l.to_radians().sin());
    let motion = crate::predict::TableMotion::default();
    let n_acc = imu.accelerometers.len();
    let angles: Vec<(f64, f64)> = plan
        .positions
        .iter()
        .map(|p| (p.beta_deg.to_radians(), p.gamma_deg.to_radians()))
        .collect();
    let spin: Vec<Vector3<f64>> = angles.iter().map(|&(b, gm)| spin_axis_p(b, gm)).collect();
    let az_rad: Vec<f64> = (0..plan.azimuths)
        .map(|n| plan.azimuth_deg(n).to_radians())
        .collect();
    let idx = |t: f64| (t * fs).round() as u64;
    let n_static = crate::plan::window_samples(plan.static_dwell_s, fs).max(1);
    let per_rev = fs * plan.revolution_s();
    let mut positions = Vec::new();
    let (mut t0, mut prev) = (0.0, (0.0, 0.0));
    for (k, p) in plan.positions.iter().enumerate() {
        let mv = crate::predict::move_s(
            (p.beta_deg - prev.0)
                .abs()
                .max((p.gamma_deg - prev.1).abs()),
            &motion,
        ) + plan.settle_s;
        let tl = crate::predict::position_timeline(plan, &motion, mv);
        let acc: [f64; 3] = std::array::from_fn(|i| {
            if i < n_acc {
                g * spin[k].dot(&imu.axis(i))
            } else {
                0.0
            }
        });
        let rate = |w: f64| -> [f64; 3] { std::array::from_fn(|j| w * spin[k][j]) };
        let statics = tl
            .statics
            .iter()
            .map(|&(a, _)| {
                let first = idx(t0 + a);
                StaticStats {
                    first_index: first,
                    last_index: first + n_static - 1,
                    rate_hz: fs,
                    count: n_static,
                    lost: 0,
                    mean_mps2: acc,
                    var_mps2: [sigma2; 3],
                    gyro_mean_radps: Some(rate(omega_v)),
                    gyro_var_radps2: Some([sigma_g2; 3]),
                }
            })
            .collect();
        let start = idx(t0 + tl.rotation.0);
        let count = (per_rev * f64::from(plan.revolutions)).round() as u64;
        let rotation = RotationStats {
            start_index: start,
            last_index: start + count.max(1) - 1,
            rate_hz: fs,
            rate_dps: plan.rate_dps,
            samples_per_revolution: per_rev,
            count,
            lost: 0,
            revolutions: (0..plan.revolutions)
                .map(|_| RevolutionStats {
                    weight: per_rev,
                    lost_weight: 0.0,
                    mean_mps2: acc,
                    var_mps2: [sigma2; 3],
                    gyro_mean_radps: Some(rate(omega + omega_v)),
                    gyro_var_radps2: Some([sigma_g2; 3]),
                })
                .collect(),
        };
        positions.push(crate::solve::PositionData { statics, rotation });
        t0 += tl.end_s;
        prev = (p.beta_deg, p.gamma_deg);
    }
    // The accelerometers' static fits, their Type A the white noise the windows expect.
    let dof = if plan.azimuths >= 4 {
        f64::from(plan.azimuths) - 3.0
    } else {
        f64::INFINITY
    };
    let fits: Vec<Vec<HarmonicFit>> = positions
        .iter()
        .map(|p| {
            (0..n_acc)
                .map(|i| {
                    let means: Vec<f64> = p.statics.iter().map(|s| s.mean_mps2[i]).collect();
                    let vars: Vec<f64> = p
                        .statics
                        .iter()
                        .map(|s| s.var_mps2[i] / s.count as f64)
                        .collect();
                    let mut f = fit_harmonic(i + 1, &az_rad, &means, &vars);
                    f.constant_std_mps2 =
                        white_var_of_static_mean(&p.statics, |s| Some(s.var_mps2[i])).sqrt();
                    f.dof = dof;
                    f
                })
                .collect()
        })
        .collect();
    let static_vars = crate::solve::static_weights_of(&positions, sigma2, q2, plan.azimuths);
    let mut model = error_model(&ModelInput {
        positions: &positions,
        spin: &spin,
        angles: &angles,
        az_rad: &az_rad,
        omega,
        fits: &fits,
        static_vars: &static_vars,
        q2,
        q2_nu: f64::INFINITY,
        q2_estimated: false,
        type_b,
        latitude_deg,
        nominal_axes: (0..n_acc).map(|i| imu.axis(i)).collect(),
        expected: true,
    });
    // A prediction has no data to judge or to find north in.
    model.goodness_of_fit.clear();
    model.north_deg = None;
    model.north_std_deg = None;
    model.earth_rate.measured_horizontal_dph = None;
    model.earth_rate.measured_horizontal_std_dph = None;
    model.not_observed.north_deg =
        Some("a prediction: north is estimated from a run's gyros at the static azimuths".into());
    Ok(model)
}

/// White-noise variance of a position's static constant (the mean of its azimuth
/// means) from the windows' own sample variances (thousands of dof each).
pub(crate) fn white_var_of_static_mean(
    statics: &[crate::accumulate::StaticStats],
    var: impl Fn(&crate::accumulate::StaticStats) -> Option<f64>,
) -> f64 {
    let n = statics.len() as f64;
    statics
        .iter()
        .map(|s| var(s).unwrap_or(0.0) / s.count as f64)
        .sum::<f64>()
        / (n * n)
}

/// White-noise variance of a rotation's weighted mean over its revolutions from the
/// revolutions' own sample variances: Σ w_r·s_r² / W².
pub(crate) fn white_var_of_rotation_mean(
    rot: &crate::accumulate::RotationStats,
    var: impl Fn(&crate::accumulate::RevolutionStats) -> Option<f64>,
) -> f64 {
    let w: f64 = rot.revolutions.iter().map(|r| r.weight).sum();
    rot.revolutions
        .iter()
        .map(|r| r.weight * var(r).unwrap_or(0.0))
        .sum::<f64>()
        / (w * w)
}

/// rᵀ·C⁺·r over the `dof` largest eigen-directions of C (the residual space).
pub(crate) fn pinv_quadratic(c: &DMatrix<f64>, r: &DVector<f64>, dof: usize) -> f64 {
    if dof == 0 {
        return 0.0;
    }
    let eig = c.clone().symmetric_eigen();
    let mut order: Vec<usize> = (0..c.nrows()).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    order
        .iter()
        .take(dof)
        .filter(|&&i| eig.eigenvalues[i] > 0.0)
        .map(|&i| {
            let p = eig.eigenvectors.column(i).dot(r);
            p * p / eig.eigenvalues[i]
        })
        .sum()
}

type NorthResult = (Option<f64>, Option<f64>, Option<f64>, Option<f64>);

/// North from a = p·X − q·Y, b = q·X + p·Y over gyros and positions (weights from the
/// harmonic coefficients' variance).
fn north(
    inp: &ModelInput,
    sensors: &[Sensor],
    harmonics: &[Vec<HarmonicFit>],
    n_acc: usize,
) -> NorthResult {
    let mut n = nalgebra::Matrix2::zeros();
    let mut rhs = nalgebra::Vector2::zeros();
    for (j, hf) in harmonics.iter().enumerate() {
        let s = &sensors[n_acc + j];
        let u = Vector3::new(s.raw[0], s.raw[1], s.raw[2]);
        // Pooled over positions: weights from five-dof variances each would understate
        // the uncertainty (E[1/s²] = σ⁻²·ν/(ν−2)), as for the tilt.
        let var = hf
            .iter()
            .map(crate::static_fit::harmonic_coeff_var)
            .sum::<f64>()
            / hf.len() as f64;
        for (k, h) in hf.iter().enumerate() {
            let m: Matrix3<f64> = outer_to_p(inp.angles[k].0, inp.angles[k].1);
            let p = (m * Vector3::x()).dot(&u);
            let q = (m * Vector3::z()).dot(&u);
            if !(var.is_finite() && var > 0.0) {
                continue;
            }
            for (row, y) in [
                (nalgebra::Vector2::new(p, -q), h.cos_mps2),
                (nalgebra::Vector2::new(q, p), h.sin_mps2),
            ] {
                n += row * row.transpose() / var;
                rhs += row * y / var;
            }
        }
    }
    let Some(cov) = n.try_inverse() else {
        return (None, None, None, None);
    };
    let t = cov * rhs;
    let r = t.norm();
    let r_std = if r > 0.0 {
        let j = t / r;
        (j.transpose() * cov * j)[(0, 0)].sqrt()
    } else {
        cov.trace().sqrt()
    };
    let meas = Some(r / DPH);
    let meas_std = Some(r_std / DPH);
    if r < 3.0 * r_std {
        return (None, None, meas, meas_std);
    }
    let j2 = nalgebra::Vector2::new(-t.y, t.x) / (r * r);
    let dir_std = (j2.transpose() * cov * j2)[(0, 0)].sqrt();
    (
        Some(t.y.atan2(t.x).to_degrees()),
        Some(dir_std.to_degrees()),
        meas,
        meas_std,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cone_radius_of_isotropic_and_one_dimensional_normals() {
        // Isotropic: r = σ·√(−2 ln 0.05) = 2.4477σ.
        let r = cone_radius(1.0, 1.0, 0.95);
        assert!((r - 2.447_747).abs() < 1e-4, "{r}");
        // One-dimensional: 1.95996σ.
        let r = cone_radius(2.0, 0.0, 0.95);
        assert!((r - 2.0 * 1.959_964).abs() < 1e-4, "{r}");
        let r = cone_radius(1.0, 0.5, 0.95);
        assert!(r > 1.96 && r < 2.4477, "{r}");
    }
}
