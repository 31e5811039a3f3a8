//! GUM uncertainty: the weighted least-squares design and its propagation, the bias-drift
//! variance of Â − Â0 for a random-walk bias over the actual window timeline, and the
//! Type B terms from stated inputs (each a list of independent causes whose effect on ρ0
//! is propagated through the same linear solution).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::{outer_to_p, spin_axis_p, w_vector};
pub use crate::units::ARCSEC;

/// Stated inputs of the Type B terms (standard uncertainties). Defaults suit a precision
/// three-axis table; enter the table's certificate values where known.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct TypeBInputs {
    /// Table angle accuracy of the middle and inner axes (each position, each axis), arcsec.
    pub table_angle_arcsec: f64,
    /// Outer-axis rate accuracy, ppm (W scales with ω², so δρ/ρ = 2·δω/ω).
    pub rate_ppm: f64,
    /// Sensitive-axis misalignment, mrad, used only when the plan's static gravity
    /// directions cannot estimate the sensitive vector (fewer than 4 independent ones).
    pub misalignment_mrad: f64,
    /// Scale-factor uncertainty of the accelerometers, ppm: used when the scale is not
    /// taken from the static gravity readings (see `gravity_std_mps2`).
    pub scale_factor_ppm: f64,
    /// Local gravity, m/s², and its standard uncertainty. The static readings measure
    /// s·g, so the scale s follows from them only as well as g is known: it is used when
    /// gravity_std/g < scale_factor_ppm (enter the local value to benefit), otherwise
    /// only the direction of s·e is taken from gravity and the scale stays nominal.
    pub gravity_mps2: f64,
    pub gravity_std_mps2: f64,
    /// Distance by which the middle/inner axes may miss the outer axis, mm (each
    /// horizontal direction of the outer gimbal).
    pub axis_intersection_mm: f64,
    /// Uncertainty of a revolution window's boundary, samples (sample-clock/table
    /// alignment); the window itself is exact on the sample clock.
    pub gating_samples: f64,
    /// IMU sample-clock accuracy, ppm (a clock error stretches the revolution window).
    pub imu_clock_ppm: f64,
    /// Lever-arm magnitude assumed for the ρ-proportional terms where ρ is not measured:
    /// by plan prediction, and in the blind directions of a partly observable plan, mm.
    pub expected_arm_mm: f64,
}

impl Default for TypeBInputs {
    fn default() -> Self {
        Self {
            table_angle_arcsec: 10.0,
            rate_ppm: 20.0,
            misalignment_mrad: 1.0,
            scale_factor_ppm: 500.0,
            gravity_mps2: crate::geometry::G,
            gravity_std_mps2: 0.01,
            axis_intersection_mm: 0.02,
            gating_samples: 0.5,
            imu_clock_ppm: 50.0,
            expected_arm_mm: 50.0,
        }
    }
}

impl TypeBInputs {
    /// All terms zero (tests of the Type A part alone).
    pub fn none() -> Self {
        Self {
            table_angle_arcsec: 0.0,
            rate_ppm: 0.0,
            misalignment_mrad: 0.0,
            scale_factor_ppm: 0.0,
            gravity_mps2: crate::geometry::G,
            gravity_std_mps2: 0.0,
            axis_intersection_mm: 0.0,
            gating_samples: 0.0,
            imu_clock_ppm: 0.0,
            expected_arm_mm: 0.0,
        }
    }

