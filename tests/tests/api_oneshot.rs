//! The REST contract (service-contract.md) without a socket: each request goes through
//! the station's `Router` with `tower::ServiceExt::oneshot`, on the built-in simulator
//! and a fresh database. One behaviour per test; the same routes over real HTTP are in
//! in_process.rs, http_guard.rs and plan_limits.rs.

use std::time::Duration;

use axum::body::Body;
use axum::http::Request;
use serde_json::{Value, json};
use station_tests::no_socket::OneShot;

const RUN_TIMEOUT: Duration = Duration::from_secs(150);

/// Three positions that observe every component, three azimuths, short windows: a run
/// of about 40 s on the sample clock.
fn quick_plan() -> Value {
    json!({
        "positions": [{"gamma_deg": 45, "beta_deg": 45}, {"gamma_deg": -45, "beta_deg": -45},
                      {"gamma_deg": 45, "beta_deg": -45}],
        "azimuths": 3,
        "static_dwell_s": 1,
        "settle_s": 0.5,
        "rate_dps": 180,
        "revolutions": 2
    })
}

/// A plan long enough to still be running while a test acts on it.
fn long_plan() -> Value {
    json!({"static_dwell_s": 30, "settle_s": 1, "rate_dps": 90, "revolutions": 16})
}

/// A `POST` with a raw body and content type.
fn post_raw(path: &str, content_type: &str, body: impl Into<Body>) -> Request<Body> {
    Request::post(path)
        .header("content-type", content_type)
        .body(body.into())
        .unwrap()
}

/// The station's error body: a non-empty `error`, `field` present.
fn error_of(v: &Value) -> &str {
    assert!(v.get("field").is_some(), "error body has `field`: {v}");
    let e = v["error"].as_str().unwrap_or_default();
    assert!(!e.is_empty(), "error body has `error`: {v}");
    e
}

