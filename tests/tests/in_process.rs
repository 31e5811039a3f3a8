//! End to end in process: the station on its built-in simulator (duplex streams), over
//! real HTTP on loopback.

use std::time::{Duration, Instant};

use eventsource_stream::Eventsource;
use futures::StreamExt;
use serde_json::{Value, json};
use station_tests::{
    InProcess, assert_within_k_uncertainty, assert_within_uncertainty, csv_rows, ideal_imu_sim,
    in_step, reached_step, short_plan,
};

const RUN_TIMEOUT: Duration = Duration::from_secs(150);

/// Reads an SSE stream until its `end` event; returns (progress events, end body). The
/// stream is parsed by an SSE client (`eventsource-stream`): a malformed event, a data
/// field that is not JSON or an event of another name fails the test.
async fn read_sse(resp: reqwest::Response) -> (Vec<Value>, Option<Value>) {
    let mut events = resp.bytes_stream().eventsource();
    let mut progress = Vec::new();
    while let Some(ev) = events.next().await {
        let ev = ev.expect("a well-formed SSE event");
        let v: Value = serde_json::from_str(&ev.data)
            .unwrap_or_else(|e| panic!("SSE `{}` data is not JSON ({e}): {}", ev.event, ev.data));
        match ev.event.as_str() {
            "progress" => progress.push(v),
            "end" => return (progress, Some(v)),
            other => panic!("unexpected SSE event `{other}`: {}", ev.data),
        }
    }
    (progress, None)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn short_plan_completes_within_2u_with_live_events_and_csv() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();
    let id = api
        .start_run(&json!({"label": "unit 0042", "plan": short_plan()}))
        .await
        .unwrap();
    let resp = api
        .http
        .get(format!("{}/api/runs/{id}/events", api.base))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    assert!(
        resp.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/event-stream")
    );
    let (progress, end) = tokio::time::timeout(RUN_TIMEOUT, read_sse(resp))
        .await
        .expect("SSE stream ends with the run");
    let end = end.expect("an `end` event");
    assert_eq!(end["state"], "completed", "{end}");
    assert!(!progress.is_empty(), "progress events");
    let p = &progress[progress.len() / 2];
    assert!(p["progress"]["fraction"].as_f64().is_some(), "{p}");
    assert!(
        p["live"]["accel_mps2"]
            .as_array()
            .is_some_and(|a| a.len() == 3),
        "{p}"
    );
    assert!(p["counters"]["frames"].as_u64().is_some(), "{p}");
    // Progress moves forward through the steps.
    let steps_seen: std::collections::BTreeSet<i64> = progress
        .iter()
        .filter_map(|p| p["progress"]["step_index"].as_i64())
        .collect();
    assert!(
        steps_seen.len() > 5,
        "step changes are published: {steps_seen:?}"
    );

    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    assert_eq!(run["label"], "unit 0042");
    assert_eq!(run["progress"]["fraction"], 1.0);
    assert!(run["finished_at"].is_string());

    let (status, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 200, "{result}");
    assert_within_k_uncertainty(&result, &st.truth.rho0_mm(), 2.0);
    for key in [
        "budget",
        "residuals",
        "chi2",
        "tilt",
        "per_revolution",
        "static_fit",
    ] {
        assert!(!result[key].is_null(), "result has {key}");
    }
    let a1 = &result["accelerometers"][0];
    assert_eq!(a1["coverage_factor"].as_f64().map(|k| k >= 2.0), Some(true));
    assert_eq!(a1["observable"], json!([true, true, true]));

    let (_, steps) = api.get(&format!("/api/runs/{id}/steps")).await.unwrap();
    let steps = steps.as_array().unwrap().clone();
    assert_eq!(steps.len(), 5 * 9);
    assert!(steps.iter().all(|s| s["state"] == "done"), "all steps done");
    assert_eq!(steps[0]["kind"], "static");
    assert_eq!(steps[8]["kind"], "rotation");
    assert_eq!(steps[0]["samples"], 3000, "3 s dwell at 1000 Hz");
    let windowed: i64 = steps.iter().map(|s| s["samples"].as_i64().unwrap()).sum();

    let (status, csv) = api
        .get_text(&format!("/api/runs/{id}/samples.csv"))
        .await
        .unwrap();
    assert_eq!(status, 200);
    let rows = csv_rows(&csv) as i64;
    assert_eq!(
        Some(rows),
        run["samples_logged"].as_i64(),
        "CSV rows = logged samples"
    );
    assert!(rows > windowed, "moves and settling are logged too");
    let first = csv.lines().filter(|l| !l.starts_with('#')).nth(1).unwrap();
    assert!(first.starts_with(&format!("{id},")), "{first}");
    assert_eq!(first.split(',').count(), 15);
    assert_eq!(
        first.split(',').nth(10),
        Some("1"),
        "first attempt: {first}"
    );

    let (_, list) = api.get("/api/runs").await.unwrap();
    assert_eq!(list[0]["id"], id.as_str());
    assert_eq!(list[0]["state"], "completed");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn abort_mid_rotation_stops_the_table_and_keeps_samples() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, in_step("rotation"))
        .await
        .unwrap();
    let (status, body) = api
        .post(&format!("/api/runs/{id}/abort"), None)
        .await
        .unwrap();
    assert_eq!(status, 202, "abort accepted at once: {body}");
    let run = api.wait_end(&id, Duration::from_secs(10)).await.unwrap();
    assert_eq!(run["state"], "aborted");
    let logged = run["samples_logged"].as_i64().unwrap();
    assert!(logged > 10_000, "samples kept: {logged}");
    let (_, csv) = api
        .get_text(&format!("/api/runs/{id}/samples.csv"))
        .await
        .unwrap();
    assert_eq!(csv_rows(&csv) as i64, logged);
    let (_, steps) = api.get(&format!("/api/runs/{id}/steps")).await.unwrap();
    let steps = steps.as_array().unwrap();
    assert!(
        steps.iter().all(|s| s["state"] != "running"),
        "the step cut short is pending again, not left running: {steps:?}"
    );
    assert!(steps.iter().any(|s| s["state"] == "done"));
    let (status, _) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 409, "no result for an aborted run");
    let (status, _) = api
        .post(&format!("/api/runs/{id}/abort"), None)
        .await
        .unwrap();
    assert_eq!(status, 409, "an ended run cannot be aborted again");
    // The outer axis decelerates to rest (the idle station paces the simulator).
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let rates = st.monitor.gimbal_state().rate_rads;
        if rates.iter().all(|r| r.abs() < 1e-6) {
            break;
        }
        assert!(Instant::now() < deadline, "table still turning: {rates:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // The station takes a new run once this one has ended.
    let (status, v) = api
        .post("/api/runs", Some(&json!({"plan": short_plan()})))
        .await
        .unwrap();
    assert_eq!(status, 201, "{v}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn table_link_dropped_mid_run_fails_keeps_samples_and_tries_to_stop() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, reached_step(2))
        .await
        .unwrap();
    st.faults.drop_table_link();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    let err = run["error"].as_str().unwrap_or_default();
    assert!(err.contains("table"), "error names the table: {err}");
    assert!(
        run["samples_logged"].as_i64().unwrap() > 1000,
        "samples kept"
    );
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    let stop_attempt = log
        .as_array()
        .unwrap()
        .iter()
        .any(|e| e["kind"] == "table" && e["message"].as_str().unwrap().contains("STOP ALL"));
    assert!(stop_attempt, "a table stop was attempted: {log}");
    let (_, station) = api.get("/api/station").await.unwrap();
    assert_eq!(station["table"]["connected"], false, "{station}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn imu_crc_garbage_is_counted_and_excluded() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();
    st.faults.corrupt_imu_frames(0.01);
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (_, station) = api.get("/api/station").await.unwrap();
    let crc = station["imu"]["counters"]["rejected_by_reason"]["crc"]
        .as_u64()
        .unwrap();
    assert!(crc > 1000, "CRC failures counted: {station}");
    let (_, steps) = api.get(&format!("/api/runs/{id}/steps")).await.unwrap();
    let lost: i64 = steps
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["lost"].as_i64().unwrap())
        .sum();
    assert!(lost > 0, "rejected frames leave gaps in the windows");
    // Rejected frames are not logged: indices in the CSV never repeat and have gaps.
    let (_, csv) = api
        .get_text(&format!("/api/runs/{id}/samples.csv"))
        .await
        .unwrap();
    let idx: Vec<u64> = csv
        .lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    assert!(
        idx.windows(2).all(|w| w[1] > w[0]),
        "sample indices increase"
    );
    assert!(
        idx.windows(2).any(|w| w[1] > w[0] + 1),
        "gaps where frames were rejected"
    );
    let (_, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_within_k_uncertainty(&result, &st.truth.rho0_mm(), 2.0);
    st.shutdown().await;
}

/// A rank-deficient plan gets 422 from both a run and a prediction, naming what is blind.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn blind_plan_is_refused_naming_the_accelerometer_and_direction() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();

    // The source's printed position table is blind for accelerometers 1 and 2.
    let printed = json!({"plan": {"positions": [
        {"gamma_deg": 0, "beta_deg": 0}, {"gamma_deg": 45, "beta_deg": 0},
        {"gamma_deg": 45, "beta_deg": 45}, {"gamma_deg": -45, "beta_deg": 0},
        {"gamma_deg": -45, "beta_deg": -45}]}});
    let (status, v) = api.post("/api/runs", Some(&printed)).await.unwrap();
    assert_eq!(status, 422, "{v}");
    let msg = v["error"].as_str().unwrap();
    assert!(
        msg.contains("accelerometer 1") || msg.contains("accelerometer 2"),
        "names the accelerometer: {msg}"
    );
    assert!(msg.contains("along ("), "names the direction: {msg}");
    let (status, v) = api.post("/api/plan/predict", Some(&printed)).await.unwrap();
    assert_eq!(status, 422, "{v}");
    st.shutdown().await;
}

/// An empty prediction request predicts the spec's default plan.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn default_plan_is_predicted_for_three_accelerometers() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();

    let (status, v) = api
        .post("/api/plan/predict", Some(&json!({})))
        .await
        .unwrap();
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["observable"], true);
    assert!(
        v["duration_s"].as_f64().unwrap() > 1000.0,
        "default plan takes long: {v}"
    );
    assert_eq!(v["accelerometers"].as_array().unwrap().len(), 3);
    st.shutdown().await;
}

