//! The spec's equations, observability of the printed and default plans, gating,
//! compensation, validation and serde shapes.
#![allow(clippy::needless_range_loop)] // (accelerometer, component) index tables

use calib_solver::geometry::{G, TableGeometry, gravity_p, r_bp, spin_axis_p, w_vector};
use calib_solver::observability::{analyse, check};
use calib_solver::{
    Compensator, GatingError, ImuLayout, NoiseModel, Plan, Push, RotationGate, RotationStats,
    StaticAccumulator, StaticStats, TypeBInputs, predict, window_samples,
};
use nalgebra::Vector3;

const S2: f64 = std::f64::consts::SQRT_2;

/// Coefficients of ρ0 in (W, ρ0)·scale at position (γ, β) for axis e, ω = 1.
fn coeffs(gamma_deg: f64, beta_deg: f64, e: Vector3<f64>, scale: f64) -> Vector3<f64> {
    w_vector(
        &spin_axis_p(beta_deg.to_radians(), gamma_deg.to_radians()),
        &e,
    ) * scale
}

fn close(a: Vector3<f64>, b: [f64; 3]) {
    assert!((a - Vector3::from(b)).norm() < 1e-12, "{a:?} vs {b:?}");
}

/// calibration-method.md "Errata": the equations that hold and the corrected ones.
#[test]
fn default_plan_reproduces_the_spec_equations() {
    let (x, y, z) = (Vector3::x(), Vector3::y(), Vector3::z());
    // X accelerometer. (0,0): ρ11 = −(Â−Â0)/ω², i.e. (W,ρ)/ω² = −ρ11.
    close(coeffs(0.0, 0.0, x, 1.0), [-1.0, 0.0, 0.0]);
    // (0, 45°): −ρ11 + ρ12 = (2/ω²)(Â−Â0).
    close(coeffs(0.0, 45.0, x, 2.0), [-1.0, 1.0, 0.0]);
    // (45°, 45°): −3ρ11 + √2ρ12 + ρ13 = (4/ω²)(Â−Â0).
    close(coeffs(45.0, 45.0, x, 4.0), [-3.0, S2, 1.0]);
    // Z accelerometer at (0,0) sees ρ33 (the source misnamed it ρ31).
    close(coeffs(0.0, 0.0, z, 1.0), [0.0, 0.0, -1.0]);
    // Corrected Z equation at (45°, 45°): ρ31 + √2ρ32 − 3ρ33.
    close(coeffs(45.0, 45.0, z, 4.0), [1.0, S2, -3.0]);
    // Y accelerometer at (0,0) sees nothing: the spin axis is its own axis.
    close(coeffs(0.0, 0.0, y, 1.0), [0.0, 0.0, 0.0]);
    // Spin axis with the sin β on the third component (the source dropped it).
    let s = spin_axis_p(30f64.to_radians(), 60f64.to_radians());
    let (b, g) = (30f64.to_radians(), 60f64.to_radians());
    close(s, [g.cos() * b.sin(), b.cos(), g.sin() * b.sin()]);
    // ... and equals R_BPᵀ·e_Y for any α.
    close(r_bp(1.1, b, g).transpose() * Vector3::y(), s.into());
}

#[test]
fn gravity_in_platter_frame() {
    // Level, all zero: g_P = (0, −g, 0).
    close(gravity_p(0.0, 0.0, 0.0, [0.0, 0.0]), [0.0, -G, 0.0]);
    // Vertical outer axis: gravity along −spin axis at any α.
    let (b, g) = (0.7, -0.4);
    close(
        gravity_p(2.0, b, g, [0.0, 0.0]),
        (-G * spin_axis_p(b, g)).into(),
    );
}

