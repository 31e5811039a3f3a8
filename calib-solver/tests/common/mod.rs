//! Synthetic runs: samples generated from the rigid-body model and fed through the
//! accumulators exactly as the server does (settle discarded, exact windows, gate).
#![allow(dead_code, clippy::needless_range_loop)]

use calib_solver::geometry::{G, gravity_p, outer_to_p, r_bp, spin_axis_p};
use calib_solver::{
    ImuLayout, NoiseModel, Plan, PositionData, Push, RotationGate, SolveInput, StaticAccumulator,
    TableGeometry, TypeBInputs, window_samples,
};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

#[derive(Clone)]
pub struct Truth {
    /// ρ0 from O, m, per accelerometer.
    pub rho0: Vec<Vector3<f64>>,
    /// True sensitive vectors s·e.
    pub se: Vec<Vector3<f64>>,
    pub bias_mps2: Vec<f64>,
    /// Horizontal components of "up" in B (sin θ cos φ, sin θ sin φ).
    pub tilt: [f64; 2],
    pub noise: NoiseModel,
    /// Samples between steps (table moves), not fed: before the first azimuth, before
    /// the others, before the rotation (spin-up). Settle comes on top.
    pub gap_samples: [u64; 3],
    /// Offset of the middle/inner axes from the outer axis, in the outer gimbal, m.
    pub axis_offset: Vector3<f64>,
    /// Per-channel multiplier of the white noise.
    pub noise_scale: Vec<f64>,
    /// Drop every sample whose index satisfies this (lost samples).
    pub lose: Option<fn(u64) -> bool>,
    /// Gyro sensitive vectors u = s·e (in P), biases (rad/s) and white rate noise
    /// density (rad/s/√Hz).
    pub gyro_u: Vec<Vector3<f64>>,
    pub gyro_bias_radps: Vec<f64>,
    pub gyro_noise_rps_rthz: f64,
    /// Earth's rate in the base frame B, rad/s (zero: none).
    pub earth_b: Vector3<f64>,
}

/// What a generated run really had, beside the [`Truth`] it was generated from.
#[derive(Clone, Debug)]
pub struct RunTruth {
    /// Each accelerometer's bias averaged over the run (first static sample to the last
    /// rotation sample), m/s² — the contract's "bias is the mean over the run".
    pub accel_bias_mean_mps2: Vec<f64>,
}

/// Earth's rate in B for a latitude and the azimuth of north from X_B towards −Z_B.
pub fn earth_rate_b(latitude_deg: f64, north_deg: f64) -> Vector3<f64> {
    let (l, n) = (latitude_deg.to_radians(), north_deg.to_radians());
    let north = Vector3::new(n.cos(), 0.0, -n.sin());
    (north * l.cos() + Vector3::y() * l.sin()) * calib_solver::model::EARTH_RATE_RADPS
}

impl Truth {
    pub fn nominal(rho0_mm: &[[f64; 3]], noise: NoiseModel) -> Self {
        let n = rho0_mm.len();
        Self {
            rho0: rho0_mm.iter().map(|r| Vector3::from(*r) * 1e-3).collect(),
            se: (0..n).map(|i| Vector3::ith(i, 1.0)).collect(),
            bias_mps2: vec![0.0; n],
            tilt: [0.0, 0.0],
            noise,
            gap_samples: [50, 50, 50],
            noise_scale: vec![1.0; n],
            axis_offset: Vector3::zeros(),
            lose: None,
            gyro_u: (0..3).map(|i| Vector3::ith(i, 1.0)).collect(),
            gyro_bias_radps: vec![0.0; 3],
            gyro_noise_rps_rthz: 0.0,
            earth_b: Vector3::zeros(),
        }
    }
}

pub fn rng(seed: u64) -> StdRng {
    StdRng::seed_from_u64(seed)
}

/// Generates a run and returns the solver input.
pub fn run(
    plan: &Plan,
    imu: &ImuLayout,
    truth: &Truth,
    type_b: TypeBInputs,
    seed: u64,
) -> SolveInput {
    run_with_truth(plan, imu, truth, type_b, seed).0
}

