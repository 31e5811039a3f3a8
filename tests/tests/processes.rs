//! End to end with the station as a process: over real pseudo-terminals to a simulator
//! process, and killed (SIGKILL) mid-run then restarted and resumed.

use std::process::Command;
use std::time::Duration;

use serde_json::json;
use station_tests::{
    Api, assert_within_k_uncertainty, csv_rows, fresh_db_url, in_step, reached_step, short_plan,
    spawn_pty_sim, spawn_station_on,
};

const STATION: &str = env!("CARGO_BIN_EXE_station");
const PTY_SIM: &str = env!("CARGO_BIN_EXE_pty-sim");
const RUN_TIMEOUT: Duration = Duration::from_secs(150);
/// How long a table stopped from 180 °/s may take to show at rest (it brakes in well
/// under a second of simulated time; the rest is a loaded machine's slack).
const REST_TIMEOUT: Duration = Duration::from_secs(60);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn short_plan_over_real_ptys_completes_within_2u() {
    let sim = spawn_pty_sim(PTY_SIM, &[]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let table = format!("serial:{}?baud=115200", sim.table);
    let imu = format!("serial:{}", sim.imu);
    let (station, base) = spawn_station_on(
        STATION,
        &fresh_db_url(dir.path()),
        &["--table", &table, "--imu", &imu],
    )
    .unwrap();
    let api = Api::new(base);
    let (_, st) = api.get("/api/station").await.unwrap();
    assert_eq!(st["simulated"], false, "{st}");
    assert_eq!(st["table"]["connected"], true, "{st}");
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (status, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 200);
    assert_within_k_uncertainty(&result, &sim.truth.rho0_mm(), 2.0);
    let (_, csv) = api
        .get_text(&format!("/api/runs/{id}/samples.csv"))
        .await
        .unwrap();
    assert_eq!(Some(csv_rows(&csv) as i64), run["samples_logged"].as_i64());
    drop(station);
    drop(sim);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_mid_run_then_restarted_is_interrupted_and_resumes_to_completion() {
    let dir = tempfile::tempdir().unwrap();
    let db = fresh_db_url(dir.path());
    let (mut station, base) = spawn_station_on(STATION, &db, &[]).unwrap();
    let api = Api::new(base);
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    // Into the second position: the first position's nine steps are done.
    api.wait_run(&id, RUN_TIMEOUT, reached_step(11))
        .await
        .unwrap();
    station.0.kill().unwrap(); // SIGKILL: no chance to clean up
    station.0.wait().unwrap();
    drop(station);

    let (station, base) = spawn_station_on(STATION, &db, &[]).unwrap();
    let api = Api::new(base);
    let run = api.run(&id).await.unwrap();
    assert_eq!(run["state"], "interrupted", "{run}");
    let (_, steps) = api.get(&format!("/api/runs/{id}/steps")).await.unwrap();
    let done_before = steps
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["state"] == "done")
        .count();
    assert!(
        done_before >= 9,
        "completed steps survived the kill: {done_before}"
    );
    let logged_before = run["samples_logged"].as_i64().unwrap();
    assert!(logged_before > 0);

    let (status, v) = api
        .post(&format!("/api/runs/{id}/resume"), None)
        .await
        .unwrap();
    assert_eq!(status, 200, "{v}");
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (_, steps2) = api.get(&format!("/api/runs/{id}/steps")).await.unwrap();
    let steps2 = steps2.as_array().unwrap();
    assert!(steps2.iter().all(|s| s["state"] == "done"));
    // The positions completed before the kill were reused, not measured again; a partly
    // measured position was measured again whole (one bias epoch and sample clock for its
    // static and rotation windows).
    let steps = steps.as_array().unwrap();
    let complete = |p: &serde_json::Value| {
        steps
            .iter()
            .filter(|s| s["position"] == *p)
            .all(|s| s["state"] == "done")
    };
    let mut reused = 0;
    let mut remeasured = 0;
    for (a, b) in steps.iter().zip(steps2) {
        if complete(&a["position"]) {
            assert_eq!(a, b, "step of a completed position reused unchanged");
            reused += 1;
        } else if a["state"] == "done" {
            assert_ne!(
                a["first_index"], b["first_index"],
                "partial position re-measured"
            );
            remeasured += 1;
        }
    }
    assert!(reused >= 9, "a whole position was reused ({reused} steps)");
    // (How far the killed station got into the next position depends on timing.)
    eprintln!("resume: {reused} steps reused, {remeasured} measured again");
    let (_, events) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    assert_eq!(
        events.to_string().contains("measured again"),
        remeasured > 0,
        "a re-measurement is logged exactly when one happened: {events}"
    );
    assert!(run["samples_logged"].as_i64().unwrap() > logged_before);
    let (status, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 200, "{result}");
    let truth = table_driver::sim::Simulator::new(table_driver::sim::SimConfig::default())
        .unwrap()
        .truth()
        .clone();
    assert_within_k_uncertainty(&result, &truth.rho0_mm(), 2.0);
    drop(station);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_mid_run_stops_the_table_and_leaves_the_run_resumable() {
    let dir = tempfile::tempdir().unwrap();
    let db = fresh_db_url(dir.path());
    let (mut station, base) = spawn_station_on(STATION, &db, &[]).unwrap();
    let api = Api::new(base);
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, in_step("rotation"))
        .await
        .unwrap();
    let pid = station.0.id().to_string();
    let term = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    assert!(term.success());
    let status = station.0.wait().unwrap();
    assert!(status.success(), "clean exit on SIGTERM: {status}");
    drop(station);

    let (station, base) = spawn_station_on(STATION, &db, &[]).unwrap();
    let api = Api::new(base);
    let run = api.run(&id).await.unwrap();
    assert_eq!(run["state"], "interrupted", "{run}");
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    let stopped =
        log.as_array().unwrap().iter().any(|e| {
            e["kind"] == "table" && e["message"].as_str().unwrap().contains("table stopped")
        });
    assert!(stopped, "the table was stopped before exit: {log}");
    drop(station);
}

/// Issue 19: a station killed (SIGKILL) while the table spins at 180 °/s leaves the
/// controller spinning (the simulator is its own process, like hardware); the station
/// started again finds it moving with no run of its own, stops it, says so in the
/// interrupted run's log and in `GET /api/station`, and the table comes to rest.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_station_restarted_after_sigkill_mid_spin_brings_the_table_to_rest() {
    let sim = spawn_pty_sim(PTY_SIM, &[]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let db = fresh_db_url(dir.path());
    let table = format!("serial:{}?baud=115200", sim.table);
    let imu = format!("serial:{}", sim.imu);
    let args = ["--table", table.as_str(), "--imu", imu.as_str()];
    let (mut station, base) = spawn_station_on(STATION, &db, &args).unwrap();
    let api = Api::new(base);
    // The simulator runs as fast as the station reads, so the short plan's 24 s spin
    // can end (and the station stop the table itself) between seeing 180 °/s and the
    // kill on a loaded machine. A 1000-revolution spin (2000 s of sample clock) is still
    // turning when the kill lands.
    let mut plan = short_plan();
    plan["revolutions"] = json!(1000);
    let id = api.start_run(&json!({"plan": plan})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, in_step("rotation"))
        .await
        .unwrap();
    // At rate: the controller itself says 180 °/s on axis 1.
    api.wait_station("axis 1 at 180 °/s", RUN_TIMEOUT, |st| {
        let rate = st["table"]["axes"][0]["rate_dps"].as_f64().unwrap_or(0.0);
        (rate - 180.0).abs() < 0.01
    })
    .await;
    station.0.kill().unwrap(); // SIGKILL mid-spin
    station.0.wait().unwrap();
    drop(station);

    let (station, base) = spawn_station_on(STATION, &db, &args).unwrap();
    let api = Api::new(base);
    // The table comes to rest (read from the controller: VEL? and STAT? of every axis).
    let st = api
        .wait_station(
            "the restarted station brings the table to rest",
            REST_TIMEOUT,
            |st| {
                st["table"]["axes"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .all(|a| a["rate_dps"].as_f64() == Some(0.0) && a["moving"] == false)
            },
        )
        .await;
    let found = &st["table"]["found_moving"];
    assert_eq!(found["axes"], json!([1]), "shown in /api/station: {st}");
    assert_eq!(found["stopped"], true, "{st}");
    assert_eq!(found["interrupted_runs"], json!([id]), "{st}");
    let run = api.run(&id).await.unwrap();
    assert_eq!(run["state"], "interrupted", "{run}");
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    let event = log
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["kind"] == "table")
        .filter_map(|e| e["message"].as_str())
        .find(|m| m.contains("found moving"));
    let event = event.unwrap_or_else(|| panic!("the run's log says so: {log}"));
    assert!(
        event.contains("axis 1 at 180.000 °/s") && event.contains("STOP ALL sent"),
        "{event}"
    );
    drop(station);
    drop(sim);
}

/// (A station whose serial devices are absent starts and keeps retrying them, as
/// `service-contract.md` "Devices come and go" says: see `devices_replug.rs`.)
#[test]
fn bad_flags_exit_non_zero_with_a_message() {
    let out = Command::new(STATION)
        .args(["--imu-format", "xyz"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--imu-format"), "{err}");
}
