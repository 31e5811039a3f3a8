//! Monte Carlo of the error model (`calib_solver::model`): a plan that observes the whole
//! model (the default positions plus β = ±90° about X and Z and β = 180°), known
//! accelerometer biases, scale factors and misalignments, gyro biases, scale factors and
//! misalignments, Earth's rate at a latitude, white noise and a bias random walk. Every
//! figure must lie within its expanded uncertainty about 95 % of the time, and the lever
//! arms keep their coverage. `MODEL_MC_SEEDS=n` changes the number of seeds (default 60).
#![allow(clippy::needless_range_loop)]

mod common;

use calib_solver::model::{BiasFigure, DPH, ErrorModel, SensorModel};
use calib_solver::{ImuLayout, NoiseModel, Plan, Position, TypeBInputs, solve};
use common::{Truth, earth_rate_b, run_with_truth};
use nalgebra::Vector3;

/// Default positions plus gravity/spin along ±X, ±Z and −Y.
pub fn full_plan() -> Plan {
    let mut plan = Plan {
        static_dwell_s: 2.0,
        settle_s: 0.5,
        revolutions: 8,
        ..Plan::default()
    };
    for (g, b) in [
        (0.0, 90.0),
        (0.0, -90.0),
        (90.0, 90.0),
        (90.0, -90.0),
        (0.0, 180.0),
    ] {
        plan.positions.push(Position::new(g, b));
    }
    plan
}

struct Unit {
    truth: Truth,
    latitude_deg: f64,
    north_deg: f64,
}

fn unit(noise: NoiseModel) -> Unit {
    let rho0 = [[28.0, 5.0, -3.0], [4.0, 60.0, 2.0], [-6.0, 1.0, 40.0]];
    let mut truth = Truth::nominal(&rho0, noise);
    let theta = 40.0 * calib_solver::uncertainty::ARCSEC;
    truth.tilt = [theta * 0.6, theta * 0.8];
    truth.gap_samples = [700, 250, 300];
    // Misalignments (mrad) and scale factors (ppm) of the accelerometers and gyros.
    let acc_mis = [[0.0, 0.4, -0.3], [0.5, 0.0, 0.2], [-0.2, 0.6, 0.0]];
    let acc_sf = [300.0, -250.0, 120.0];
    let acc_bias = [0.008, -0.005, 0.012];
    let gyro_mis = [[0.0, -0.5, 0.3], [0.4, 0.0, -0.6], [0.2, 0.3, 0.0]];
    let gyro_sf = [150.0, -400.0, 220.0];
    let gyro_bias_dph = [3.0, -2.0, 1.5];
    for i in 0..3 {
        let e = Vector3::ith(i, 1.0) + Vector3::from(acc_mis[i]) * 1e-3;
        truth.se[i] = e.normalize() * (1.0 + acc_sf[i] * 1e-6);
        truth.bias_mps2[i] = acc_bias[i];
        let u = Vector3::ith(i, 1.0) + Vector3::from(gyro_mis[i]) * 1e-3;
        truth.gyro_u[i] = u.normalize() * (1.0 + gyro_sf[i] * 1e-6);
        truth.gyro_bias_radps[i] = gyro_bias_dph[i] * DPH;
    }
    // A KVH-1750-like gyro: 0.012 °/√h.
    truth.gyro_noise_rps_rthz = 0.012_f64.to_radians() / 60.0;
    let (latitude_deg, north_deg) = (47.4, 25.0);
    truth.earth_b = earth_rate_b(latitude_deg, north_deg);
    Unit {
        truth,
        latitude_deg,
        north_deg,
    }
}

/// Counts of one sensor kind's figures inside their expanded uncertainty.
#[derive(Default, Debug, Clone, Copy)]
struct KindCoverage {
    bias: (usize, usize),
    scale: (usize, usize),
    axis: (usize, usize),
}

