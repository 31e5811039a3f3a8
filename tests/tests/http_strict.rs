//! The guard reads every authority a request names (HTTP/2 `:authority`, absolute-form
//! URIs, `Host`); duplicated security headers are refused; bodies are JSON objects;
//! text fields carry no control characters; storage errors are named (never a bare
//! 500); the SSE `end` event carries the run's `finished_at` (issue 19).

use std::time::{Duration, Instant};

use axum::body::Bytes;
use futures::StreamExt;
use serde_json::{Value, json};
use station_tests::disk::{Mount, fill};
use station_tests::raw_http::raw;
use station_tests::{InProcess, reached_step, short_plan, sqlite_url};
use table_driver::sim::SimConfig;
use tokio::net::TcpStream;

const RUN_TIMEOUT: Duration = Duration::from_secs(240);

/// One HTTP/2 (prior knowledge) request to `addr` whose `:authority` is that of `url`.
async fn h2_request(addr: &str, method: &str, url: &str, body: Option<&str>) -> (u16, String) {
    let tcp = TcpStream::connect(addr).await.unwrap();
    let (client, conn) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(async move {
        let _ = conn.await;
    });
    let mut client = client.ready().await.unwrap();
    let mut req = axum::http::Request::builder().method(method).uri(url);
    if body.is_some() {
        req = req.header("content-type", "application/json");
    }
    let (resp, mut send) = client
        .send_request(req.body(()).unwrap(), body.is_none())
        .unwrap();
    if let Some(b) = body {
        // The station may answer (and close the stream) before the body is sent.
        let _ = send.send_data(Bytes::from(b.to_string()), true);
    }
    let resp = tokio::time::timeout(Duration::from_secs(30), resp)
        .await
        .unwrap()
        .unwrap();
    let status = resp.status().as_u16();
    let mut data = resp.into_body();
    let mut out = Vec::new();
    while let Some(chunk) = data.data().await {
        let chunk = chunk.unwrap();
        let _ = data.flow_control().release_capacity(chunk.len());
        out.extend_from_slice(&chunk);
    }
    (status, String::from_utf8_lossy(&out).to_string())
}

