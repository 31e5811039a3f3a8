//! A run's end is published promptly: a frozen table + IMU fails the run within the IMU
//! timeout + 1 s, an IMU stream of nothing but corrupt frames fails it naming the
//! rejects, and an abort is answered at once (202) with the run `aborted` right after.

use std::time::{Duration, Instant};

use serde_json::json;
use station_tests::{InProcess, in_step, short_plan};

const RUN_TIMEOUT: Duration = Duration::from_secs(150);

async fn started(st: &InProcess) -> String {
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, in_step("azimuth"))
        .await
        .unwrap();
    id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frozen_table_and_imu_fail_the_run_within_the_imu_timeout_plus_1_s() {
    let st = InProcess::start(&["--imu-timeout-s", "3"]).await.unwrap();
    let id = started(&st).await;
    st.faults.stall_replies(true);
    st.faults.stop_imu(true);
    let t0 = Instant::now();
    let run = st
        .api()
        .wait_run(&id, Duration::from_secs(30), |v| v["state"] == "failed")
        .await
        .unwrap();
    let took = t0.elapsed().as_secs_f64();
    eprintln!("failure published {took:.2} s after the freeze");
    assert!(
        run["error"].as_str().unwrap().contains("IMU"),
        "the reason names the IMU: {run}"
    );
    assert!(
        took <= 3.0 + 1.0,
        "failure published {took:.2} s after the freeze (IMU timeout 3 s)"
    );
    let (_, station) = st.api().get("/api/station").await.unwrap();
    // The run task may still be trying to stop the frozen table; it then lets go.
    st.faults.stall_replies(false);
    st.faults.stop_imu(false);
    st.api()
        .wait_station("no phantom active run", Duration::from_secs(20), |v| {
            v["active_run"].is_null()
        })
        .await;
    eprintln!(
        "station right after the failure: active_run {}",
        station["active_run"]
    );
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_imu_stream_of_corrupt_frames_fails_naming_the_rejects() {
    let st = InProcess::start(&["--imu-timeout-s", "2"]).await.unwrap();
    let id = started(&st).await;
    st.faults.corrupt_imu_frames(1.0);
    let run = st
        .api()
        .wait_end(&id, Duration::from_secs(60))
        .await
        .unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    let error = run["error"].as_str().unwrap();
    assert!(
        error.contains("no valid sample") && error.contains("rejected") && error.contains("crc"),
        "{error}"
    );
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn abort_answers_at_once_and_the_run_is_aborted_shortly_after() {
    let st = InProcess::start(&[]).await.unwrap();
    let id = started(&st).await;
    // A table that stops answering: the controlled stop then takes its timeouts, but
    // the abort is answered at once all the same.
    st.faults.stall_replies(true);
    let t0 = Instant::now();
    let (status, body) = st
        .api()
        .post(&format!("/api/runs/{id}/abort"), None)
        .await
        .unwrap();
    let answered = t0.elapsed().as_secs_f64();
    assert_eq!(status, 202, "{body}");
    let run = st
        .api()
        .wait_end(&id, Duration::from_secs(10))
        .await
        .unwrap();
    assert_eq!(run["state"], "aborted", "{run}");
    eprintln!(
        "abort answered in {answered:.3} s, run aborted {:.3} s after the request",
        t0.elapsed().as_secs_f64()
    );
    assert!(answered < 5.0, "abort answered after {answered:.1} s");
    st.faults.stall_replies(false);
    st.shutdown().await;
}

/// Issue 19: a run's end and its steps' final states land in one write. With the table
/// frozen the failed run's controlled stop takes its timeouts (STOP ALL, then ABORT:
/// seconds); from the moment the run shows `failed`, no step of it is `running` (the
/// step in progress is `pending` again) and `samples_logged` is what the export holds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn when_a_failed_run_s_end_is_visible_no_step_is_running() {
    let st = InProcess::start(&["--imu-timeout-s", "2"]).await.unwrap();
    let api = st.api();
    let id = started(&st).await;
    // A step in progress on disk (the writer flushes within 200 ms).
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let (_, steps) = api.get(&format!("/api/runs/{id}/steps")).await.unwrap();
        if steps
            .as_array()
            .unwrap()
            .iter()
            .any(|s| s["state"] == "running")
        {
            break;
        }
        assert!(Instant::now() < deadline, "no step in progress: {steps}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    st.faults.stall_replies(true);
    st.faults.stop_imu(true);
    let deadline = Instant::now() + Duration::from_secs(30);
    let run = loop {
        let run = api.run(&id).await.unwrap();
        if run["state"] != "running" {
            break run;
        }
        assert!(Instant::now() < deadline, "never ended: {run}");
        tokio::time::sleep(Duration::from_millis(5)).await;
    };
    // Read at once: the end is visible now.
    let (_, steps) = api.get(&format!("/api/runs/{id}/steps")).await.unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    let running: Vec<_> = steps
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["state"] == "running")
        .collect();
    assert!(
        running.is_empty(),
        "the end is visible but steps are still running: {running:?} ({run})"
    );
    let (_, listed) = api.get("/api/runs").await.unwrap();
    assert_eq!(listed[0]["state"], "failed", "the list agrees: {listed}");
    st.faults.stall_replies(false);
    st.faults.stop_imu(false);
    let (_, csv) = api
        .get_text(&format!("/api/runs/{id}/samples.csv"))
        .await
        .unwrap();
    assert_eq!(
        Some(station_tests::csv_rows(&csv) as i64),
        run["samples_logged"].as_i64(),
        "samples_logged final once the end is visible"
    );
    st.shutdown().await;
}
