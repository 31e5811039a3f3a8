//! End-to-end recovery on synthetic runs fed through the accumulators.
#![allow(clippy::needless_range_loop)] // (accelerometer, component) index tables

mod common;

use calib_solver::{ImuLayout, NoiseModel, Plan, TypeBInputs, solve};
use common::{Truth, noiseless, run};
use nalgebra::Vector3;
use rand::Rng;

fn short_plan() -> Plan {
    Plan {
        static_dwell_s: 1.0,
        settle_s: 0.5,
        revolutions: 2,
        ..Plan::default()
    }
}

/// Noise-free data on the default plan recovers random ρ to 1e-9 m, with misaligned and
/// scaled sensitive axes and biases (estimated from the static gravity directions).
/// With the default (unknown) local gravity only the direction is estimated, and the
/// nominal scale-factor term covers the scale error.
#[test]
fn exact_synthetic_recovery_default_plan() {
    let plan = short_plan();
    let imu = ImuLayout::default();
    let mut r = common::rng(7);
    for trial in 0..5 {
        let rho0: Vec<[f64; 3]> = (0..3)
            .map(|_| std::array::from_fn(|_| r.random_range(-80.0..80.0)))
            .collect();
        let mut truth = Truth::nominal(&rho0, noiseless(100.0));
        // Misalignment ~2 mrad, scale 1e-3, bias 0.05 m/s².
        for i in 0..3 {
            let d = Vector3::new(
                r.random_range(-2e-3..2e-3),
                r.random_range(-2e-3..2e-3),
                r.random_range(-2e-3..2e-3),
            );
            truth.se[i] = (truth.se[i] + d) * (1.0 + r.random_range(-1e-3..1e-3));
            truth.bias_mps2[i] = r.random_range(-0.05..0.05);
        }
        // Local gravity known (1e-5 m/s²): the scale, too, comes from the static data.
        let type_b = TypeBInputs {
            gravity_std_mps2: 1e-5,
            ..TypeBInputs::default()
        };
        let input = run(&plan, &imu, &truth, type_b, trial);
        let cal = solve(&input).unwrap();
        for (i, a) in cal.accelerometers.iter().enumerate() {
            assert_eq!(a.observable, [true; 3]);
            for j in 0..3 {
                let err_m = (a.rho0_mm[j] - rho0[i][j]) * 1e-3;
                assert!(
                    err_m.abs() < 1e-9,
                    "trial {trial} acc {} comp {j}: error {err_m:e} m",
                    i + 1
                );
            }
            assert!(cal.sensitive_axes[i].estimated && cal.sensitive_axes[i].scale_from_gravity);
            let se = Vector3::from(cal.sensitive_axes[i].vector);
            assert!((se - truth.se[i]).norm() < 1e-9);
        }
        // Unknown local gravity (default): only the direction comes from gravity; the
        // scale stays nominal, so ρ0 comes out scaled by the true |s·e| and the nominal
        // scale-factor term (500 ppm) is exactly that cause at 500 ppm.
        let nominal_scale =
            solve(&run(&plan, &imu, &truth, TypeBInputs::default(), trial)).unwrap();
        for (i, a) in nominal_scale.accelerometers.iter().enumerate() {
            assert!(!nominal_scale.sensitive_axes[i].scale_from_gravity);
            let t = nominal_scale.budget[i]
                .terms
                .iter()
                .find(|t| t.name == "scale factor (nominal)")
                .unwrap();
            let s = truth.se[i].norm();
            for j in 0..3 {
                let err = a.rho0_mm[j] - rho0[i][j];
                assert!(
                    (err - (s - 1.0) * rho0[i][j]).abs() < 1e-6,
                    "{i} {j}: {err}"
                );
                assert!(
                    (t.std_mm[j] - 5e-4 * a.rho0_mm[j].abs()).abs() < 1e-9,
                    "{i} {j}: {}",
                    t.std_mm[j]
                );
            }
        }
        // Consistent equations: every residual vanishes.
        for r in cal.residuals.iter().flat_map(|p| &p.accelerometers) {
            assert!(r.residual_mps2.abs() < 1e-12, "{r:?}");
            assert!((r.fitted_mps2 - r.delta_mps2).abs() < 1e-12);
        }
        // Position 1 spins about Y: the (misaligned) Y accelerometer sees only
        // ω²·misalignment of lever, so it gets no per-revolution projection (which would
        // divide noise by ~0), while X and Z do.
        let p1 = &cal.per_revolution[0];
        assert!(p1.directions[1].is_none() && p1.scatter_mm[1].is_none());
        assert!(p1.revolutions.iter().all(|r| r.projection_mm[1].is_none()));
        assert!(p1.directions[0].is_some() && p1.directions[2].is_some());
    }
}