#[test]
fn configurable_table_maps_controller_axes() {
    let mut geo = TableGeometry::default();
    assert_eq!(geo.controller_deg(10.0, 20.0, 30.0), [10.0, 20.0, 30.0]);
    geo.outer.controller_axis = 3;
    geo.inner.controller_axis = 1;
    geo.middle.sign = -1.0;
    geo.middle.zero_offset_deg = 5.0;
    geo.validate().unwrap();
    let c = geo.controller_deg(10.0, 20.0, 30.0);
    assert_eq!(c, [30.0, -15.0, 10.0]);
    assert_eq!(geo.gimbal_deg(c), [10.0, 20.0, 30.0]);
    assert_eq!(geo.outer_rate_command(90.0), (3, 90.0));
    geo.inner.controller_axis = 3;
    assert!(
        geo.validate()
            .unwrap_err()
            .to_string()
            .contains("own controller axis")
    );
}

/// The printed position table is blind for accelerometers 1 and 2, with the direction;
/// accelerometer 3 and the default plan have rank 3.
#[test]
fn printed_plan_rejected_default_accepted() {
    let imu = ImuLayout::default();
    let geo = TableGeometry::default();
    let err = check(&Plan::source_printed(), &imu, &geo).unwrap_err();
    let blind: Vec<usize> = err.blind.iter().map(|b| b.accelerometer).collect();
    assert_eq!(blind, vec![1, 2]);
    assert_eq!(err.blind[0].rank, 2);
    // X accelerometer: blind along (0, 1/√3, −√(2/3)) (⟂ x and ⟂ (−3, √2, 1)).
    let d = Vector3::from(err.blind[0].direction);
    assert!(
        (d - Vector3::new(0.0, 1.0 / 3f64.sqrt(), -(2.0 / 3.0f64).sqrt())).norm() < 1e-9,
        "{d:?}"
    );
    // Y accelerometer: blind along (0, 1/√3, √(2/3)).
    let d = Vector3::from(err.blind[1].direction);
    assert!(
        (d - Vector3::new(0.0, 1.0 / 3f64.sqrt(), (2.0 / 3.0f64).sqrt())).norm() < 1e-9,
        "{d:?}"
    );
    let msg = err.to_string();
    assert!(
        msg.starts_with("accelerometer 1 cannot observe its lever arm along (0.000, 0.577, -0.816): plan rank 2 < 3"),
        "{msg}"
    );
    assert!(
        msg.contains("accelerometer 2 cannot observe its lever arm along (0.000, 0.577, 0.816)"),
        "{msg}"
    );
    let o = analyse(&Plan::source_printed(), &imu, &geo);
    assert_eq!(o.accelerometers[2].rank, 3);
    assert!(o.accelerometers[2].condition.is_finite());

    let ok = check(&Plan::default(), &imu, &geo).unwrap();
    for a in &ok.accelerometers {
        assert_eq!(a.rank, 3, "accelerometer {}", a.index);
        assert!(a.condition < 10.0, "condition {}", a.condition);
        assert!(a.blind_directions.is_empty());
    }
    // The single-axis preset sees one direction per accelerometer only.
    let e = check(&Plan::source_single_axis(), &imu, &geo).unwrap_err();
    assert_eq!(e.blind.len(), 3);
    assert_eq!(e.blind[0].rank, 1);
    assert_eq!(e.blind[1].rank, 0);
}

