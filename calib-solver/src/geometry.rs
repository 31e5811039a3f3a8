//! Table geometry (calibration-method.md "Frames and table geometry"): R_BP =
//! Rot_Y(α)·Rot_Z(β)·Rot_Y(γ), the spin axis and gravity in the platter frame P, the
//! design vector W, and the map between controller axes and the method's gimbals.

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// Standard gravity, m/s².
pub const G: f64 = 9.80665;

/// Which controller axis (1..=3) drives a gimbal, with what sign and zero offset:
/// `controller_deg = zero_offset_deg + sign·gimbal_deg`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct AxisMap {
    pub controller_axis: u8,
    pub sign: f64,
    pub zero_offset_deg: f64,
}

/// The table as the method sees it: outer (α, along Y_B), middle (β, along Z of the outer
/// gimbal), inner (γ, along Y of the middle gimbal). Default: controller axes 1, 2, 3,
/// positive, no offset.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct TableGeometry {
    pub outer: AxisMap,
    pub middle: AxisMap,
    pub inner: AxisMap,
}

impl Default for TableGeometry {
    fn default() -> Self {
        let m = |a| AxisMap {
            controller_axis: a,
            sign: 1.0,
            zero_offset_deg: 0.0,
        };
        Self {
            outer: m(1),
            middle: m(2),
            inner: m(3),
        }
    }
}

/// A table description that cannot be used; names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} {message}")]
pub struct GeometryError {
    pub field: &'static str,
    pub message: &'static str,
}

impl TableGeometry {
    pub fn validate(&self) -> Result<(), GeometryError> {
        let maps = [
            ("geometry.outer", self.outer),
            ("geometry.middle", self.middle),
            ("geometry.inner", self.inner),
        ];
        for (f, m) in maps {
            if !(1..=3).contains(&m.controller_axis) {
                return Err(GeometryError {
                    field: f,
                    message: "controller_axis must be 1, 2 or 3",
                });
            }
            if m.sign != 1.0 && m.sign != -1.0 {
                return Err(GeometryError {
                    field: f,
                    message: "sign must be +1 or -1",
                });
            }
            if !m.zero_offset_deg.is_finite() {
                return Err(GeometryError {
                    field: f,
                    message: "zero_offset_deg must be finite",
                });
            }
        }
        let a = [
            self.outer.controller_axis,
            self.middle.controller_axis,
            self.inner.controller_axis,
        ];
        if a[0] == a[1] || a[1] == a[2] || a[0] == a[2] {
            return Err(GeometryError {
                field: "geometry",
                message: "each gimbal needs its own controller axis",
            });
        }
        Ok(())
    }

    /// Controller angles (index = controller axis − 1) for gimbal angles α, β, γ (deg).
    pub fn controller_deg(&self, alpha_deg: f64, beta_deg: f64, gamma_deg: f64) -> [f64; 3] {
        let mut out = [0.0; 3];
        for (m, v) in [
            (self.outer, alpha_deg),
            (self.middle, beta_deg),
            (self.inner, gamma_deg),
        ] {
            out[usize::from(m.controller_axis - 1)] = m.zero_offset_deg + m.sign * v;
        }
        out
    }

    /// Gimbal angles [α, β, γ] (deg) from controller angles (index = axis − 1).
    pub fn gimbal_deg(&self, controller_deg: [f64; 3]) -> [f64; 3] {
        let g = |m: AxisMap| {
            (controller_deg[usize::from(m.controller_axis - 1)] - m.zero_offset_deg) * m.sign
        };
        [g(self.outer), g(self.middle), g(self.inner)]
    }

    /// Controller axis (1..=3) and signed rate to command so the outer gimbal turns at
    /// `rate_dps` (right-handed about Y_B).
    pub fn outer_rate_command(&self, rate_dps: f64) -> (u8, f64) {
        (self.outer.controller_axis, self.outer.sign * rate_dps)
    }
}

pub fn rot_y(a: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::y_axis(), a).matrix()
}

pub fn rot_z(a: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::z_axis(), a).matrix()
}

/// R_BP = Rot_Y(α)·Rot_Z(β)·Rot_Y(γ) (P → B), angles in rad.
pub fn r_bp(alpha: f64, beta: f64, gamma: f64) -> Matrix3<f64> {
    rot_y(alpha) * rot_z(beta) * rot_y(gamma)
}

/// M = (Rot_Z(β)·Rot_Y(γ))ᵀ: outer-gimbal coordinates → P coordinates.
pub fn outer_to_p(beta: f64, gamma: f64) -> Matrix3<f64> {
    (rot_z(beta) * rot_y(gamma)).transpose()
}

/// Unit spin axis of the outer gimbal in P: R_BPᵀ·e_Y = (cos γ·sin β, cos β, sin γ·sin β).
pub fn spin_axis_p(beta: f64, gamma: f64) -> Vector3<f64> {
    Vector3::new(
        gamma.cos() * beta.sin(),
        beta.cos(),
        gamma.sin() * beta.sin(),
    )
}

/// Gravity in P, m/s², for gimbal angles (rad) and a base whose outer axis is tilted:
/// `tilt` = horizontal components (x, z) of the world's up direction seen in B
/// (sin θ·cos φ, sin θ·sin φ). g_B = −g·up, g_P = R_BPᵀ·g_B.
pub fn gravity_p(alpha: f64, beta: f64, gamma: f64, tilt: [f64; 2]) -> Vector3<f64> {
    let s2 = tilt[0] * tilt[0] + tilt[1] * tilt[1];
    let up = Vector3::new(tilt[0], (1.0 - s2).max(0.0).sqrt(), tilt[1]);
    r_bp(alpha, beta, gamma).transpose() * (-G * up)
}

/// W = (ω,e)·ω − |ω|²·e: the centripetal design vector, (W, ρ0) = Â − Â0.
pub fn w_vector(omega: &Vector3<f64>, e: &Vector3<f64>) -> Vector3<f64> {
    omega * omega.dot(e) - e * omega.norm_squared()
}