/// Out of range, wrong type, unknown field: 422 naming the field.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_fields_get_422_naming_the_field() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();

    // Out of range, wrong type, unknown field: 422 naming the field.
    for (body, field) in [
        (json!({"plan": {"rate_dps": -5}}), "plan.rate_dps"),
        (json!({"plan": {"azimuths": "eight"}}), "plan.azimuths"),
        (json!({"plan": {"revolutions": 1}}), "plan.revolutions"),
        (
            json!({"imu": {"accelerometers": [{"axis": [2, 0, 0]}]}}),
            "imu.accelerometers[0].axis",
        ),
    ] {
        let (status, v) = api.post("/api/runs", Some(&body)).await.unwrap();
        assert_eq!(status, 422, "{body}: {v}");
        assert_eq!(v["field"], field, "{body}: {v}");
        assert!(v["error"].as_str().unwrap().contains(field), "{v}");
    }
    let (status, v) = api
        .post("/api/runs", Some(&json!({"plan": {"rpm": 3}})))
        .await
        .unwrap();
    assert_eq!(status, 422, "{v}");
    assert!(v["error"].as_str().unwrap().contains("rpm"), "{v}");
    st.shutdown().await;
}

/// A body that is not JSON gets 400 saying so; one too large gets 413.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_and_oversized_bodies_get_400_and_413() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();

    // Malformed JSON: 400 saying so.
    let r = api
        .http
        .post(format!("{}/api/runs", api.base))
        .header("content-type", "application/json")
        .body("{\"plan\": {")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let v: Value = r.json().await.unwrap();
    assert!(
        v["error"].as_str().unwrap().contains("malformed JSON"),
        "{v}"
    );
    // Oversized body.
    let big = format!("{{\"label\": \"{}\"}}", "x".repeat(200_000));
    let r = api
        .http
        .post(format!("{}/api/runs", api.base))
        .header("content-type", "application/json")
        .body(big)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 413);
    st.shutdown().await;
}

