//! Resuming a run that failed part-way through a position (server/src/run.rs `resume`):
//! completed positions are reused untouched, the partly measured one is measured again
//! from its first azimuth, in a second attempt. The fault is made deterministic by the
//! simulator's move trigger (`FaultHandle::latch_fault_on_move`): it fires on the n-th
//! move command of the outer axis, not at a wall-clock moment. Also: a resume refused
//! while the table is disconnected (`drop_table_link_on_move`).

use std::time::Duration;

use serde_json::{Value, json};
use station_tests::no_socket::OneShot;
use station_tests::{assert_within_uncertainty, csv_rows, ideal_imu_sim};
use table_driver::table::Axis;
use table_driver::table::codec::ErrorCode;

const RUN_TIMEOUT: Duration = Duration::from_secs(150);
const AZIMUTHS: u64 = 8;
/// Per position: one step per azimuth, then the rotation.
const STEPS_PER_POSITION: usize = AZIMUTHS as usize + 1;
/// Position 2's azimuths measured before the fault.
const DONE_AT_POSITION_2: usize = 3;

fn plan() -> Value {
    json!({
        "positions": [{"gamma_deg": 45, "beta_deg": 45}, {"gamma_deg": -45, "beta_deg": -45},
                      {"gamma_deg": 45, "beta_deg": -45}],
        "azimuths": AZIMUTHS,
        "static_dwell_s": 1,
        "settle_s": 0.5,
        "rate_dps": 180,
        "revolutions": 4
    })
}

/// (index, stats_json, finished_at) of every step, from the station's database: what a
/// resume must leave alone for the reused steps.
async fn stored_steps(st: &OneShot, id: &str) -> Vec<(i64, Option<String>, Option<String>)> {
    let pool = sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(1)
        .connect(&st.state().config.db)
        .await
        .unwrap();
    let rows = sqlx::query_as(
        "SELECT idx, stats_json, finished_at FROM steps WHERE run_id = ? ORDER BY idx",
    )
    .bind(id.parse::<i64>().unwrap())
    .fetch_all(&pool)
    .await
    .unwrap();
    pool.close().await;
    rows
}

