//! Simulator speed and the simulator over real ptys. Run with
//! `cargo bench -p table-driver --bench sim`; prints figures.
//!
//! 1. Frame generation alone (table physics + kinematics + IMU model + KVH encoder), at
//!    1000 Hz with the outer axis spinning at 90 °/s and β = 45°: × real time.
//! 2. In-process end to end: `spawn_in_process` at max speed, read by the IMU reader
//!    task (KVH decode) into a consumer: × real time (target ≥ 500×).
//! 3. Over ptys: `spawn_on_ptys` at 5000 Hz in real time, read through `open_serial`
//!    and the reader for 10 s: every sample must arrive in order, none lost or rejected.
//!    Then the same at max speed (sustained pty throughput of the whole simulator).

use std::time::{Duration, Instant};

use bytes::BytesMut;
use table_driver::imu::reader::spawn_reader;
use table_driver::sim::pty::spawn_on_ptys;
use table_driver::sim::table_model::{TableConfig, TableModel};
use table_driver::sim::{SimConfig, Simulator, Speed, spawn_in_process};
use table_driver::table::{self, Axis, Mode};
use table_driver::transport::{IMU_DEFAULT_BAUD, TABLE_DEFAULT_BAUD, open_serial};

fn spinning(mut sim_cmd: impl FnMut(&str)) {
    for line in ["MOVEABS 2 45", "MODE 1 RATE", "RATE 1 90 90"] {
        sim_cmd(line);
    }
}

fn bench_generate() {
    let sim = Simulator::new(SimConfig::default()).unwrap();
    spinning(|l| {
        sim.command(l);
    });
    let (mut imu_loop, _server) = sim.into_parts();
    let mut buf = BytesMut::with_capacity(64 * 36);
    // Warm up through the spin-up.
    for _ in 0..200 {
        buf.clear();
        imu_loop.generate(50, &mut buf);
    }
    let n = 1_000_000usize;
    let t0 = Instant::now();
    let mut done = 0;
    while done < n {
        buf.clear();
        done += imu_loop.generate(64, &mut buf);
    }
    let dt = t0.elapsed().as_secs_f64();
    println!(
        "generate (physics + kinematics + IMU model + KVH encode), 1000 Hz: {:.2} M samples/s = {:.0}x real time",
        done as f64 / dt / 1e6,
        done as f64 / dt / 1000.0
    );

    let mut t = TableModel::new(TableConfig::default());
    spinning(|l| {
        t.handle_text(l);
    });
    let t0 = Instant::now();
    let mut acc = 0.0;
    for i in 1..=n {
        t.advance_to(i as f64 / 1000.0);
        acc += t.gimbal_state().rate_rads[0];
    }
    let dt = t0.elapsed().as_secs_f64();
    std::hint::black_box(acc);
    println!(
        "table physics alone, 1000 Hz: {:.2} M steps/s = {:.0}x real time",
        n as f64 / dt / 1e6,
        n as f64 / dt / 1000.0
    );
}

async fn bench_in_process() {
    let sim = spawn_in_process(SimConfig::default()).unwrap();
    let mut reader = spawn_reader(sim.imu_io, sim.imu_config, 4096);
    let (t, _) = table::spawn(sim.table_io);
    let consumer = tokio::spawn(async move {
        let mut n = 0u64;
        let mut last = None;
        let t0 = Instant::now();
        while let Some(s) = reader.samples.recv().await {
            n += 1;
            last = Some(s.index);
            if n == 300_000 {
                break;
            }
        }
        (n, last, t0.elapsed(), reader.counters.snapshot())
    });
    // Spin while streaming, like a rotation step.
    let long = Duration::from_secs(60);
    t.move_to(Axis::Middle, 45.0, None, long).await.unwrap();
    t.set_mode(Axis::Outer, Mode::Rate).await.unwrap();
    t.spin(Axis::Outer, 90.0, None, long).await.unwrap();
    let (n, last, dt, c) = consumer.await.unwrap();
    let dt = dt.as_secs_f64();
    println!(
        "in-process sim -> KVH reader -> consumer, 1000 Hz: {n} samples (last index {last:?}) in {dt:.2} s = {:.0}x real time; lost {}, rejected {}  (target >= 500x)",
        n as f64 / dt / 1000.0,
        c.lost,
        c.rejected
    );
}

async fn bench_pty(speed: Speed, seconds: f64) {
    let cfg = SimConfig {
        rate_hz: 5000.0,
        speed,
        ..SimConfig::default()
    };
    let sim = spawn_on_ptys(cfg, None, None).unwrap();
    let imu = open_serial(sim.imu_path.to_str().unwrap(), IMU_DEFAULT_BAUD).unwrap();
    let mut reader = spawn_reader(imu, sim.imu_config, 8192);
    let port = open_serial(sim.table_path.to_str().unwrap(), TABLE_DEFAULT_BAUD).unwrap();
    let (t, _) = table::spawn(port);
    let spin = tokio::spawn(async move {
        let long = Duration::from_secs(60);
        t.set_mode(Axis::Outer, Mode::Rate).await?;
        t.spin(Axis::Outer, 90.0, None, long).await
    });
    // Skip whatever the pty buffered before we opened it.
    let first = reader.samples.recv().await.unwrap().index;
    let t0 = Instant::now();
    let mut n = 0u64;
    let mut in_order = true;
    let mut expect = first + 1;
    while t0.elapsed().as_secs_f64() < seconds {
        match tokio::time::timeout(Duration::from_secs(2), reader.samples.recv()).await {
            Ok(Some(s)) => {
                in_order &= s.index == expect;
                expect = s.index + 1;
                n += 1;
            }
            _ => break,
        }
    }
    let dt = t0.elapsed().as_secs_f64();
    let c = reader.counters.snapshot();
    let spun = spin.await.unwrap().is_ok();
    let ok = in_order && c.lost == 0 && c.rejected == 0;
    println!(
        "pty sim KVH 5000 Hz, speed {speed}: {n} frames in {dt:.2} s = {:.0} frames/s ({:.2}x of 5000 Hz), lost {}, rejected {}, in order {in_order}, table spun up {spun}: {}",
        n as f64 / dt,
        n as f64 / dt / 5000.0,
        c.lost,
        c.rejected,
        if ok { "PASS (no loss)" } else { "FAIL" }
    );
}

fn main() {
    bench_generate();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(bench_in_process());
    rt.block_on(bench_pty(Speed::Factor(1.0), 10.0));
    rt.block_on(bench_pty(Speed::Max, 3.0));
}
