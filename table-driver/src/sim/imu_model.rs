//! The simulated IMU on the platter: three single-axis accelerometers at their own lever
//! arms ρ0 from O, three gyros, and a temperature, with the usual sensor errors.
//!
//! Accelerometer k reads (`calibration-method.md`, measurement model, with errors):
//! A_k = s_k·(e_k, f(ρ0_k)) + Δa_k(t) + ξ_k, f(ρ) = ω̇×ρ + ω×(ω×ρ) − g_P
//! (`PlatterMotion::specific_force`), e_k the true (misaligned) sensitive axis, s_k = 1 +
//! scale factor error, Δa_k a bias doing a random walk, ξ_k white noise; the result is then
//! quantised. Gyro k reads b_k + s_k·(e_k, ω + Ω_e) + white noise: e_k its true
//! (misaligned) axis, s_k = 1 + its scale factor error, ω the platter's rate relative to
//! the base and Ω_e Earth's rate (with `site_latitude_deg`: Ω_e·(cos φ·north + sin φ·up),
//! north = (cos N, 0, −sin N) in B for `north_deg` = N, made horizontal against the true
//! up of a tilted base; none without a latitude, as before).
//!
//! Noise densities are per the Allan convention: a white noise of density N (per √Hz)
//! sampled at f_s has per-sample σ = N·√f_s, so a T-second average has σ = N/√T.
//! Deterministic for a seed: every call draws the same 9 normal deviates in the same order.

use nalgebra::{Rotation3, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::kinematics::{PlatterMotion, STANDARD_GRAVITY};
use crate::imu::Sample;

pub use crate::imu::FrameEncoder;

const UG: f64 = 1e-6 * STANDARD_GRAVITY;
/// Earth's rotation rate, rad/s.
pub const EARTH_RATE_RADPS: f64 = 7.292_115e-5;
const DEG: f64 = std::f64::consts::PI / 180.0;

/// One simulated single-axis accelerometer. In a config file `rho0_mm` and `axis` are
/// required; the error terms default to the [`Default`] (typical tactical-grade) values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccelSimConfig {
    /// Lever arm ρ0 from O to the accelerometer's proof mass, in P, mm.
    pub rho0_mm: [f64; 3],
    /// Nominal sensitive axis, in P (normalised by the model).
    pub axis: [f64; 3],
    /// Small rotation (rotation vector, mrad, in P) taking the nominal axis to the true one.
    #[serde(default)]
    pub misalignment_mrad: [f64; 3],
    /// Scale factor error, ppm (s = 1 + ppm·10⁻⁶).
    #[serde(default = "d_scale_factor_ppm")]
    pub scale_factor_ppm: f64,
    /// Initial bias, µg.
    #[serde(default = "d_bias_ug")]
    pub bias_ug: f64,
    /// Bias random walk, µg/√s (bias instability as a random walk).
    #[serde(default = "d_bias_random_walk")]
    pub bias_random_walk_ug_per_sqrt_s: f64,
    /// White noise density, µg/√Hz.
    #[serde(default = "d_noise_density")]
    pub noise_density_ug_per_sqrt_hz: f64,
    /// Output quantisation step (LSB), µg; 0 = none.
    #[serde(default = "d_quantisation")]
    pub quantisation_ug: f64,
}

fn d_scale_factor_ppm() -> f64 {
    150.0
}
fn d_bias_ug() -> f64 {
    500.0
}
fn d_bias_random_walk() -> f64 {
    0.3
}
fn d_noise_density() -> f64 {
    120.0
}
fn d_quantisation() -> f64 {
    0.5
}

impl Default for AccelSimConfig {
    fn default() -> Self {
        Self {
            rho0_mm: [0.0; 3],
            axis: [1.0, 0.0, 0.0],
            misalignment_mrad: [0.0; 3],
            scale_factor_ppm: d_scale_factor_ppm(),
            bias_ug: d_bias_ug(),
            bias_random_walk_ug_per_sqrt_s: d_bias_random_walk(),
            noise_density_ug_per_sqrt_hz: d_noise_density(),
            quantisation_ug: d_quantisation(),
        }
    }
}

