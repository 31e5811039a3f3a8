//! Devices come and go (`service-contract.md`), over real pseudo-terminals reached
//! through symlinks, as a `/dev/serial/by-id/…` link reaches an adapter: the station
//! starts with both devices absent and says why; a run asked then is 503 naming the
//! device; the links appear → connected; the simulator is killed → disconnected with a
//! reason; a new simulator and the links re-pointed → reconnected; a run dropped mid-way
//! ends failed; the run after the replug completes.

use std::path::Path;
use std::time::Duration;

use serde_json::{Value, json};
use station_tests::{Api, Proc, fresh_db_url, reached_step, spawn_pty_sim, spawn_station_on};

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
    let (table, imu) = (table.to_str().unwrap(), imu.to_str().unwrap());
    let sim = spawn_pty_sim(PTY_SIM, &["--table-link", table, "--imu-link", imu]).unwrap();
    let lines = sim.lines;
    std::thread::spawn(move || for _ in lines {});
    sim.proc
}

fn both(v: &Value, connected: bool) -> bool {
    v["table"]["connected"] == connected && v["imu"]["connected"] == connected
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn absent_plugged_unplugged_and_replugged_devices_reconnect_and_run() {
    let dir = tempfile::tempdir().unwrap();
    let table = dir.path().join("serial-by-id-table");
    let imu = dir.path().join("serial-by-id-imu");
    let table_spec = format!("serial:{}", table.display());
    let imu_spec = format!("serial:{}", imu.display());
    let (_station, base) = spawn_station_on(
        STATION,
        &fresh_db_url(dir.path()),
        &["--table", &table_spec, "--imu", &imu_spec],
    )
    .expect("the station starts with its devices absent");
    let api = Api::new(base);

    // Absent: shown with the reason.
    let v = api
        .wait_station("absent devices reported", WAIT, |v| {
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
    let v = api.wait_station("connected", WAIT, |v| both(v, true)).await;
    assert_eq!(v["table"]["error"], Value::Null, "{v}");
    assert!(
        v["table"]["identity"]
            .as_str()
            .is_some_and(|i| i.contains("SIMTABLE")),
        "{v}"
    );

    // A run in progress when the devices drop ends failed.
    let id = api.start_run(&json!({"plan": quick_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, reached_step(1))
        .await
        .unwrap();
    drop(sim); // SIGKILL: the ptys close under the station
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    let v = api
        .wait_station("disconnected", WAIT, |v| both(v, false))
        .await;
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
    api.wait_station("reconnected", WAIT, |v| both(v, true))
        .await;
    let id = api.start_run(&json!({"plan": quick_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
}