    pub fn validate(&self) -> Result<(), crate::plan::InputError> {
        let fields = [
            ("type_b.table_angle_arcsec", self.table_angle_arcsec),
            ("type_b.rate_ppm", self.rate_ppm),
            ("type_b.misalignment_mrad", self.misalignment_mrad),
            ("type_b.scale_factor_ppm", self.scale_factor_ppm),
            ("type_b.gravity_std_mps2", self.gravity_std_mps2),
            ("type_b.axis_intersection_mm", self.axis_intersection_mm),
            ("type_b.gating_samples", self.gating_samples),
            ("type_b.imu_clock_ppm", self.imu_clock_ppm),
            ("type_b.expected_arm_mm", self.expected_arm_mm),
        ];
        if !(self.gravity_mps2.is_finite() && (9.7..=9.9).contains(&self.gravity_mps2)) {
            return Err(crate::plan::InputError {
                field: "type_b.gravity_mps2".into(),
                message: "must be within 9.7..9.9".into(),
            });
        }
        for (f, v) in fields {
            if !(v.is_finite() && v >= 0.0) {
                return Err(crate::plan::InputError {
                    field: f.into(),
                    message: "must be finite and ≥ 0".into(),
                });
            }
        }
        Ok(())
    }
}

/// Weighted least squares for one accelerometer: rows W_k, variances v_k. Solved by the
/// pseudo-inverse so a partly blind plan still yields its observable components.
#[derive(Debug, Clone)]
pub struct Design {
    pub ws: Vec<Vector3<f64>>,
    pub vs: Vec<f64>,
    /// (Σ W Wᵀ/v)⁺: the covariance of ρ0 when the v_k are the true variances.
    pub npinv: Matrix3<f64>,
    /// Projector onto the unobservable subspace.
    pub null_proj: Matrix3<f64>,
    pub rank: usize,
}

impl Design {
    pub fn new(ws: Vec<Vector3<f64>>, vs: Vec<f64>) -> Self {
        let mut n = Matrix3::zeros();
        for (w, v) in ws.iter().zip(&vs) {
            n += w * w.transpose() / *v;
        }
        let eig = n.symmetric_eigen();
        let lmax = eig.eigenvalues.max().max(f64::MIN_POSITIVE);
        let tol = lmax * crate::observability::RANK_TOLERANCE.powi(2);
        let (mut npinv, mut null_proj, mut rank) = (Matrix3::zeros(), Matrix3::zeros(), 0);
        for i in 0..3 {
            let u = eig.eigenvectors.column(i).into_owned();
            let l = eig.eigenvalues[i];
            if l > tol {
                npinv += u * u.transpose() / l;
                rank += 1;
            } else {
                null_proj += u * u.transpose();
            }
        }
        Self {
            ws,
            vs,
            npinv,
            null_proj,
            rank,
        }
    }

    /// Coefficient vector c_k: ρ0 = Σ c_k·d_k.
    pub fn coeff(&self, k: usize) -> Vector3<f64> {
        self.npinv * self.ws[k] / self.vs[k]
    }

    pub fn solve(&self, ds: &[f64]) -> Vector3<f64> {
        (0..self.ws.len()).map(|k| self.coeff(k) * ds[k]).sum()
    }

    /// Component j is observable when e_j has no part in the blind subspace.
    pub fn observable(&self) -> [bool; 3] {
        std::array::from_fn(|j| self.null_proj[(j, j)] < 1e-8)
    }

    /// First-order δρ0 for perturbed rows W_k + δW_k given residuals r_k.
    pub fn delta_for_w(
        &self,
        dws: &[Vector3<f64>],
        rho0: &Vector3<f64>,
        residuals: &[f64],
    ) -> Vector3<f64> {
        let mut s = Vector3::zeros();
        for k in 0..self.ws.len() {
            s += (dws[k] * residuals[k] - self.ws[k] * dws[k].dot(rho0)) / self.vs[k];
        }
        self.npinv * s
    }
}

