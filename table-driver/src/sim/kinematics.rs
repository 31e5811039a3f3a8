//! Rigid-body kinematics of the simulated table (the simulator's physics, kept
//! independent of `calib-solver`'s geometry so that one checks the other).
//!
//! Frames as in `calibration-method.md`: base B (Y_B up), outer axis (α) along Y_B,
//! middle axis (β) along Z of the outer gimbal, inner axis (γ) along Y of the middle
//! gimbal; R_BP = Rot_Y(α)·Rot_Z(β)·Rot_Y(γ) maps platter (P) coordinates to B.

use nalgebra::{Matrix3, Rotation3, Vector3};

/// Standard gravity, m/s² (the unit `g` of KVH accelerometer words).
pub const STANDARD_GRAVITY: f64 = 9.80665;

/// True mechanical state of the three gimbals: angle, rate and angular acceleration of
/// axes 1 (α, outer), 2 (β, middle), 3 (γ, inner), in rad, rad/s, rad/s².
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GimbalState {
    pub angle_rad: [f64; 3],
    pub rate_rads: [f64; 3],
    pub accel_rads2: [f64; 3],
}

/// How the table base sits in the world: the outer axis tilted from the vertical by
/// `tilt_rad`, towards the horizontal direction at `tilt_azimuth_rad` measured in the
/// X_B–Z_B plane from X_B towards Z_B; `gravity_mps2` its magnitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseAttitude {
    pub tilt_rad: f64,
    pub tilt_azimuth_rad: f64,
    pub gravity_mps2: f64,
}

impl Default for BaseAttitude {
    fn default() -> Self {
        Self {
            tilt_rad: 0.0,
            tilt_azimuth_rad: 0.0,
            gravity_mps2: STANDARD_GRAVITY,
        }
    }
}

impl BaseAttitude {
    /// Gravity in the base frame: g_B = −g·u, u the world's "up" seen from the base.
    pub fn gravity_b(&self) -> Vector3<f64> {
        let (s, c) = self.tilt_rad.sin_cos();
        let up = Vector3::new(
            s * self.tilt_azimuth_rad.cos(),
            c,
            s * self.tilt_azimuth_rad.sin(),
        );
        -self.gravity_mps2 * up
    }
}

/// Motion of the platter frame P, all vectors in P coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlatterMotion {
    /// R_BP (P → B).
    pub r_bp: Matrix3<f64>,
    /// Angular velocity ω of P relative to the (inertial) base, rad/s.
    pub omega: Vector3<f64>,
    /// Angular acceleration ω̇, rad/s².
    pub omega_dot: Vector3<f64>,
    /// Gravity g_P = R_BPᵀ·g_B, m/s².
    pub gravity: Vector3<f64>,
}

impl PlatterMotion {
    /// Specific force at the point `rho` (m, from O, in P): f = ω̇×ρ + ω×(ω×ρ) − g_P.
    /// O, where the axes meet, is fixed, so the point's acceleration is purely rotational.
    pub fn specific_force(&self, rho: &Vector3<f64>) -> Vector3<f64> {
        self.omega_dot.cross(rho) + self.omega.cross(&self.omega.cross(rho)) - self.gravity
    }
}

fn rot_y(a: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::y_axis(), a).matrix()
}

fn rot_z(a: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::z_axis(), a).matrix()
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    v.cross_matrix()
}

/// Platter motion for a gimbal state, including the angular velocity and acceleration
/// contributed by moving middle and inner axes.
///
/// ω_P = Ry(γ)ᵀ·(Rz(β)ᵀ·α̇·ŷ + β̇·ẑ) + γ̇·ŷ, and ω̇_P its time derivative (for a body's
/// own angular velocity the derivative is the same seen from either frame).
pub fn platter_motion(state: &GimbalState, base: &BaseAttitude) -> PlatterMotion {
    let [a, b, c] = state.angle_rad;
    let [da, db, dc] = state.rate_rads;
    let [dda, ddb, ddc] = state.accel_rads2;
    let y = Vector3::y();
    let z = Vector3::z();
    let ry_a = rot_y(a);
    let rz_b = rot_z(b);
    let ry_c = rot_y(c);
    let r_bp = ry_a * rz_b * ry_c;

    // u: angular velocity of the middle gimbal, in middle-gimbal coordinates.
    let rz_bt_y = rz_b.transpose() * y;
    let u = rz_bt_y * da + z * db;
    // d/dt(Rᵀ) = −[ω_rel]×·Rᵀ for R = Rot(axis, θ(t)) with ω_rel = θ̇·axis.
    let du = -skew(&(z * db)) * rz_bt_y * da + rz_bt_y * dda + z * ddb;
    let omega = ry_c.transpose() * u + y * dc;
    let omega_dot = -skew(&(y * dc)) * ry_c.transpose() * u + ry_c.transpose() * du + y * ddc;
    let gravity = r_bp.transpose() * base.gravity_b();
    PlatterMotion {
        r_bp,
        omega,
        omega_dot,
        gravity,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The spec's closed form: turning the outer axis alone at ω gives
    /// ω_P = ω·(cos γ·sin β, cos β, sin γ·sin β).
    #[test]
    fn outer_axis_rate_matches_spec_closed_form() {
        for &(b, c) in &[
            (0.0, 0.0),
            (0.7, 0.0),
            (0.7, 0.7),
            (-0.7, -0.7),
            (1.1, -2.0),
        ] {
            let w = 1.3;
            let s = GimbalState {
                angle_rad: [0.4, b, c],
                rate_rads: [w, 0.0, 0.0],
                ..Default::default()
            };
            let m = platter_motion(&s, &BaseAttitude::default());
            let f: f64 = b;
            let g: f64 = c;
            let expect = w * Vector3::new(g.cos() * f.sin(), f.cos(), g.sin() * f.sin());
            assert!(
                (m.omega - expect).norm() < 1e-12,
                "{:?} vs {:?}",
                m.omega,
                expect
            );
            assert!(m.omega_dot.norm() < 1e-12);
        }
    }

    /// ω̇ must be the time derivative of ω along a trajectory with all axes moving.
    #[test]
    fn omega_dot_is_derivative_of_omega() {
        let traj = |t: f64| GimbalState {
            angle_rad: [
                0.3 + 0.5 * t + 0.1 * t * t,
                -0.2 + 0.3 * t - 0.2 * t * t,
                0.9 - 0.4 * t + 0.3 * t * t,
            ],
            rate_rads: [0.5 + 0.2 * t, 0.3 - 0.4 * t, -0.4 + 0.6 * t],
            accel_rads2: [0.2, -0.4, 0.6],
        };
        let base = BaseAttitude::default();
        let h = 1e-6;
        for &t in &[0.0, 0.5, 1.7] {
            let d = (platter_motion(&traj(t + h), &base).omega
                - platter_motion(&traj(t - h), &base).omega)
                / (2.0 * h);
            let m = platter_motion(&traj(t), &base);
            assert!(
                (d - m.omega_dot).norm() < 1e-7,
                "t={t}: {d:?} vs {:?}",
                m.omega_dot
            );
        }
    }

    /// At rest and level, an accelerometer whose axis points up reads +g.
    #[test]
    fn level_rest_reads_plus_g_upwards() {
        let m = platter_motion(&GimbalState::default(), &BaseAttitude::default());
        let f = m.specific_force(&Vector3::new(0.01, 0.02, 0.03));
        assert!((f - Vector3::new(0.0, STANDARD_GRAVITY, 0.0)).norm() < 1e-12);
    }
}