/// ρ = ρ0 + ПО and the nominal axis is echoed.
#[test]
fn reference_offset_is_added() {
    let plan = short_plan();
    let imu = ImuLayout {
        reference_offset_mm: [1.0, -2.0, 3.5],
        ..ImuLayout::default()
    };
    let rho0 = [[10.0, 20.0, 30.0], [-5.0, 7.0, 1.0], [3.0, -4.0, 12.0]];
    let input = run(
        &plan,
        &imu,
        &Truth::nominal(&rho0, noiseless(100.0)),
        TypeBInputs::default(),
        1,
    );
    let cal = solve(&input).unwrap();
    for (i, a) in cal.accelerometers.iter().enumerate() {
        for j in 0..3 {
            assert!((a.rho_mm[j] - rho0[i][j] - imu.reference_offset_mm[j]).abs() < 1e-6);
        }
        assert_eq!(a.axis, imu.accelerometers[i].axis);
    }
    // Relative arms do not depend on П.
    let rel = &cal.relative_arms[0];
    assert_eq!((rel.from, rel.to), (1, 2));
    for j in 0..3 {
        assert!((rel.delta_mm[j] - (rho0[1][j] - rho0[0][j])).abs() < 1e-6);
    }
}

/// A tilted outer axis shows as a first harmonic over azimuth; its magnitude and direction
/// are recovered, and the lever arms are unaffected.
#[test]
fn tilt_is_estimated_from_the_azimuth_harmonic() {
    let plan = short_plan();
    let imu = ImuLayout::default();
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let mut truth = Truth::nominal(&rho0, noiseless(100.0));
    let (theta, phi) = (30.0 * calib_solver::uncertainty::ARCSEC, 2.0_f64);
    truth.tilt = [theta.sin() * phi.cos(), theta.sin() * phi.sin()];
    let cal = solve(&run(&plan, &imu, &truth, TypeBInputs::default(), 3)).unwrap();
    let tilt = cal.tilt.expect("tilt estimated");
    assert!((tilt.tilt_arcsec - 30.0).abs() < 1e-3, "{tilt:?}");
    assert!(
        (tilt.direction_deg - phi.to_degrees()).abs() < 1e-3,
        "{tilt:?}"
    );
    for fit in &cal.static_fit[0].accelerometers {
        assert_eq!(fit.azimuth_means_mps2.len(), 8);
    }
    // Position (0,0), X accelerometer: amplitude g·θ.
    let amp = cal.static_fit[0].accelerometers[0].amplitude_mps2;
    assert!((amp - common::GRAVITY * theta.sin()).abs() < 1e-9, "{amp}");
    for (i, a) in cal.accelerometers.iter().enumerate() {
        for j in 0..3 {
            // Exact revolutions: the rotating gravity harmonic averages out (quadrature
            // of the sampled harmonic leaves < 1e-7 m at 400 samples/rev).
            assert!(
                (a.rho0_mm[j] - rho0[i][j]).abs() < 1e-4,
                "{i} {j} {}",
                a.rho0_mm[j]
            );
        }
    }
}