/// The gate's windows are exact whole revolutions even when a revolution is not a whole
/// number of samples: a strong once-per-revolution signal averages to its constant.
/// A window one sample (a fraction of a revolution) off would leave it in.
#[test]
fn gate_windows_are_exact_revolutions() {
    let fs = 100.0;
    let rate = 7.0; // 5142.857… samples per revolution
    let revs = 3;
    let start = 12_345;
    let mut gate = RotationGate::new(start, fs, rate, revs).unwrap();
    let per_rev = fs * 360.0 / rate;
    assert!((gate.samples_per_revolution() - per_rev).abs() < 1e-12);
    assert_eq!(gate.last_index(), start + (per_rev * 3.0).ceil() as u64 - 1);
    let signal = |i: u64| {
        // Cell [i, i+1) average of 1 + cos(2π·t/per_rev + 0.4), exactly integrated.
        let k = 2.0 * std::f64::consts::PI / per_rev;
        let t = (i - start) as f64;
        1.0 + ((k * (t + 1.0) + 0.4).sin() - (k * t + 0.4).sin()) / k
    };
    let mut i = start;
    while gate.push(i, &[signal(i), 0.0, 0.0]).unwrap() != Push::Done {
        i += 1;
    }
    assert_eq!(i, gate.last_index());
    let stats = gate.finish().unwrap();
    assert_eq!(stats.revolutions.len(), 3);
    for r in &stats.revolutions {
        assert!((r.weight - per_rev).abs() < 1e-9);
        // Sample-held cells integrate the cell averages exactly except at the split cells.
        assert!(
            (r.mean_mps2[0] - 1.0).abs() < 2e-4 / per_rev,
            "{}",
            r.mean_mps2[0]
        );
    }
    // A naive window of a whole number of samples (rounded) per revolution is off by a
    // fraction of a revolution and leaves a visible residue.
    let naive_len = per_rev.round() as u64;
    let naive: f64 = (start..start + naive_len).map(signal).sum::<f64>() / naive_len as f64;
    assert!(
        (naive - 1.0).abs() > 10.0 * 2e-4 / per_rev,
        "naive residue {}",
        naive - 1.0
    );
}

#[test]
fn gate_rejects_misuse_and_early_finish() {
    let mut gate = RotationGate::new(100, 100.0, 90.0, 2).unwrap();
    assert_eq!(gate.last_index(), 100 + 800 - 1);
    assert_eq!(
        gate.push(99, &[0.0; 3]),
        Err(GatingError::BeforeWindow {
            index: 99,
            start: 100
        })
    );
    gate.push(100, &[0.0; 3]).unwrap();
    assert_eq!(
        gate.push(100, &[0.0; 3]),
        Err(GatingError::OutOfOrder {
            index: 100,
            previous: 100
        })
    );
    gate.push(500, &[0.0; 3]).unwrap();
    // Finishing before the last needed index is an error, never a partial window.
    assert!(matches!(
        gate.clone().finish(),
        Err(GatingError::Incomplete {
            needed: 899,
            seen: Some(500)
        })
    ));
    // A sample past the end also completes the window (the last ones were lost).
    assert_eq!(gate.push(950, &[0.0; 3]).unwrap(), Push::Done);
    let s = gate.finish().unwrap();
    assert_eq!(s.count, 2);
    assert_eq!(s.lost, 798);
    assert!(RotationGate::new(0, 100.0, 0.0, 2).is_err());
    assert!(RotationGate::new(0, 100.0, 90.0, 0).is_err());
    // A revolution with no samples at all is an error, not a silent gap.
    let mut g = RotationGate::new(0, 100.0, 90.0, 3).unwrap();
    g.push(0, &[0.0; 3]).unwrap();
    g.push(1199, &[0.0; 3]).unwrap();
    assert_eq!(
        g.finish(),
        Err(GatingError::EmptyRevolution { revolution: 2 })
    );
}

#[test]
fn static_accumulator_window_and_statistics() {
    assert_eq!(window_samples(60.0, 1000.0), 60_000);
    assert_eq!(window_samples(0.0015, 1000.0), 2);
    let n = window_samples(2.0, 100.0);
    let mut acc = StaticAccumulator::new(5000, n, 100.0).unwrap();
    assert_eq!(acc.last_index(), 5199);
    assert!(acc.push(4999, &[0.0; 3]).is_err());
    // Large offset, small scatter: shifted sums keep the variance exact.
    let x = |i: u64| 9.80665e3 + if i.is_multiple_of(2) { 1e-3 } else { -1e-3 };
    for i in 5000..5199 {
        assert_eq!(acc.push(i, &[x(i), 1.0, -2.0]).unwrap(), Push::Accepted);
    }
    assert!(acc.clone().finish().is_err());
    assert_eq!(acc.push(5199, &[x(5199), 1.0, -2.0]).unwrap(), Push::Done);
    let s = acc.finish().unwrap();
    assert_eq!((s.count, s.lost), (200, 0));
    assert!((s.mean_mps2[0] - 9.80665e3).abs() < 1e-9);
    assert!(
        (s.var_mps2[0] - 1e-6 * 200.0 / 199.0).abs() < 1e-15,
        "{}",
        s.var_mps2[0]
    );
    assert_eq!(s.mean_mps2[1], 1.0);
}