/// ∫ F(u)² du for F(u) = ∫_u^∞ f, f piecewise constant on `windows` (t0, t1, density)
/// with ∫ f = 0: the variance of ∫ f·b for a unit random walk b (Var = q²·∫F²).
pub fn random_walk_functional(windows: &[(f64, f64, f64)]) -> f64 {
    let mut points: Vec<f64> = windows.iter().flat_map(|w| [w.0, w.1]).collect();
    points.sort_by(f64::total_cmp);
    points.dedup();
    let density = |t: f64| -> f64 {
        windows
            .iter()
            .filter(|w| w.0 <= t && t < w.1)
            .map(|w| w.2)
            .sum()
    };
    // Walk from the right end, where F = 0.
    let (mut f_right, mut total) = (0.0, 0.0);
    for seg in points.windows(2).rev() {
        let (a, b) = (seg[0], seg[1]);
        let len = b - a;
        let f_left = f_right + density(0.5 * (a + b)) * len;
        total += len / 3.0 * (f_left * f_left + f_left * f_right + f_right * f_right);
        f_right = f_left;
    }
    total
}

/// Variance of Â − Â0 due to the bias random walk, per unit q² (s), for one timeline:
/// the static windows average with weight −1/N each, the rotation window with +1.
pub(crate) fn drift_functional(statics: &[(f64, f64)], rotation: (f64, f64)) -> f64 {
    let n = statics.len() as f64;
    let mut w: Vec<(f64, f64, f64)> = statics
        .iter()
        .map(|&(a, b)| (a, b, -1.0 / (n * (b - a))))
        .collect();
    w.push((rotation.0, rotation.1, 1.0 / (rotation.1 - rotation.0)));
    random_walk_functional(&w)
}

/// Random-walk strength q² ((m/s²)²/s) estimated from consecutive revolution means of
/// duration `rev_s`: E[(m_{j+h} − m_j)²] = 2σ_w² + q²·T·(h − 1/3) for white noise σ_w² per
/// mean, so the slope over lags h = 1..R/2 estimates q²·T. None with fewer than 6 means.
pub fn random_walk_from_revolutions(means: &[f64], rev_s: f64) -> Option<f64> {
    let r = means.len();
    if r < 6 {
        return None;
    }
    let lags: Vec<(f64, f64)> = (1..=r / 2)
        .map(|h| {
            let d: f64 = (0..r - h)
                .map(|j| (means[j + h] - means[j]).powi(2))
                .sum::<f64>()
                / (r - h) as f64;
            (h as f64 - 1.0 / 3.0, d)
        })
        .collect();
    let n = lags.len() as f64;
    let mx = lags.iter().map(|l| l.0).sum::<f64>() / n;
    let my = lags.iter().map(|l| l.1).sum::<f64>() / n;
    let sxx: f64 = lags.iter().map(|l| (l.0 - mx).powi(2)).sum();
    let sxy: f64 = lags.iter().map(|l| (l.0 - mx) * (l.1 - my)).sum();
    Some(sxy / sxx / rev_s)
}

/// Per-position inputs to the Type B terms for one accelerometer.
pub struct TypeBContext<'a> {
    pub type_b: &'a TypeBInputs,
    /// (β, γ) of each position, rad.
    pub angles: &'a [(f64, f64)],
    pub omega_radps: f64,
    /// Sensitive vector used in W.
    pub se: Vector3<f64>,
    /// The sensitive-vector fit (covariance, gain), or None when the axis is nominal.
    pub se_fit: Option<&'a crate::static_fit::SensitiveFit>,
    /// With a fit: whether its scale is used (else only its direction, nominal scale).
    pub scale_from_gravity: bool,
    pub rho0: Vector3<f64>,
    pub residuals: &'a [f64],
    /// First-harmonic amplitude of gravity at each position, m/s².
    pub harmonic_mps2: &'a [f64],
    /// Total relative gating error of each position's window (fraction of the window).
    pub gating_fraction: &'a [f64],
}

/// One Type B term: independent causes, each with its effect δρ0 (m). `shared` causes are
/// the same physical quantity for every accelerometer (cause i ↔ cause i), so relative
/// arms subtract them; unshared ones are independent between accelerometers.
#[derive(Debug, Clone)]
pub struct TermEffects {
    pub name: &'static str,
    pub shared: bool,
    pub effects: Vec<Vector3<f64>>,
    /// Per cause, how it moves the data Â_k − Â0_k away from the model (W_k, ρ0), m/s²
    /// per position: what it does to the residuals (the goodness of fit counts it).
    pub data: Vec<Vec<f64>>,
}