/// The source's single-axis experiment: γ = β = 0, 20 °/s, six revolutions; two X
/// accelerometers at 28.08 mm and 66.51 mm with noise such that one revolution scatters
/// by 0.11 mm and 0.03 mm. Recovered, with per-revolution scatter matching and a
/// reported uncertainty no smaller than that scatter allows.
#[test]
fn source_single_axis_experiment() {
    let plan = Plan {
        revolutions: 6,
        static_dwell_s: 20.0,
        settle_s: 1.0,
        ..Plan::source_single_axis()
    };
    let x = calib_solver::Accelerometer {
        axis: [1.0, 0.0, 0.0],
    };
    let imu = ImuLayout {
        accelerometers: vec![x, x],
        reference_offset_mm: [0.0; 3],
    };
    let fs: f64 = 100.0;
    let omega = 20f64.to_radians();
    let rev_s: f64 = 18.0;
    let targets_mm = [0.11, 0.03];
    let rho0 = [[28.08, 3.0, -2.0], [66.51, -1.0, 4.0]];
    // Per-revolution σ of ρ11 → σ of a revolution mean → per-sample σ → density.
    let sample_sigma = |t: f64| t * 1e-3 * omega * omega * (rev_s * fs).sqrt();
    let noise = NoiseModel {
        rate_hz: fs,
        noise_density_ug_rthz: sample_sigma(targets_mm[0]) / fs.sqrt() / common::GRAVITY * 1e6,
        bias_random_walk_ug_rts: 0.0,
    };
    let mut truth = Truth::nominal(&rho0, noise);
    truth.se = vec![Vector3::x(), Vector3::x()];
    truth.noise_scale = vec![1.0, targets_mm[1] / targets_mm[0]];
    let seeds = 20;
    let mut scatter2 = [0.0; 2];
    let mut err2 = [0.0; 2];
    let mut std2 = [0.0; 2];
    for seed in 0..seeds {
        let cal = solve(&run(&plan, &imu, &truth, TypeBInputs::none(), 100 + seed)).unwrap();
        assert_eq!(cal.per_revolution[0].revolutions.len(), 6);
        for i in 0..2 {
            let a = &cal.accelerometers[i];
            assert_eq!(a.observable, [true, false, false]);
            assert_eq!(a.std_mm[1], None);
            assert!(
                !cal.sensitive_axes[i].estimated,
                "one gravity direction: nominal axis"
            );
            let s = cal.per_revolution[0].scatter_mm[i].unwrap();
            // Never below what the revolutions' own scatter supports.
            let std = a.std_mm[0].unwrap();
            assert!(std >= 0.99 * s / 6f64.sqrt(), "{std} vs {s}");
            scatter2[i] += s * s;
            err2[i] += (a.rho0_mm[0] - rho0[i][0]).powi(2);
            std2[i] += std * std;
            // Few revolutions: the coverage factor widens beyond 2.
            assert!(
                a.coverage_factor > 2.1 && a.dof_eff[0].unwrap() < 30.0,
                "k = {}",
                a.coverage_factor
            );
        }
    }
    for i in 0..2 {
        let n = seeds as f64;
        let scatter = (scatter2[i] / n).sqrt();
        assert!(
            (scatter / targets_mm[i] - 1.0).abs() < 0.15,
            "acc {i}: scatter {scatter} vs {}",
            targets_mm[i]
        );
        let (rms_err, rms_std) = ((err2[i] / n).sqrt(), (std2[i] / n).sqrt());
        assert!(
            rms_err < 1.6 * rms_std,
            "acc {i}: rms error {rms_err} vs std {rms_std}"
        );
        // Rotation 108 s plus the static mean over 8 × 20 s with the same noise.
        let expected = targets_mm[i] / 6f64.sqrt() * (1.0 + 108.0 / 160.0f64).sqrt();
        assert!(
            (rms_std / expected - 1.0).abs() < 0.2,
            "acc {i}: std {rms_std} vs {expected}"
        );
    }
}