/// After compensation a rotating IMU's accelerometers all read the specific force of П,
/// with ω̇ from differenced gyro rates (exact for a quadratic rate profile).
#[test]
fn compensation_moves_readings_to_the_reference_point() {
    let rho_mm = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let axes = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let comp = Compensator::new(&rho_mm, &axes);
    let fs = 200.0;
    let omega = |t: f64| Vector3::new(1.0 + 0.5 * t - 0.2 * t * t, -0.7 + 0.3 * t * t, 2.0 - t);
    let omega_dot = |t: f64| Vector3::new(0.5 - 0.4 * t, 0.6 * t, -1.0);
    let a_ref = |t: f64| Vector3::new(0.1 * t, G, -0.3);
    let (mut accel, mut gyro) = (Vec::new(), Vec::new());
    for n in 0..50 {
        let t = f64::from(n) / fs;
        let (w, wd) = (omega(t), omega_dot(t));
        let f = |i: usize| {
            let r = Vector3::from(rho_mm[i]) * 1e-3;
            (a_ref(t) + wd.cross(&r) + w.cross(&w.cross(&r)))[i]
        };
        accel.push([f(0), f(1), f(2)]);
        gyro.push(w.into());
    }
    let out = comp.compensate_batch(&accel, &gyro, fs, true);
    for (n, o) in out.iter().enumerate() {
        let a = a_ref(n as f64 / fs);
        for i in 0..3 {
            assert!(
                (o[i] - a[i]).abs() < 1e-12,
                "sample {n} channel {i}: {} vs {}",
                o[i],
                a[i]
            );
        }
    }
    // Without ω̇ the tangential term remains (so the option matters).
    let out = comp.compensate_batch(&accel, &gyro, fs, false);
    assert!((out[10][0] - a_ref(10.0 / fs)[0]).abs() > 1e-4);
}