/// One simulated gyro, measuring the platter's angular rate about P axis k.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GyroSimConfig {
    /// Bias, °/h.
    pub bias_dph: f64,
    /// Angle random walk (white rate noise), °/√h.
    pub arw_deg_per_sqrt_h: f64,
    /// Scale factor error, ppm (s = 1 + ppm·10⁻⁶).
    pub scale_factor_ppm: f64,
    /// Small rotation (rotation vector, mrad, in P) taking the nominal axis to the true one.
    pub misalignment_mrad: [f64; 3],
}

impl Default for GyroSimConfig {
    fn default() -> Self {
        Self {
            bias_dph: 1.0,
            arw_deg_per_sqrt_h: 0.012,
            scale_factor_ppm: 0.0,
            misalignment_mrad: [0.0; 3],
        }
    }
}

/// Temperature reported by the IMU: `start_c + drift_c_per_h · t`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TemperatureSimConfig {
    pub start_c: f64,
    pub drift_c_per_h: f64,
}

impl Default for TemperatureSimConfig {
    fn default() -> Self {
        Self {
            start_c: 40.0,
            drift_c_per_h: 0.5,
        }
    }
}

/// The simulated IMU. `Default` is a plausible tactical-grade unit (KVH 1750 class:
/// 120 µg/√Hz, 0.012 °/√h) sitting a few centimetres above O.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImuSimConfig {
    /// Accelerometers 1–3 (sensing, nominally, X, Y, Z of P).
    pub accelerometers: [AccelSimConfig; 3],
    /// Gyros about X, Y, Z of P.
    pub gyros: [GyroSimConfig; 3],
    pub temperature: TemperatureSimConfig,
    /// Site latitude, deg, positive north: the gyros sense Earth's rate. None: no Earth
    /// rate (the table's rotation alone).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub site_latitude_deg: Option<f64>,
    /// Azimuth of north from X_B towards −Z_B, deg (north = (cos, 0, −sin)(north_deg)).
    pub north_deg: f64,
}

impl Default for ImuSimConfig {
    fn default() -> Self {
        Self {
            accelerometers: [
                AccelSimConfig {
                    rho0_mm: [12.0, 38.0, -5.0],
                    axis: [1.0, 0.0, 0.0],
                    misalignment_mrad: [0.0, 0.3, -0.2],
                    scale_factor_ppm: 150.0,
                    bias_ug: 800.0,
                    ..Default::default()
                },
                AccelSimConfig {
                    rho0_mm: [-4.0, 47.0, 6.0],
                    axis: [0.0, 1.0, 0.0],
                    misalignment_mrad: [0.25, 0.0, 0.15],
                    scale_factor_ppm: -120.0,
                    bias_ug: -500.0,
                    ..Default::default()
                },
                AccelSimConfig {
                    rho0_mm: [3.0, 35.0, 14.0],
                    axis: [0.0, 0.0, 1.0],
                    misalignment_mrad: [-0.1, 0.2, 0.0],
                    scale_factor_ppm: 90.0,
                    bias_ug: 1200.0,
                    ..Default::default()
                },
            ],
            gyros: [
                GyroSimConfig {
                    bias_dph: 1.0,
                    ..Default::default()
                },
                GyroSimConfig {
                    bias_dph: -0.7,
                    ..Default::default()
                },
                GyroSimConfig {
                    bias_dph: 0.5,
                    ..Default::default()
                },
            ],
            temperature: TemperatureSimConfig::default(),
            site_latitude_deg: None,
            north_deg: 0.0,
        }
    }
}

/// An invalid simulated-IMU setting; the message names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct ImuSimConfigError {
    pub field: String,
    pub problem: String,
}