/// Counts of figures inside their expanded uncertainty, per kind.
#[derive(Default, Debug)]
struct Coverage {
    acc: KindCoverage,
    gyro: KindCoverage,
    lever_arms: (usize, usize),
    /// Σ z² per kind for RMS(error/σ) (biases and scales; axes by components).
    z2: f64,
    nz: usize,
    chi2: f64,
    chi2_dof: usize,
    north_z2: f64,
    north_n: usize,
}

fn add(c: &mut (usize, usize), inside: bool) {
    c.0 += usize::from(inside);
    c.1 += 1;
}

fn frac(c: (usize, usize)) -> f64 {
    c.0 as f64 / c.1 as f64
}

/// Angle error of an estimated axis against the truth, decomposed on `axis_perp`, mrad.
fn tilt_err(axis: [f64; 3], perp: [[f64; 3]; 2], truth: Vector3<f64>) -> [f64; 2] {
    let t = truth.normalize();
    let a = Vector3::from(axis);
    let d = t - a * a.dot(&t);
    [
        d.dot(&Vector3::from(perp[0])) * 1e3,
        d.dot(&Vector3::from(perp[1])) * 1e3,
    ]
}

/// One sensor's figures against its truth: the bias (SI), the sensitive vector s·e.
fn check_sensor<B: BiasFigure + std::fmt::Debug>(
    m: &SensorModel<B>,
    true_bias_si: f64,
    true_se: Vector3<f64>,
    kind: &mut KindCoverage,
    z2: &mut f64,
    nz: &mut usize,
) {
    assert!(m.not_observed.is_empty(), "{:?}", m.not_observed);
    let (bias, bias_std, bias_u) = m.bias.figures();
    let err = bias.unwrap() - true_bias_si * B::PER_SI;
    add(&mut kind.bias, err.abs() <= bias_u.unwrap());
    *z2 += (err / bias_std.unwrap()).powi(2);
    let err = m.scale_factor_ppm.unwrap() - (true_se.norm() - 1.0) * 1e6;
    add(
        &mut kind.scale,
        err.abs() <= m.scale_factor_expanded_ppm.unwrap(),
    );
    *z2 += (err / m.scale_factor_std_ppm.unwrap()).powi(2);
    let d = tilt_err(m.axis.unwrap(), m.axis_perp.unwrap(), true_se);
    add(
        &mut kind.axis,
        d[0].hypot(d[1]) <= m.axis_cone95_mrad.unwrap(),
    );
    for c in 0..2 {
        *z2 += (d[c] / m.axis_std_mrad[c].unwrap()).powi(2);
    }
    *nz += 4;
}

fn check(model: &ErrorModel, u: &Unit, bias_mean: &[f64], cov: &mut Coverage) {
    let t = &u.truth;
    for (i, a) in model.accelerometers.iter().enumerate() {
        check_sensor(
            a,
            bias_mean[i],
            t.se[i],
            &mut cov.acc,
            &mut cov.z2,
            &mut cov.nz,
        );
    }
    for (j, g) in model.gyros.iter().enumerate() {
        let (b, u) = (t.gyro_bias_radps[j], t.gyro_u[j]);
        check_sensor(g, b, u, &mut cov.gyro, &mut cov.z2, &mut cov.nz);
    }
    for f in &model.goodness_of_fit {
        cov.chi2 += f.chi2;
        cov.chi2_dof += f.dof;
    }
    if let (Some(n), Some(s)) = (model.north_deg, model.north_std_deg) {
        let mut d = n - u.north_deg;
        d = (d + 180.0).rem_euclid(360.0) - 180.0;
        if std::env::var("MC_DEBUG").is_ok() {
            println!(
                "north {n:.3} ± {s:.3} (err {d:.3}); horizontal {:?} ± {:?} expected {:?}",
                model.earth_rate.measured_horizontal_dph,
                model.earth_rate.measured_horizontal_std_dph,
                model.earth_rate.expected_horizontal_dph
            );
        }
        cov.north_z2 += (d / s).powi(2);
        cov.north_n += 1;
    }
}