async fn run_count(st: &InProcess) -> usize {
    let (_, list) = st.api().get("/api/runs").await.unwrap();
    list.as_array().unwrap().len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_authority_is_checked_whatever_the_http_version() {
    let st = InProcess::start(&[]).await.unwrap();
    let addr = st.base.trim_start_matches("http://").to_string();
    let port = addr.rsplit_once(':').unwrap().1.to_string();
    // HTTP/2: the rebound name only in `:authority` (no Host header).
    let (status, b) = h2_request(
        &addr,
        "GET",
        &format!("http://evil.example:{port}/api/station"),
        None,
    )
    .await;
    assert_eq!(status, 403, "h2 :authority evil.example: {b}");
    assert!(b.contains("evil.example"), "{b}");
    let body = json!({"plan": short_plan()}).to_string();
    let (status, b) = h2_request(
        &addr,
        "POST",
        &format!("http://evil.example:{port}/api/runs"),
        Some(&body),
    )
    .await;
    assert_eq!(status, 403, "{b}");
    assert_eq!(run_count(&st).await, 0);
    // The station's own name over HTTP/2 is served.
    let (status, b) = h2_request(
        &addr,
        "GET",
        &format!("http://localhost:{port}/api/station"),
        None,
    )
    .await;
    assert_eq!(status, 200, "{b}");
    // HTTP/1 absolute-form: the URI names the rebound host, Host a loopback one.
    let (status, b) = raw(
        &st.base,
        &format!(
            "GET http://evil.example:{port}/api/station HTTP/1.1\r\nHost: localhost:{port}\r\n\
             Connection: close\r\n\r\n"
        ),
    )
    .await;
    assert_eq!(status, 403, "absolute-form: {b}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn duplicated_security_headers_are_refused_naming_them() {
    let st = InProcess::start(&[]).await.unwrap();
    let host = st.base.trim_start_matches("http://").to_string();
    let body = json!({"plan": short_plan()}).to_string();
    let post = |headers: &str| {
        format!(
            "POST /api/runs HTTP/1.1\r\nHost: {host}\r\n{headers}Content-Length: {}\r\n\
             Connection: close\r\n\r\n{body}",
            body.len()
        )
    };
    for (name, headers) in [
        (
            "origin",
            format!("Origin: http://{host}\r\nOrigin: http://evil.example\r\nContent-Type: application/json\r\n"),
        ),
        (
            "content-type",
            "Content-Type: application/json\r\nContent-Type: text/plain\r\n".to_string(),
        ),
        (
            "sec-fetch-site",
            "Sec-Fetch-Site: same-origin\r\nSec-Fetch-Site: cross-site\r\nContent-Type: application/json\r\n"
                .to_string(),
        ),
        (
            "authorization",
            "Authorization: Bearer a\r\nAuthorization: Bearer b\r\nContent-Type: application/json\r\n"
                .to_string(),
        ),
        (
            "host",
            "Host: evil.example\r\nContent-Type: application/json\r\n".to_string(),
        ),
    ] {
        let (status, b) = raw(&st.base, &post(&headers)).await;
        assert_eq!(status, 400, "two {name}: {b}");
        assert!(b.to_ascii_lowercase().contains(name), "two {name}: {b}");
    }
    assert_eq!(run_count(&st).await, 0, "no refused request created a run");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bodies_are_json_objects_and_text_fields_have_no_control_characters() {
    let st = InProcess::start(&[]).await.unwrap();
    let host = st.base.trim_start_matches("http://").to_string();
    let post = |path: &str, body: &str| {
        format!(
            "POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n\
             Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        )
    };
    for (path, body) in [
        ("/api/table/move", "[2, 30]"),
        ("/api/table/home", "[1]"),
        ("/api/table/park", "null"),
        ("/api/runs", "[null, null, null]"),
        ("/api/runs", "null"),
        ("/api/runs", "5"),
        ("/api/plan/predict", "[]"),
        ("/api/plan/design", "\"x\""),
    ] {
        let (status, b) = raw(&st.base, &post(path, body)).await;
        assert_eq!(status, 422, "{path} {body}: {b}");
        let v: Value = serde_json::from_str(&b).unwrap();
        assert!(
            v["error"]
                .as_str()
                .unwrap()
                .contains("body must be a JSON object"),
            "{path} {body}: {v}"
        );
    }
    let rates = st.monitor.gimbal_state().rate_rads;
    assert!(
        rates.iter().all(|r| r.abs() < 1e-9),
        "the table never moved"
    );

    for (field, body) in [
        ("label", json!({"label": "unit\u{0}42"})),
        ("label", json!({"label": "line\r\nForged: yes"})),
        ("operator", json!({"operator": "J.\tDoe"})),
        (
            "unit.serial",
            json!({"unit": {"serial": "SN-\u{1b}[2J0042"}}),
        ),
        ("unit.model", json!({"unit": {"model": "KVH\u{7f}"}})),
        ("operator", json!({"operator": "J.\u{85}Doe"})),
    ] {
        let (status, v) = st.api().post("/api/runs", Some(&body)).await.unwrap();
        assert_eq!(status, 422, "{body}: {v}");
        assert_eq!(v["field"], field, "{body}: {v}");
        assert!(
            v["error"].as_str().unwrap().contains("control character"),
            "{v}"
        );
    }
    assert_eq!(run_count(&st).await, 0, "no refused request created a run");
    // Letters of every script are fine.
    let (status, v) = st
        .api()
        .post(
            "/api/runs",
            Some(&json!({"label": "東京 ไทย 한국 ρ", "plan": short_plan()})),
        )
        .await
        .unwrap();
    assert_eq!(status, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let _ = st.api().post(&format!("/api/runs/{id}/abort"), None).await;
    st.api().wait_end(&id, RUN_TIMEOUT).await.unwrap();
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_sse_end_event_carries_finished_at() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, reached_step(1))
        .await
        .unwrap();
    let sse = st
        .http
        .get(format!("{}/api/runs/{id}/events", st.base))
        .send()
        .await
        .unwrap();
    let mut stream = sse.bytes_stream();
    // Aborted mid-run: the end is published before the table has stopped.
    let (status, _) = api
        .post(&format!("/api/runs/{id}/abort"), None)
        .await
        .unwrap();
    assert_eq!(status, 202);
    let mut text = String::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    let end = loop {
        assert!(Instant::now() < deadline, "no end event: {text}");
        let chunk = tokio::time::timeout(Duration::from_secs(40), stream.next())
            .await
            .expect("events keep coming")
            .expect("the stream ends after its end event")
            .unwrap();
        text.push_str(&String::from_utf8_lossy(&chunk));
        if let Some(i) = text.find("event: end\n") {
            let rest = &text[i..];
            if let Some(data) = rest.lines().find_map(|l| l.strip_prefix("data: "))
                && rest.contains("\n\n")
            {
                break serde_json::from_str::<Value>(data).unwrap();
            }
        }
    };
    assert_eq!(end["state"], "aborted", "{end}");
    assert!(
        end["finished_at"].as_str().is_some_and(|t| !t.is_empty()),
        "the end event's run has no finished_at: {end}"
    );
    assert_eq!(
        end["finished_at"],
        api.run(&id).await.unwrap()["finished_at"]
    );
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_answers_a_named_storage_error_not_a_bare_500() {
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("disk");
    let Some(mount) = Mount::tmpfs(&mnt, "64m") else {
        return;
    };
    let db = sqlite_url(&mnt);
    let st = InProcess::start_on(&db, &[], SimConfig::default(), tempfile::tempdir().unwrap())
        .await
        .unwrap();
    let api = st.api();
    // A run to delete later.
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let _ = api.post(&format!("/api/runs/{id}/abort"), None).await;
    api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    fill(&mnt.join("filler"));
    let (status, v) = api
        .post(
            "/api/runs",
            Some(&json!({"label": "x".repeat(200), "plan": short_plan()})),
        )
        .await
        .unwrap();
    assert_eq!(status, 503, "POST /api/runs on a full disk: {v}");
    let e = v["error"].as_str().unwrap();
    assert!(e.contains("storage") && e.contains("full"), "{v}");
    let r = st
        .http
        .delete(format!("{}/api/runs/{id}", st.base))
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let text = r.text().await.unwrap();
    assert_ne!(status, 500, "DELETE on a full disk: {text}");
    if status != 204 {
        assert_eq!(status, 503, "{text}");
        assert!(text.contains("storage"), "{text}");
    }
    st.shutdown().await;
    drop(mount);
}