impl ImuSimConfig {
    /// The same lever arms and axes with every error, noise and drift set to zero.
    pub fn ideal(&self) -> Self {
        let mut c = self.clone();
        for a in &mut c.accelerometers {
            a.misalignment_mrad = [0.0; 3];
            a.scale_factor_ppm = 0.0;
            a.bias_ug = 0.0;
            a.bias_random_walk_ug_per_sqrt_s = 0.0;
            a.noise_density_ug_per_sqrt_hz = 0.0;
            a.quantisation_ug = 0.0;
        }
        for g in &mut c.gyros {
            *g = GyroSimConfig {
                bias_dph: 0.0,
                arw_deg_per_sqrt_h: 0.0,
                scale_factor_ppm: 0.0,
                misalignment_mrad: [0.0; 3],
            };
        }
        c.temperature.drift_c_per_h = 0.0;
        c
    }

    /// Checks every field, naming the first bad one (e.g. `accelerometers[2].axis`).
    pub fn validate(&self) -> Result<(), ImuSimConfigError> {
        let err = |field: String, problem: &str| ImuSimConfigError {
            field,
            problem: problem.to_string(),
        };
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        for (k, a) in self.accelerometers.iter().enumerate() {
            let f = |name: &str| format!("accelerometers[{}].{name}", k + 1);
            if !finite(&a.rho0_mm) {
                return Err(err(f("rho0_mm"), "must be finite"));
            }
            let n = Vector3::from(a.axis).norm();
            if !(n.is_finite() && n > 1e-9) {
                return Err(err(f("axis"), "must be a finite non-zero vector"));
            }
            if !finite(&a.misalignment_mrad) {
                return Err(err(f("misalignment_mrad"), "must be finite"));
            }
            if !(a.scale_factor_ppm.is_finite() && a.scale_factor_ppm > -1e6) {
                return Err(err(f("scale_factor_ppm"), "must be finite and above -1e6"));
            }
            if !a.bias_ug.is_finite() {
                return Err(err(f("bias_ug"), "must be finite"));
            }
            for (name, v) in [
                (
                    "bias_random_walk_ug_per_sqrt_s",
                    a.bias_random_walk_ug_per_sqrt_s,
                ),
                (
                    "noise_density_ug_per_sqrt_hz",
                    a.noise_density_ug_per_sqrt_hz,
                ),
                ("quantisation_ug", a.quantisation_ug),
            ] {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(err(f(name), "must be finite and >= 0"));
                }
            }
        }
        for (k, g) in self.gyros.iter().enumerate() {
            if !g.bias_dph.is_finite() {
                return Err(err(format!("gyros[{}].bias_dph", k + 1), "must be finite"));
            }
            if !(g.arw_deg_per_sqrt_h.is_finite() && g.arw_deg_per_sqrt_h >= 0.0) {
                return Err(err(
                    format!("gyros[{}].arw_deg_per_sqrt_h", k + 1),
                    "must be finite and >= 0",
                ));
            }
        }
        for (k, g) in self.gyros.iter().enumerate() {
            if !(g.scale_factor_ppm.is_finite() && g.scale_factor_ppm > -1e6) {
                return Err(err(
                    format!("gyros[{}].scale_factor_ppm", k + 1),
                    "must be finite and above -1e6",
                ));
            }
            if !finite(&g.misalignment_mrad) {
                return Err(err(
                    format!("gyros[{}].misalignment_mrad", k + 1),
                    "must be finite",
                ));
            }
        }
        if let Some(l) = self.site_latitude_deg
            && !(l.is_finite() && (-90.0..=90.0).contains(&l))
        {
            return Err(err("site_latitude_deg".into(), "must be within -90..90"));
        }
        if !self.north_deg.is_finite() {
            return Err(err("north_deg".into(), "must be finite"));
        }
        let t = &self.temperature;
        if !(t.start_c.is_finite() && t.drift_c_per_h.is_finite()) {
            return Err(err(
                "temperature".into(),
                "start_c and drift_c_per_h must be finite",
            ));
        }
        Ok(())
    }
}