/// The single-axis plan with the default X/Y/Z layout: the Y accelerometer (rank 0)
/// sees nothing yet the run solves — ρ11 and ρ33 recovered, every blind component
/// reported unobservable with no uncertainty — and the prediction names the blind
/// directions instead of failing.
#[test]
fn single_axis_plan_with_a_blind_accelerometer_solves_and_predicts() {
    let plan = Plan {
        revolutions: 2,
        static_dwell_s: 1.0,
        settle_s: 0.5,
        ..Plan::source_single_axis()
    };
    let imu = ImuLayout::default();
    let rho0 = [[28.0, 3.0, -2.0], [-5.0, 40.0, 7.0], [1.0, -4.0, 55.0]];
    let truth = Truth::nominal(&rho0, noiseless(100.0));
    let cal = solve(&run(&plan, &imu, &truth, TypeBInputs::default(), 3)).unwrap();
    let expect = [[true, false, false], [false; 3], [false, false, true]];
    for (i, a) in cal.accelerometers.iter().enumerate() {
        assert_eq!(a.observable, expect[i], "acc {}", i + 1);
        for j in 0..3 {
            assert_eq!(
                a.std_mm[j].is_some(),
                expect[i][j],
                "acc {} comp {j}",
                i + 1
            );
            if expect[i][j] {
                assert!((a.rho0_mm[j] - rho0[i][j]).abs() < 1e-6, "acc {}", i + 1);
            }
        }
    }
    let noise = NoiseModel {
        rate_hz: 100.0,
        noise_density_ug_rthz: 60.0,
        bias_random_walk_ug_rts: 0.0,
    };
    let geometry = Default::default();
    assert!(matches!(
        calib_solver::predict(&plan, &imu, &geometry, &noise, &TypeBInputs::default()),
        Err(calib_solver::predict::PredictError::Unobservable(_))
    ));
    let p = calib_solver::predict::predict_allowing_unobservable(
        &plan,
        &imu,
        &geometry,
        &noise,
        &TypeBInputs::default(),
    )
    .unwrap();
    assert!(!p.observable);
    for (i, a) in p.accelerometers.iter().enumerate() {
        assert_eq!(a.observable, expect[i], "acc {}", i + 1);
        // A blind component has no figures; an observable one has all three.
        for j in 0..3 {
            for figure in [a.std_mm[j], a.expanded_mm[j], a.random_std_mm[j]] {
                assert_eq!(figure.is_some(), expect[i][j], "acc {} comp {j}", i + 1);
            }
        }
    }
    let blind: Vec<(usize, [f64; 3])> = p
        .blind
        .iter()
        .map(|b| (b.accelerometer, b.direction))
        .collect();
    assert_eq!(blind.iter().filter(|b| b.0 == 1).count(), 2);
    assert_eq!(blind.iter().filter(|b| b.0 == 2).count(), 3);
    assert_eq!(blind.iter().filter(|b| b.0 == 3).count(), 2);
    // Accelerometer 1's blind directions span y and z: none has an x part.
    assert!(
        blind
            .iter()
            .filter(|b| b.0 == 1)
            .all(|b| b.1[0].abs() < 1e-9)
    );
    assert!(p.accelerometers[0].std_mm[0].is_some_and(|s| s.is_finite() && s > 0.0));
}

/// Lost samples (a gap every 997 samples) neither shift the revolution windows nor bias
/// the answer; they are counted.
#[test]
fn lost_samples_are_counted_and_do_not_shift_windows() {
    let plan = short_plan();
    let imu = ImuLayout::default();
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let mut truth = Truth::nominal(&rho0, noiseless(100.0));
    truth.lose = Some(|i| i % 97 == 0);
    let input = run(&plan, &imu, &truth, TypeBInputs::default(), 5);
    let lost: u64 = input.positions.iter().map(|p| p.rotation.lost).sum();
    assert!(lost > 0);
    for p in &input.positions {
        let r = &p.rotation;
        assert_eq!(r.last_index - r.start_index + 1, 800);
        assert_eq!(r.count + r.lost, 800);
    }
    let cal = solve(&input).unwrap();
    assert!(
        cal.per_revolution
            .iter()
            .map(|p| p.lost_samples)
            .sum::<u64>()
            == lost
    );
    for (i, a) in cal.accelerometers.iter().enumerate() {
        for j in 0..3 {
            assert!((a.rho0_mm[j] - rho0[i][j]).abs() < 1e-6);
        }
    }
}

