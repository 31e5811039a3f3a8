//! The HTTP surface is the lab's, not the web's (service-contract.md): real requests
//! against a served station, as a foreign web page would make the technician's browser
//! send them, and as curl and scripts do.

use std::time::{Duration, Instant};

use serde_json::{Value, json};
use station_tests::InProcess;
use station_tests::raw_http::{RawReply, header, raw_request};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

fn host_of(base: &str) -> String {
    base.trim_start_matches("http://").to_string()
}

/// The body of a refusal is the station's error shape.
fn assert_error_body(body: &str) {
    let v: Value = serde_json::from_str(body.trim()).unwrap_or_else(|e| panic!("{e}: {body}"));
    assert!(v["error"].as_str().is_some_and(|e| !e.is_empty()), "{v}");
    assert!(v.get("field").is_some_and(Value::is_null), "{v}");
}

async fn run_count(st: &InProcess) -> usize {
    let (_, list) = st.api().get("/api/runs").await.unwrap();
    list.as_array().unwrap().len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foreign_pages_cannot_start_a_run_and_scripts_still_can() {
    let st = InProcess::start(&[]).await.unwrap();
    let host = host_of(&st.base);
    let body =
        r#"{"plan": {"static_dwell_s": 3, "settle_s": 1, "rate_dps": 180, "revolutions": 12}}"#;
    let post = |extra: &str, ct: &str, body: &str| {
        format!(
            "POST /api/runs HTTP/1.1\r\nHost: {host}\r\n{extra}{ct}Content-Length: {}\r\n\
             Connection: close\r\n\r\n{body}",
            body.len()
        )
    };
    let json_ct = "Content-Type: application/json\r\n";

    // A foreign Origin, even with a JSON body (a CORS preflight would be skipped by a
    // text/plain one, tried next).
    let RawReply {
        status,
        headers,
        body: b,
    } = raw_request(
        &st.base,
        &post("Origin: http://evil.example\r\n", json_ct, body),
    )
    .await;
    assert_eq!(status, 403, "{b}");
    assert_error_body(&b);
    assert_eq!(header(&headers, "x-content-type-options"), Some("nosniff"));
    // The "simple" request a page can send without preflight: text/plain.
    let RawReply {
        status, body: b, ..
    } = raw_request(
        &st.base,
        &post(
            "Origin: http://evil.example\r\n",
            "Content-Type: text/plain\r\n",
            body,
        ),
    )
    .await;
    assert_eq!(status, 403, "{b}");
    // Same, without Origin (an old browser, a form): not JSON → 415.
    let RawReply {
        status, body: b, ..
    } = raw_request(&st.base, &post("", "Content-Type: text/plain\r\n", body)).await;
    assert_eq!(status, 415, "{b}");
    assert_error_body(&b);
    // An empty <form method=post>.
    let RawReply {
        status, body: b, ..
    } = raw_request(
        &st.base,
        &post(
            "",
            "Content-Type: application/x-www-form-urlencoded\r\n",
            "",
        ),
    )
    .await;
    assert_eq!(status, 415, "{b}");
    // A body without any Content-Type.
    let RawReply { status, .. } = raw_request(&st.base, &post("", "", body)).await;
    assert_eq!(status, 415);
    // Fetch metadata: a cross-site request whatever its Origin says.
    let RawReply { status, .. } = raw_request(
        &st.base,
        &post("Sec-Fetch-Site: cross-site\r\n", json_ct, body),
    )
    .await;
    assert_eq!(status, 403);
    // `null` (a sandboxed frame, a file: page).
    let RawReply { status, .. } =
        raw_request(&st.base, &post("Origin: null\r\n", json_ct, body)).await;
    assert_eq!(status, 403);
    assert_eq!(run_count(&st).await, 0, "no refused request created a run");
    let moved = st.monitor.gimbal_state().rate_rads;
    assert!(
        moved.iter().all(|r| r.abs() < 1e-9),
        "the table never moved"
    );

    // The station's own page (its Origin is the address it was loaded from) and a
    // script (no Origin) do.
    let own = format!("Origin: http://{host}\r\nSec-Fetch-Site: same-origin\r\n");
    let RawReply {
        status, body: b, ..
    } = raw_request(&st.base, &post(&own, json_ct, body)).await;
    assert_eq!(status, 201, "{b}");
    let id = serde_json::from_str::<Value>(&b).unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // `curl -X POST …/abort`: no body, no Content-Type.
    let RawReply {
        status, body: b, ..
    } = raw_request(
        &st.base,
        &format!("POST /api/runs/{id}/abort HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n"),
    )
    .await;
    assert_eq!(status, 202, "{b}");
    let run = st
        .api()
        .wait_end(&id, Duration::from_secs(30))
        .await
        .unwrap();
    assert_eq!(run["state"], "aborted");
    // Through the HTTP client of scripts (JSON body, no Origin).
    let (status, v) = st
        .api()
        .post("/api/plan/predict", Some(&json!({})))
        .await
        .unwrap();
    assert_eq!(status, 200, "{v}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rebound_host_names_are_refused_and_allowed_ones_served() {
    let st = InProcess::start(&[
        "--allow-host",
        "lab-pc.local",
        "--allow-origin",
        "https://lims.lab.example",
    ])
    .await
    .unwrap();
    let port = host_of(&st.base).rsplit_once(':').unwrap().1.to_string();
    let get = |host: &str, path: &str| {
        format!("GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n")
    };
    // DNS rebinding: the attacker's name now resolves to 127.0.0.1.
    for path in ["/api/station", "/", "/api/runs"] {
        let RawReply {
            status,
            headers,
            body: b,
        } = raw_request(&st.base, &get(&format!("evil.example:{port}"), path)).await;
        assert_eq!(status, 403, "{path}: {b}");
        assert_error_body(&b);
        assert_eq!(header(&headers, "x-frame-options"), Some("DENY"));
    }
    for host in [
        format!("localhost:{port}"),
        format!("127.0.0.1:{port}"),
        format!("[::1]:{port}"),
        "localhost".to_string(),
        format!("lab-pc.local:{port}"),
    ] {
        let RawReply {
            status, body: b, ..
        } = raw_request(&st.base, &get(&host, "/api/station")).await;
        assert_eq!(status, 200, "{host}: {b}");
    }
    // An origin named by --allow-origin may post; another page may not.
    let predict = |origin: &str| {
        format!(
            "POST /api/plan/predict HTTP/1.1\r\nHost: localhost:{port}\r\nOrigin: {origin}\r\n\
             Content-Type: application/json\r\nContent-Length: 2\r\nConnection: close\r\n\r\n{{}}"
        )
    };
    let RawReply {
        status, body: b, ..
    } = raw_request(&st.base, &predict("https://lims.lab.example")).await;
    assert_eq!(status, 200, "{b}");
    let RawReply { status, .. } =
        raw_request(&st.base, &predict("https://other.lab.example")).await;
    assert_eq!(status, 403);
    // The station's page under a loopback name other than the one addressed.
    let RawReply {
        status, body: b, ..
    } = raw_request(&st.base, &predict(&format!("http://127.0.0.1:{port}"))).await;
    assert_eq!(status, 200, "{b}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_response_forbids_sniffing_and_framing() {
    let st = InProcess::start(&[]).await.unwrap();
    for path in [
        "/",
        "/app.js",
        "/api/station",
        "/api/runs/999",
        "/healthz",
        "/nope",
    ] {
        let r = st
            .http
            .get(format!("{}{path}", st.base))
            .send()
            .await
            .unwrap();
        let h = r.headers();
        assert_eq!(h["x-content-type-options"], "nosniff", "{path}");
        assert_eq!(h["x-frame-options"], "DENY", "{path}");
        let csp = h["content-security-policy"].to_str().unwrap();
        assert!(csp.contains("frame-ancestors 'none'"), "{path}: {csp}");
        assert!(csp.contains("script-src 'self'"), "{path}: {csp}");
    }
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_ids_bodies_and_tokens_are_refused_clearly() {
    let st = InProcess::start(&["--api-token", "s3cret"]).await.unwrap();
    let url = |p: &str| format!("{}{p}", st.base);
    // Trailing garbage after the JSON value.
    let r = st
        .http
        .post(url("/api/plan/predict"))
        .header("content-type", "application/json")
        .body(r#"{"plan": {}} garbage"#)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let v: Value = r.json().await.unwrap();
    assert!(v["error"].as_str().unwrap().contains("trailing"), "{v}");
    // Non-canonical ids do not alias run 1.
    let id = st
        .api()
        .start_run(&json!({"plan": station_tests::short_plan()}))
        .await
        .unwrap();
    assert_eq!(id, "1");
    for bad in ["01", "+1", "1.0", "%201"] {
        let (status, v) = st.api().get(&format!("/api/runs/{bad}")).await.unwrap();
        assert_eq!(status, 404, "{bad}: {v}");
        assert!(v["error"].as_str().unwrap().contains("decimal"), "{v}");
    }
    // The bearer scheme is case-insensitive (RFC 7235); a wrong token still is not.
    for (auth, accepted) in [
        ("bearer nope", false),
        ("bearer s3cret", true),
        ("BEARER s3cret", true),
    ] {
        let r = st
            .http
            .post(url(&format!("/api/runs/{id}/abort")))
            .header("authorization", auth)
            .send()
            .await
            .unwrap();
        // Accepted: 202 (aborting) or 409 (already ended by the previous one).
        let status = r.status().as_u16();
        if accepted {
            assert!(status == 202 || status == 409, "{auth}: {status}");
        } else {
            assert_eq!(status, 401, "{auth}");
        }
    }
    st.shutdown().await;

    // An empty token would make every mutation 401: refused at start, naming the flag.
    let e = match InProcess::start(&["--api-token", ""]).await {
        Ok(s) => {
            s.shutdown().await;
            panic!("a station started with an empty --api-token");
        }
        Err(e) => e.to_string(),
    };
    assert!(e.contains("--api-token") && e.contains("empty"), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_request_head_loses_its_socket() {
    let st = InProcess::start(&[]).await.unwrap();
    let host = host_of(&st.base);
    let mut s = TcpStream::connect(&host).await.unwrap();
    // Slow-loris: a request line and one header, then nothing.
    s.write_all(format!("GET /api/station HTTP/1.1\r\nHost: {host}\r\n").as_bytes())
        .await
        .unwrap();
    let t0 = Instant::now();
    let mut buf = Vec::new();
    let r = tokio::time::timeout(Duration::from_secs(20), s.read_to_end(&mut buf)).await;
    assert!(
        r.is_ok(),
        "the station still holds the socket of an unfinished request head after 20 s"
    );
    eprintln!(
        "unfinished request head closed after {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    // The station keeps serving.
    let (status, _) = st.api().get("/api/station").await.unwrap();
    assert_eq!(status, 200);
    st.shutdown().await;
}