impl TermEffects {
    pub fn variance(&self) -> Vector3<f64> {
        self.effects.iter().map(|e| e.component_mul(e)).sum()
    }
}

pub fn type_b_terms(design: &Design, ctx: &TypeBContext) -> Vec<TermEffects> {
    let tb = ctx.type_b;
    let k_n = ctx.angles.len();
    let w_of = |beta: f64, gamma: f64, se: &Vector3<f64>| {
        w_vector(&(spin_axis_p(beta, gamma) * ctx.omega_radps), se)
    };
    let mut terms = Vec::new();

    // Table angle accuracy: each position's β and γ independently. An angle error turns
    // the spin axis (W_k) and, when se is estimated from the static gravity directions,
    // moves the estimate: the static constant c_k changes by g·(δω̂_k, se).
    let du = tb.table_angle_arcsec * ARCSEC;
    let mut effects = Vec::new();
    let mut data = Vec::new();
    for k in 0..k_n {
        let (b, g) = ctx.angles[k];
        for (db, dg) in [(du, 0.0), (0.0, du)] {
            let mut dws = vec![Vector3::zeros(); k_n];
            let d_axis = spin_axis_p(b + db, g + dg) - spin_axis_p(b, g);
            dws[k] = w_of(b + db, g + dg, &ctx.se) - design.ws[k];
            if let Some(fit) = ctx.se_fit {
                // The solver reads c_k + δc_k with the nominal axis: its se moves by
                // gain·δc while the data keep the true one (so this part enters with the
                // opposite sign to the spin-axis change: δW = W_true − W_used).
                let dse = fit.gain[k] * (crate::geometry::G * d_axis.dot(&ctx.se));
                for (kk, dw) in dws.iter_mut().enumerate() {
                    let (bb, gg) = ctx.angles[kk];
                    *dw -= w_of(bb, gg, &(ctx.se + dse)) - design.ws[kk];
                }
            }
            effects.push(design.delta_for_w(&dws, &ctx.rho0, ctx.residuals));
            data.push(dws.iter().map(|dw| dw.dot(&ctx.rho0)).collect());
        }
    }
    terms.push(TermEffects {
        name: "table angle accuracy",
        shared: true,
        effects,
        data,
    });

    // Rate accuracy: W ∝ ω².
    let s = 2.0 * tb.rate_ppm * 1e-6;
    let dws: Vec<_> = design.ws.iter().map(|w| w * s).collect();
    terms.push(TermEffects {
        name: "rate accuracy",
        shared: true,
        effects: vec![design.delta_for_w(&dws, &ctx.rho0, ctx.residuals)],
        data: vec![dws.iter().map(|dw| dw.dot(&ctx.rho0)).collect()],
    });

    // Sensitive axis: the estimate's covariance, or the stated misalignment and scale.
    let mut effects = Vec::new();
    let mut data = Vec::new();
    let mut perturb = |dse: Vector3<f64>| {
        let dws: Vec<_> = ctx
            .angles
            .iter()
            .zip(&design.ws)
            .map(|(&(b, g), w)| w_of(b, g, &(ctx.se + dse)) - w)
            .collect();
        effects.push(design.delta_for_w(&dws, &ctx.rho0, ctx.residuals));
        data.push(dws.iter().map(|dw| dw.dot(&ctx.rho0)).collect());
    };
    let name = match ctx.se_fit {
        Some(fit) => {
            let eig = fit.cov.symmetric_eigen();
            for i in 0..3 {
                perturb(eig.eigenvectors.column(i) * eig.eigenvalues[i].max(0.0).sqrt());
            }
            if ctx.scale_from_gravity {
                "sensitive axis (estimated from static gravity)"
            } else {
                "sensitive axis direction (estimated from static gravity)"
            }
        }
        None => {
            let e = ctx.se.normalize();
            let p1 = e
                .cross(&if e.x.abs() < 0.9 {
                    Vector3::x()
                } else {
                    Vector3::y()
                })
                .normalize();
            let p2 = e.cross(&p1);
            let m = tb.misalignment_mrad * 1e-3;
            perturb(p1 * m);
            perturb(p2 * m);
            perturb(e * tb.scale_factor_ppm * 1e-6);
            "sensitive axis (nominal: misalignment and scale)"
        }
    };
    terms.push(TermEffects {
        name,
        shared: false,
        effects,
        data,
    });
    // Scale of s·e: from gravity (uncertain as g is, common to all accelerometers) or
    // nominal (the stated scale-factor uncertainty, per accelerometer).
    let scale_perturb = |rel: f64| {
        let dws: Vec<_> = ctx
            .angles
            .iter()
            .zip(&design.ws)
            .map(|(&(b, g), w)| w_of(b, g, &(ctx.se * (1.0 + rel))) - w)
            .collect();
        (
            design.delta_for_w(&dws, &ctx.rho0, ctx.residuals),
            dws.iter().map(|dw| dw.dot(&ctx.rho0)).collect::<Vec<f64>>(),
        )
    };
    if ctx.se_fit.is_some() {
        if ctx.scale_from_gravity {
            let (e, d) = scale_perturb(tb.gravity_std_mps2 / tb.gravity_mps2);
            terms.push(TermEffects {
                name: "scale from local gravity",
                shared: true,
                effects: vec![e],
                data: vec![d],
            });
        } else {
            let (e, d) = scale_perturb(tb.scale_factor_ppm * 1e-6);
            terms.push(TermEffects {
                name: "scale factor (nominal)",
                shared: false,
                effects: vec![e],
                data: vec![d],
            });
        }
    }

    // Axis intersection: an offset δ fixed in the outer gimbal moves the effective arm by
    // M_k·δ at position k (δd_k = W_k·M_k·δ).
    let mut effects = Vec::new();
    let mut data = Vec::new();
    for dir in [Vector3::x(), Vector3::z()] {
        let delta = dir * tb.axis_intersection_mm * 1e-3;
        let d: Vec<f64> = (0..k_n)
            .map(|k| design.ws[k].dot(&(outer_to_p(ctx.angles[k].0, ctx.angles[k].1) * delta)))
            .collect();
        effects.push(design.solve(&d));
        data.push(d);
    }
    terms.push(TermEffects {
        name: "axis intersection",
        shared: true,
        effects,
        data,
    });

    // Revolution gating: a window error ε (fraction of the window) leaves up to H·ε of the
    // gravity harmonic in Â; rms over the unknown phase H·ε/√2.
    let data: Vec<Vec<f64>> = (0..k_n)
        .map(|k| {
            let mut d = vec![0.0; k_n];
            d[k] = ctx.harmonic_mps2[k] * ctx.gating_fraction[k] / std::f64::consts::SQRT_2;
            d
        })
        .collect();
    terms.push(TermEffects {
        name: "revolution gating",
        shared: true,
        effects: data.iter().map(|d| design.solve(d)).collect(),
        data,
    });
    terms
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two adjacent windows of length T (mean difference): Var = q²·2T/3.
    #[test]
    fn random_walk_functional_of_adjacent_windows() {
        let t = 7.0;
        let v = random_walk_functional(&[(0.0, t, -1.0 / t), (t, 2.0 * t, 1.0 / t)]);
        assert!((v - 2.0 * t / 3.0).abs() < 1e-12, "{v}");
        // Separated by a gap g: T/3 + g + T/3.
        let g = 3.0;
        let v = random_walk_functional(&[(0.0, t, -1.0 / t), (t + g, 2.0 * t + g, 1.0 / t)]);
        assert!((v - (2.0 * t / 3.0 + g)).abs() < 1e-12, "{v}");
    }
}