/// The result serialises with the contract's field names and shapes, and the solver's
/// input and output survive a JSON round trip (the server stores both).
#[test]
fn calibration_json_has_the_contract_shape() {
    let plan = short_plan();
    let imu = ImuLayout::default();
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let noise = NoiseModel {
        rate_hz: 100.0,
        noise_density_ug_rthz: 50.0,
        bias_random_walk_ug_rts: 0.5,
    };
    let input = run(
        &plan,
        &imu,
        &Truth::nominal(&rho0, noise),
        TypeBInputs::default(),
        11,
    );
    // serde_json's default float parsing may differ in the last bit: compare answers.
    let back: calib_solver::SolveInput =
        serde_json::from_str(&serde_json::to_string(&input).unwrap()).unwrap();
    let cal = solve(&input).unwrap();
    let cal_back = solve(&back).unwrap();
    for (a, b) in cal.accelerometers.iter().zip(&cal_back.accelerometers) {
        for j in 0..3 {
            assert!((a.rho0_mm[j] - b.rho0_mm[j]).abs() < 1e-9);
            assert!((a.std_mm[j].unwrap() - b.std_mm[j].unwrap()).abs() < 1e-9);
        }
    }
    let v: serde_json::Value = serde_json::to_value(&cal).unwrap();
    let accs = v["accelerometers"].as_array().unwrap();
    assert_eq!(accs.len(), 3);
    for (i, a) in accs.iter().enumerate() {
        assert_eq!(a["index"], i + 1);
        for key in [
            "axis",
            "rho_mm",
            "rho0_mm",
            "std_mm",
            "expanded_mm",
            "observable",
        ] {
            let arr = a[key]
                .as_array()
                .unwrap_or_else(|| panic!("{key} is not an array"));
            assert_eq!(arr.len(), 3, "{key}");
        }
        assert!(a["std_mm"][0].is_f64());
        assert!(a["observable"][2].as_bool().unwrap());
        assert!(a["coverage_factor"].as_f64().unwrap() >= 2.0);
        let cov = a["covariance_mm2"].as_array().unwrap();
        assert_eq!(cov.len(), 3);
        assert!(cov.iter().all(|r| r.as_array().unwrap().len() == 3));
        // Diagonal of the covariance is std².
        let s = a["std_mm"][1].as_f64().unwrap();
        assert!((cov[1][1].as_f64().unwrap() - s * s).abs() < 1e-12);
    }
    for key in [
        "budget",
        "residuals",
        "chi2",
        "tilt",
        "per_revolution",
        "static_fit",
        "relative_arms",
    ] {
        assert!(!v[key].is_null(), "{key} missing");
    }
    let terms = v["budget"][0]["terms"].as_array().unwrap();
    let names: Vec<&str> = terms.iter().map(|t| t["name"].as_str().unwrap()).collect();
    for want in [
        "table angle accuracy",
        "rate accuracy",
        "axis intersection",
        "revolution gating",
    ] {
        assert!(names.contains(&want), "{want} not in {names:?}");
    }
    assert!(terms.iter().all(|t| t["type"] == "A" || t["type"] == "B"));
    let back: calib_solver::Calibration = serde_json::from_value(v).unwrap();
    assert_eq!(back.accelerometers.len(), 3);
    assert!((back.accelerometers[2].rho_mm[2] - cal.accelerometers[2].rho_mm[2]).abs() < 1e-12);
}

/// Inputs that do not match the plan are refused with the field named.
#[test]
fn mismatched_input_is_refused() {
    let plan = short_plan();
    let imu = ImuLayout::default();
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let input = run(
        &plan,
        &imu,
        &Truth::nominal(&rho0, noiseless(100.0)),
        TypeBInputs::default(),
        2,
    );
    let mut bad = input.clone();
    bad.positions.pop();
    assert!(
        solve(&bad)
            .unwrap_err()
            .to_string()
            .starts_with("positions: expected 5, got 4")
    );
    let mut bad = input.clone();
    bad.positions[2].statics.pop();
    assert!(
        solve(&bad)
            .unwrap_err()
            .to_string()
            .contains("positions[2].statics")
    );
    let mut bad = input.clone();
    bad.positions[1].rotation.rate_dps = 45.0;
    assert!(
        solve(&bad)
            .unwrap_err()
            .to_string()
            .contains("positions[1].rotation.rate_dps")
    );
    let mut bad = input.clone();
    bad.positions[0].rotation.revolutions.pop();
    assert!(
        solve(&bad)
            .unwrap_err()
            .to_string()
            .contains("positions[0].rotation.revolutions: expected 2, got 1")
    );
    let mut bad = input;
    bad.plan.rate_dps = -1.0;
    assert!(
        solve(&bad)
            .unwrap_err()
            .to_string()
            .contains("plan.rate_dps")
    );
}

