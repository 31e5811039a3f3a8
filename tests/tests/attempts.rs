//! A resumed run keeps every sample's identity distinct: each attempt's samples carry
//! their attempt number (the sample clock restarts with the station), in storage and
//! in samples.csv, and nothing logged earlier is deleted.

use std::collections::HashSet;
use std::time::Duration;

use serde_json::json;
use station_tests::{InProcess, csv_rows, fresh_db_url, reached_step, short_plan};
use table_driver::sim::SimConfig;

const RUN_TIMEOUT: Duration = Duration::from_secs(150);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resumed_run_exports_no_repeated_sample_identity() {
    let dir = tempfile::tempdir().unwrap();
    let db = fresh_db_url(dir.path());
    let st = InProcess::start_on(&db, &[], SimConfig::default(), tempfile::tempdir().unwrap())
        .await
        .unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, reached_step(11))
        .await
        .unwrap();
    st.shutdown().await;

    // A new station (its simulator's sample clock starts at 0 again) resumes the run.
    let st = InProcess::start_on(&db, &[], SimConfig::default(), tempfile::tempdir().unwrap())
        .await
        .unwrap();
    let api = st.api();
    let before = api.run(&id).await.unwrap();
    assert_eq!(before["state"], "interrupted", "{before}");
    let logged_before = before["samples_logged"].as_i64().unwrap();
    let (status, v) = api
        .post(&format!("/api/runs/{id}/resume"), None)
        .await
        .unwrap();
    assert_eq!(status, 200, "{v}");
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (_, csv) = api
        .get_text(&format!("/api/runs/{id}/samples.csv"))
        .await
        .unwrap();
    let rows = csv_rows(&csv) as i64;
    assert_eq!(
        Some(rows),
        run["samples_logged"].as_i64(),
        "nothing counted twice"
    );
    assert!(rows > logged_before, "the first attempt's samples are kept");
    let mut seen = HashSet::new();
    let mut per_attempt = [0i64; 3];
    let mut clock_restarted = false;
    for line in csv.lines().filter(|l| !l.starts_with('#')).skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let attempt: usize = f[10].parse().unwrap();
        per_attempt[attempt] += 1;
        let key = (
            f[0].to_string(),
            f[1].to_string(),
            f[2].to_string(),
            attempt,
        );
        assert!(seen.insert(key), "a repeated sample identity: {line}");
        if attempt == 2 && seen.contains(&(f[0].into(), f[1].into(), f[2].into(), 1)) {
            clock_restarted = true;
        }
    }
    assert_eq!(
        per_attempt[1], logged_before,
        "attempt 1 = what was logged before"
    );
    assert!(per_attempt[2] > 0, "attempt 2 logged");
    eprintln!(
        "attempt 1: {} rows, attempt 2: {} rows; the clock restarted: {clock_restarted}",
        per_attempt[1], per_attempt[2]
    );
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    assert!(log.to_string().contains("attempt 2"), "{log}");
    st.shutdown().await;
}
