//! In-flight compensation (calibration-method.md): each accelerometer's reading is moved
//! to the reference point П, (ŵ_П, e) = Ã − (ω,e)(ω,ρ) + (ρ,e)|ω|² − (ω̇×ρ, e).

use nalgebra::Vector3;

use crate::solve::Calibration;

/// Lever arms ρ (from П, m) and axes e of the accelerometers (channel i ↔ accelerometer i).
#[derive(Debug, Clone, PartialEq)]
pub struct Compensator {
    rho_m: Vec<Vector3<f64>>,
    axes: Vec<Vector3<f64>>,
}

impl Compensator {
    /// From arms in mm relative to П and nominal axes (normalised).
    pub fn new(rho_mm: &[[f64; 3]], axes: &[[f64; 3]]) -> Self {
        assert_eq!(rho_mm.len(), axes.len(), "one axis per lever arm");
        assert!(rho_mm.len() <= 3, "at most three accelerometer channels");
        Self {
            rho_m: rho_mm.iter().map(|r| Vector3::from(*r) * 1e-3).collect(),
            axes: axes.iter().map(|a| Vector3::from(*a).normalize()).collect(),
        }
    }

    /// Uses `rho_mm` (relative to П) of a calibration.
    pub fn from_calibration(cal: &Calibration) -> Self {
        let rho: Vec<[f64; 3]> = cal.accelerometers.iter().map(|a| a.rho_mm).collect();
        let axes: Vec<[f64; 3]> = cal.accelerometers.iter().map(|a| a.axis).collect();
        Self::new(&rho, &axes)
    }

    /// One sample: accel (m/s²) per channel, ω (rad/s) and optionally ω̇ (rad/s²) in the
    /// instrument frame. Channels beyond the calibrated accelerometers pass unchanged.
    pub fn compensate(
        &self,
        accel_mps2: &[f64; 3],
        omega_radps: &[f64; 3],
        omega_dot_radps2: Option<&[f64; 3]>,
    ) -> [f64; 3] {
        let w = Vector3::from(*omega_radps);
        let w2 = w.norm_squared();
        let mut out = *accel_mps2;
        for (i, (rho, e)) in self.rho_m.iter().zip(&self.axes).enumerate() {
            let mut v = accel_mps2[i] - w.dot(e) * w.dot(rho) + rho.dot(e) * w2;
            if let Some(wd) = omega_dot_radps2 {
                v -= Vector3::from(*wd).cross(rho).dot(e);
            }
            out[i] = v;
        }
        out
    }

    /// A batch of consecutive samples at `rate_hz`. With `use_omega_dot`, ω̇ is taken from
    /// the differenced gyro rates (central differences; second-order one-sided at the ends).
    pub fn compensate_batch(
        &self,
        accel_mps2: &[[f64; 3]],
        gyro_radps: &[[f64; 3]],
        rate_hz: f64,
        use_omega_dot: bool,
    ) -> Vec<[f64; 3]> {
        assert_eq!(
            accel_mps2.len(),
            gyro_radps.len(),
            "one gyro sample per accel sample"
        );
        let n = accel_mps2.len();
        let g = |i: usize| Vector3::from(gyro_radps[i]);
        (0..n)
            .map(|i| {
                let wd = (use_omega_dot && n >= 3).then(|| {
                    let d = if i == 0 {
                        -3.0 * g(0) + 4.0 * g(1) - g(2)
                    } else if i == n - 1 {
                        3.0 * g(n - 1) - 4.0 * g(n - 2) + g(n - 3)
                    } else {
                        g(i + 1) - g(i - 1)
                    };
                    let v: [f64; 3] = (d * (0.5 * rate_hz)).into();
                    v
                });
                self.compensate(&accel_mps2[i], &gyro_radps[i], wd.as_ref())
            })
            .collect()
    }
}
