//! Monte Carlo validation of the uncertainty: 200 seeds of white noise, bias random walk,
//! a tilted outer axis and misaligned sensitive axes on a reduced default plan (100 Hz,
//! short windows). The k-intervals must cover 95 % ± 3 %, error/σ must have unit RMS, and
//! the plan prediction must match the observed scatter.
#![allow(clippy::needless_range_loop)] // (accelerometer, component) index tables

mod common;

use calib_solver::{ImuLayout, NoiseModel, Plan, TableGeometry, TypeBInputs, predict, solve};
use common::{Truth, run};
use nalgebra::Vector3;
use rand::Rng;

#[test]
fn monte_carlo_coverage_and_prediction() {
    let plan = Plan {
        static_dwell_s: 2.0,
        settle_s: 0.5,
        revolutions: 8,
        ..Plan::default()
    };
    let imu = ImuLayout::default();
    let noise = NoiseModel {
        rate_hz: 100.0,
        noise_density_ug_rthz: 100.0,
        bias_random_walk_ug_rts: 4.0,
    };
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let mut truth = Truth::nominal(&rho0, noise);
    let theta = 40.0 * calib_solver::uncertainty::ARCSEC;
    truth.tilt = [theta * 0.6, theta * 0.8];
    // Timeline as the prediction assumes (180° then 45° moves at 30 °/s, spin-up 3 s).
    truth.gap_samples = [700, 250, 300];
    let mut r = common::rng(99);
    for i in 0..3 {
        let d = Vector3::new(
            r.random_range(-1e-3..1e-3),
            r.random_range(-1e-3..1e-3),
            r.random_range(-1e-3..1e-3),
        );
        truth.se[i] = (truth.se[i] + d) * 1.0005;
        truth.bias_mps2[i] = r.random_range(-0.02..0.02);
    }
    let seeds = 200;
    let (mut covered, mut total, mut z2) = (0usize, 0usize, 0.0);
    let mut errors = [[0.0f64; 3]; 3];
    let (mut tilt_z2, mut tilt_err) = (0.0, 0.0);
    let (mut chi2, mut chi2_dof) = (0.0, 0usize);
    for seed in 0..seeds {
        let cal = solve(&run(&plan, &imu, &truth, TypeBInputs::none(), 1000 + seed)).unwrap();
        if seed == 0 {
            for t in &cal.budget[0].terms {
                println!("budget acc 1: {} ({}) {:?} mm", t.name, t.kind, t.std_mm);
            }
        }
        for (i, a) in cal.accelerometers.iter().enumerate() {
            for j in 0..3 {
                let err = a.rho0_mm[j] - rho0[i][j];
                let std = a.std_mm[j].unwrap();
                covered += usize::from(err.abs() <= a.expanded_mm[j].unwrap());
                total += 1;
                z2 += (err / std).powi(2);
                errors[i][j] += err * err;
            }
        }
        chi2 += cal.chi2.value;
        chi2_dof += cal.chi2.dof;
        let t = cal.tilt.unwrap();
        tilt_z2 += ((t.tilt_arcsec - 40.0) / t.tilt_std_arcsec).powi(2);
        tilt_err += t.tilt_arcsec - 40.0;
    }
    let coverage = covered as f64 / total as f64;
    let rms_z = (z2 / total as f64).sqrt();
    let tilt_rms_z = (tilt_z2 / seeds as f64).sqrt();
    println!(
        "coverage {coverage:.4}, RMS(error/σ) {rms_z:.3}, tilt RMS z {tilt_rms_z:.3}, mean tilt error {:.3}\"",
        tilt_err / seeds as f64
    );
    // χ² over the 2 redundant positions per accelerometer: about its dof.
    let chi2_ratio = chi2 / chi2_dof as f64;
    println!("χ²/dof {chi2_ratio:.3}");
    assert!((0.7..=1.5).contains(&chi2_ratio), "χ²/dof = {chi2_ratio}");
    assert!((coverage - 0.95).abs() <= 0.03, "coverage {coverage}");
    assert!((0.8..=1.2).contains(&rms_z), "RMS(error/σ) = {rms_z}");
    assert!(
        (0.7..=1.3).contains(&tilt_rms_z),
        "tilt RMS z = {tilt_rms_z}"
    );

    let pred = predict(
        &plan,
        &imu,
        &TableGeometry::default(),
        &noise,
        &TypeBInputs::none(),
    )
    .unwrap();
    for i in 0..3 {
        for j in 0..3 {
            let mc = (errors[i][j] / seeds as f64).sqrt();
            let p = pred.accelerometers[i].random_std_mm[j].unwrap();
            println!("acc {} comp {j}: MC {mc:.4} mm, predicted {p:.4} mm", i + 1);
            assert!(
                (p / mc - 1.0).abs() <= 0.2,
                "acc {} comp {j}: predicted {p} vs MC {mc}",
                i + 1
            );
        }
    }
}

/// A bias walk five times stronger than the stated noise model: the revolution means
/// reveal it, the budget says so, and the intervals still cover.
#[test]
fn drift_stronger_than_the_noise_model_is_detected() {
    let plan = Plan {
        static_dwell_s: 2.0,
        settle_s: 0.5,
        revolutions: 48,
        ..Plan::default()
    };
    let imu = ImuLayout::default();
    let stated = NoiseModel {
        rate_hz: 100.0,
        noise_density_ug_rthz: 30.0,
        bias_random_walk_ug_rts: 1.0,
    };
    let actual = NoiseModel {
        bias_random_walk_ug_rts: 5.0,
        ..stated
    };
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let mut truth = Truth::nominal(&rho0, actual);
    truth.gap_samples = [700, 250, 300];
    let seeds = 60;
    let (mut covered, mut total, mut z2, mut flagged) = (0usize, 0usize, 0.0, 0usize);
    for seed in 0..seeds {
        let mut input = run(&plan, &imu, &truth, TypeBInputs::none(), 5000 + seed);
        input.noise = stated;
        let cal = solve(&input).unwrap();
        flagged += cal.budget.iter().filter(|b| b.terms[2].kind == "A").count();
        for (i, a) in cal.accelerometers.iter().enumerate() {
            for j in 0..3 {
                let err = a.rho0_mm[j] - rho0[i][j];
                covered += usize::from(err.abs() <= a.expanded_mm[j].unwrap());
                total += 1;
                z2 += (err / a.std_mm[j].unwrap()).powi(2);
            }
        }
    }
    let coverage = covered as f64 / total as f64;
    let rms_z = (z2 / total as f64).sqrt();
    println!(
        "stronger drift: coverage {coverage:.3}, RMS(error/σ) {rms_z:.3}, flagged {flagged}/{}",
        3 * seeds
    );
    assert!(
        flagged as f64 >= 0.8 * 3.0 * seeds as f64,
        "flagged {flagged}"
    );
    assert!(coverage >= 0.9, "coverage {coverage}");
    assert!(rms_z <= 1.25, "RMS(error/σ) {rms_z}");
}
