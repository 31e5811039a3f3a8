//! Devices come and go (`service-contract.md`), over real pseudo-terminals reached
//! through symlinks, as a `/dev/serial/by-id/…` link reaches an adapter: the station
//! starts with both devices absent and says why; a run asked then is 503 naming the
//! device; the links appear → connected; the simulator is killed → disconnected with a
//! reason; a new simulator and the links re-pointed → reconnected; a run dropped mid-way
//! ends failed; the run after the replug completes.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use station_tests::{Api, Proc, spawn_station};

const STATION: &str = env!("CARGO_BIN_EXE_station");
const PTY_SIM: &str = env!("CARGO_BIN_EXE_pty-sim");
const WAIT: Duration = Duration::from_secs(60);
const RUN_TIMEOUT: Duration = Duration::from_secs(240);

/// A short plan (the default positions; short windows).
fn quick_plan() -> Value {
    json!({"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 4})
}

/// Starts the pty simulator with its ptys linked at `table` and `imu`; waits until it
/// printed its paths (the links exist then).
fn plug(table: &Path, imu: &Path) -> Proc {
    let mut sim = Command::new(PTY_SIM)
        .args(["--table-link", table.to_str().unwrap()])
        .args(["--imu-link", imu.to_str().unwrap()])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let out = sim.stdout.take().unwrap();
    let proc = Proc(sim);
    let mut lines = BufReader::new(out).lines();
    for key in ["TABLE=", "IMU=", "TRUTH="] {
        let l = lines.next().unwrap().unwrap();
        assert!(l.starts_with(key), "{l}");
    }
    std::thread::spawn(move || for _ in lines {});
    proc
}

async fn wait_station(api: &Api, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + WAIT;
    loop {
        let (_, v) = api.get("/api/station").await.unwrap();
        if pred(&v) {
            return v;
        }
        assert!(Instant::now() < deadline, "{what}: not reached; last {v}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn both(v: &Value, connected: bool) -> bool {
    v["table"]["connected"] == connected && v["imu"]["connected"] == connected
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn absent_plugged_unplugged_and_replugged_devices_reconnect_and_run() {
    let dir = tempfile::tempdir().unwrap();
    let table = dir.path().join("serial-by-id-table");
    let imu = dir.path().join("serial-by-id-imu");
    let db = format!("sqlite://{}/station.db", dir.path().display());
    let table_spec = format!("serial:{}", table.display());
    let imu_spec = format!("serial:{}", imu.display());
    let (_station, base) = spawn_station(
        STATION,
        &[
            "--listen",
            "127.0.0.1:0",
            "--db",
            &db,
            "--table",
            &table_spec,
            "--imu",
            &imu_spec,
        ],
    )
    .expect("the station starts with its devices absent");
    let api = Api::new(base);

    // Absent: shown with the reason.
    let v = wait_station(&api, "absent devices reported", |v| {
        v["table"]["error"].as_str().is_some() && v["imu"]["error"].as_str().is_some()
    })
    .await;
    assert!(both(&v, false), "{v}");
    for dev in ["table", "imu"] {
        let e = v[dev]["error"].as_str().unwrap();
        assert!(
            e.contains("No such file or directory") && e.contains("serial-by-id"),
            "{dev}: {e}"
        );
    }
    let (status, r) = api
        .post("/api/runs", Some(&json!({"plan": quick_plan()})))
        .await
        .unwrap();
    assert_eq!(status, 503, "{r}");
    assert!(r["error"].as_str().unwrap().contains("table"), "{r}");

    // Plugged: the links appear and the station connects on its own.
    let sim = plug(&table, &imu);
    let v = wait_station(&api, "connected", |v| both(v, true)).await;
    assert_eq!(v["table"]["error"], Value::Null, "{v}");
    assert!(
        v["table"]["identity"]
            .as_str()
            .is_some_and(|i| i.contains("SIMTABLE")),
        "{v}"
    );

    // A run in progress when the devices drop ends failed.
    let id = api.start_run(&json!({"plan": quick_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, |v| {
        v["progress"]["step_index"].as_i64().is_some_and(|i| i >= 1)
    })
    .await
    .unwrap();
    drop(sim); // SIGKILL: the ptys close under the station
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    let v = wait_station(&api, "disconnected", |v| both(v, false)).await;
    for dev in ["table", "imu"] {
        assert!(v[dev]["error"].as_str().is_some(), "{dev} says why: {v}");
    }
    let (status, r) = api
        .post("/api/runs", Some(&json!({"plan": quick_plan()})))
        .await
        .unwrap();
    assert_eq!(status, 503, "{r}");

    // Replugged: a new simulator on new ptys, the same links re-pointed.
    let _sim = plug(&table, &imu);
    wait_station(&api, "reconnected", |v| both(v, true)).await;
    let id = api.start_run(&json!({"plan": quick_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
}