/// As [`run`], with the run's own truth (the biases' mean over the run).
pub fn run_with_truth(
    plan: &Plan,
    imu: &ImuLayout,
    truth: &Truth,
    type_b: TypeBInputs,
    seed: u64,
) -> (SolveInput, RunTruth) {
    let mut grng = rng(seed ^ 0x9E37_79B9_7F4A_7C15);
    let mut gnormal = move || -> f64 { StandardNormal.sample(&mut grng) };
    let gyro_sigma = truth.gyro_noise_rps_rthz * truth.noise.rate_hz.sqrt();
    let mut gyro = |omega_p: &Vector3<f64>| -> [f64; 3] {
        std::array::from_fn(|j| {
            truth.gyro_bias_radps[j] + truth.gyro_u[j].dot(omega_p) + gyro_sigma * gnormal()
        })
    };
    // Σ bias over the run's samples (from the first static window on).
    let mut bias_sum = vec![0.0; imu.accelerometers.len()];
    let mut bias_n = 0u64;
    let mut started = false;
    let mut rng = rng(seed);
    let fs = truth.noise.rate_hz;
    let sigma = truth.noise.sample_std_mps2();
    let q_step = truth.noise.q_mps2_rts() / fs.sqrt();
    let n_acc = imu.accelerometers.len();
    let mut bias: Vec<f64> = truth.bias_mps2.clone();
    let mut index: u64 = 1000;
    let omega = plan.rate_dps.to_radians();
    let mut normal = move || -> f64 { StandardNormal.sample(&mut rng) };
    // Advance the clock by one sample: bias walks.
    let tick = |bias: &mut Vec<f64>,
                normal: &mut dyn FnMut() -> f64,
                sum: &mut Vec<f64>,
                n: &mut u64,
                started: bool| {
        if started {
            for (s, b) in sum.iter_mut().zip(bias.iter()) {
                *s += *b;
            }
            *n += 1;
        }
        for b in bias.iter_mut() {
            *b += q_step * normal();
        }
    };
    let mut positions = Vec::new();
    let settle = window_samples(plan.settle_s, fs);
    let dwell = window_samples(plan.static_dwell_s, fs);
    for p in &plan.positions {
        let (beta, gamma) = (p.beta_deg.to_radians(), p.gamma_deg.to_radians());
        let spin = spin_axis_p(beta, gamma) * omega;
        let mut statics = Vec::new();
        for n in 0..plan.azimuths {
            let alpha = plan.azimuth_deg(n).to_radians();
            let gap = if n == 0 {
                truth.gap_samples[0]
            } else {
                truth.gap_samples[1]
            };
            for _ in 0..gap + settle {
                tick(&mut bias, &mut normal, &mut bias_sum, &mut bias_n, started);
                index += 1;
            }
            started = true;
            let g_p = gravity_p(alpha, beta, gamma, truth.tilt);
            let earth_p = r_bp(alpha, beta, gamma).transpose() * truth.earth_b;
            let mut acc = StaticAccumulator::new(index, dwell, fs).unwrap();
            loop {
                let mut a = [0.0; 3];
                for i in 0..n_acc {
                    a[i] =
                        -g_p.dot(&truth.se[i]) + bias[i] + sigma * truth.noise_scale[i] * normal();
                }
                let lost = truth.lose.is_some_and(|f| f(index));
                let w = gyro(&earth_p);
                let done = if lost {
                    index >= acc.last_index()
                } else {
                    acc.push_imu(index, &a, &w).unwrap() == Push::Done
                };
                tick(&mut bias, &mut normal, &mut bias_sum, &mut bias_n, started);
                index += 1;
                if done {
                    break;
                }
            }
            statics.push(acc.finish().unwrap());
        }
        for _ in 0..truth.gap_samples[2] + settle {
            tick(&mut bias, &mut normal, &mut bias_sum, &mut bias_n, started);
            index += 1;
        }
        let mut gate = RotationGate::new(index, fs, plan.rate_dps, plan.revolutions).unwrap();
        let alpha0 = 0.3;
        let start = index;
        loop {
            let t = (index - start) as f64 / fs;
            let g_p = gravity_p(alpha0 + omega * t, beta, gamma, truth.tilt);
            let earth_p = r_bp(alpha0 + omega * t, beta, gamma).transpose() * truth.earth_b;
            let w = gyro(&(spin + earth_p));
            let mut a = [0.0; 3];
            for i in 0..n_acc {
                let r = truth.rho0[i] + outer_to_p(beta, gamma) * truth.axis_offset;
                let f = spin.cross(&spin.cross(&r)) - g_p;
                a[i] = f.dot(&truth.se[i]) + bias[i] + sigma * truth.noise_scale[i] * normal();
            }
            let lost = truth.lose.is_some_and(|f| f(index));
            let done = if lost {
                index >= gate.last_index()
            } else {
                gate.push_imu(index, &a, &w).unwrap() == Push::Done
            };
            tick(&mut bias, &mut normal, &mut bias_sum, &mut bias_n, started);
            index += 1;
            if done {
                break;
            }
        }
        positions.push(PositionData {
            statics,
            rotation: gate.finish().unwrap(),
        });
    }
    let input = SolveInput {
        plan: plan.clone(),
        imu: imu.clone(),
        geometry: TableGeometry::default(),
        noise: truth.noise,
        type_b,
        positions,
        site_latitude_deg: None,
    };
    let run_truth = RunTruth {
        accel_bias_mean_mps2: bias_sum.iter().map(|s| s / bias_n as f64).collect(),
    };
    (input, run_truth)
}

pub fn noiseless(rate_hz: f64) -> NoiseModel {
    NoiseModel {
        rate_hz,
        noise_density_ug_rthz: 0.0,
        bias_random_walk_ug_rts: 0.0,
    }
}

pub const GRAVITY: f64 = G;
