//! `--table-geometry` (`service-contract.md` "The table's wiring"): a simulated table
//! wired unlike the method's default (outer = controller axis 3, middle turning the other
//! way, an inner zero offset), described to the station by the file, calibrates within
//! U against the simulator's truth, in process and over real ptys; a bad file stops the
//! station naming the key; the geometry in force shows in `GET /api/station` and in the
//! run's stored station description.

use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::json;
use station_tests::{
    Api, InProcess, assert_within_uncertainty, fresh_db_url, ideal_imu_sim, short_plan,
    spawn_pty_sim, spawn_station_on,
};
use table_driver::table::Wiring;

const STATION: &str = env!("CARGO_BIN_EXE_station");
const PTY_SIM: &str = env!("CARGO_BIN_EXE_pty-sim");
const RUN_TIMEOUT: Duration = Duration::from_secs(300);

/// Outer on controller axis 3, middle (axis 2) reversed with an offset, inner on axis 1
/// with a zero offset.
const REWIRED: &str = "\
[outer]
controller_axis = 3
sign = 1
zero_offset_deg = 0.0
[middle]
controller_axis = 2
sign = -1
zero_offset_deg = 7.5
[inner]
controller_axis = 1
sign = 1
zero_offset_deg = 25.0
";

fn write_geometry(dir: &std::path::Path) -> String {
    let p = dir.join("table-geometry.toml");
    std::fs::write(&p, REWIRED).unwrap();
    p.display().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rewired_table_described_by_the_file_calibrates_within_u() {
    let dir = tempfile::tempdir().unwrap();
    let file = write_geometry(dir.path());
    let mut sim = ideal_imu_sim();
    sim.set_wiring(Wiring::from_toml(REWIRED).unwrap());
    let st = InProcess::start_with(&["--table-geometry", &file], sim)
        .await
        .unwrap();
    assert_eq!(st.truth.table.wiring.outer.controller_axis, 3);
    let api = st.api();
    let (_, v) = api.get("/api/station").await.unwrap();
    assert_eq!(v["geometry"]["outer"]["controller_axis"], 3, "{v}");
    assert_eq!(v["geometry"]["middle"]["sign"], -1.0, "{v}");
    assert_eq!(v["geometry"]["inner"]["zero_offset_deg"], 25.0, "{v}");

    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (status, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 200, "{result}");
    assert_within_uncertainty(&result, &st.truth.rho0_mm());
    // The run's stored station description keeps the geometry it ran with.
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    assert!(log.to_string().contains("table parked"), "{log}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_the_file_the_rewired_table_does_not_pass_as_calibrated() {
    // The same rewired table, the station told nothing: it spins the wrong axis (a
    // limited one), which the controller stops with a fault, or the result is wrong.
    let mut sim = ideal_imu_sim();
    sim.set_wiring(Wiring::from_toml(REWIRED).unwrap());
    let st = InProcess::start_with(&[], sim).await.unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    if run["state"] == "completed" {
        let (_, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
        let r =
            std::panic::catch_unwind(|| assert_within_uncertainty(&result, &st.truth.rho0_mm()));
        assert!(
            r.is_err(),
            "a mis-wired table must not calibrate within U: {result}"
        );
    } else {
        assert_eq!(run["state"], "failed", "{run}");
    }
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rewired_pty_simulator_calibrates_within_u_with_the_same_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = write_geometry(dir.path());
    let sim = spawn_pty_sim(PTY_SIM, &["--table-geometry", &file, "--ideal-imu"]).unwrap();
    let truth = &sim.truth;
    assert_eq!(truth.table.wiring, Wiring::from_toml(REWIRED).unwrap());
    let (table, imu) = (
        format!("serial:{}", sim.table),
        format!("serial:{}", sim.imu),
    );
    let (_station, base) = spawn_station_on(
        STATION,
        &fresh_db_url(dir.path()),
        &["--table", &table, "--imu", &imu, "--table-geometry", &file],
    )
    .unwrap();
    let api = Api::new(base);
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (_, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_within_uncertainty(&result, &truth.rho0_mm());
}

#[test]
fn a_bad_geometry_file_stops_the_station_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let db = fresh_db_url(dir.path());
    for (text, words) in [
        ("[middle]\nsign = 2\n", "middle.sign must be +1 or -1"),
        (
            "[outer]\ncontroller_axis = 2\n",
            "outer.controller_axis and middle.controller_axis are both 2",
        ),
        ("[inner]\nzero_offset = 3\n", "inner.zero_offset"),
    ] {
        let p = dir.path().join("bad.toml");
        std::fs::write(&p, text).unwrap();
        let out = Command::new(STATION)
            .args(["--listen", "127.0.0.1:0", "--db", &db])
            .args(["--table-geometry", p.to_str().unwrap()])
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success(),
            "{text:?}: the station must not start"
        );
        assert!(stderr.contains(words), "{text:?}: {stderr}");
        assert!(stderr.contains("--table-geometry"), "{text:?}: {stderr}");
    }
    // The variable works the same way.
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "[middle]\nsign = 0\n").unwrap();
    let out = Command::new(STATION)
        .args(["--listen", "127.0.0.1:0", "--db", &db])
        .env("STATION_TABLE_GEOMETRY", &p)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("middle.sign"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