async fn steps(st: &OneShot, id: &str) -> Vec<Value> {
    let r = st.get(&format!("/api/runs/{id}/steps")).await;
    assert_eq!(r.status(), 200, "{}", r.text());
    r.json().as_array().unwrap().clone()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_partly_measured_position_is_measured_again_from_its_first_azimuth() {
    let st = OneShot::start_with(&[], ideal_imu_sim()).await.unwrap();
    // The outer axis gets one MOVEABS per azimuth and one RATE per rotation: position
    // 1's nine moves, then position 2's first three azimuths; its fourth move faults.
    let n = AZIMUTHS + 1 + DONE_AT_POSITION_2 as u64 + 1;
    st.faults
        .latch_fault_on_move(Axis::Outer, n, ErrorCode::FollowingError);
    let id = st.start_run(&json!({"plan": plan()})).await.unwrap();
    let run = st.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    assert!(
        run["error"]
            .as_str()
            .is_some_and(|e| e.contains("FOLLOWING ERROR")),
        "the error names the fault: {run}"
    );
    assert_eq!(st.faults.moves_until_fault(), None, "the trigger fired");

    let before = steps(&st, &id).await;
    let stored_before = stored_steps(&st, &id).await;
    assert_eq!(before.len(), 3 * STEPS_PER_POSITION);
    let p1 = 0..STEPS_PER_POSITION;
    let p2_done = STEPS_PER_POSITION..STEPS_PER_POSITION + DONE_AT_POSITION_2;
    for (i, s) in before.iter().enumerate() {
        let done = p1.contains(&i) || p2_done.contains(&i);
        assert_eq!(
            s["state"],
            if done { "done" } else { "pending" },
            "step {i}: {s}"
        );
    }
    let last_of_attempt_1 = before
        .iter()
        .filter_map(|s| s["last_index"].as_i64())
        .max()
        .unwrap();

    // The operator clears the fault by hand, then resumes.
    let r = st.post("/api/table/clear", Some(&json!({}))).await;
    assert_eq!(r.status(), 202, "{}", r.text());
    assert_eq!(st.monitor.with_table(|t| t.fault()), None, "cleared");
    let r = st.post(&format!("/api/runs/{id}/resume"), None).await;
    assert_eq!(r.status(), 200, "{}", r.text());
    let run = st.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");

    let after = steps(&st, &id).await;
    let stored_after = stored_steps(&st, &id).await;
    assert!(after.iter().all(|s| s["state"] == "done"), "{after:?}");
    // Position 1: reused untouched (window, counts, statistics, finish time).
    for i in p1.clone() {
        assert_eq!(after[i], before[i], "position 1 step {i} is reused");
        assert_eq!(
            stored_after[i], stored_before[i],
            "position 1 step {i} stats"
        );
    }
    // Position 2: every step measured again in the second attempt, from azimuth 1.
    let p2 = STEPS_PER_POSITION..2 * STEPS_PER_POSITION;
    let mut previous = last_of_attempt_1;
    for i in p2 {
        let first = after[i]["first_index"].as_i64().unwrap();
        assert!(
            first > previous,
            "position 2 step {i} measured after the fault, in order: first {first}, \
             previous {previous}: {}",
            after[i]
        );
        previous = after[i]["last_index"].as_i64().unwrap();
        if p2_done.contains(&i) {
            assert_ne!(stored_after[i], stored_before[i], "step {i} measured again");
        }
    }

    let log = st.get(&format!("/api/runs/{id}/log")).await.json();
    let resumes: Vec<&str> = log
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["kind"] == "resume")
        .filter_map(|e| e["message"].as_str())
        .collect();
    assert!(
        resumes.iter().any(|m| m.starts_with(&format!(
            "position 2: {DONE_AT_POSITION_2} completed step(s) measured again"
        ))),
        "the resume names the position measured again: {resumes:?}"
    );
    assert!(
        !resumes
            .iter()
            .any(|m| m.starts_with("position 1:") || m.starts_with("position 3:")),
        "only position 2 was partly measured: {resumes:?}"
    );
    assert!(resumes.contains(&"attempt 2: resumed"), "{resumes:?}");

    // Attempt 2's samples are in the export, after attempt 1's.
    let r = st.get(&format!("/api/runs/{id}/samples.csv")).await;
    let csv = r.text();
    assert_eq!(Some(csv_rows(&csv) as i64), run["samples_logged"].as_i64());
    let attempts: std::collections::BTreeSet<&str> = csv
        .lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .filter_map(|l| l.split(',').nth(10))
        .collect();
    assert_eq!(attempts.into_iter().collect::<Vec<_>>(), ["1", "2"]);

    let r = st.get(&format!("/api/runs/{id}/result")).await;
    assert_eq!(r.status(), 200, "{}", r.text());
    assert_within_uncertainty(&r.json(), &st.truth.rho0_mm());
    st.shutdown().await;
}

/// The table's link drops on a known move (position 1's second azimuth): the run fails
/// naming the table with exactly the first step done, and a resume is refused (503
/// naming the table) while the controller is gone, changing nothing. (The built-in
/// simulator's table link is not reopened once dropped: the refusal is not a race.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_link_dropped_on_a_move_fails_the_run_and_resume_waits_for_the_table() {
    let st = OneShot::start(&[]).await.unwrap();
    st.faults.drop_table_link_on_move(Axis::Outer, 2);
    let id = st.start_run(&json!({"plan": plan()})).await.unwrap();
    let run = st.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    assert!(
        run["error"].as_str().is_some_and(|e| e.contains("table")),
        "the error names the table: {run}"
    );
    let before = steps(&st, &id).await;
    let done: Vec<usize> = (0..before.len())
        .filter(|&i| before[i]["state"] == "done")
        .collect();
    assert_eq!(done, [0], "only the first azimuth was measured: {before:?}");
    assert!(before.iter().all(|s| s["state"] != "running"), "{before:?}");

    let r = st.post(&format!("/api/runs/{id}/resume"), None).await;
    assert_eq!(r.status(), 503, "{}", r.text());
    assert!(r.text().contains("table"), "names the table: {}", r.text());
    assert_eq!(st.run(&id).await.unwrap()["state"], "failed");
    assert_eq!(
        steps(&st, &id).await,
        before,
        "a refused resume changes nothing"
    );
    st.shutdown().await;
}
