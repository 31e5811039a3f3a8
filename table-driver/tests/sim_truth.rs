//! The simulator's IMU stream at a fixed pose (outer axis spinning at a constant rate,
//! β and γ set, tilted base) equals the closed form of `calibration-method.md`,
//! computed here independently, to the precision of the wire format (float32).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use table_driver::imu::reader::spawn_reader;
use table_driver::imu::{GyroWords, Sample};
use table_driver::sim::kinematics::platter_motion;
use table_driver::sim::{SimConfig, spawn_in_process};
use table_driver::table::{self, Axis, Mode};

type V = [f64; 3];

fn mat_vec(m: &[[f64; 3]; 3], v: V) -> V {
    [0, 1, 2].map(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}
fn mat_t(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| m[j][i]))
}
fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}
fn dot(a: V, b: V) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn ry(a: f64) -> [[f64; 3]; 3] {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}
fn rz(a: f64) -> [[f64; 3]; 3] {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

#[tokio::test]
async fn imu_output_at_a_fixed_pose_matches_the_closed_form() {
    let mut cfg = SimConfig::default();
    cfg.imu = cfg.imu.ideal();
    cfg.gyro = GyroWords::Rate;
    cfg.rate_hz = 1000.0;
    cfg.imu.accelerometers[0].rho0_mm = [28.0, -4.0, 6.0];
    cfg.imu.accelerometers[1].rho0_mm = [-5.0, 35.0, 3.0];
    cfg.imu.accelerometers[2].rho0_mm = [7.0, -6.0, 42.0];
    let sim = spawn_in_process(cfg.clone()).unwrap();
    let truth = sim.truth.clone();
    let monitor = sim.monitor.clone();
    let mut reader = spawn_reader(sim.imu_io, sim.imu_config, 1024);

    // Keep the clock running; keep 3000 samples from `from` on.
    let from = Arc::new(AtomicU64::new(u64::MAX));
    let keep = {
        let from = from.clone();
        tokio::spawn(async move {
            let mut kept: Vec<Sample> = Vec::new();
            while let Some(s) = reader.samples.recv().await {
                if s.index >= from.load(Ordering::SeqCst) {
                    kept.push(s);
                    if kept.len() == 3000 {
                        break;
                    }
                }
            }
            (kept, reader.counters.snapshot())
        })
    };

    let (t, _) = table::spawn(sim.table_io);
    let long = Duration::from_secs(30);
    t.move_to(Axis::Middle, 30.0, None, long).await.unwrap();
    t.move_to(Axis::Inner, -60.0, None, long).await.unwrap();
    t.set_mode(Axis::Outer, Mode::Rate).await.unwrap();
    t.spin(Axis::Outer, 90.0, None, long).await.unwrap();
    // Reference: the true state at one sample index, while the rate is constant.
    let (t_ref, s_ref, base) =
        monitor.with_table(|m| (m.time_s(), m.gimbal_state(), m.base_attitude()));
    let n_ref = (t_ref * cfg.rate_hz).round() as u64;
    from.store(n_ref + 1, Ordering::SeqCst);
    let (kept, counters) = tokio::time::timeout(long, keep).await.unwrap().unwrap();
    assert_eq!(kept.len(), 3000);
    assert_eq!(counters.lost, 0);
    assert_eq!(counters.rejected, 0);

    let tb = &truth.table;
    let beta = (30.0 + tb.middle_offset_deg).to_radians();
    let gamma = (-60.0 + tb.inner_offset_deg).to_radians();
    let w = 90f64.to_radians() * (1.0 + tb.rate_scale_error);
    assert!((s_ref.angle_rad[1] - beta).abs() < 1e-12);
    assert!((s_ref.angle_rad[2] - gamma).abs() < 1e-12);
    assert!((s_ref.rate_rads[0] - w).abs() < 1e-12);
    let tilt = (tb.tilt_arcsec / 3600.0).to_radians();
    let phi = tb.tilt_azimuth_deg.to_radians();
    let g = tb.gravity_mps2;
    let g_b = [
        -g * tilt.sin() * phi.cos(),
        -g * tilt.cos(),
        -g * tilt.sin() * phi.sin(),
    ];
    // ω_P = ω·(cos γ·sin β, cos β, sin γ·sin β).
    let omega = [
        gamma.cos() * beta.sin(),
        beta.cos(),
        gamma.sin() * beta.sin(),
    ]
    .map(|c| w * c);

    // In double precision, the simulator's own platter motion at the reference state.
    let m = platter_motion(&s_ref, &base);
    for k in 0..3 {
        assert!(
            (m.omega[k] - omega[k]).abs() < 1e-13,
            "{:?} vs {omega:?}",
            m.omega
        );
        assert!(m.omega_dot[k].abs() < 1e-13);
    }
    let r_bp = mat_mul(&mat_mul(&ry(s_ref.angle_rad[0]), &rz(beta)), &ry(gamma));
    let g_p = mat_vec(&mat_t(&r_bp), g_b);
    for k in 0..3 {
        assert!(
            (m.gravity[k] - g_p[k]).abs() < 1e-12,
            "{:?} vs {g_p:?}",
            m.gravity
        );
    }

    let mut worst_a: f64 = 0.0;
    let mut worst_g: f64 = 0.0;
    for s in &kept {
        let alpha = s_ref.angle_rad[0] + w * ((s.index - n_ref) as f64 / cfg.rate_hz);
        let r_bp = mat_mul(&mat_mul(&ry(alpha), &rz(beta)), &ry(gamma));
        let g_p = mat_vec(&mat_t(&r_bp), g_b);
        for k in 0..3 {
            let a = &truth.imu.accelerometers[k];
            let rho = a.rho0_mm.map(|x| x * 1e-3);
            // A = (ω,e)(ω,ρ) − (ρ,e)|ω|² − (g_P, e)   (ω̇ = 0)
            let e = a.axis;
            let expect =
                dot(omega, e) * dot(omega, rho) - dot(rho, e) * dot(omega, omega) - dot(g_p, e);
            worst_a = worst_a.max((s.accel_mps2[k] - expect).abs());
            worst_g = worst_g.max((s.gyro_radps[k] - omega[k]).abs());
        }
    }
    // float32 words: ~1e-7 relative of ~10 m/s² and ~1.6 rad/s.
    assert!(worst_a < 2e-6, "accel deviates by {worst_a} m/s²");
    assert!(worst_g < 5e-7, "gyro deviates by {worst_g} rad/s");
    // The lever-arm term is far above that precision: the comparison is not vacuous.
    let centripetal = dot(omega, omega) * 0.028;
    assert!(centripetal > 1e-2);
}
