//! Full-size Monte Carlo (the unit test runs a reduced plan): the default plan at
//! 1000 Hz with the default noise model, a tilted outer axis and misaligned axes.
//! Prints coverage of the k-intervals, RMS(error/σ) and prediction vs scatter.
//! `cargo bench -p calib-solver --bench monte_carlo_full` (≈ 0.5 s per seed; MC_SEEDS=n to change the default 100).

#[path = "../tests/common/mod.rs"]
mod common;

use calib_solver::{ImuLayout, NoiseModel, Plan, TableGeometry, TypeBInputs, predict, solve};
use common::{Truth, run};
use nalgebra::Vector3;
use rand::Rng;

fn main() {
    let seeds: u64 = std::env::var("MC_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(100);
    let seed0: u64 = std::env::var("MC_SEED0")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let plan = Plan::default();
    let imu = ImuLayout::default();
    let noise = NoiseModel::default();
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let mut truth = Truth::nominal(&rho0, noise);
    let theta = 30.0 * calib_solver::uncertainty::ARCSEC;
    truth.tilt = [theta * 0.6, theta * 0.8];
    truth.gap_samples = [7000, 2500, 3000];
    let mut r = common::rng(7);
    for i in 0..3 {
        let d = Vector3::new(
            r.random_range(-1e-3..1e-3),
            r.random_range(-1e-3..1e-3),
            r.random_range(-1e-3..1e-3),
        );
        truth.se[i] = (truth.se[i] + d) * 1.0003;
    }
    let t0 = std::time::Instant::now();
    let (mut covered, mut total, mut z2, mut flagged) = (0usize, 0usize, 0.0, 0usize);
    let mut err2 = [[0.0f64; 3]; 3];
    let mut std2 = [[0.0f64; 3]; 3];
    for seed in 0..seeds {
        let cal = solve(&run(&plan, &imu, &truth, TypeBInputs::none(), seed0 + seed)).unwrap();
        flagged += usize::from(cal.budget[0].terms[2].kind == "A");
        for (i, a) in cal.accelerometers.iter().enumerate() {
            for j in 0..3 {
                let err = a.rho0_mm[j] - rho0[i][j];
                covered += usize::from(err.abs() <= a.expanded_mm[j].unwrap());
                total += 1;
                z2 += (err / a.std_mm[j].unwrap()).powi(2);
                err2[i][j] += err * err;
                std2[i][j] += a.std_mm[j].unwrap().powi(2);
            }
        }
    }
    let pred = predict(
        &plan,
        &imu,
        &TableGeometry::default(),
        &noise,
        &TypeBInputs::none(),
    )
    .unwrap();
    println!(
        "full default plan, {seeds} seeds in {:.1} s: coverage {:.3}, RMS(error/σ) {:.3}, drift estimated from data in {flagged} runs",
        t0.elapsed().as_secs_f64(),
        covered as f64 / total as f64,
        (z2 / total as f64).sqrt()
    );
    for i in 0..3 {
        let mc: Vec<String> = (0..3)
            .map(|j| format!("{:.4}", (err2[i][j] / seeds as f64).sqrt()))
            .collect();
        let p: Vec<String> = pred.accelerometers[i]
            .random_std_mm
            .iter()
            .map(|v| v.map_or("-".into(), |v| format!("{v:.4}")))
            .collect();
        let rep: Vec<String> = (0..3)
            .map(|j| format!("{:.4}", (std2[i][j] / seeds as f64).sqrt()))
            .collect();
        println!(
            "accelerometer {}: MC scatter {mc:?} mm, reported (RMS) {rep:?} mm, predicted {p:?} mm",
            i + 1
        );
    }
}
