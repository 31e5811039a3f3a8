//! Throughput of a full default run: 5 positions × (8 × 60 s + 256 s) at 1000 Hz, three
//! accelerometers, fed sample by sample through the accumulators, then solved.
//! Targets: ≥ 20 M samples/s accumulated per core, solve ≤ 10 ms. Prints the figures.

use std::hint::black_box;
use std::time::Instant;

use calib_solver::geometry::{gravity_p, spin_axis_p};
use calib_solver::{
    ImuLayout, NoiseModel, Plan, PositionData, RotationGate, SolveInput, StaticAccumulator,
    TableGeometry, TypeBInputs, solve, window_samples,
};
use nalgebra::Vector3;

fn main() {
    let plan = Plan::default();
    let fs = 1000.0;
    let rho0 = [
        Vector3::new(0.028, 0.005, -0.003),
        Vector3::new(0.004, 0.060, 0.002),
        Vector3::new(-0.006, 0.001, 0.040),
    ];
    let omega = plan.rate_dps.to_radians();
    let dwell = window_samples(plan.static_dwell_s, fs);
    // Precompute the noise-free signal per position (kept out of the timed loop), plus a
    // cheap deterministic dither so the sums are not trivially constant.
    let mut index = 0u64;
    let mut positions = Vec::new();
    let mut samples = 0u64;
    let mut accumulate_s = 0.0;
    for p in &plan.positions {
        let (b, g) = (p.beta_deg.to_radians(), p.gamma_deg.to_radians());
        let spin = spin_axis_p(b, g) * omega;
        let mut statics = Vec::new();
        for n in 0..plan.azimuths {
            let gp = gravity_p(plan.azimuth_deg(n).to_radians(), b, g, [1e-4, 0.0]);
            let base: [f64; 3] = (-gp).into();
            index += 5000;
            let t0 = Instant::now();
            let mut acc = StaticAccumulator::new(index, dwell, fs).unwrap();
            for i in index..index + dwell {
                let d = ((i & 1023) as f64 - 511.5) * 1e-7;
                black_box(
                    acc.push(i, &[base[0] + d, base[1] - d, base[2] + d])
                        .unwrap(),
                );
            }
            statics.push(acc.finish().unwrap());
            accumulate_s += t0.elapsed().as_secs_f64();
            samples += dwell;
            index += dwell;
        }
        index += 5000;
        let mut gate = RotationGate::new(index, fs, plan.rate_dps, plan.revolutions).unwrap();
        let n_rot = gate.last_index() - index + 1;
        let signal: Vec<[f64; 3]> = (0..n_rot)
            .map(|k| {
                let gp = gravity_p(0.3 + omega * k as f64 / fs, b, g, [1e-4, 0.0]);
                std::array::from_fn(|i| (spin.cross(&spin.cross(&rho0[i])) - gp)[i])
            })
            .collect();
        let t0 = Instant::now();
        for (k, a) in signal.iter().enumerate() {
            black_box(gate.push(index + k as u64, a).unwrap());
        }
        positions.push(PositionData {
            statics,
            rotation: gate.finish().unwrap(),
        });
        accumulate_s += t0.elapsed().as_secs_f64();
        samples += n_rot;
        index += n_rot;
    }
    let input = SolveInput {
        plan,
        imu: ImuLayout::default(),
        geometry: TableGeometry::default(),
        noise: NoiseModel::default(),
        type_b: TypeBInputs::default(),
        positions,
        site_latitude_deg: None,
    };
    let reps = 200;
    let t0 = Instant::now();
    let mut cal = None;
    for _ in 0..reps {
        cal = Some(black_box(solve(black_box(&input)).unwrap()));
    }
    let solve_ms = t0.elapsed().as_secs_f64() * 1e3 / f64::from(reps);
    let cal = cal.unwrap();
    println!("default run: {samples} samples × 3 accelerometers");
    println!(
        "accumulate: {:.3} s, {:.1} M samples/s (target ≥ 20)",
        accumulate_s,
        samples as f64 / accumulate_s / 1e6
    );
    println!("solve: {solve_ms:.3} ms (target ≤ 10)");
    for (a, r) in cal.accelerometers.iter().zip(rho0) {
        let err: Vec<f64> = (0..3).map(|j| a.rho0_mm[j] - r[j] * 1e3).collect();
        println!("accelerometer {}: rho0 error {:?} mm", a.index, err);
    }
}