/// Type B terms propagate their causes: a rate error u scales W by 2u, so the rate term is
/// 2u·|ρ0| per component; a table whose true rate is u fast biases ρ0 by 2u·ρ0, which
/// the term covers.
#[test]
fn rate_term_matches_a_true_rate_error() {
    let plan = short_plan();
    let imu = ImuLayout::default();
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let type_b = TypeBInputs {
        rate_ppm: 100.0,
        ..TypeBInputs::none()
    };
    let cal = solve(&run(
        &plan,
        &imu,
        &Truth::nominal(&rho0, noiseless(100.0)),
        type_b,
        4,
    ))
    .unwrap();
    for (i, b) in cal.budget.iter().enumerate() {
        let t = b.terms.iter().find(|t| t.name == "rate accuracy").unwrap();
        assert_eq!(t.kind, "B");
        for j in 0..3 {
            assert!(
                (t.std_mm[j] - 2e-4 * rho0[i][j].abs()).abs() < 1e-9,
                "{i} {j}: {}",
                t.std_mm[j]
            );
        }
        // The other Type B terms are zero with zero inputs (nothing invented).
        let others: f64 = b
            .terms
            .iter()
            .filter(|t| t.name == "axis intersection")
            .map(|t| t.std_mm[0])
            .sum();
        assert_eq!(others, 0.0);
    }
    // The true table turns 100 ppm fast: solved with the commanded rate, ρ0 comes out
    // scaled by (1 + 1e-4)², the term's cause.
    let fast = Plan {
        rate_dps: plan.rate_dps * (1.0 + 1e-4),
        ..plan.clone()
    };
    let mut input = run(
        &fast,
        &imu,
        &Truth::nominal(&rho0, noiseless(100.0)),
        type_b,
        4,
    );
    // The station gated and solved with the commanded rate.
    input.plan = plan.clone();
    for p in &mut input.positions {
        p.rotation.rate_dps = plan.rate_dps;
    }
    let cal2 = solve(&input).unwrap();
    for (i, a) in cal2.accelerometers.iter().enumerate() {
        for j in 0..3 {
            let err = a.rho0_mm[j] - rho0[i][j];
            assert!(
                (err - 2e-4 * rho0[i][j]).abs() < 2e-6 * rho0[i][j].abs().max(1.0),
                "{i} {j}: {err}"
            );
            assert!(
                err.abs()
                    <= 1.001
                        * cal.budget[i]
                            .terms
                            .iter()
                            .find(|t| t.name == "rate accuracy")
                            .unwrap()
                            .std_mm[j]
            );
        }
    }
}

/// A table angle error of the stated size (any one position, β or γ) leaves an error the
/// table-angle term covers: the term lists exactly these causes, first order.
#[test]
fn table_angle_term_covers_true_angle_errors() {
    let plan = short_plan();
    let imu = ImuLayout::default();
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let type_b = TypeBInputs {
        table_angle_arcsec: 10.0,
        ..TypeBInputs::none()
    };
    let u_deg = 10.0 / 3600.0;
    let mut worst: f64 = 0.0;
    for k in 0..plan.positions.len() {
        for axis in 0..2 {
            let mut actual = plan.clone();
            if axis == 0 {
                actual.positions[k].beta_deg += u_deg;
            } else {
                actual.positions[k].gamma_deg += u_deg;
            }
            let mut input = run(
                &actual,
                &imu,
                &Truth::nominal(&rho0, noiseless(100.0)),
                type_b,
                4,
            );
            input.plan = plan.clone();
            let cal = solve(&input).unwrap();
            for (i, a) in cal.accelerometers.iter().enumerate() {
                let t = cal.budget[i]
                    .terms
                    .iter()
                    .find(|t| t.name == "table angle accuracy")
                    .unwrap();
                for j in 0..3 {
                    let err = a.rho0_mm[j] - rho0[i][j];
                    worst = worst.max(err.abs() / t.std_mm[j]);
                }
            }
        }
    }
    println!("worst single-cause error / term = {worst}");
    assert!(worst <= 1.01, "single-cause error / term = {worst}");
    assert!(worst > 0.3, "the causes matter: {worst}");
}

