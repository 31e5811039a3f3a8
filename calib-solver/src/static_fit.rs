//! Static analysis: per position and accelerometer, the first-harmonic fit over azimuth
//! m(α) = c + a·cos α + b·sin α (c = Â0); the outer axis' tilt from the harmonics; and
//! each accelerometer's effective sensitive vector s·e (and bias) from the constants,
//! c_k = g·(ω̂_k, s·e) + bias, since gravity in P is −g·ω̂_k for a vertical outer axis.

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::{G, outer_to_p};
use crate::units::ARCSEC;

/// Harmonic fit of one accelerometer at one position.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HarmonicFit {
    /// 1-based accelerometer index.
    pub index: usize,
    pub azimuth_deg: Vec<f64>,
    pub azimuth_means_mps2: Vec<f64>,
    /// c (= Â0), a, b.
    pub constant_mps2: f64,
    pub cos_mps2: f64,
    pub sin_mps2: f64,
    pub amplitude_mps2: f64,
    /// Phase φ of a·cos α + b·sin α = A·cos(α − φ), degrees.
    pub phase_deg: f64,
    /// Residual scatter about the fit (dof = azimuths − 3), m/s².
    pub residual_std_mps2: f64,
    /// Degrees of freedom of the constant (null in JSON when infinite: three azimuths).
    #[cfg_attr(feature = "openapi", schema(value_type = Option<f64>))]
    #[serde(deserialize_with = "null_is_infinite")]
    pub dof: f64,
    /// Standard uncertainty of the constant, m/s².
    pub constant_std_mps2: f64,
}

/// Reads back what serde_json writes for a non-finite f64 (`null`) as +∞ (an unbounded
/// dof), so a stored fit decodes to what was stored.
fn null_is_infinite<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
}

/// Fits c + a cos α + b sin α. `mean_var` is each azimuth mean's variance from its own
/// samples, used for the constant when there is no residual dof (three azimuths).
pub fn fit_harmonic(
    index: usize,
    azimuth_rad: &[f64],
    means: &[f64],
    mean_var: &[f64],
) -> HarmonicFit {
    let n = means.len();
    let x = DMatrix::from_fn(n, 3, |r, c| match c {
        0 => 1.0,
        1 => azimuth_rad[r].cos(),
        _ => azimuth_rad[r].sin(),
    });
    let y = DVector::from_column_slice(means);
    let ntn = (x.transpose() * &x)
        .try_inverse()
        .unwrap_or_else(|| DMatrix::zeros(3, 3));
    let beta = &ntn * x.transpose() * &y;
    let resid = &y - &x * &beta;
    let dof = n as f64 - 3.0;
    let (s2, var_c, dof_c) = if dof >= 1.0 {
        let s2 = resid.norm_squared() / dof;
        (s2, s2 * ntn[(0, 0)], dof)
    } else {
        let v = mean_var.iter().sum::<f64>() / (n * n) as f64;
        (0.0, v, f64::INFINITY)
    };
    let (c, a, b) = (beta[0], beta[1], beta[2]);
    HarmonicFit {
        index,
        azimuth_deg: azimuth_rad.iter().map(|v| v.to_degrees()).collect(),
        azimuth_means_mps2: means.to_vec(),
        constant_mps2: c,
        cos_mps2: a,
        sin_mps2: b,
        amplitude_mps2: a.hypot(b),
        phase_deg: b.atan2(a).to_degrees(),
        residual_std_mps2: s2.sqrt(),
        dof: dof_c,
        constant_std_mps2: var_c.sqrt(),
    }
}

/// Variance of the fitted cos/sin coefficients for equally spaced azimuths: 2s²/N.
pub(crate) fn harmonic_coeff_var(fit: &HarmonicFit) -> f64 {
    let n = fit.azimuth_means_mps2.len() as f64;
    if fit.dof.is_finite() {
        2.0 * fit.residual_std_mps2.powi(2) / n
    } else {
        2.0 * n * fit.constant_std_mps2.powi(2) / n
    }
}

/// Tilt of the outer axis from the vertical: the world's up direction seen in B has
/// horizontal components (x, z) = sin θ·(cos φ, sin φ).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TiltEstimate {
    pub tilt_arcsec: f64,
    pub tilt_std_arcsec: f64,
    /// φ, measured in the X_B–Z_B plane from X_B towards Z_B, degrees.
    pub direction_deg: f64,
    pub direction_std_deg: f64,
    pub x_arcsec: f64,
    pub z_arcsec: f64,
    pub covariance_arcsec2: [[f64; 2]; 2],
}

/// One (a, b) pair observed by one accelerometer at one position.
pub(crate) struct HarmonicObservation {
    pub beta: f64,
    pub gamma: f64,
    pub se: Vector3<f64>,
    pub a: f64,
    pub b: f64,
    pub var: f64,
}

