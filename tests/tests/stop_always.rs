//! STOP is never refused (service-contract.md "STOP is never refused"): a
//! `POST /api/table/stop` with any `Content-Type` or none, any `Origin`, any body or
//! none stops the table and aborts the active run; only the bearer token still applies.

use std::time::{Duration, Instant};

use serde_json::{Value, json};
use station_tests::raw_http::raw;
use station_tests::{InProcess, in_step, short_plan};

const RUN_TIMEOUT: Duration = Duration::from_secs(240);

/// A STOP request with `headers` (each ending in CRLF) and `body`.
fn stop_request(host: &str, headers: &str, body: &[u8]) -> Vec<u8> {
    let mut r = format!(
        "POST /api/table/stop HTTP/1.1\r\nHost: {host}\r\n{headers}Content-Length: {}\r\n\
         Connection: close\r\n\r\n",
        body.len()
    )
    .into_bytes();
    r.extend_from_slice(body);
    r
}

/// Starts a short run and waits until the table spins in its first rotation.
async fn spinning_run(st: &InProcess) -> String {
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, in_step("rotation, 12 revolutions"))
        .await
        .unwrap();
    let deadline = Instant::now() + RUN_TIMEOUT;
    while st.monitor.gimbal_state().rate_rads[0].abs() < 1.0 {
        assert!(Instant::now() < deadline, "the table never spun up");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    id
}

/// Waits until every simulated axis is at rest.
async fn wait_at_rest(st: &InProcess, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let rates = st.monitor.gimbal_state().rate_rads;
        if rates.iter().all(|r| r.abs() < 1e-9) {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "{what}: the table still moves: {rates:?} rad/s"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stop_with_any_origin_content_type_or_body_stops_the_table_and_aborts_the_run() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();
    let host = st.base.trim_start_matches("http://").to_string();
    let evil = "Origin: http://evil.example\r\nSec-Fetch-Site: cross-site\r\n";
    let cases: Vec<(&str, String, &[u8])> = vec![
        (
            "foreign Origin, text/plain",
            format!("{evil}Content-Type: text/plain\r\n"),
            b"{}",
        ),
        (
            "form-encoded",
            "Content-Type: application/x-www-form-urlencoded\r\n".into(),
            b"axis=1",
        ),
        ("no header, no body", String::new(), b""),
        ("no Content-Type, a body", String::new(), b"{ }"),
        ("null", "Content-Type: application/json\r\n".into(), b"null"),
        ("[]", "Content-Type: application/json\r\n".into(), b"[]"),
        (
            "[1], foreign Origin",
            format!("{evil}Content-Type: application/json\r\n"),
            b"[1]",
        ),
        (
            "garbage",
            "Content-Type: application/octet-stream\r\n".into(),
            b"\x00\xffnot json",
        ),
        (
            "an unknown axis",
            "Content-Type: application/json\r\n".into(),
            br#"{"axis": 9}"#,
        ),
        // The Host of a rebinding attack: a foreign page can at most stop the table.
        ("foreign Host", evil.to_string(), b""),
    ];
    for (what, headers, body) in cases {
        let id = spinning_run(&st).await;
        let to = if what == "foreign Host" {
            "evil.example:8080"
        } else {
            &host
        };
        let req = stop_request(to, &headers, body);
        let (status, b) = raw(&st.base, &req).await;
        assert_eq!(status, 202, "{what}: {b}");
        let v: Value = serde_json::from_str(&b).unwrap();
        assert_eq!(v["aborted_run"], json!(id), "{what}: {v}");
        // Anything but one valid axis stops every axis.
        assert_eq!(v["commands"], json!(["STOP ALL"]), "{what}: {v}");
        let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
        assert_eq!(run["state"], "aborted", "{what}: {run}");
        wait_at_rest(&st, what).await;
    }
    // A body naming one valid axis stops that axis (and still aborts the run).
    let id = spinning_run(&st).await;
    let (status, b) = raw(
        &st.base,
        &stop_request(&host, "Content-Type: text/plain\r\n", br#"{"axis": 1}"#),
    )
    .await;
    assert_eq!(status, 202, "{b}");
    let v: Value = serde_json::from_str(&b).unwrap();
    assert_eq!(v["commands"], json!(["STOP 1"]), "{v}");
    assert_eq!(v["aborted_run"], json!(id), "{v}");
    assert_eq!(
        api.wait_end(&id, RUN_TIMEOUT).await.unwrap()["state"],
        "aborted"
    );
    wait_at_rest(&st, "STOP 1").await;
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stop_still_needs_the_token_when_one_is_set() {
    let st = InProcess::start(&["--api-token", "s3cret"]).await.unwrap();
    let host = st.base.trim_start_matches("http://").to_string();
    let api = st.api();
    let (status, v) = api
        .post("/api/table/rate", Some(&json!({"axis": 1, "dps": 60.0})))
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    let deadline = Instant::now() + Duration::from_secs(60);
    while st.monitor.gimbal_state().rate_rads[0].abs() < 0.5 {
        assert!(Instant::now() < deadline, "the table never spun up");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let foreign = "Origin: http://evil.example\r\nContent-Type: text/plain\r\n";
    let (status, b) = raw(&st.base, &stop_request(&host, foreign, b"stop")).await;
    assert_eq!(status, 401, "{b}");
    assert!(st.monitor.gimbal_state().rate_rads[0].abs() > 0.5);
    let (status, b) = raw(
        &st.base,
        &stop_request(
            &host,
            &format!("{foreign}Authorization: Bearer s3cret\r\n"),
            b"stop",
        ),
    )
    .await;
    assert_eq!(status, 202, "{b}");
    wait_at_rest(&st, "STOP with the token").await;
    // The run-less answer.
    let v: Value = serde_json::from_str(&b).unwrap();
    assert_eq!(v["aborted_run"], Value::Null, "{v}");
    st.shutdown().await;
}