/// What the simulated IMU really is (the answer a calibration should find).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AccelTruth {
    /// Lever arm ρ0 from O, in P, mm.
    pub rho0_mm: [f64; 3],
    /// True (misaligned) unit sensitive axis e, in P.
    pub axis: [f64; 3],
    /// Scale factor s (1 = perfect).
    pub scale_factor: f64,
    /// Bias at sample 0, m/s².
    pub bias_mps2: f64,
}

/// What a simulated gyro really is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GyroTruth {
    /// True (misaligned) unit sensitive axis, in P.
    pub axis: [f64; 3],
    /// Scale factor s (1 = perfect).
    pub scale_factor: f64,
    pub bias_radps: f64,
}

/// Truth of the whole simulated IMU.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImuTruth {
    pub accelerometers: [AccelTruth; 3],
    pub gyro_bias_radps: [f64; 3],
    pub gyros: [GyroTruth; 3],
    /// Site latitude (deg) whose Earth rate the gyros sense; None: no Earth rate.
    pub site_latitude_deg: Option<f64>,
    pub north_deg: f64,
}

#[derive(Debug, Clone)]
struct Accel {
    rho0_m: Vector3<f64>,
    e: Vector3<f64>,
    scale: f64,
    bias_mps2: f64,
    /// m/s² per √s.
    random_walk: f64,
    /// m/s² per √Hz.
    noise_density: f64,
    /// m/s².
    lsb: f64,
}

#[derive(Debug, Clone)]
struct Gyro {
    e: Vector3<f64>,
    scale: f64,
    bias_radps: f64,
    /// rad/s per √Hz (= rad/√s).
    arw: f64,
}

/// A running simulated IMU (see module docs).
#[derive(Debug, Clone)]
pub struct ImuModel {
    accels: [Accel; 3],
    gyros: [Gyro; 3],
    temperature: TemperatureSimConfig,
    rng: StdRng,
    truth: ImuTruth,
    /// Earth's rate, rad/s: (horizontal towards north, vertical), and north's azimuth.
    earth: Option<(f64, f64, f64)>,
}

impl ImuModel {
    /// # Panics
    /// If `config` fails [`ImuSimConfig::validate`] (validate user input first).
    pub fn new(config: &ImuSimConfig, seed: u64) -> Self {
        if let Err(e) = config.validate() {
            panic!("ImuModel::new: {e}");
        }
        let accels = config.accelerometers.clone().map(|a| {
            let nominal = Vector3::from(a.axis).normalize();
            let m = Rotation3::new(Vector3::from(a.misalignment_mrad) * 1e-3);
            Accel {
                rho0_m: Vector3::from(a.rho0_mm) * 1e-3,
                e: (m * nominal).normalize(),
                scale: 1.0 + a.scale_factor_ppm * 1e-6,
                bias_mps2: a.bias_ug * UG,
                random_walk: a.bias_random_walk_ug_per_sqrt_s * UG,
                noise_density: a.noise_density_ug_per_sqrt_hz * UG,
                lsb: a.quantisation_ug * UG,
            }
        });
        let gyros: [Gyro; 3] = std::array::from_fn(|k| {
            let g = &config.gyros[k];
            let m = Rotation3::new(Vector3::from(g.misalignment_mrad) * 1e-3);
            Gyro {
                e: (m * Vector3::ith(k, 1.0)).normalize(),
                scale: 1.0 + g.scale_factor_ppm * 1e-6,
                bias_radps: g.bias_dph * DEG / 3600.0,
                arw: g.arw_deg_per_sqrt_h * DEG / 60.0,
            }
        });
        let truth = ImuTruth {
            accelerometers: accels.clone().map(|a| AccelTruth {
                rho0_mm: (a.rho0_m * 1e3).into(),
                axis: a.e.into(),
                scale_factor: a.scale,
                bias_mps2: a.bias_mps2,
            }),
            gyro_bias_radps: gyros.clone().map(|g| g.bias_radps),
            gyros: gyros.clone().map(|g| GyroTruth {
                axis: g.e.into(),
                scale_factor: g.scale,
                bias_radps: g.bias_radps,
            }),
            site_latitude_deg: config.site_latitude_deg,
            north_deg: config.north_deg,
        };
        let earth = config.site_latitude_deg.map(|l| {
            let l = l * DEG;
            (
                EARTH_RATE_RADPS * l.cos(),
                EARTH_RATE_RADPS * l.sin(),
                config.north_deg * DEG,
            )
        });
        Self {
            accels,
            gyros,
            temperature: config.temperature.clone(),
            rng: StdRng::seed_from_u64(seed),
            truth,
            earth,
        }
    }