/// a = g·(p·tx + q·tz), b = g·(q·tx − p·tz) with p = (M e_x, se), q = (M e_z, se).
pub(crate) fn estimate_tilt(obs: &[HarmonicObservation]) -> Option<TiltEstimate> {
    let mut n = nalgebra::Matrix2::zeros();
    let mut rhs = nalgebra::Vector2::zeros();
    for o in obs {
        if o.var.is_nan() || o.var <= 0.0 {
            continue;
        }
        let m = outer_to_p(o.beta, o.gamma);
        let p = (m * Vector3::x()).dot(&o.se);
        let q = (m * Vector3::z()).dot(&o.se);
        for (row, y) in [
            (nalgebra::Vector2::new(p, q) * G, o.a),
            (nalgebra::Vector2::new(q, -p) * G, o.b),
        ] {
            n += row * row.transpose() / o.var;
            rhs += row * y / o.var;
        }
    }
    let cov = n.try_inverse()?;
    if !(cov[(0, 0)].is_finite() && cov[(1, 1)].is_finite()) || n.determinant() <= 0.0 {
        return None;
    }
    let t = cov * rhs;
    let r = t.norm();
    let as2 = (1.0 / ARCSEC).powi(2);
    let (tilt_std, dir_std) = if r > 0.0 {
        let j1 = t / r;
        let j2 = nalgebra::Vector2::new(-t.y, t.x) / (r * r);
        (
            (j1.transpose() * cov * j1)[(0, 0)].sqrt(),
            (j2.transpose() * cov * j2)[(0, 0)].sqrt(),
        )
    } else {
        (cov.trace().sqrt(), std::f64::consts::PI)
    };
    Some(TiltEstimate {
        tilt_arcsec: r.asin() / ARCSEC,
        tilt_std_arcsec: tilt_std / ARCSEC,
        direction_deg: t.y.atan2(t.x).to_degrees(),
        direction_std_deg: dir_std.to_degrees().min(180.0),
        x_arcsec: t.x / ARCSEC,
        z_arcsec: t.y / ARCSEC,
        covariance_arcsec2: [
            [cov[(0, 0)] * as2, cov[(0, 1)] * as2],
            [cov[(1, 0)] * as2, cov[(1, 1)] * as2],
        ],
    })
}

/// Estimated sensitive vector s·e of one accelerometer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SensitiveAxis {
    pub index: usize,
    /// True when estimated from the static gravity directions; false = nominal axis.
    pub estimated: bool,
    /// s·e used in W.
    pub vector: [f64; 3],
    /// |s·e| − 1 of the estimate, ppm (0 for a nominal axis).
    pub scale_error_ppm: f64,
    /// Whether that scale is used (else only the direction, at nominal scale).
    pub scale_from_gravity: bool,
    /// Angle between s·e and the nominal axis, mrad.
    pub misalignment_mrad: f64,
    pub bias_mps2: Option<f64>,
}

/// The fitted sensitive vector with its covariance and its gain on the data:
/// δse = Σ_k gain_k·δc_k (how a disturbance of position k's constant moves it).
#[derive(Debug, Clone)]
pub struct SensitiveFit {
    pub se: Vector3<f64>,
    pub bias: f64,
    pub cov: Matrix3<f64>,
    pub gain: Vec<Vector3<f64>>,
}

/// Least squares c_k = g·(ω̂_k, se) + bias over positions (g the local gravity); None when the gravity
/// directions with the bias column do not have full rank (condition > 1e4).
pub(crate) fn estimate_sensitive_vector(
    spin_axes: &[Vector3<f64>],
    constants: &[f64],
    vars: &[f64],
    gravity_mps2: f64,
) -> Option<SensitiveFit> {
    let k = spin_axes.len();
    if k < 4 {
        return None;
    }
    let x = DMatrix::from_fn(k, 4, |r, c| {
        if c < 3 {
            gravity_mps2 * spin_axes[r][c] / vars[r].sqrt()
        } else {
            1.0 / vars[r].sqrt()
        }
    });
    let y = DVector::from_fn(k, |r, _| constants[r] / vars[r].sqrt());
    // A zero or non-finite variance (a noiseless model) leaves no weights to fit with;
    // nalgebra's SVD never returns on a non-finite matrix.
    if x.iter().chain(y.iter()).any(|v| !v.is_finite()) {
        return None;
    }
    let svd = x.clone().svd(false, false);
    let sv = &svd.singular_values;
    if sv.min() <= 1e-4 * sv.max() {
        return None;
    }
    let ntn_inv = (x.transpose() * &x).try_inverse()?;
    let pinv = &ntn_inv * x.transpose();
    let beta = &pinv * y;
    Some(SensitiveFit {
        se: Vector3::new(beta[0], beta[1], beta[2]),
        bias: beta[3],
        cov: ntn_inv.fixed_view::<3, 3>(0, 0).into_owned(),
        gain: (0..k)
            .map(|r| Vector3::new(pinv[(0, r)], pinv[(1, r)], pinv[(2, r)]) / vars[r].sqrt())
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_infinite_dof_round_trips_through_json_as_null() {
        let az: Vec<f64> = [0.0f64, 120.0, 240.0]
            .iter()
            .map(|d| d.to_radians())
            .collect();
        let fit = fit_harmonic(1, &az, &[9.8, 9.7, 9.9], &[1e-6; 3]);
        assert!(fit.dof.is_infinite());
        let json = serde_json::to_string(&fit).unwrap();
        assert!(json.contains("\"dof\":null"), "{json}");
        let back: HarmonicFit = serde_json::from_str(&json).expect("a stored fit decodes");
        assert!(back.dof.is_infinite(), "{back:?}");
        // A finite dof stays the number it was.
        let five: Vec<f64> = (0..5).map(|i| f64::from(i) * 1.2).collect();
        let fit = fit_harmonic(1, &five, &[9.8, 9.7, 9.9, 9.8, 9.7], &[1e-6; 5]);
        let back: HarmonicFit =
            serde_json::from_str(&serde_json::to_string(&fit).unwrap()).unwrap();
        assert_eq!(back.dof, 2.0);
    }
}