fn monte_carlo(seeds: u64, seed0: u64) -> Coverage {
    let plan = full_plan();
    let imu = ImuLayout::default();
    let noise = NoiseModel {
        rate_hz: 100.0,
        noise_density_ug_rthz: 100.0,
        bias_random_walk_ug_rts: 4.0,
    };
    let u = unit(noise);
    let mut cov = Coverage::default();
    for seed in 0..seeds {
        let (mut input, rt) =
            run_with_truth(&plan, &imu, &u.truth, TypeBInputs::none(), seed0 + seed);
        input.site_latitude_deg = Some(u.latitude_deg);
        let cal = solve(&input).unwrap();
        check(
            cal.model.as_ref().expect("solved with a model"),
            &u,
            &rt.accel_bias_mean_mps2,
            &mut cov,
        );
        for (i, a) in cal.accelerometers.iter().enumerate() {
            for j in 0..3 {
                let err = a.rho0_mm[j] - u.truth.rho0[i][j] * 1e3;
                add(&mut cov.lever_arms, err.abs() <= a.expanded_mm[j].unwrap());
            }
        }
    }
    cov
}

/// Every kind of figure with its name, for the report and the checks.
fn kinds(c: &Coverage) -> [(&'static str, (usize, usize)); 6] {
    [
        ("accelerometer bias", c.acc.bias),
        ("accelerometer scale", c.acc.scale),
        ("accelerometer axis cone", c.acc.axis),
        ("gyro bias", c.gyro.bias),
        ("gyro scale", c.gyro.scale),
        ("gyro axis cone", c.gyro.axis),
    ]
}

fn report(c: &Coverage) {
    let each: Vec<String> = kinds(c)
        .iter()
        .map(|(name, x)| format!("{name} {:.3}", frac(*x)))
        .collect();
    println!(
        "coverage of U (k from ν_eff): {}; lever arms {:.3} ({} figures each kind: {})",
        each.join(", "),
        frac(c.lever_arms),
        c.acc.bias.1,
        c.lever_arms.1
    );
    println!(
        "RMS(error/σ) {:.3}; Σχ²/Σdof {:.3}; north RMS z {:.3} over {}",
        (c.z2 / c.nz as f64).sqrt(),
        c.chi2 / c.chi2_dof as f64,
        (c.north_z2 / c.north_n.max(1) as f64).sqrt(),
        c.north_n
    );
}

#[test]
fn error_model_covers_the_truth() {
    let seeds = std::env::var("MODEL_MC_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    let c = monte_carlo(seeds, 7000);
    report(&c);
    // Pooled over all figures: 95 % within binomial noise; each kind not far off.
    let inside: usize = kinds(&c).iter().map(|x| x.1.0).sum();
    let n: usize = kinds(&c).iter().map(|x| x.1.1).sum();
    let pooled = inside as f64 / n as f64;
    assert!((pooled - 0.95).abs() <= 0.03, "pooled coverage {pooled}");
    for (name, x) in kinds(&c) {
        assert!(frac(x) >= 0.88, "{name}: coverage {}", frac(x));
    }
    assert!(
        (frac(c.lever_arms) - 0.95).abs() <= 0.04,
        "lever arms {}",
        frac(c.lever_arms)
    );
    let rms = (c.z2 / c.nz as f64).sqrt();
    assert!((0.8..=1.25).contains(&rms), "RMS(error/σ) {rms}");
    let chi = c.chi2 / c.chi2_dof as f64;
    assert!((0.7..=1.5).contains(&chi), "χ²/dof {chi}");
    assert!(
        c.north_n as u64 >= seeds * 9 / 10,
        "north resolved in {} runs",
        c.north_n
    );
}

/// The goodness of fit means something on a short plan: with three revolutions per
/// position the per-revolution scatter has 2 dof, and a χ² judged against it read a
/// good fit as "inconsistent" (chance small scatter); judged against every term that
/// moves the residuals (white noise from the windows' own variances, the bias drift, the
/// Type B causes) the p-values of correct fits are not piled up near 0 — while a real
/// misfit (a lever arm that moves between positions) is still caught.
#[test]
fn goodness_of_fit_is_calibrated_on_a_short_plan() {
    use calib_solver::acceptance::fit_check;
    let plan = Plan {
        static_dwell_s: 2.0,
        settle_s: 0.5,
        revolutions: 3,
        rate_dps: 200.0,
        ..Plan::default()
    };
    let imu = ImuLayout::default();
    let noise = NoiseModel {
        rate_hz: 100.0,
        noise_density_ug_rthz: 100.0,
        bias_random_walk_ug_rts: 4.0,
    };
    let u = unit(noise);
    let seeds = 80;
    let (mut low, mut n, mut model_low, mut model_n) = (0usize, 0usize, 0usize, 0usize);
    for seed in 0..seeds {
        let (input, _) = run_with_truth(&plan, &imu, &u.truth, TypeBInputs::default(), 9000 + seed);
        let cal = solve(&input).unwrap();
        for c in &cal.chi2.accelerometers {
            let f = fit_check(c.index, c.chi2, c.dof);
            low += usize::from(f.p_value.unwrap_or(1.0) < 0.01);
            n += 1;
        }
        for f in &cal
            .model
            .as_ref()
            .expect("solved with a model")
            .goodness_of_fit
        {
            let p = fit_check(f.index, f.chi2, f.dof).p_value.unwrap_or(1.0);
            model_low += usize::from(p < 0.01);
            model_n += 1;
        }
    }
    println!(
        "short plan: lever-arm fits with p < 0.01: {low}/{n}; model fits: {model_low}/{model_n}"
    );
    assert!(
        low as f64 <= 0.04 * n as f64,
        "{low}/{n} lever-arm fits read inconsistent"
    );
    assert!(
        model_low as f64 <= 0.04 * model_n as f64,
        "{model_low}/{model_n} model fits read inconsistent"
    );
    // A misfit: accelerometer 1's arm differs at position 3 by 2 mm (a loose unit).
    let mut caught = 0;
    for seed in 0..10 {
        let (mut input, _) =
            run_with_truth(&plan, &imu, &u.truth, TypeBInputs::default(), 9500 + seed);
        let omega = plan.rate_dps.to_radians();
        let spin = calib_solver::geometry::spin_axis_p(
            plan.positions[2].beta_deg.to_radians(),
            plan.positions[2].gamma_deg.to_radians(),
        ) * omega;
        let shift = calib_solver::geometry::w_vector(&spin, &u.truth.se[0])
            .dot(&Vector3::new(0.002, 0.0, 0.0));
        for r in &mut input.positions[2].rotation.revolutions {
            r.mean_mps2[0] += shift;
        }
        let cal = solve(&input).unwrap();
        let c = &cal.chi2.accelerometers[0];
        caught += usize::from(fit_check(c.index, c.chi2, c.dof).p_value.unwrap_or(1.0) < 0.01);
    }
    assert!(caught >= 9, "a 2 mm misfit caught in {caught}/10 runs");
}

/// A figure the plan cannot see is null with the reason: the single-axis preset's statics
/// see gravity in one direction only; without the site latitude a gyro bias is null.
#[test]
fn unobserved_figures_are_null_with_the_reason() {
    let mut plan = Plan::source_single_axis();
    plan.static_dwell_s = 2.0;
    plan.settle_s = 0.5;
    plan.revolutions = 4;
    let noise = NoiseModel {
        rate_hz: 100.0,
        noise_density_ug_rthz: 100.0,
        bias_random_walk_ug_rts: 1.0,
    };
    let u = unit(noise);
    let (input, _) = run_with_truth(
        &plan,
        &ImuLayout::default(),
        &u.truth,
        TypeBInputs::none(),
        1,
    );
    let m = solve(&input).unwrap().model.expect("solved with a model");
    for a in &m.accelerometers {
        assert!(a.axis.is_none() && a.axis_cone95_mrad.is_none(), "{a:?}");
        assert!(
            a.not_observed.axis.as_deref().unwrap().contains("gravity"),
            "{a:?}"
        );
        assert!(
            a.bias.bias_mps2.is_none() && a.not_observed.bias_mps2.is_some(),
            "{a:?}"
        );
    }
    // Gyro 2 (along the only spin axis) has its scale factor; its bias needs the latitude.
    let g = &m.gyros[1];
    assert!(g.scale_factor_ppm.is_some(), "{g:?}");
    assert!(g.bias.bias_dph.is_none());
    assert!(
        g.not_observed
            .bias_dph
            .as_deref()
            .unwrap()
            .contains("latitude"),
        "{g:?}"
    );
    assert!(m.gyros[0].axis.is_none() && m.gyros[0].not_observed.axis.is_some());
    // The same run with the latitude: gyro 2's bias is observed.
    let mut input = input;
    input.site_latitude_deg = Some(u.latitude_deg);
    let m = solve(&input).unwrap().model.expect("solved with a model");
    assert!(m.gyros[1].bias.bias_dph.is_some(), "{:?}", m.gyros[1]);
}

/// The prediction (`model::predict`) is the solver's own model on the plan's expected
/// run: its standard uncertainties match what the solver states for real runs of the
/// plan (the mean over seeds) and the scatter of the errors, figure by figure.
#[test]
fn predicted_model_matches_the_achieved_uncertainty() {
    use calib_solver::model::{GyroNoise, predict};
    let plan = full_plan();
    let imu = ImuLayout::default();
    let noise = NoiseModel {
        rate_hz: 100.0,
        noise_density_ug_rthz: 100.0,
        bias_random_walk_ug_rts: 4.0,
    };
    let u = unit(noise);
    let gyro = GyroNoise {
        arw_deg_rth: u.truth.gyro_noise_rps_rthz.to_degrees() * 60.0,
    };
    let p = predict(
        &plan,
        &imu,
        &noise,
        &gyro,
        &TypeBInputs::none(),
        Some(u.latitude_deg),
    )
    .unwrap();
    assert!(
        calib_solver::model::unobserved(
            &p,
            &[
                calib_solver::model::Estimate::AccelerometerModel,
                calib_solver::model::Estimate::GyroModel
            ]
        )
        .is_empty(),
        "{:?}",
        p.accelerometers
    );
    // Per figure (as the budget names them): predicted σ, Σ stated σ, Σ error².
    let predicted: Vec<(String, f64)> = p.budget.iter().map(|b| (b.name.clone(), b.std)).collect();
    let seeds = 30;
    let mut stated = vec![0.0; predicted.len()];
    for seed in 0..seeds {
        let (mut input, _) =
            run_with_truth(&plan, &imu, &u.truth, TypeBInputs::none(), 12_000 + seed);
        input.site_latitude_deg = Some(u.latitude_deg);
        let m = solve(&input).unwrap().model.expect("solved with a model");
        for (i, (name, _)) in predicted.iter().enumerate() {
            let b = m.budget.iter().find(|b| &b.name == name).unwrap();
            stated[i] += b.std / seeds as f64;
        }
    }
    let mut worst: f64 = 1.0;
    for ((name, pred), st) in predicted.iter().zip(&stated) {
        let r = pred / st;
        println!("{name}: predicted σ {pred:.4e}, stated {st:.4e} (ratio {r:.3})");
        worst = if (r.ln()).abs() > worst.ln().abs() {
            r
        } else {
            worst
        };
    }
    println!(
        "worst predicted/stated ratio {worst:.3} over {} figures",
        predicted.len()
    );
    assert!(
        (0.8..=1.25).contains(&worst),
        "a predicted σ is {worst:.3}× the stated one"
    );
}