async fn run_count(st: &OneShot) -> usize {
    st.get("/api/runs").await.json().as_array().unwrap().len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_answers_ok() {
    let st = OneShot::start(&[]).await.unwrap();
    let r = st.get("/healthz").await;
    assert_eq!((r.status(), r.json()), (200, json!({"status": "ok"})));
    assert_eq!(r.header("x-content-type-options"), Some("nosniff"));
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn station_body_names_the_devices_and_their_state() {
    let st = OneShot::start(&[]).await.unwrap();
    let r = st.get("/api/station").await;
    assert_eq!(r.status(), 200, "{}", r.text());
    let v = r.json();
    assert_eq!(v["simulated"], true, "{v}");
    assert!(v["active_run"].is_null(), "{v}");
    assert_eq!(v["table"]["connected"], true, "{v}");
    assert!(
        v["table"]["identity"]
            .as_str()
            .is_some_and(|i| i.contains("SIMTABLE")),
        "{v}"
    );
    let axes = v["table"]["axes"].as_array().unwrap();
    assert_eq!(axes.len(), 3, "{v}");
    for (i, a) in axes.iter().enumerate() {
        assert_eq!(a["axis"], i + 1, "{a}");
        for key in ["angle_deg", "rate_dps", "in_position", "at_rate"] {
            assert!(a.get(key).is_some(), "axis {} has {key}: {a}", i + 1);
        }
    }
    assert_eq!(v["table"]["park_deg"], json!([0.0, 0.0, 0.0]), "{v}");
    assert_eq!(v["imu"]["format"], "kvh1750a", "{v}");
    assert_eq!(v["imu"]["rate_hz"], 1000.0, "{v}");
    assert_eq!(v["imu"]["gyro"], "delta", "{v}");
    assert!(v["imu"]["counters"]["frames"].is_u64(), "{v}");
    assert!(v["geometry"].is_object(), "{v}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_run_is_404_naming_it() {
    let st = OneShot::start(&[]).await.unwrap();
    for path in [
        "/api/runs/999",
        "/api/runs/999/steps",
        "/api/runs/999/log",
        "/api/runs/999/result",
        "/api/runs/999/samples.csv",
    ] {
        let r = st.get(path).await;
        assert_eq!(r.status(), 404, "{path}: {}", r.text());
        assert!(error_of(&r.json()).contains("999"), "{path}: {}", r.text());
    }
    let r = st.post("/api/runs/999/abort", None).await;
    assert_eq!(r.status(), 404, "{}", r.text());
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn non_canonical_run_ids_are_404_not_an_alias() {
    let st = OneShot::start(&[]).await.unwrap();
    let id = st.start_run(&json!({"plan": long_plan()})).await.unwrap();
    assert_eq!(id, "1");
    for bad in ["01", "+1", "1.0", "0x1", "%201", "-1"] {
        let r = st.get(&format!("/api/runs/{bad}")).await;
        assert_eq!(r.status(), 404, "{bad}: {}", r.text());
        assert!(
            error_of(&r.json()).contains("decimal"),
            "{bad}: {}",
            r.text()
        );
    }
    assert_eq!(st.get("/api/runs/1").await.status(), 200);
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_json_is_400_saying_so() {
    let st = OneShot::start(&[]).await.unwrap();
    let r = st
        .send(post_raw("/api/runs", "application/json", "{\"plan\": {"))
        .await;
    assert_eq!(r.status(), 400, "{}", r.text());
    assert!(
        error_of(&r.json()).contains("malformed JSON"),
        "{}",
        r.text()
    );
    assert_eq!(run_count(&st).await, 0);
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trailing_data_after_the_json_value_is_400() {
    let st = OneShot::start(&[]).await.unwrap();
    for path in ["/api/runs", "/api/plan/predict"] {
        let r = st
            .send(post_raw(
                path,
                "application/json",
                r#"{"plan": {}} {"x": 1}"#,
            ))
            .await;
        assert_eq!(r.status(), 400, "{path}: {}", r.text());
        assert!(
            error_of(&r.json()).contains("trailing"),
            "{path}: {}",
            r.text()
        );
    }
    assert_eq!(run_count(&st).await, 0);
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_over_the_limit_is_413() {
    let st = OneShot::start(&["--body-limit", "4096"]).await.unwrap();
    let big = format!("{{\"label\": \"{}\"}}", "x".repeat(5000));
    let r = st
        .send(post_raw("/api/runs", "application/json", big))
        .await;
    assert_eq!(r.status(), 413, "{}", r.text());
    assert_eq!(run_count(&st).await, 0);
    // Just under the limit is read (and refused for what it says, not its size).
    let fits = format!(
        "{{\"label\": \"{}\", \"plan\": {{\"rpm\": 1}}}}",
        "x".repeat(3000)
    );
    let r = st
        .send(post_raw("/api/runs", "application/json", fits))
        .await;
    assert_eq!(r.status(), 422, "{}", r.text());
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_non_json_body_is_415() {
    let st = OneShot::start(&[]).await.unwrap();
    let body = json!({"plan": quick_plan()}).to_string();
    for ct in ["text/plain", "application/x-www-form-urlencoded"] {
        let r = st.send(post_raw("/api/runs", ct, body.clone())).await;
        assert_eq!(r.status(), 415, "{ct}: {}", r.text());
        error_of(&r.json());
    }
    // A body without any Content-Type (framed by Content-Length, as every HTTP/1.1
    // client sends it: the guard sees a body by that header).
    let req = Request::post("/api/runs")
        .header("content-length", body.len())
        .body(Body::from(body))
        .unwrap();
    let r = st.send(req).await;
    assert_eq!(r.status(), 415, "{}", r.text());
    assert_eq!(run_count(&st).await, 0, "nothing was started");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invalid_fields_are_422_naming_the_field() {
    let st = OneShot::start(&["--max-rate-dps", "200"]).await.unwrap();
    for (body, field) in [
        (json!({"plan": {"rate_dps": -5}}), "plan.rate_dps"),
        (json!({"plan": {"rate_dps": 250}}), "plan.rate_dps"),
        (json!({"plan": {"azimuths": "eight"}}), "plan.azimuths"),
        (json!({"plan": {"azimuths": 2}}), "plan.azimuths"),
        (json!({"plan": {"revolutions": 1}}), "plan.revolutions"),
        (
            json!({"plan": {"static_dwell_s": 0}}),
            "plan.static_dwell_s",
        ),
        (json!({"plan": {"positions": []}}), "plan.positions"),
        (
            json!({"imu": {"accelerometers": [{"axis": [2, 0, 0]}]}}),
            "imu.accelerometers[0].axis",
        ),
    ] {
        let r = st.post("/api/runs", Some(&body)).await;
        assert_eq!(r.status(), 422, "{body}: {}", r.text());
        let v = r.json();
        assert_eq!(v["field"], field, "{body}: {v}");
        assert!(error_of(&v).contains(field), "{body}: {v}");
    }
    assert_eq!(run_count(&st).await, 0, "nothing was started");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_foreign_origin_cannot_start_a_run() {
    let st = OneShot::start(&[]).await.unwrap();
    let body = json!({"plan": quick_plan()}).to_string();
    for origin in ["http://evil.example", "null", "http://localhost:1"] {
        let req = Request::post("/api/runs")
            .header("host", "localhost:8080")
            .header("origin", origin)
            .header("content-type", "application/json")
            .body(Body::from(body.clone()))
            .unwrap();
        let r = st.send(req).await;
        assert_eq!(r.status(), 403, "{origin}: {}", r.text());
        error_of(&r.json());
    }
    assert_eq!(run_count(&st).await, 0, "nothing was started");
    // The station's own page may.
    let req = Request::post("/api/plan/predict")
        .header("host", "localhost:8080")
        .header("origin", "http://localhost:8080")
        .header("content-type", "application/json")
        .body(Body::from(body))
        .unwrap();
    let r = st.send(req).await;
    assert_eq!(r.status(), 200, "{}", r.text());
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_api_token_is_required_on_mutating_routes_when_set() {
    let mut st = OneShot::start(&["--api-token", "s3cret"]).await.unwrap();
    st.token = None;
    let r = st
        .post("/api/runs", Some(&json!({"plan": long_plan()})))
        .await;
    assert_eq!(r.status(), 401, "{}", r.text());
    error_of(&r.json());
    st.token = Some("guess".into());
    let r = st
        .post("/api/runs", Some(&json!({"plan": long_plan()})))
        .await;
    assert_eq!(r.status(), 401, "a wrong token: {}", r.text());
    assert_eq!(
        run_count(&st).await,
        0,
        "reads need no token; nothing started"
    );

    st.token = Some("s3cret".into());
    let id = st.start_run(&json!({"plan": long_plan()})).await.unwrap();
    let r = st.post(&format!("/api/runs/{id}/abort"), None).await;
    assert_eq!(r.status(), 202, "{}", r.text());
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_run_completes_with_its_steps_log_result_and_samples() {
    let st = OneShot::start(&[]).await.unwrap();
    let r = st
        .post(
            "/api/runs",
            Some(&json!({"label": "unit 0042", "plan": quick_plan()})),
        )
        .await;
    assert_eq!(r.status(), 201, "{}", r.text());
    let created = r.json();
    let id = created["id"].as_str().unwrap().to_string();
    assert!(created["state"].is_string(), "{created}");

    let run = st.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    assert_eq!(run["id"], id.as_str());
    assert_eq!(run["label"], "unit 0042");
    assert_eq!(run["progress"]["fraction"], 1.0, "{run}");
    assert!(run["error"].is_null(), "{run}");

    let steps = st.get(&format!("/api/runs/{id}/steps")).await.json();
    let steps = steps.as_array().unwrap();
    assert_eq!(steps.len(), 3 * (3 + 1), "{steps:?}");
    for (i, s) in steps.iter().enumerate() {
        assert_eq!(s["state"], "done", "{s}");
        assert_eq!(s["position"], i / 4 + 1, "{s}");
        let kind = if i % 4 == 3 { "rotation" } else { "static" };
        assert_eq!(s["kind"], kind, "{s}");
        if kind == "static" {
            assert_eq!(s["samples"], 1000, "1 s dwell at 1000 Hz: {s}");
        }
        let (first, last) = (s["first_index"].as_i64(), s["last_index"].as_i64());
        assert!(first.is_some() && last > first, "{s}");
    }

    let log = st.get(&format!("/api/runs/{id}/log")).await.json();
    let log = log.as_array().unwrap();
    assert!(
        log.iter()
            .all(|e| e["kind"].is_string() && e["message"].is_string()),
        "{log:?}"
    );
    assert!(log.iter().any(|e| e["kind"] == "start"), "{log:?}");
    assert!(log.iter().any(|e| e["kind"] == "position"), "{log:?}");

    let r = st.get(&format!("/api/runs/{id}/result")).await;
    assert_eq!(r.status(), 200, "{}", r.text());
    let result = r.json();
    let accs = result["accelerometers"].as_array().unwrap();
    assert_eq!(accs.len(), 3, "{result}");
    for (i, a) in accs.iter().enumerate() {
        assert_eq!(a["index"], i + 1, "{a}");
        for key in [
            "axis",
            "rho_mm",
            "rho0_mm",
            "std_mm",
            "expanded_mm",
            "observable",
        ] {
            assert_eq!(a[key].as_array().map(Vec::len), Some(3), "{key}: {a}");
        }
        assert!(
            a["coverage_factor"].as_f64().is_some_and(|k| k >= 2.0),
            "{a}"
        );
        let cov = a["covariance_mm2"].as_array().unwrap();
        assert!(
            cov.len() == 3 && cov.iter().all(|r| r.as_array().map(Vec::len) == Some(3)),
            "{a}"
        );
    }

    let r = st.get(&format!("/api/runs/{id}/samples.csv")).await;
    assert_eq!(r.status(), 200);
    assert!(
        r.header("content-type")
            .is_some_and(|c| c.starts_with("text/csv")),
        "{:?}",
        r.headers
    );
    let csv = r.text();
    let rows = station_tests::csv_rows(&csv) as i64;
    assert_eq!(
        Some(rows),
        run["samples_logged"].as_i64(),
        "CSV rows = logged"
    );
    let windowed: i64 = steps.iter().map(|s| s["samples"].as_i64().unwrap()).sum();
    assert!(rows > windowed, "moves and settling are logged too");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_run_while_one_is_active_is_409() {
    let st = OneShot::start(&[]).await.unwrap();
    let id = st.start_run(&json!({"plan": long_plan()})).await.unwrap();
    let r = st
        .post("/api/runs", Some(&json!({"plan": quick_plan()})))
        .await;
    assert_eq!(r.status(), 409, "{}", r.text());
    assert!(
        error_of(&r.json()).contains(&id),
        "names the active run: {}",
        r.text()
    );
    assert_eq!(run_count(&st).await, 1, "no second run was created");
    let station = st.get("/api/station").await.json();
    assert_eq!(station["active_run"], id.as_str(), "{station}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn abort_ends_a_running_run_aborted() {
    let st = OneShot::start(&[]).await.unwrap();
    let id = st.start_run(&json!({"plan": long_plan()})).await.unwrap();
    st.wait_run(&id, RUN_TIMEOUT, |v| v["state"] == "running")
        .await
        .unwrap();
    let r = st.post(&format!("/api/runs/{id}/abort"), None).await;
    assert_eq!(r.status(), 202, "{}", r.text());
    let run = st.wait_end(&id, Duration::from_secs(30)).await.unwrap();
    assert_eq!(run["state"], "aborted", "{run}");
    assert!(run["error"].is_null(), "{run}");
    let r = st.get(&format!("/api/runs/{id}/result")).await;
    assert_eq!(
        r.status(),
        409,
        "no result for an aborted run: {}",
        r.text()
    );
    let r = st.post(&format!("/api/runs/{id}/abort"), None).await;
    assert_eq!(r.status(), 409, "an ended run cannot be aborted again");
    st.shutdown().await;
}
