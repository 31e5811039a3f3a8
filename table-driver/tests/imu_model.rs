//! The simulated IMU against the spec's measurement model, and through the wire formats.

use bytes::BytesMut;
use nalgebra::{Matrix3, Vector3};
use table_driver::imu::kvh::KvhDecoder;
use table_driver::imu::vnimu::VnimuDecoder;
use table_driver::imu::{GyroWords, ImuEvent, ImuFormat, Sample};
use table_driver::sim::imu_model::{FrameEncoder, ImuModel, ImuSimConfig};
use table_driver::sim::kinematics::{BaseAttitude, GimbalState, STANDARD_GRAVITY, platter_motion};
use tokio_util::codec::Decoder;

// Rotations written out here, independent of the simulator's kinematics.
fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}
fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// The spec's model for the outer axis turning at `w` (rad/s) with angular acceleration
/// `dw`, level base: A = (ω̇×ρ0,e) + (ω,e)(ω,ρ0) − (ρ0,e)|ω|² − (R_BPᵀ g_B, e).
fn spec_a(
    alpha: f64,
    beta: f64,
    gamma: f64,
    w: f64,
    dw: f64,
    rho0: Vector3<f64>,
    e: Vector3<f64>,
) -> f64 {
    let dir = Vector3::new(
        gamma.cos() * beta.sin(),
        beta.cos(),
        gamma.sin() * beta.sin(),
    );
    let omega = w * dir;
    let omega_dot = dw * dir;
    let r_bp = rot_y(alpha) * rot_z(beta) * rot_y(gamma);
    let g_b = Vector3::new(0.0, -STANDARD_GRAVITY, 0.0);
    omega_dot.cross(&rho0).dot(&e) + omega.dot(&e) * omega.dot(&rho0)
        - rho0.dot(&e) * omega.norm_squared()
        - (r_bp.transpose() * g_b).dot(&e)
}

fn poses() -> Vec<(f64, f64, f64, f64, f64)> {
    let d = std::f64::consts::PI / 180.0;
    vec![
        (0.0, 0.0, 0.0, 90.0 * d, 0.0),
        (37.0 * d, 45.0 * d, 0.0, 90.0 * d, 0.0),
        (200.0 * d, 45.0 * d, 45.0 * d, 90.0 * d, 0.0),
        (-80.0 * d, -45.0 * d, -45.0 * d, -180.0 * d, 0.0),
        (123.0 * d, 20.0 * d, -70.0 * d, 300.0 * d, 0.0),
        // Spinning up: ω̇×ρ0 matters.
        (10.0 * d, 45.0 * d, 45.0 * d, 30.0 * d, 50.0 * d),
    ]
}

fn motion(
    alpha: f64,
    beta: f64,
    gamma: f64,
    w: f64,
    dw: f64,
    base: &BaseAttitude,
) -> table_driver::sim::kinematics::PlatterMotion {
    platter_motion(
        &GimbalState {
            angle_rad: [alpha, beta, gamma],
            rate_rads: [w, 0.0, 0.0],
            accel_rads2: [dw, 0.0, 0.0],
        },
        base,
    )
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}

#[test]
fn ideal_model_equals_spec_measurement_model() {
    let cfg = ImuSimConfig::default().ideal();
    let mut m = ImuModel::new(&cfg, 1);
    let truth = m.truth().clone();
    for (i, &(a, b, g, w, dw)) in poses().iter().enumerate() {
        let s = m.sample(
            &motion(a, b, g, w, dw, &BaseAttitude::default()),
            i as u64,
            1000.0,
        );
        for k in 0..3 {
            let t = &truth.accelerometers[k];
            let rho0 = Vector3::from(t.rho0_mm) * 1e-3;
            let e = Vector3::from(t.axis);
            let want = spec_a(a, b, g, w, dw, rho0, e);
            assert!(
                close(s.accel_mps2[k], want, 1e-13),
                "pose {i} acc {k}: {} vs {want}",
                s.accel_mps2[k]
            );
        }
        let dir = Vector3::new(g.cos() * b.sin(), b.cos(), g.sin() * b.sin());
        for k in 0..3 {
            assert!(
                close(s.gyro_radps[k], w * dir[k], 1e-13),
                "pose {i} gyro {k}"
            );
        }
    }
    // The ideal model's truth is the nominal geometry.
    assert_eq!(
        truth.accelerometers[1].rho0_mm,
        cfg.accelerometers[1].rho0_mm
    );
    assert_eq!(truth.accelerometers[2].axis, [0.0, 0.0, 1.0]);
    assert_eq!(truth.accelerometers[0].scale_factor, 1.0);
}