/// Axes that miss each other by the stated distance (either horizontal direction of the
/// outer gimbal) leave an error the axis-intersection term covers.
#[test]
fn axis_intersection_term_covers_true_offsets() {
    let plan = short_plan();
    let imu = ImuLayout::default();
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let type_b = TypeBInputs {
        axis_intersection_mm: 0.05,
        ..TypeBInputs::none()
    };
    let mut worst: f64 = 0.0;
    for dir in [Vector3::x(), Vector3::z()] {
        let mut truth = Truth::nominal(&rho0, noiseless(100.0));
        truth.axis_offset = dir * 0.05e-3;
        let cal = solve(&run(&plan, &imu, &truth, type_b, 4)).unwrap();
        for (i, a) in cal.accelerometers.iter().enumerate() {
            let t = cal.budget[i]
                .terms
                .iter()
                .find(|t| t.name == "axis intersection")
                .unwrap();
            for j in 0..3 {
                let err = a.rho0_mm[j] - rho0[i][j];
                if t.std_mm[j] > 1e-9 {
                    worst = worst.max(err.abs() / t.std_mm[j]);
                } else {
                    assert!(err.abs() < 1e-9);
                }
            }
        }
    }
    println!("worst single-cause error / term = {worst}");
    assert!(worst <= 1.0 + 1e-6, "single-cause error / term = {worst}");
    assert!(worst > 0.5, "the causes matter: {worst}");
}

/// With one gravity direction (single-axis plan) the sensitive axis cannot be estimated:
/// the nominal misalignment/scale term must cover a true misalignment or scale error of
/// the stated size.
#[test]
fn nominal_axis_term_covers_true_misalignment() {
    let plan = Plan {
        revolutions: 2,
        static_dwell_s: 1.0,
        settle_s: 0.5,
        ..Plan::source_single_axis()
    };
    let x = calib_solver::Accelerometer {
        axis: [1.0, 0.0, 0.0],
    };
    let imu = ImuLayout {
        accelerometers: vec![x],
        reference_offset_mm: [0.0; 3],
    };
    let rho0 = [[28.08, 3.0, -12.0]];
    let type_b = TypeBInputs {
        misalignment_mrad: 1.0,
        scale_factor_ppm: 500.0,
        // The unseen arm components (ρ12, ρ13) couple through a misalignment.
        expected_arm_mm: 50.0,
        ..TypeBInputs::none()
    };
    let mut worst: f64 = 0.0;
    for se in [
        Vector3::new(1.0, 0.0, 1e-3),
        Vector3::new(1.0, -1e-3, 0.0),
        Vector3::new(1.0 + 5e-4, 0.0, 0.0),
    ] {
        let mut truth = Truth::nominal(&rho0, noiseless(100.0));
        truth.se = vec![se];
        let cal = solve(&run(&plan, &imu, &truth, type_b, 4)).unwrap();
        let t = cal.budget[0]
            .terms
            .iter()
            .find(|t| t.name.starts_with("sensitive axis (nominal"))
            .unwrap();
        let err = cal.accelerometers[0].rho0_mm[0] - rho0[0][0];
        worst = worst.max(err.abs() / t.std_mm[0]);
    }
    println!("worst single-cause error / term = {worst}");
    assert!(worst <= 1.0 + 1e-3, "single-cause error / term = {worst}");
    assert!(worst > 0.2, "the causes matter: {worst}");
}