/// One active run per station: a second start, its result, a resume all conflict (409).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_run_conflicts_while_one_is_active() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();

    // One active run per station.
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let (status, v) = api
        .post("/api/runs", Some(&json!({"plan": short_plan()})))
        .await
        .unwrap();
    assert_eq!(status, 409, "{v}");
    let (_, station) = api.get("/api/station").await.unwrap();
    assert_eq!(station["active_run"], id.as_str());
    assert_eq!(station["simulated"], true);
    let (status, _) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 409, "no result before completion");
    let (status, _) = api
        .post(&format!("/api/runs/{id}/resume"), None)
        .await
        .unwrap();
    assert_eq!(status, 409, "an active run cannot be resumed");
    let (status, _) = api
        .post(&format!("/api/runs/{id}/abort"), None)
        .await
        .unwrap();
    assert_eq!(status, 202, "abort accepted");
    let (status, _) = api.get("/api/runs/999").await.unwrap();
    assert_eq!(status, 404);
    st.shutdown().await;
}

/// The page, the health check and the OpenAPI document are served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn page_health_and_openapi_are_served() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();

    // Page, health and OpenAPI.
    let r = api.http.get(format!("{}/", api.base)).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        r.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/html")
    );
    let (status, h) = api.get("/healthz").await.unwrap();
    assert_eq!((status, h), (200, json!({"status": "ok"})));
    let (status, doc) = api.get("/api/openapi.json").await.unwrap();
    assert_eq!(status, 200);
    assert!(doc["paths"]["/api/runs/{id}/result"].is_object(), "{doc}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_token_is_required_on_mutating_requests() {
    let mut st = InProcess::start(&["--api-token", "s3cret"]).await.unwrap();
    st.token = None;
    let anon = st.api();
    let (status, v) = anon.post("/api/runs", Some(&json!({}))).await.unwrap();
    assert_eq!(status, 401, "{v}");
    let mut wrong = st.api();
    wrong.token = Some("guess".into());
    let (status, _) = wrong.post("/api/runs", Some(&json!({}))).await.unwrap();
    assert_eq!(status, 401);
    let (status, _) = anon.get("/api/runs").await.unwrap();
    assert_eq!(status, 200, "reads need no token");
    // A prediction changes nothing: the page may show it before the token is given.
    let (status, v) = anon
        .post("/api/plan/predict", Some(&json!({})))
        .await
        .unwrap();
    assert_eq!(status, 200, "{v}");
    let mut ok = st.api();
    ok.token = Some("s3cret".into());
    let id = ok.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let (status, _) = anon
        .post(&format!("/api/runs/{id}/abort"), None)
        .await
        .unwrap();
    assert_eq!(status, 401);
    let (status, v) = ok
        .post(&format!("/api/runs/{id}/abort"), None)
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    assert_eq!(v["state"], "aborted");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn imu_silence_mid_run_fails_the_run() {
    let st = InProcess::start(&["--imu-timeout-s", "1"]).await.unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, reached_step(1))
        .await
        .unwrap();
    st.faults.stop_imu(true);
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    let err = run["error"].as_str().unwrap_or_default();
    assert!(err.contains("IMU"), "error names the IMU: {err}");
    assert!(run["samples_logged"].as_i64().unwrap() > 0, "samples kept");
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    assert!(
        log.as_array().unwrap().iter().any(|e| e["kind"] == "table"),
        "a table stop was made: {log}"
    );
    st.faults.stop_imu(false);
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ideal_imu_short_plan_is_within_its_expanded_uncertainty() {
    let st = InProcess::start_with(&[], ideal_imu_sim()).await.unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (_, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_within_uncertainty(&result, &st.truth.rho0_mm());
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn table_fault_mid_run_fails_the_run_naming_the_fault() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, reached_step(1))
        .await
        .unwrap();
    st.faults
        .latch_fault(table_driver::table::ErrorCode::FollowingError);
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    let err = run["error"].as_str().unwrap_or_default();
    assert!(
        err.contains("FOLLOWING ERROR"),
        "error names the fault: {err}"
    );
    // The next run clears the latched fault (CLR) and completes.
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    let cleared = log
        .as_array()
        .unwrap()
        .iter()
        .any(|e| e["message"].as_str().unwrap().contains("CLR"));
    assert!(cleared, "{log}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vnimu_stream_short_plan_with_warm_up_completes() {
    let st = InProcess::start(&["--imu-format", "vnimu"]).await.unwrap();
    let api = st.api();
    let (_, station) = api.get("/api/station").await.unwrap();
    assert_eq!(station["imu"]["format"], "vnimu");
    let id = api
        .start_run(&json!({"plan": short_plan(), "warmup_s": 2}))
        .await
        .unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    assert_eq!(run["warmup_s"], 2.0);
    let (_, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_within_k_uncertainty(&result, &st.truth.rho0_mm(), 2.0);
    // Warm-up (and table preparation) samples are logged outside any step: an empty
    // step column, at least the 2 s of warm-up.
    let (_, csv) = api
        .get_text(&format!("/api/runs/{id}/samples.csv"))
        .await
        .unwrap();
    let warm = csv
        .lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .filter(|l| l.split(',').nth(1) == Some(""))
        .count();
    assert!(warm >= 2000, "warm-up samples: {warm}");
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    assert!(
        log.as_array()
            .unwrap()
            .iter()
            .any(|e| e["kind"] == "warm-up"),
        "{log}"
    );
    st.shutdown().await;
}

/// The source's single-axis experiment (γ = β = 0) is blind for most of ρ: refused by
/// default, run with the operator's `allow_unobservable` opt-in. Accelerometer 1's x and
/// accelerometer 3's z come out within 2·U; the Y accelerometer sees nothing and says so.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn single_axis_plan_runs_only_with_allow_unobservable() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();
    let plan = json!({
        "positions": [{"gamma_deg": 0, "beta_deg": 0}],
        "rate_dps": 180,
        "revolutions": 4,
        "static_dwell_s": 2,
        "settle_s": 1
    });
    let (status, v) = api
        .post("/api/runs", Some(&json!({"plan": plan})))
        .await
        .unwrap();
    assert_eq!(status, 422, "refused without the opt-in: {v}");
    let msg = v["error"].as_str().unwrap();
    assert!(
        msg.contains("accelerometer 2") && msg.contains("along ("),
        "{msg}"
    );
    let (status, v) = api
        .post("/api/plan/predict", Some(&json!({"plan": plan})))
        .await
        .unwrap();
    assert_eq!(status, 422, "{v}");

    // Predicted with the opt-in: null figures and a blind list.
    let (status, p) = api
        .post(
            "/api/plan/predict",
            Some(&json!({"plan": plan, "allow_unobservable": true})),
        )
        .await
        .unwrap();
    assert_eq!(status, 200, "{p}");
    assert_eq!(p["observable"], false);
    assert!(
        p["accelerometers"][0]["std_mm"][0].as_f64().unwrap() > 0.0,
        "{p}"
    );
    assert!(p["accelerometers"][0]["std_mm"][1].is_null(), "{p}");
    assert_eq!(
        p["accelerometers"][1]["expanded_mm"],
        json!([null, null, null])
    );
    let blind = p["blind"].as_array().unwrap();
    assert!(
        blind.iter().any(|b| b["accelerometer"] == 2),
        "names accelerometer 2: {p}"
    );
    assert!(
        blind
            .iter()
            .all(|b| b["direction"].as_array().unwrap().len() == 3)
    );

    let id = api
        .start_run(&json!({"label": "single axis", "plan": plan, "allow_unobservable": true}))
        .await
        .unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    assert_eq!(run["allow_unobservable"], true);
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    assert!(
        log.as_array()
            .unwrap()
            .iter()
            .any(|e| e["kind"] == "unobservable"
                && e["message"]
                    .as_str()
                    .unwrap()
                    .contains("accelerometer 2 along (")),
        "the opt-in is logged naming the blind directions: {log}"
    );

    let (status, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 200, "{result}");
    let truth = st.truth.rho0_mm();
    let accs = result["accelerometers"].as_array().unwrap();
    assert_eq!(
        accs[0]["observable"],
        json!([true, false, false]),
        "{result}"
    );
    assert_eq!(
        accs[1]["observable"],
        json!([false, false, false]),
        "{result}"
    );
    assert_eq!(
        accs[2]["observable"],
        json!([false, false, true]),
        "{result}"
    );
    assert_eq!(accs[1]["std_mm"], json!([null, null, null]));
    assert_eq!(accs[1]["expanded_mm"], json!([null, null, null]));
    for (i, c) in [(0, 0), (2, 2)] {
        let got = accs[i]["rho0_mm"][c].as_f64().unwrap();
        let u = accs[i]["expanded_mm"][c].as_f64().unwrap();
        assert!(u > 0.0 && u < 2.0, "acc {} comp {c}: U = {u}", i + 1);
        assert!(
            (got - truth[i][c]).abs() <= 2.0 * u,
            "acc {} comp {c}: ρ0 = {got:.4} mm, truth {:.4} mm, U = {u:.4} mm",
            i + 1,
            truth[i][c]
        );
    }
    st.shutdown().await;
}

/// `v` with every leaf replaced by its JSON type: the shape of a body (members, array
/// lengths and which figures are null).
fn shape(v: &Value) -> Value {
    match v {
        Value::Object(m) => Value::Object(m.iter().map(|(k, x)| (k.clone(), shape(x))).collect()),
        Value::Array(a) => Value::Array(a.iter().map(shape).collect()),
        Value::Null => json!("null"),
        Value::Bool(_) => json!("bool"),
        Value::Number(_) => json!("number"),
        Value::String(_) => json!("string"),
    }
}

/// `GET /api/station`, `POST /api/plan/predict` and `POST /api/plan/design` keep the
/// bodies they have always had: the same members at every level, the same figures null
/// (a blind component's, exactly).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn station_predict_and_design_bodies_keep_their_shape() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();

    let (status, text) = api.get_text("/healthz").await.unwrap();
    assert_eq!((status, text.as_str()), (200, r#"{"status":"ok"}"#));

    // The station once the IMU has a live sample and the table has answered every query
    // (`mode` stays null: no command has set one).
    let deadline = Instant::now() + Duration::from_secs(20);
    let station = loop {
        let (status, text) = api.get_text("/api/station").await.unwrap();
        assert_eq!(status, 200, "{text}");
        let v: Value = serde_json::from_str(&text).unwrap();
        let answered = v["table"]["axes"].as_array().is_some_and(|axes| {
            axes.iter()
                .all(|a| !a["angle_deg"].is_null() && !a["status"].is_null())
        });
        if answered && !v["imu"]["live"].is_null() {
            break v;
        }
        assert!(
            Instant::now() < deadline,
            "the station never showed live data: {v}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let n3 = json!(["number", "number", "number"]);
    let wiring =
        json!({"controller_axis": "number", "sign": "number", "zero_offset_deg": "number"});
    let axis = json!({
        "angle_deg": "number", "at_rate": "bool", "axis": "number", "enabled": "bool",
        "fault": "bool", "in_position": "bool", "mode": "null", "moving": "bool",
        "rate_dps": "number", "status": "number"
    });
    let expected = json!({
        "active_run": "null",
        "database": {"engine": "string", "error": "null", "reachable": "bool", "url": "string"},
        "geometry": {"inner": wiring, "middle": wiring, "outer": wiring},
        "imu": {
            "connected": "bool",
            "counters": {
                "consumer_full": "number", "device_errors": "number",
                "discarded_bytes": "number", "disconnected": "bool", "frames": "number",
                "lost": "number", "rejected": "number",
                "rejected_by_reason": {
                    "checksum": "number", "crc": "number", "invalid": "number",
                    "parse": "number"
                },
                "skipped_headers": "number"
            },
            "error": "null",
            "format": "string",
            "gyro": "string",
            "last_index": "number",
            "live": {
                "accel_mps2": n3, "gyro_radps": n3, "index": "number",
                "temperature_c": "number"
            },
            "rate_hz": "number",
            "spec": "string"
        },
        "simulated": "bool",
        "table": {
            "axes": [axis, axis, axis], "connected": "bool", "dialect": "string",
            "error": "null", "found_moving": "null", "identity": "string", "park_deg": n3,
            "spec": "string"
        }
    });
    assert_eq!(shape(&station), expected, "GET /api/station: {station}");

    // Predictions: per accelerometer its figures (number, or null where blind).
    let acc = |figures: [&str; 3], condition: &str| {
        json!({
            "condition": condition, "coverage_factor": "number", "expanded_mm": figures,
            "index": "number", "observable": ["bool", "bool", "bool"],
            "random_std_mm": figures, "std_mm": figures
        })
    };
    let noise = json!({
        "bias_walk_ug_rts": "number", "gyro_arw_deg_rth": "number", "run": "null",
        "source": "string", "white_ug_rthz": "number"
    });
    let prediction = |accelerometers: Vec<Value>, blind: usize| {
        let spot = json!({"accelerometer": "number", "direction": n3, "rank": "number"});
        json!({
            "accelerometers": accelerometers, "blind": vec![spot; blind],
            "duration_s": "number", "noise": noise, "observable": "bool"
        })
    };
    let seen = ["number"; 3];
    let predict = |body: Value| {
        let api = api.clone();
        async move {
            let r = api
                .http
                .post(format!("{}/api/plan/predict", api.base))
                .json(&body)
                .send()
                .await
                .unwrap();
            let status = r.status().as_u16();
            let text = r.text().await.unwrap();
            assert_eq!(status, 200, "{text}");
            serde_json::from_str::<Value>(&text).unwrap()
        }
    };
    let default = predict(json!({})).await;
    assert_eq!(
        shape(&default),
        prediction(vec![acc(seen, "number"); 3], 0),
        "{default}"
    );
    let single = predict(json!({
        "plan": {"positions": [{"gamma_deg": 0, "beta_deg": 0}], "revolutions": 2},
        "allow_unobservable": true
    }))
    .await;
    let blind = [
        acc(["number", "null", "null"], "null"),
        acc(["null"; 3], "null"),
        acc(["null", "null", "number"], "null"),
    ];
    assert_eq!(shape(&single), prediction(blind.to_vec(), 7), "{single}");
    for a in single["accelerometers"].as_array().unwrap() {
        for j in 0..3 {
            let seen = a["observable"][j].as_bool().unwrap();
            for key in ["std_mm", "expanded_mm", "random_std_mm"] {
                assert_eq!(a[key][j].is_null(), !seen, "{key}[{j}] of {a}");
            }
        }
    }

    // The design: its members in the order served so far (the plan's own first), the
    // prediction inside written as predict writes it.
    let r = api
        .http
        .post(format!("{}/api/plan/design", api.base))
        .json(&json!({"time_budget_s": 600}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let text = r.text().await.unwrap();
    let design: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(
        shape(&design["predicted"]),
        prediction(vec![acc(seen, "number"); 3], 0),
        "{design}"
    );
    // The members of the design answer and of its parts (order is not part of JSON).
    let keys = |v: &Value| -> Vec<String> {
        let mut k: Vec<String> = v
            .as_object()
            .map(|m| m.keys().cloned().collect())
            .unwrap_or_default();
        k.sort();
        k
    };
    let sorted = |k: &[&str]| -> Vec<String> {
        let mut k: Vec<String> = k.iter().map(|s| s.to_string()).collect();
        k.sort();
        k
    };
    assert_eq!(
        keys(&design),
        sorted(&[
            "plan",
            "predicted",
            "worst_expanded_mm",
            "limiting",
            "default_plan",
            "noise",
            "max_rate_dps",
            "candidates",
            "design_ms",
            "warnings",
        ]),
        "{text}"
    );
    assert_eq!(
        keys(&design["plan"]),
        sorted(&[
            "positions",
            "azimuths",
            "static_dwell_s",
            "settle_s",
            "rate_dps",
            "revolutions"
        ]),
    );
    assert_eq!(
        keys(&design["limiting"]),
        sorted(&[
            "term",
            "accelerometer",
            "component",
            "shares",
            "explanation"
        ]),
    );
    assert_eq!(
        keys(&design["limiting"]["shares"]),
        sorted(&["white_noise", "bias_drift", "type_b"]),
    );
    assert_eq!(
        keys(&design["default_plan"]),
        sorted(&["worst_expanded_mm", "duration_s", "fits_budget"]),
    );
    assert_eq!(
        keys(&design["noise"]),
        sorted(&[
            "white_ug_rthz",
            "bias_walk_ug_rts",
            "gyro_arw_deg_rth",
            "source",
            "run"
        ]),
    );
    st.shutdown().await;
}