#[test]
fn deterministic_errors_follow_truth() {
    // Misalignment, scale factor and bias on; noise, random walk and quantisation off.
    let mut cfg = ImuSimConfig::default();
    for a in &mut cfg.accelerometers {
        a.bias_random_walk_ug_per_sqrt_s = 0.0;
        a.noise_density_ug_per_sqrt_hz = 0.0;
        a.quantisation_ug = 0.0;
    }
    for g in &mut cfg.gyros {
        g.arw_deg_per_sqrt_h = 0.0;
    }
    let mut m = ImuModel::new(&cfg, 7);
    let truth = m.truth().clone();
    for k in 0..3 {
        let e = Vector3::from(truth.accelerometers[k].axis);
        let nominal = Vector3::from(cfg.accelerometers[k].axis);
        let angle = e.angle(&nominal);
        let mis = Vector3::from(cfg.accelerometers[k].misalignment_mrad) * 1e-3;
        // Only the part of the rotation perpendicular to the axis tilts it.
        assert!((angle - mis.cross(&nominal).norm()).abs() < 1e-9);
        assert!((e.norm() - 1.0).abs() < 1e-15);
    }
    for (i, &(a, b, g, w, dw)) in poses().iter().enumerate() {
        let s = m.sample(
            &motion(a, b, g, w, dw, &BaseAttitude::default()),
            i as u64,
            1000.0,
        );
        for k in 0..3 {
            let t = &truth.accelerometers[k];
            let want = t.scale_factor
                * spec_a(
                    a,
                    b,
                    g,
                    w,
                    dw,
                    Vector3::from(t.rho0_mm) * 1e-3,
                    Vector3::from(t.axis),
                )
                + t.bias_mps2;
            assert!(close(s.accel_mps2[k], want, 1e-13), "pose {i} acc {k}");
        }
        assert!(close(
            s.gyro_radps[0] - truth.gyro_bias_radps[0],
            motion(a, b, g, w, dw, &BaseAttitude::default()).omega[0],
            1e-13
        ));
    }
}

#[test]
fn tilted_base_gravity_enters_through_motion() {
    let cfg = ImuSimConfig::default().ideal();
    let mut m = ImuModel::new(&cfg, 1);
    let base = BaseAttitude {
        tilt_rad: 30e-6,
        tilt_azimuth_rad: 1.0,
        gravity_mps2: STANDARD_GRAVITY,
    };
    let t = m.truth().clone();
    let mo = motion(0.3, 0.5, 0.2, 1.5, 0.0, &base);
    let s = m.sample(&mo, 0, 1000.0);
    for k in 0..3 {
        let rho0 = Vector3::from(t.accelerometers[k].rho0_mm) * 1e-3;
        let e = Vector3::from(t.accelerometers[k].axis);
        let r_bp = rot_y(0.3) * rot_z(0.5) * rot_y(0.2);
        let w = mo.omega;
        let want = w.dot(&e) * w.dot(&rho0)
            - rho0.dot(&e) * w.norm_squared()
            - (r_bp.transpose() * base.gravity_b()).dot(&e);
        assert!(close(s.accel_mps2[k], want, 1e-13));
    }
}

fn decode_all(
    d: &mut impl Decoder<Item = ImuEvent, Error = std::io::Error>,
    b: &mut BytesMut,
) -> Vec<Sample> {
    let mut out = vec![];
    while let Some(ev) = d.decode(b).unwrap() {
        match ev {
            ImuEvent::Sample { sample, lost } => {
                assert_eq!(lost, 0);
                out.push(sample)
            }
            other => panic!("unexpected {other:?}"),
        }
    }
    out
}

