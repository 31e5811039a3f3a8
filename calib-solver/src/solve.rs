//! Solve: per accelerometer, weighted least squares over positions of
//! (W_k, ρ0) = Â_k − Â0_k with W_k = (ω_k, se)·ω_k − |ω_k|²·se, its GUM budget, residuals
//! and χ², the tilt, per-revolution estimates, static fits and relative arms.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::accumulate::{RotationStats, StaticStats};
use crate::geometry::{GeometryError, TableGeometry, spin_axis_p, w_vector};
use crate::model::ErrorModel;
use crate::plan::{ImuLayout, InputError, Plan};
use crate::predict::NoiseModel;
use crate::static_fit::{
    HarmonicFit, HarmonicObservation, SensitiveAxis, SensitiveFit, TiltEstimate,
    estimate_sensitive_vector, estimate_tilt, fit_harmonic, harmonic_coeff_var,
};
use crate::stats::{coverage_factor, welch_satterthwaite};
use crate::uncertainty::{
    Design, TermEffects, TypeBContext, TypeBInputs, drift_functional, random_walk_from_revolutions,
    random_walk_functional, type_b_terms,
};

/// Finished statistics of one plan position, in plan order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PositionData {
    /// One window per static azimuth, in azimuth order α_n = n·360°/azimuths.
    pub statics: Vec<StaticStats>,
    pub rotation: RotationStats,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SolveInput {
    pub plan: Plan,
    pub imu: ImuLayout,
    #[serde(default)]
    pub geometry: TableGeometry,
    #[serde(default)]
    pub noise: NoiseModel,
    #[serde(default)]
    pub type_b: TypeBInputs,
    pub positions: Vec<PositionData>,
    /// Site latitude, deg, positive north (Earth's vertical rate in the gyro biases);
    /// None: gyro biases are not reported.
    #[serde(default)]
    pub site_latitude_deg: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolveError {
    #[error(transparent)]
    Invalid(#[from] InputError),
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    #[error("{what}: expected {expected}, got {got}")]
    Mismatch {
        what: String,
        expected: String,
        got: String,
    },
}

fn mismatch(what: impl Into<String>, expected: impl ToString, got: impl ToString) -> SolveError {
    SolveError::Mismatch {
        what: what.into(),
        expected: expected.to_string(),
        got: got.to_string(),
    }
}

/// One accelerometer's result (contract field names).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AccelerometerResult {
    pub index: usize,
    pub axis: [f64; 3],
    /// ρ = ρ0 + ПО, relative to П, mm.
    pub rho_mm: [f64; 3],
    /// ρ0, relative to O, mm (minimum-norm in blind directions).
    pub rho0_mm: [f64; 3],
    /// Combined standard uncertainty; null for an unobservable component.
    pub std_mm: [Option<f64>; 3],
    pub expanded_mm: [Option<f64>; 3],
    /// Largest t-factor over the observable components (95.45 %, → 2 for large ν_eff).
    pub coverage_factor: f64,
    /// Combined covariance of ρ0 (= of ρ), mm²; zero in blind directions.
    pub covariance_mm2: [[f64; 3]; 3],
    pub observable: [bool; 3],
    /// Welch–Satterthwaite ν_eff per component; null when infinite or unobservable.
    pub dof_eff: [Option<f64>; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct BudgetTerm {
    pub name: String,
    /// "A" or "B".
    #[serde(rename = "type")]
    pub kind: String,
    pub std_mm: [f64; 3],
    /// Degrees of freedom (null = infinite).
    pub dof: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AccelerometerBudget {
    pub index: usize,
    pub terms: Vec<BudgetTerm>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ResidualEntry {
    pub index: usize,
    /// Â − Â0, m/s².
    pub delta_mps2: f64,
    /// (W, ρ0) of the solution, m/s².
    pub fitted_mps2: f64,
    pub residual_mps2: f64,
    /// Standard uncertainty of Â − Â0 (Type A + drift), m/s².
    pub std_mps2: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PositionResidual {
    /// 1-based position.
    pub position: usize,
    pub gamma_deg: f64,
    pub beta_deg: f64,
    pub accelerometers: Vec<ResidualEntry>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Chi2Entry {
    pub index: usize,
    pub chi2: f64,
    pub dof: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Chi2 {
    pub value: f64,
    pub dof: usize,
    pub accelerometers: Vec<Chi2Entry>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RevolutionEstimate {
    /// 1-based revolution.
    pub revolution: usize,
    /// Per accelerometer: Â_rev − Â0, m/s².
    pub delta_mps2: Vec<f64>,
    /// Per accelerometer: (ρ0, W/|W|) from this revolution alone, mm (null when |W| = 0).
    pub projection_mm: Vec<Option<f64>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PositionRevolutions {
    pub position: usize,
    /// Per accelerometer: W/|W| (the direction each projection measures).
    pub directions: Vec<Option<[f64; 3]>>,
    /// Per accelerometer: sample standard deviation of the projections, mm.
    pub scatter_mm: Vec<Option<f64>>,
    pub lost_samples: u64,
    pub revolutions: Vec<RevolutionEstimate>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PositionStaticFit {
    pub position: usize,
    pub lost_samples: u64,
    pub accelerometers: Vec<HarmonicFit>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RelativeArm {
    /// 1-based accelerometers: delta = ρ_to − ρ_from.
    pub from: usize,
    pub to: usize,
    pub delta_mm: [f64; 3],
    pub std_mm: [Option<f64>; 3],
}

/// The answer: the contract's `accelerometers` plus everything a metrologist checks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Calibration {
    pub accelerometers: Vec<AccelerometerResult>,
    pub budget: Vec<AccelerometerBudget>,
    pub residuals: Vec<PositionResidual>,
    pub chi2: Chi2,
    pub tilt: Option<TiltEstimate>,
    pub per_revolution: Vec<PositionRevolutions>,
    pub static_fit: Vec<PositionStaticFit>,
    pub relative_arms: Vec<RelativeArm>,
    pub sensitive_axes: Vec<SensitiveAxis>,
    /// The unit's error model (service-contract.md, "The IMU's whole error model");
    /// always solved, absent from results stored before the model existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(nullable = false))]
    pub model: Option<ErrorModel>,
}

fn check_input(inp: &SolveInput) -> Result<(), SolveError> {
    inp.plan.validate()?;
    inp.imu.validate()?;
    inp.geometry.validate()?;
    inp.noise.validate()?;
    inp.type_b.validate()?;
    if let Some(l) = inp.site_latitude_deg
        && !(l.is_finite() && (-90.0..=90.0).contains(&l))
    {
        return Err(SolveError::Invalid(InputError {
            field: "site_latitude_deg".into(),
            message: "must be within -90..90".into(),
        }));
    }
    let plan = &inp.plan;
    if inp.positions.len() != plan.positions.len() {
        return Err(mismatch(
            "positions",
            plan.positions.len(),
            inp.positions.len(),
        ));
    }
    for (k, p) in inp.positions.iter().enumerate() {
        if p.statics.len() != plan.azimuths as usize {
            return Err(mismatch(
                format!("positions[{k}].statics"),
                plan.azimuths,
                p.statics.len(),
            ));
        }
        let r = &p.rotation;
        if (r.rate_dps.abs() - plan.rate_dps).abs() > 1e-9 * plan.rate_dps {
            return Err(mismatch(
                format!("positions[{k}].rotation.rate_dps"),
                plan.rate_dps,
                r.rate_dps,
            ));
        }
        if r.revolutions.len() != plan.revolutions as usize {
            return Err(mismatch(
                format!("positions[{k}].rotation.revolutions"),
                plan.revolutions,
                r.revolutions.len(),
            ));
        }
        for (n, s) in p.statics.iter().enumerate() {
            if s.count == 0 || s.rate_hz != r.rate_hz {
                return Err(mismatch(
                    format!("positions[{k}].statics[{n}].rate_hz"),
                    r.rate_hz,
                    s.rate_hz,
                ));
            }
        }
    }
    Ok(())
}

/// What the later stages need from one accelerometer's solution.
struct Solved {
    observable: [bool; 3],
    rho0: Vector3<f64>,
    random_var: Vector3<f64>,
    terms: Vec<TermEffects>,
}

/// Plan quantities every stage reads: angles, spin axes, azimuths, rate, model q².
struct Setup<'a> {
    inp: &'a SolveInput,
    k_n: usize,
    n_acc: usize,
    omega: f64,
    /// (β, γ) per position, rad.
    angles: Vec<(f64, f64)>,
    /// ω̂_k in P (calibration-method.md, "Frames": ω_P = ω·(cos γ·sin β, cos β, sin γ·sin β)).
    spin: Vec<Vector3<f64>>,
    az_rad: Vec<f64>,
    /// The noise model's random-walk q², (m/s²)²/s.
    q2: f64,
}

impl<'a> Setup<'a> {
    fn new(inp: &'a SolveInput) -> Self {
        let plan = &inp.plan;
        let angles: Vec<(f64, f64)> = plan
            .positions
            .iter()
            .map(|p| (p.beta_deg.to_radians(), p.gamma_deg.to_radians()))
            .collect();
        Setup {
            inp,
            k_n: plan.positions.len(),
            n_acc: inp.imu.accelerometers.len(),
            omega: plan.rate_dps.to_radians(),
            spin: angles.iter().map(|&(b, g)| spin_axis_p(b, g)).collect(),
            angles,
            az_rad: (0..plan.azimuths)
                .map(|n| plan.azimuth_deg(n).to_radians())
                .collect(),
            q2: inp.noise.q_mps2_rts().powi(2),
        }
    }
}

/// Solves a finished run: static fits → drift → per accelerometer (sensitive axis, least
/// squares, residuals and χ², budget) → per-revolution estimates → relative arms.
pub fn solve(inp: &SolveInput) -> Result<Calibration, SolveError> {
    check_input(inp)?;
    let s = Setup::new(inp);
    let fits = static_fits(&s);
    let drift = drift_model(&s);

    let mut results = Vec::new();
    let mut budgets = Vec::new();
    let mut solved = Vec::new();
    let mut sensitive_axes = Vec::new();
    let mut residual_entries: Vec<Vec<ResidualEntry>> = vec![Vec::new(); s.k_n];
    let mut chi2_entries = Vec::new();
    let mut rev_directions: Vec<Vec<Option<[f64; 3]>>> = vec![Vec::new(); s.k_n];
    let mut tilt_obs = Vec::new();
    for i in 0..s.n_acc {
        let a = solve_accelerometer(&s, &fits, &drift, i);
        results.push(a.result);
        budgets.push(a.budget);
        sensitive_axes.push(a.sensitive_axis);
        chi2_entries.push(a.chi2);
        for (k, (entry, dir)) in a.residuals.into_iter().zip(a.directions).enumerate() {
            residual_entries[k].push(entry);
            rev_directions[k].push(dir);
        }
        tilt_obs.extend(a.tilt_obs);
        solved.push(a.solved);
    }

    let model = crate::model::error_model(&crate::model::ModelInput {
        positions: &inp.positions,
        spin: &s.spin,
        angles: &s.angles,
        az_rad: &s.az_rad,
        omega: s.omega,
        fits: &fits,
        static_vars: &static_weights(&s),
        q2: drift.q2,
        q2_nu: drift.nu,
        q2_estimated: drift.estimated,
        type_b: &inp.type_b,
        latitude_deg: inp.site_latitude_deg,
        nominal_axes: (0..s.n_acc).map(|i| inp.imu.axis(i)).collect(),
        expected: false,
    });
    let per_revolution = per_revolution(&s, &fits, &rev_directions, &sensitive_axes);
    let relative_arms = relative_arms(&solved);
    let chi2 = Chi2 {
        value: chi2_entries.iter().map(|c| c.chi2).sum(),
        dof: chi2_entries.iter().map(|c| c.dof).sum(),
        accelerometers: chi2_entries,
    };
    let plan = &inp.plan;
    Ok(Calibration {
        accelerometers: results,
        budget: budgets,
        residuals: (0..s.k_n)
            .map(|k| PositionResidual {
                position: k + 1,
                gamma_deg: plan.positions[k].gamma_deg,
                beta_deg: plan.positions[k].beta_deg,
                accelerometers: std::mem::take(&mut residual_entries[k]),
            })
            .collect(),
        chi2,
        tilt: estimate_tilt(&tilt_obs),
        per_revolution,
        static_fit: fits
            .into_iter()
            .enumerate()
            .map(|(k, f)| PositionStaticFit {
                position: k + 1,
                lost_samples: inp.positions[k].statics.iter().map(|s| s.lost).sum(),
                accelerometers: f,
            })
            .collect(),
        relative_arms,
        sensitive_axes,
        model: Some(model),
    })
}

/// Static fits, `fits[k][i]`: m(α) = Â0 + a·cos α + b·sin α over the azimuths of position
/// k for accelerometer i (calibration-method.md, "Measurement model": the eight static
/// azimuths cancel a tilted outer axis to first order).
fn static_fits(s: &Setup) -> Vec<Vec<HarmonicFit>> {
    s.inp
        .positions
        .iter()
        .map(|p| {
            (0..s.n_acc)
                .map(|i| {
                    let means: Vec<f64> = p.statics.iter().map(|s| s.mean_mps2[i]).collect();
                    let vars: Vec<f64> = p
                        .statics
                        .iter()
                        .map(|s| s.var_mps2[i] / s.count as f64)
                        .collect();
                    fit_harmonic(i + 1, &s.az_rad, &means, &vars)
                })
                .collect()
        })
        .collect()
}

/// The bias random walk over the actual window timeline, per unit q², and the q² in force.
struct Drift {
    /// Var(Â_k − Â0_k) per unit q² (s), per position.
    unit: Vec<f64>,
    /// Var of the harmonic coefficients a, b per unit q², per position.
    ab_unit: Vec<f64>,
    /// The q² used: the model's, or the revolutions' estimate when significantly stronger.
    q2: f64,
    /// Degrees of freedom of `q2` (∞ for the model's).
    nu: f64,
    estimated: bool,
}

/// Drift: Var(Â − Â0) = q²·∫F² over each position's static and rotation windows (GUM
/// Type B from the noise model, or Type A from the revolution means' lag structure).
fn drift_model(s: &Setup) -> Drift {
    let inp = s.inp;
    // Timeline per position: bias drift between the static and rotation windows.
    let unit: Vec<f64> = inp
        .positions
        .iter()
        .map(|p| {
            let fs = p.rotation.rate_hz;
            let st: Vec<(f64, f64)> = p
                .statics
                .iter()
                .map(|s| (s.first_index as f64 / fs, (s.last_index + 1) as f64 / fs))
                .collect();
            let t0 = p.rotation.start_index as f64 / fs;
            drift_functional(&st, (t0, t0 + p.rotation.duration_s()))
        })
        .collect();

    // Drift variance of the harmonic coefficients a, b (density (2/N)·cos α_n / D_n).
    let ab_unit: Vec<f64> = inp
        .positions
        .iter()
        .map(|p| {
            let fs = p.rotation.rate_hz;
            let n = p.statics.len() as f64;
            let per = |f: fn(f64) -> f64| {
                let w: Vec<(f64, f64, f64)> = p
                    .statics
                    .iter()
                    .zip(&s.az_rad)
                    .map(|(s, &a)| {
                        let (t0, t1) = (s.first_index as f64 / fs, (s.last_index + 1) as f64 / fs);
                        (t0, t1, 2.0 / n * f(a) / (t1 - t0))
                    })
                    .collect();
                random_walk_functional(&w)
            };
            per(f64::cos).max(per(f64::sin))
        })
        .collect();

    // Bias random walk: the noise model's, unless the revolution means show a
    // significantly stronger one (by 2 standard errors; ~3 % false alarms, which only
    // widen the interval), pooled over positions and accelerometers (one IMU). Then the
    // data's estimate is used, as a Type A term. Its power is limited (the long lags
    // carry the information), so the stated noise model should be honest.
    let q2_hat: Vec<f64> = (0..s.n_acc)
        .flat_map(|i| {
            inp.positions.iter().filter_map(move |p| {
                let m: Vec<f64> = p
                    .rotation
                    .revolutions
                    .iter()
                    .map(|r| r.mean_mps2[i])
                    .collect();
                random_walk_from_revolutions(
                    &m,
                    p.rotation.samples_per_revolution / p.rotation.rate_hz,
                )
            })
        })
        .collect();
    let q2 = s.q2;
    let (q2_i, nu, estimated) = if q2_hat.len() >= 3 {
        let n = q2_hat.len() as f64;
        let mean = q2_hat.iter().sum::<f64>() / n;
        let se = (q2_hat.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt();
        if mean - 2.0 * se > q2 {
            (mean, n - 1.0, true)
        } else {
            (q2, f64::INFINITY, false)
        }
    } else {
        (q2, f64::INFINITY, false)
    };
    Drift {
        unit,
        ab_unit,
        q2: q2_i,
        nu,
        estimated,
    }
}

/// One accelerometer's share of the answer, gathered into [`Calibration`] by `solve`.
struct AccelerometerSolution {
    result: AccelerometerResult,
    budget: AccelerometerBudget,
    sensitive_axis: SensitiveAxis,
    chi2: Chi2Entry,
    /// Per position.
    residuals: Vec<ResidualEntry>,
    /// Per position: W/|W| where a per-revolution projection is meaningful.
    directions: Vec<Option<[f64; 3]>>,
    tilt_obs: Vec<HarmonicObservation>,
    solved: Solved,
}

/// The effective sensitive vector of one accelerometer and how it was obtained.
struct SensitiveEstimate {
    axis: SensitiveAxis,
    /// s·e used in W.
    se: Vector3<f64>,
    fit: Option<SensitiveFit>,
    scale_from_gravity: bool,
}

/// Variances weighting the static constants in the sensitive-vector fit (from the noise
/// model, data-independent): white noise of the azimuth means plus the walk over the
/// span of the positions' first statics.
fn static_weights(s: &Setup) -> Vec<f64> {
    static_weights_of(
        &s.inp.positions,
        s.inp.noise.sample_std_mps2().powi(2),
        s.q2,
        s.inp.plan.azimuths,
    )
}

/// Weights' variances of the static constants from the noise model (data-independent,
/// like the main solution): white noise σ² over the windows plus q² over the statics'
/// span. Shared with the model's prediction (`model::predict`).
pub(crate) fn static_weights_of(
    positions: &[PositionData],
    sigma2: f64,
    q2: f64,
    azimuths: u32,
) -> Vec<f64> {
    let span_s = {
        let f = |p: &PositionData| p.statics[0].first_index as f64 / p.rotation.rate_hz;
        let t0 = positions.iter().map(f).fold(f64::INFINITY, f64::min);
        let t1 = positions.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
        t1 - t0
    };
    positions
        .iter()
        .map(|p| {
            let v = sigma2 * p.statics.iter().map(|s| 1.0 / s.count as f64).sum::<f64>()
                / f64::from(azimuths).powi(2)
                + q2 * span_s;
            if v > 0.0 { v } else { 1.0 }
        })
        .collect()
}

/// Sensitive axis: s·e from the static constants, Â0_k = g·(ω̂_k, s·e) + bias
/// (calibration-method.md, "Measurement model": the gravity term −(R_BPᵀ g_B, e)).
fn sensitive_axis(s: &Setup, i: usize, c: &[f64]) -> SensitiveEstimate {
    let inp = s.inp;
    let e = inp.imu.axis(i);
    let se_vars = static_weights(s);
    let est = estimate_sensitive_vector(&s.spin, c, &se_vars, inp.type_b.gravity_mps2);
    let scale_from_gravity =
        inp.type_b.gravity_std_mps2 / inp.type_b.gravity_mps2 <= inp.type_b.scale_factor_ppm * 1e-6;
    let (se, bias) = match &est {
        Some(fit) if scale_from_gravity => (fit.se, Some(fit.bias)),
        Some(fit) => (fit.se.normalize(), Some(fit.bias)),
        None => (e, None),
    };
    SensitiveEstimate {
        axis: SensitiveAxis {
            index: i + 1,
            estimated: est.is_some(),
            vector: se.into(),
            scale_error_ppm: est.as_ref().map_or(0.0, |f| (f.se.norm() - 1.0) * 1e6),
            scale_from_gravity: est.is_some() && scale_from_gravity,
            misalignment_mrad: se.normalize().dot(&e).clamp(-1.0, 1.0).acos() * 1e3,
            bias_mps2: bias,
        },
        se,
        fit: est,
        scale_from_gravity,
    }
}

/// Â_k of one accelerometer over its exact revolutions, with its Type A variance and dof.
struct RotationMeans {
    a_mean: Vec<f64>,
    var_a: Vec<f64>,
    nu_a: Vec<f64>,
    /// The noise model's variance of Â_k − Â0_k (the least-squares weights).
    model_var: Vec<f64>,
}

/// Rotation means: Â_k = weighted mean over whole revolutions (calibration-method.md,
/// "Measurement model": averaged over a whole number of revolutions, ω̇ = 0).
fn rotation_means(s: &Setup, i: usize, sigma2: f64, model_drift: &[f64]) -> RotationMeans {
    let k_n = s.k_n;
    let mut out = RotationMeans {
        a_mean: Vec::with_capacity(k_n),
        var_a: Vec::with_capacity(k_n),
        nu_a: Vec::with_capacity(k_n),
        model_var: Vec::with_capacity(k_n),
    };
    for (k, p) in s.inp.positions.iter().enumerate() {
        let revs = &p.rotation.revolutions;
        let w: f64 = revs.iter().map(|r| r.weight).sum();
        let m = revs.iter().map(|r| r.weight * r.mean_mps2[i]).sum::<f64>() / w;
        let r_n = revs.len() as f64;
        let (v, nu) = if revs.len() >= 2 {
            let s2 = revs
                .iter()
                .map(|r| (r.mean_mps2[i] - m).powi(2))
                .sum::<f64>()
                / (r_n - 1.0);
            let w2: f64 = revs.iter().map(|r| r.weight * r.weight).sum();
            (s2 * w2 / (w * w), r_n - 1.0)
        } else {
            (
                revs[0].var_mps2[i] / revs[0].weight,
                (revs[0].weight - 1.0).max(1.0),
            )
        };
        out.a_mean.push(m);
        out.var_a.push(v);
        out.nu_a.push(nu);
        let n_static: f64 = p.statics.iter().map(|s| 1.0 / s.count as f64).sum::<f64>()
            / (s.inp.plan.azimuths as f64).powi(2);
        out.model_var
            .push(sigma2 * (n_static + 1.0 / w) + model_drift[k]);
    }
    out
}

/// Per accelerometer: weighted least squares of (W_k, ρ0) = Â_k − Â0_k with
/// W_k = (ω_k, se)·ω_k − |ω_k|²·se (calibration-method.md, "Measurement model"), then
/// its residuals, χ², Type B terms and GUM budget.
fn solve_accelerometer(
    s: &Setup,
    fits: &[Vec<HarmonicFit>],
    drift: &Drift,
    i: usize,
) -> AccelerometerSolution {
    let inp = s.inp;
    let (k_n, omega) = (s.k_n, s.omega);
    // Â0_k and its Type A variance (static scatter about the harmonic).
    let c: Vec<f64> = (0..k_n).map(|k| fits[k][i].constant_mps2).collect();
    let var_c: Vec<f64> = (0..k_n)
        .map(|k| fits[k][i].constant_std_mps2.powi(2))
        .collect();
    let nu_c: Vec<f64> = (0..k_n).map(|k| fits[k][i].dof).collect();
    let sigma2 = inp.noise.sample_std_mps2().powi(2);
    let sens = sensitive_axis(s, i, &c);
    let se = sens.se;

    let drift_var: Vec<f64> = drift.unit.iter().map(|d| d * drift.q2).collect();
    let drift_ab: Vec<f64> = drift.ab_unit.iter().map(|d| d * drift.q2).collect();
    let model_drift: Vec<f64> = drift.unit.iter().map(|d| d * s.q2).collect();
    let rot = rotation_means(s, i, sigma2, &model_drift);

    let d: Vec<f64> = (0..k_n).map(|k| rot.a_mean[k] - c[k]).collect();
    let ws: Vec<Vector3<f64>> = s
        .spin
        .iter()
        .map(|sp| w_vector(&(sp * omega), &se))
        .collect();
    let vs: Vec<f64> = rot
        .model_var
        .iter()
        .map(|v| if *v > 0.0 { *v } else { 1.0 })
        .collect();
    let design = Design::new(ws, vs);
    let rho0 = design.solve(&d);
    let observable = design.observable();
    let fit = residuals_and_chi2(
        s, fits, i, &design, &rho0, &d, &var_c, &rot.var_a, &drift_var, &drift_ab, se,
    );

    // Type B.
    let harmonic: Vec<f64> = (0..k_n).map(|k| fits[k][i].amplitude_mps2).collect();
    let gating: Vec<f64> = inp
        .positions
        .iter()
        .map(|p| {
            let r = &p.rotation;
            let window = r.samples_per_revolution * r.revolutions.len() as f64;
            (inp.type_b.gating_samples + r.lost as f64) / window
                + (inp.type_b.rate_ppm + inp.type_b.imu_clock_ppm) * 1e-6
        })
        .collect();
    let terms = type_b_terms(
        &design,
        &TypeBContext {
            type_b: &inp.type_b,
            angles: &s.angles,
            omega_radps: omega,
            se,
            se_fit: sens.fit.as_ref(),
            scale_from_gravity: sens.scale_from_gravity,
            // Blind components are unknown, not zero: couplings through them (e.g. a
            // misalignment times an unseen arm) are evaluated at the expected arm.
            rho0: rho0 + design.null_proj * Vector3::repeat(inp.type_b.expected_arm_mm * 1e-3),
            residuals: &fit.residuals_mps2,
            harmonic_mps2: &harmonic,
            gating_fraction: &gating,
        },
    );

    let chi2 = lever_arm_chi2(s, i, &design, &fit.residuals_mps2, &drift_var, &terms);
    let mut fit = fit;
    fit.chi2.chi2 = chi2;

    let budget = budget(
        &design,
        &Variances {
            var_c: &var_c,
            nu_c: &nu_c,
            var_a: &rot.var_a,
            nu_a: &rot.nu_a,
            drift: &drift_var,
            drift_nu: drift.nu,
            drift_estimated: drift.estimated,
        },
        &terms,
    );
    let rho0_mm: [f64; 3] = std::array::from_fn(|j| rho0[j] * 1e3);
    let (std, k_cov, dof_eff, cov) = (budget.std, budget.k_cov, budget.dof_eff, budget.cov);
    AccelerometerSolution {
        result: AccelerometerResult {
            index: i + 1,
            axis: inp.imu.accelerometers[i].axis,
            rho_mm: std::array::from_fn(|j| rho0_mm[j] + inp.imu.reference_offset_mm[j]),
            rho0_mm,
            std_mm: std,
            expanded_mm: std.map(|s| s.map(|s| s * k_cov)),
            coverage_factor: k_cov,
            covariance_mm2: std::array::from_fn(|r| std::array::from_fn(|c| cov[(r, c)] * 1e6)),
            observable,
            dof_eff,
        },
        budget: AccelerometerBudget {
            index: i + 1,
            terms: budget.terms,
        },
        sensitive_axis: sens.axis,
        chi2: fit.chi2,
        residuals: fit.entries,
        directions: fit.directions,
        tilt_obs: fit.tilt_obs,
        solved: Solved {
            observable,
            rho0,
            random_var: budget.random_var,
            terms,
        },
    }
}

/// The least-squares fit checked against the data, for one accelerometer.
struct FitCheck {
    residuals_mps2: Vec<f64>,
    entries: Vec<ResidualEntry>,
    chi2: Chi2Entry,
    directions: Vec<Option<[f64; 3]>>,
    tilt_obs: Vec<HarmonicObservation>,
}

/// Residuals and a first χ² (Σ r_k² / Var(Â_k − Â0_k), replaced by [`lever_arm_chi2`]
/// once the Type B terms are known), dof = positions − rank; and the harmonics each
/// position contributes to the tilt.
#[allow(clippy::too_many_arguments)]
fn residuals_and_chi2(
    s: &Setup,
    fits: &[Vec<HarmonicFit>],
    i: usize,
    design: &Design,
    rho0: &Vector3<f64>,
    d: &[f64],
    var_c: &[f64],
    var_a: &[f64],
    drift: &[f64],
    drift_ab: &[f64],
    se: Vector3<f64>,
) -> FitCheck {
    let (k_n, omega) = (s.k_n, s.omega);
    let residuals: Vec<f64> = (0..k_n).map(|k| d[k] - design.ws[k].dot(rho0)).collect();
    let var_d: Vec<f64> = (0..k_n).map(|k| var_c[k] + var_a[k] + drift[k]).collect();
    let chi2: f64 = (0..k_n)
        .map(|k| residuals[k].powi(2) / var_d[k].max(1e-300))
        .sum();
    // Harmonic coefficient variance pooled over positions: 1/s² weights from five
    // dof each would understate the tilt's uncertainty (E[1/s²] = σ⁻²·ν/(ν−2)).
    let pooled_coeff_var = (0..k_n)
        .map(|k| harmonic_coeff_var(&fits[k][i]))
        .sum::<f64>()
        / k_n as f64;
    let mut entries = Vec::with_capacity(k_n);
    let mut directions = Vec::with_capacity(k_n);
    let mut tilt_obs = Vec::with_capacity(k_n);
    for k in 0..k_n {
        entries.push(ResidualEntry {
            index: i + 1,
            delta_mps2: d[k],
            fitted_mps2: design.ws[k].dot(rho0),
            residual_mps2: residuals[k],
            std_mps2: var_d[k].sqrt(),
        });
        // A position where this accelerometer's axis is (nearly) along the spin axis
        // sees almost no centripetal lever: |W| is then ω²·(misalignment), and a
        // per-revolution projection would divide noise by it. Below 5 % of the full
        // lever ω²·|se| no per-revolution estimate is reported (the position still
        // enters the least squares with its proper, small weight).
        let wn = design.ws[k].norm();
        let full_lever = omega * omega * se.norm();
        directions.push((wn > 0.05 * full_lever).then(|| (design.ws[k] / wn).into()));
        tilt_obs.push(HarmonicObservation {
            beta: s.angles[k].0,
            gamma: s.angles[k].1,
            se,
            a: fits[k][i].cos_mps2,
            b: fits[k][i].sin_mps2,
            var: pooled_coeff_var + drift_ab[k],
        });
    }
    FitCheck {
        residuals_mps2: residuals,
        entries,
        chi2: Chi2Entry {
            index: i + 1,
            chi2,
            dof: k_n.saturating_sub(design.rank),
        },
        directions,
        tilt_obs,
    }
}

/// χ² of one accelerometer's lever-arm residuals against every term that moves them:
/// r = (I − H)·d, C_r = (I − H)·C·(I − H)ᵀ with C = white noise (from the windows' own
/// sample variances, so not the few-dof scatter of the means) + the bias drift between
/// the windows (as the budget counts it, independent between positions) + each Type B
/// cause's effect on the data; χ² = rᵀ·C_r⁺·r on positions − rank dof.
fn lever_arm_chi2(
    s: &Setup,
    i: usize,
    design: &Design,
    residuals: &[f64],
    drift: &[f64],
    terms: &[TermEffects],
) -> f64 {
    use nalgebra::{DMatrix, DVector};
    let k_n = s.k_n;
    let mut c = DMatrix::from_diagonal(&DVector::from_fn(k_n, |k, _| {
        let p = &s.inp.positions[k];
        crate::model::white_var_of_static_mean(&p.statics, |st| Some(st.var_mps2[i]))
            + crate::model::white_var_of_rotation_mean(&p.rotation, |r| Some(r.var_mps2[i]))
            + drift[k]
    }));
    for t in terms {
        for d in &t.data {
            let v = DVector::from_column_slice(d);
            c += &v * v.transpose();
        }
    }
    let ih = DMatrix::from_fn(k_n, k_n, |r, col| {
        f64::from(u8::from(r == col)) - design.ws[r].dot(&design.coeff(col))
    });
    let cr = &ih * c * ih.transpose();
    crate::model::pinv_quadratic(
        &cr,
        &DVector::from_column_slice(residuals),
        k_n.saturating_sub(design.rank),
    )
}

/// Per-position Type A and drift variances of one accelerometer, with their dof.
struct Variances<'a> {
    var_c: &'a [f64],
    nu_c: &'a [f64],
    var_a: &'a [f64],
    nu_a: &'a [f64],
    drift: &'a [f64],
    drift_nu: f64,
    drift_estimated: bool,
}

/// The GUM budget of one accelerometer.
struct Budget {
    terms: Vec<BudgetTerm>,
    cov: Matrix3<f64>,
    std: [Option<f64>; 3],
    dof_eff: [Option<f64>; 3],
    k_cov: f64,
    /// Type A + drift variance of ρ0 (independent between accelerometers).
    random_var: Vector3<f64>,
}

/// Budget: u²(ρ0_j) = Σ_k c_kj²·Var(Â_k − Â0_k) + Σ Type B, ν_eff by Welch–Satterthwaite,
/// k = t_95.45(ν_eff) (calibration-method.md, "Uncertainty"; GUM G.4).
// `k` is the position index across several per-position tables.
#[allow(clippy::needless_range_loop)]
fn budget(design: &Design, v: &Variances, terms: &[TermEffects]) -> Budget {
    let k_n = v.var_c.len();
    let observable = design.observable();
    // Type A and drift propagated through the fixed coefficients c_k.
    let coeffs: Vec<Vector3<f64>> = (0..k_n).map(|k| design.coeff(k)).collect();
    let prop = |x: &[f64]| -> Vector3<f64> {
        (0..k_n)
            .map(|k| coeffs[k].component_mul(&coeffs[k]) * x[k])
            .sum()
    };
    let va_static = prop(v.var_c);
    let va_rot = prop(v.var_a);
    let v_drift = prop(v.drift);
    let mut cov = Matrix3::zeros();
    for k in 0..k_n {
        cov += coeffs[k] * coeffs[k].transpose() * (v.var_c[k] + v.var_a[k] + v.drift[k]);
    }
    for t in terms {
        for eff in &t.effects {
            cov += eff * eff.transpose();
        }
    }
    let ws_dof = |j: usize| -> f64 {
        let mut parts = Vec::new();
        for k in 0..k_n {
            let c2 = coeffs[k][j].powi(2);
            parts.push((c2 * v.var_c[k], v.nu_c[k]));
            parts.push((c2 * v.var_a[k], v.nu_a[k]));
            parts.push((c2 * v.drift[k], v.drift_nu));
        }
        for t in terms {
            parts.push((t.variance()[j], f64::INFINITY));
        }
        welch_satterthwaite(parts)
    };
    let dof_static = |j: usize| {
        welch_satterthwaite((0..k_n).map(|k| (coeffs[k][j].powi(2) * v.var_c[k], v.nu_c[k])))
    };
    let dof_rot = |j: usize| {
        welch_satterthwaite((0..k_n).map(|k| (coeffs[k][j].powi(2) * v.var_a[k], v.nu_a[k])))
    };
    let mut k_cov: f64 = 0.0;
    let mut dof_eff = [None; 3];
    let mut std = [None; 3];
    for j in 0..3 {
        if observable[j] {
            let nu = ws_dof(j);
            k_cov = k_cov.max(coverage_factor(nu));
            dof_eff[j] = nu.is_finite().then_some(nu);
            std[j] = Some(cov[(j, j)].sqrt() * 1e3);
        }
    }
    if k_cov == 0.0 {
        k_cov = 2.0;
    }
    let fin = |x: f64| x.is_finite().then_some(x);
    let mut budget_terms = vec![
        BudgetTerm {
            name: "static azimuth scatter (Â0)".into(),
            kind: "A".into(),
            std_mm: std::array::from_fn(|j| va_static[j].sqrt() * 1e3),
            dof: fin(dof_static(0).min(dof_static(1)).min(dof_static(2))),
        },
        BudgetTerm {
            name: "per-revolution scatter (Â)".into(),
            kind: "A".into(),
            std_mm: std::array::from_fn(|j| va_rot[j].sqrt() * 1e3),
            dof: fin(dof_rot(0).min(dof_rot(1)).min(dof_rot(2))),
        },
        if v.drift_estimated {
            BudgetTerm {
                name: "bias drift between static and rotation windows (estimated from the revolutions; exceeds the noise model)".into(),
                kind: "A".into(),
                std_mm: std::array::from_fn(|j| v_drift[j].sqrt() * 1e3),
                dof: fin(v.drift_nu),
            }
        } else {
            BudgetTerm {
                name: "bias drift between static and rotation windows (noise model)".into(),
                kind: "B".into(),
                std_mm: std::array::from_fn(|j| v_drift[j].sqrt() * 1e3),
                dof: None,
            }
        },
    ];
    for t in terms {
        let var = t.variance();
        budget_terms.push(BudgetTerm {
            name: t.name.into(),
            kind: "B".into(),
            std_mm: std::array::from_fn(|j| var[j].sqrt() * 1e3),
            dof: None,
        });
    }
    Budget {
        terms: budget_terms,
        cov,
        std,
        dof_eff,
        k_cov,
        random_var: va_static + va_rot + v_drift,
    }
}

/// Per-revolution estimates: (ρ0, W/|W|) = (Â_rev − Â0)/|W| from each revolution alone
/// (calibration-method.md, "Reference result": the scatter of repeated revolutions).
fn per_revolution(
    s: &Setup,
    fits: &[Vec<HarmonicFit>],
    rev_directions: &[Vec<Option<[f64; 3]>>],
    sensitive_axes: &[SensitiveAxis],
) -> Vec<PositionRevolutions> {
    let (n_acc, omega) = (s.n_acc, s.omega);
    s.inp
        .positions
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let dirs = &rev_directions[k];
            let revolutions: Vec<RevolutionEstimate> = p
                .rotation
                .revolutions
                .iter()
                .enumerate()
                .map(|(r, rev)| {
                    let delta: Vec<f64> = (0..n_acc)
                        .map(|i| rev.mean_mps2[i] - fits[k][i].constant_mps2)
                        .collect();
                    let projection_mm = (0..n_acc)
                        .map(|i| {
                            dirs[i].map(|_| {
                                let w = w_vector(
                                    &(s.spin[k] * omega),
                                    &Vector3::from(sensitive_axes[i].vector),
                                )
                                .norm();
                                delta[i] / w * 1e3
                            })
                        })
                        .collect();
                    RevolutionEstimate {
                        revolution: r + 1,
                        delta_mps2: delta,
                        projection_mm,
                    }
                })
                .collect();
            let scatter_mm = (0..n_acc)
                .map(|i| {
                    let v: Vec<f64> = revolutions
                        .iter()
                        .filter_map(|r| r.projection_mm[i])
                        .collect();
                    (v.len() >= 2).then(|| {
                        let m = v.iter().sum::<f64>() / v.len() as f64;
                        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64)
                            .sqrt()
                    })
                })
                .collect();
            PositionRevolutions {
                position: k + 1,
                directions: dirs.clone(),
                scatter_mm,
                lost_samples: p.rotation.lost,
                revolutions,
            }
        })
        .collect()
}

/// Relative arms ρ_b − ρ_a: independent parts add, shared Type B causes subtract
/// (GUM 5.2, fully correlated inputs).
fn relative_arms(solved: &[Solved]) -> Vec<RelativeArm> {
    let n_acc = solved.len();
    let mut relative_arms = Vec::new();
    for a in 0..n_acc {
        for b in a + 1..n_acc {
            let (sa, sb) = (&solved[a], &solved[b]);
            let mut var = sa.random_var + sb.random_var;
            for (ta, tb) in sa.terms.iter().zip(&sb.terms) {
                if ta.shared {
                    for (ea, eb) in ta.effects.iter().zip(&tb.effects) {
                        let d = eb - ea;
                        var += d.component_mul(&d);
                    }
                } else {
                    var += ta.variance() + tb.variance();
                }
            }
            relative_arms.push(RelativeArm {
                from: a + 1,
                to: b + 1,
                delta_mm: std::array::from_fn(|j| (sb.rho0[j] - sa.rho0[j]) * 1e3),
                std_mm: std::array::from_fn(|j| {
                    (sa.observable[j] && sb.observable[j]).then(|| var[j].sqrt() * 1e3)
                }),
            });
        }
    }
    relative_arms
}