#[test]
fn plan_json_defaults_and_validation_name_the_field() {
    let p: Plan = serde_json::from_str("{}").unwrap();
    assert_eq!(p, Plan::default());
    assert_eq!(p.positions.len(), 5);
    assert_eq!(
        (
            p.azimuths,
            p.static_dwell_s,
            p.settle_s,
            p.rate_dps,
            p.revolutions
        ),
        (8, 60.0, 5.0, 90.0, 64)
    );
    let p: Plan = serde_json::from_str(
        r#"{"positions":[{"gamma_deg":0,"beta_deg":0},{"gamma_deg":0,"beta_deg":45}],
            "azimuths":8,"static_dwell_s":60,"settle_s":5,"rate_dps":20,"revolutions":16}"#,
    )
    .unwrap();
    assert_eq!(p.positions[1].beta_deg, 45.0);
    assert_eq!(p.rate_dps, 20.0);
    p.validate().unwrap();
    let bad = |f: &dyn Fn(&mut Plan)| {
        let mut p = Plan::default();
        f(&mut p);
        p.validate().unwrap_err()
    };
    assert_eq!(
        bad(&|p| p.rate_dps = 0.0).to_string(),
        "plan.rate_dps must be ≥ 0.01 (ten times the table's at-rate tolerance) and ≤ 1000"
    );
    assert_eq!(bad(&|p| p.rate_dps = 2000.0).field, "plan.rate_dps");
    assert_eq!(
        bad(&|p| p.positions[2].beta_deg = f64::NAN).field,
        "plan.positions[2].beta_deg"
    );
    assert_eq!(bad(&|p| p.azimuths = 2).field, "plan.azimuths");
    assert_eq!(bad(&|p| p.revolutions = 1).field, "plan.revolutions");
    assert_eq!(
        bad(&|p| p.static_dwell_s = -1.0).field,
        "plan.static_dwell_s"
    );
    assert_eq!(bad(&|p| p.positions.clear()).field, "plan.positions");
    assert!(
        serde_json::from_str::<Plan>(r#"{"rate":5}"#).is_err(),
        "unknown fields are errors"
    );

    let imu: ImuLayout = serde_json::from_str(
        r#"{"accelerometers":[{"axis":[1,0,0]},{"axis":[0,1,0]},{"axis":[0,0,1]}],"reference_offset_mm":[0,0,0]}"#,
    )
    .unwrap();
    assert_eq!(imu, ImuLayout::default());
    assert_eq!(
        serde_json::from_str::<ImuLayout>("{}").unwrap(),
        ImuLayout::default()
    );
    let imu: ImuLayout = serde_json::from_str(r#"{"accelerometers":[{"axis":[2,0,0]}]}"#).unwrap();
    assert_eq!(
        imu.validate().unwrap_err().field,
        "imu.accelerometers[0].axis"
    );
}

/// Step statistics survive a JSON round trip (the server persists them to resume).
#[test]
fn step_statistics_round_trip() {
    let mut acc = StaticAccumulator::new(0, 3, 100.0).unwrap();
    for i in 0..3 {
        acc.push(i, &[0.1 * i as f64, 1.0, 2.0]).unwrap();
    }
    let s = acc.finish().unwrap();
    let back: StaticStats = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
    assert_eq!(back, s);
    let mut gate = RotationGate::new(0, 100.0, 90.0, 2).unwrap();
    for i in 0..800 {
        gate.push(i, &[(i as f64).sin(), 0.0, 1.0]).unwrap();
    }
    let r = gate.finish().unwrap();
    let back: RotationStats = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
    assert_eq!(back, r);
}

#[test]
fn prediction_of_default_plan() {
    let noise = NoiseModel::default();
    let p = predict(
        &Plan::default(),
        &ImuLayout::default(),
        &TableGeometry::default(),
        &noise,
        &TypeBInputs::default(),
    )
    .unwrap();
    assert!(p.observable);
    // Along-axis components (the spin axis ⟂ e at level): σ ≈ σ_ΔA/ω², well below 0.1 mm.
    let std = |p: &calib_solver::Prediction, i: usize, j: usize| {
        p.accelerometers[i].std_mm[j].expect("an observable component has a figure")
    };
    assert!(std(&p, 0, 0) < 0.05 && std(&p, 2, 2) < 0.05);
    // 5 × (8 × 60 s dwell + 256 s rotation) plus moves and settling.
    assert!(
        p.duration_s > 5.0 * (480.0 + 256.0) && p.duration_s < 5.0 * (480.0 + 256.0) + 1200.0,
        "{}",
        p.duration_s
    );
    for a in &p.accelerometers {
        assert_eq!(a.observable, [true; 3]);
        for j in 0..3 {
            let (s, r, u) = (
                a.std_mm[j].unwrap(),
                a.random_std_mm[j].unwrap(),
                a.expanded_mm[j].unwrap(),
            );
            assert!(s >= r);
            assert!(s > 0.0 && s < 0.2, "tactical IMU at 90 °/s: {s}");
            assert!((u - a.coverage_factor * s).abs() < 1e-12);
        }
    }
    // A faster table is more accurate (signal ∝ ω²).
    let slow = Plan {
        rate_dps: 20.0,
        revolutions: 16,
        ..Plan::default()
    };
    let ps = predict(
        &slow,
        &ImuLayout::default(),
        &TableGeometry::default(),
        &noise,
        &TypeBInputs::none(),
    )
    .unwrap();
    let pf = predict(
        &Plan::default(),
        &ImuLayout::default(),
        &TableGeometry::default(),
        &noise,
        &TypeBInputs::none(),
    )
    .unwrap();
    assert!(std(&ps, 0, 0) > 5.0 * std(&pf, 0, 0));
    let err = predict(
        &Plan::source_printed(),
        &ImuLayout::default(),
        &TableGeometry::default(),
        &noise,
        &TypeBInputs::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("accelerometer 1 cannot observe"));
}