#[test]
fn model_output_survives_kvh_and_vnimu_to_wire_precision() {
    let cfg = ImuSimConfig::default().ideal();
    for (format, gyro) in [
        (ImuFormat::Kvh1750a, GyroWords::Delta),
        (ImuFormat::Kvh1750a, GyroWords::Rate),
        (ImuFormat::Vnimu, GyroWords::Delta),
    ] {
        let rate_hz = 1000.0;
        let mut m = ImuModel::new(&cfg, 3);
        let enc = FrameEncoder::new(format, gyro, rate_hz);
        let mut buf = BytesMut::new();
        let mut sent = vec![];
        for (i, &(a, b, g, w, dw)) in poses().iter().enumerate() {
            let s = m.sample(
                &motion(a, b, g, w, dw, &BaseAttitude::default()),
                i as u64,
                rate_hz,
            );
            enc.encode(&s, &mut buf);
            sent.push(s);
        }
        let got = match format {
            ImuFormat::Kvh1750a => decode_all(&mut KvhDecoder::new(gyro, rate_hz), &mut buf),
            ImuFormat::Vnimu => decode_all(&mut VnimuDecoder::new(), &mut buf),
        };
        assert_eq!(got.len(), sent.len());
        for (s, r) in sent.iter().zip(&got) {
            assert_eq!(r.index, s.index);
            for k in 0..3 {
                let (tol_a, tol_g) = match format {
                    // f32: relative 2⁻²⁴ per rounding.
                    ImuFormat::Kvh1750a => (
                        s.accel_mps2[k].abs() * 1.2e-7,
                        s.gyro_radps[k].abs() * 1.2e-7,
                    ),
                    // Decimal digits written by the encoder.
                    ImuFormat::Vnimu => (0.5e-6, 0.5e-8),
                };
                assert!(
                    (r.accel_mps2[k] - s.accel_mps2[k]).abs() <= tol_a + 1e-300,
                    "{format} acc {k}: {} vs {}",
                    r.accel_mps2[k],
                    s.accel_mps2[k]
                );
                assert!(
                    (r.gyro_radps[k] - s.gyro_radps[k]).abs() <= tol_g + 1e-300,
                    "{format} {gyro} gyro {k}"
                );
            }
            assert_eq!(r.temperature_c, s.temperature_c.round());
        }
    }
}

#[test]
fn same_seed_same_stream_and_noise_density_convention() {
    let cfg = ImuSimConfig::default();
    let mo = motion(0.0, 0.0, 0.0, 0.0, 0.0, &BaseAttitude::default());
    let run = |seed| {
        let mut m = ImuModel::new(&cfg, seed);
        (0..20_000u64)
            .map(|i| m.sample(&mo, i, 1000.0))
            .collect::<Vec<_>>()
    };
    let a = run(42);
    assert_eq!(a, run(42));
    assert_ne!(a[..10], run(43)[..10]);

    // Per-sample σ = N·√f_s (Allan convention); the X accelerometer sees only noise + bias
    // (+ a tiny misalignment share of g, constant).
    let n = a.len() as f64;
    let x: Vec<f64> = a.iter().map(|s| s.accel_mps2[0]).collect();
    let mean = x.iter().sum::<f64>() / n;
    let sd = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    let want = cfg.accelerometers[0].noise_density_ug_per_sqrt_hz
        * 1e-6
        * STANDARD_GRAVITY
        * 1000f64.sqrt();
    assert!((sd / want - 1.0).abs() < 0.03, "σ {sd} vs {want}");

    // Quantised to the configured LSB.
    let lsb = cfg.accelerometers[0].quantisation_ug * 1e-6 * STANDARD_GRAVITY;
    for v in &x[..100] {
        let q = v / lsb;
        assert!((q - q.round()).abs() < 1e-6, "{v} not a multiple of {lsb}");
    }

    // Temperature drifts at the configured rate: 20 s at 0.5 °C/h.
    let dt_c = a.last().unwrap().temperature_c - a[0].temperature_c;
    assert!((dt_c - 0.5 * 19.999 / 3600.0).abs() < 1e-9);
}
