//! The driver over real pseudo-terminals: the simulator serving the masters
//! (`sim::pty`), the station opening the slave paths with `transport::open_serial`, and
//! the `table-sim` binary.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use table_driver::imu::reader::spawn_reader;
use table_driver::sim::pty::spawn_on_ptys;
use table_driver::sim::{SimConfig, Speed};
use table_driver::table::{self, Axis, ClientConfig, Mode, TableError};
use table_driver::transport::{IMU_DEFAULT_BAUD, TABLE_DEFAULT_BAUD, open_serial};

const LONG: Duration = Duration::from_secs(20);

fn client() -> ClientConfig {
    ClientConfig {
        reply_timeout: Duration::from_millis(500),
        ..ClientConfig::default()
    }
}

#[tokio::test]
async fn driver_over_a_pty_pair() {
    let sim = spawn_on_ptys(SimConfig::default(), None, None).unwrap();
    let imu = open_serial(sim.imu_path.to_str().unwrap(), IMU_DEFAULT_BAUD).unwrap();
    let mut reader = spawn_reader(imu, sim.imu_config, 4096);
    let drain = tokio::spawn(async move {
        let mut last = None;
        while let Some(s) = reader.samples.recv().await {
            last = Some(s.index);
        }
        (last, reader.counters.snapshot())
    });
    let port = open_serial(sim.table_path.to_str().unwrap(), TABLE_DEFAULT_BAUD).unwrap();
    let (t, _) = table::spawn_with(port, client());
    assert_eq!(t.identify().await.unwrap().model, "3AX-SIM");
    t.move_to(Axis::Middle, 45.0, Some(30.0), LONG)
        .await
        .unwrap();
    t.set_mode(Axis::Outer, Mode::Rate).await.unwrap();
    t.spin(Axis::Outer, 90.0, None, LONG).await.unwrap();
    assert_eq!(t.rate(Axis::Outer).await.unwrap(), 90.0);
    t.stop_and_wait(Axis::Outer, LONG).await.unwrap();

    // Closing the simulator (the masters) reads as EIO on the slaves: disconnected.
    drop(sim);
    let t0 = std::time::Instant::now();
    let err = t.status(Axis::Outer).await.unwrap_err();
    assert_eq!(err, TableError::Disconnected);
    assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", t0.elapsed());
    let (last, counters) = tokio::time::timeout(LONG, drain).await.unwrap().unwrap();
    assert!(counters.disconnected);
    assert!(last.unwrap() > 1000, "the IMU streamed: {last:?}");
    assert_eq!(counters.rejected, 0);
    assert_eq!(counters.lost, 0);
}

#[tokio::test]
async fn pty_master_closing_mid_wait_is_disconnected_not_a_hang() {
    // Real time: the move takes seconds, so the wait is in progress when the line dies.
    let cfg = SimConfig {
        speed: Speed::Factor(1.0),
        ..SimConfig::default()
    };
    let sim = spawn_on_ptys(cfg, None, None).unwrap();
    let port = open_serial(sim.table_path.to_str().unwrap(), TABLE_DEFAULT_BAUD).unwrap();
    let (t, _) = table::spawn_with(port, client());
    let waiter = {
        let t = t.clone();
        tokio::spawn(async move { t.move_to(Axis::Inner, 120.0, Some(10.0), LONG).await })
    };
    // The line dies once the controller has the move (polled, never a fixed sleep).
    let deadline = std::time::Instant::now() + LONG;
    while sim.monitor.counters().commands == 0 {
        assert!(
            std::time::Instant::now() < deadline,
            "the controller never got the move"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    drop(sim);
    let t0 = std::time::Instant::now();
    let res = tokio::time::timeout(Duration::from_secs(3), waiter).await;
    let err = res
        .expect("wait hung after the pty closed")
        .unwrap()
        .unwrap_err();
    assert_eq!(err, TableError::Disconnected);
    assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", t0.elapsed());
    assert!(!t.is_connected());
}

/// Kills the simulator process even if the test fails.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[tokio::test]
async fn table_sim_binary_serves_both_devices() {
    let dir = std::env::temp_dir().join(format!("table-sim-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let table_link = dir.join("table");
    let mut child = Child(
        Command::new(env!("CARGO_BIN_EXE_table-sim"))
            .args([
                "--print-truth",
                "--seed",
                "5",
                "--rho0-mm",
                "1=28,-4,6",
                "--format",
                "vnimu",
            ])
            .arg("--table-link")
            .arg(&table_link)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut lines = BufReader::new(child.0.stdout.take().unwrap()).lines();
    let mut next = |key: &str| {
        let l = lines.next().unwrap().unwrap();
        l.strip_prefix(&format!("{key}="))
            .unwrap_or_else(|| panic!("{l}"))
            .to_string()
    };
    let table_path = next("TABLE");
    let imu_path = next("IMU");
    let truth: serde_json::Value = serde_json::from_str(&next("TRUTH")).unwrap();
    assert_eq!(truth["seed"], 5);
    assert_eq!(truth["format"], "vnimu");
    assert_eq!(
        truth["imu"]["accelerometers"][0]["rho0_mm"],
        serde_json::json!([28.0, -4.0, 6.0])
    );
    assert_eq!(
        std::fs::read_link(&table_link).unwrap().to_str().unwrap(),
        table_path
    );

    let imu = open_serial(&imu_path, IMU_DEFAULT_BAUD).unwrap();
    let cfg = table_driver::imu::ImuConfig {
        format: table_driver::imu::ImuFormat::Vnimu,
        ..Default::default()
    };
    let mut reader = spawn_reader(imu, cfg, 1024);
    // Through the symlink, as a station configured with a fixed path would.
    let port = open_serial(table_link.to_str().unwrap(), TABLE_DEFAULT_BAUD).unwrap();
    let (t, _) = table::spawn_with(port, client());
    assert_eq!(t.identify().await.unwrap().maker, "SIMTABLE");
    let mut n = 0;
    while n < 200 {
        tokio::time::timeout(LONG, reader.samples.recv())
            .await
            .unwrap()
            .unwrap();
        n += 1;
    }
    // At rest and level-ish, accelerometer 2 (Y) reads +g on average (noise σ ≈ 4 mg
    // per sample, bias 0.5 mg).
    let mut sum = 0.0;
    for _ in 0..400 {
        sum += reader.samples.recv().await.unwrap().accel_mps2[1];
    }
    let mean = sum / 400.0;
    assert!((mean - 9.80665).abs() < 0.02, "{mean}");

    child.0.kill().unwrap();
    child.0.wait().unwrap();
    let err = tokio::time::timeout(LONG, t.status(Axis::Outer))
        .await
        .unwrap()
        .unwrap_err();
    assert_eq!(err, TableError::Disconnected);
    let _ = std::fs::remove_dir_all(&dir);
}