    /// The true lever arms (mm), sensitive axes, scale factors and initial biases.
    pub fn truth(&self) -> &ImuTruth {
        &self.truth
    }

    /// Current accelerometer biases (they random-walk), m/s².
    pub fn accel_bias_mps2(&self) -> [f64; 3] {
        [0, 1, 2].map(|k| self.accels[k].bias_mps2)
    }

    /// The IMU's output for sample `index` at platter motion `motion`. Call once per
    /// sample index, in order (each call advances the bias random walk by 1/`rate_hz`).
    pub fn sample(&mut self, motion: &PlatterMotion, index: u64, rate_hz: f64) -> Sample {
        let dt = 1.0 / rate_hz;
        let sqrt_fs = rate_hz.sqrt();
        let mut accel_mps2 = [0.0; 3];
        for (k, a) in self.accels.iter_mut().enumerate() {
            let n: f64 = self.rng.sample(StandardNormal);
            let w: f64 = self.rng.sample(StandardNormal);
            let f = motion.specific_force(&a.rho0_m);
            let mut v = a.scale * a.e.dot(&f) + a.bias_mps2 + a.noise_density * sqrt_fs * n;
            if a.lsb > 0.0 {
                v = (v / a.lsb).round() * a.lsb;
            }
            accel_mps2[k] = v;
            a.bias_mps2 += a.random_walk * dt.sqrt() * w;
        }
        // Earth's rate in P: up against gravity, north made horizontal against it.
        let earth_p = self.earth.map_or(Vector3::zeros(), |(h, v, n)| {
            let up = -motion.gravity.normalize();
            let north_b = Vector3::new(n.cos(), 0.0, -n.sin());
            let north = motion.r_bp.transpose() * north_b;
            let north = (north - up * up.dot(&north)).normalize();
            north * h + up * v
        });
        let omega = motion.omega + earth_p;
        let mut gyro_radps = [0.0; 3];
        for (k, g) in self.gyros.iter().enumerate() {
            let n: f64 = self.rng.sample(StandardNormal);
            gyro_radps[k] = g.scale * g.e.dot(&omega) + g.bias_radps + g.arw * sqrt_fs * n;
        }
        let t_h = index as f64 * dt / 3600.0;
        Sample {
            index,
            accel_mps2,
            gyro_radps,
            temperature_c: self.temperature.start_c + self.temperature.drift_c_per_h * t_h,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validate_names_the_field() {
        let mut c = ImuSimConfig::default();
        assert!(c.validate().is_ok());
        c.accelerometers[1].axis = [0.0; 3];
        assert_eq!(
            c.validate().unwrap_err().to_string(),
            "accelerometers[2].axis: must be a finite non-zero vector"
        );
        let mut c = ImuSimConfig::default();
        c.gyros[2].arw_deg_per_sqrt_h = -1.0;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .starts_with("gyros[3].arw_deg_per_sqrt_h")
        );
    }

    #[test]
    fn config_toml_partial_and_unknown_fields() {
        let c: ImuSimConfig = toml::from_str("[temperature]\nstart_c = 25.0\n").unwrap();
        assert_eq!(c.temperature.start_c, 25.0);
        assert_eq!(c.accelerometers, ImuSimConfig::default().accelerometers);
        let e = toml::from_str::<ImuSimConfig>("[temperature]\nstrat_c = 25.0\n").unwrap_err();
        assert!(e.to_string().contains("strat_c"), "{e}");
    }

    #[test]
    fn accelerometers_in_toml_need_position_and_axis() {
        let text = r#"
            [[accelerometers]]
            rho0_mm = [10.0, 40.0, 0.0]
            axis = [1.0, 0.0, 0.0]
            noise_density_ug_per_sqrt_hz = 50.0
            [[accelerometers]]
            rho0_mm = [0.0, 45.0, 5.0]
            axis = [0.0, 1.0, 0.0]
            [[accelerometers]]
            rho0_mm = [0.0, 35.0, 12.0]
            axis = [0.0, 0.0, 1.0]
        "#;
        let c: ImuSimConfig = toml::from_str(text).unwrap();
        assert_eq!(c.accelerometers[2].axis, [0.0, 0.0, 1.0]);
        assert_eq!(c.accelerometers[0].noise_density_ug_per_sqrt_hz, 50.0);
        assert_eq!(c.accelerometers[1].noise_density_ug_per_sqrt_hz, 120.0);
        assert_eq!(c.gyros, ImuSimConfig::default().gyros);
        let e = toml::from_str::<ImuSimConfig>(&text.replace("axis = [0.0, 1.0, 0.0]", ""))
            .unwrap_err();
        assert!(e.to_string().contains("axis"), "{e}");
        // Three accelerometers, no more, no fewer.
        let two = text.rsplit_once("[[accelerometers]]").unwrap().0;
        assert!(toml::from_str::<ImuSimConfig>(two).is_err());
    }

    /// Gyros read b + s·(e, ω + Ω_e): Earth's rate at the site latitude with north at
    /// `north_deg` (from X_B towards −Z_B), scale factor and misalignment applied.
    #[test]
    fn gyros_sense_earth_rate_with_scale_and_misalignment() {
        use super::super::kinematics::{BaseAttitude, GimbalState, platter_motion};
        let mut c = ImuSimConfig::default().ideal();
        c.site_latitude_deg = Some(47.4);
        c.north_deg = 25.0;
        c.gyros[0].scale_factor_ppm = 300.0;
        c.gyros[0].misalignment_mrad = [0.0, 0.0, 2.0];
        c.gyros[0].bias_dph = 3.0;
        let mut m = ImuModel::new(&c, 1);
        let (l, n) = (47.4 * DEG, 25.0 * DEG);
        let earth_b = (Vector3::new(n.cos(), 0.0, -n.sin()) * l.cos() + Vector3::y() * l.sin())
            * EARTH_RATE_RADPS;
        for (alpha, rate) in [(0.0, 0.0), (1.0, 0.0), (0.3, 0.5)] {
            let state = GimbalState {
                angle_rad: [alpha, 0.0, 0.0],
                rate_rads: [rate, 0.0, 0.0],
                ..Default::default()
            };
            let motion = platter_motion(&state, &BaseAttitude::default());
            let omega = motion.omega + motion.r_bp.transpose() * earth_b;
            let s = m.sample(&motion, 0, 1000.0);
            let e = Rotation3::new(Vector3::new(0.0, 0.0, 2e-3)) * Vector3::x();
            let expect = 3.0 * DEG / 3600.0 + (1.0 + 300e-6) * e.dot(&omega);
            assert!(
                (s.gyro_radps[0] - expect).abs() < 1e-15,
                "{} vs {expect}",
                s.gyro_radps[0]
            );
            assert!((s.gyro_radps[1] - omega.y).abs() < 1e-15);
            assert!((s.gyro_radps[2] - omega.z).abs() < 1e-15);
        }
        let t = m.truth();
        assert_eq!(t.gyros[0].scale_factor, 1.0 + 300e-6);
        assert_eq!(t.site_latitude_deg, Some(47.4));
    }
}
