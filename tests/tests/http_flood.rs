//! What idle or slow clients can hold (issue 19): a flood of idle HTTP/2 connections
//! under the common 1,024 open-file limit leaves STOP answering within a second; idle
//! HTTP/2 and HTTP/1 connections are closed after a few seconds; a live SSE stream is
//! not.

use std::os::unix::process::CommandExt;
use std::process::Command;
use std::time::{Duration, Instant};

use futures::StreamExt;
use serde_json::{Value, json};
use station_tests::{Api, InProcess, fresh_db_url, spawn_station_cmd};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const STATION: &str = env!("CARGO_BIN_EXE_station");

/// HTTP/2 with prior knowledge: the client preface and an empty SETTINGS frame.
const H2_PREFACE_AND_SETTINGS: &[u8] =
    b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00";

/// Raises this process's open-file soft limit to its hard limit; returns it.
fn raise_own_nofile() -> u64 {
    use nix::sys::resource::{Resource, getrlimit, setrlimit};
    let (soft, hard) = getrlimit(Resource::RLIMIT_NOFILE).unwrap();
    if soft < hard {
        setrlimit(Resource::RLIMIT_NOFILE, hard, hard).unwrap();
    }
    hard
}

/// Reads until the peer closes (true) or `deadline` passes (false).
async fn closed_by(s: &mut TcpStream, deadline: Instant) -> bool {
    let mut buf = [0u8; 512];
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            Ok(Ok(_)) => continue,
            Err(_) => return false,
        }
    }
}

fn rate_of_axis1(v: &Value) -> f64 {
    v["table"]["axes"][0]["rate_dps"]
        .as_f64()
        .unwrap_or(f64::NAN)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_http2_flood_under_1024_open_files_leaves_stop_answering_within_a_second() {
    const FLOOD: usize = 1100;
    let own = raise_own_nofile();
    assert!(
        own >= FLOOD as u64 + 200,
        "this test needs an open-file hard limit of at least {} (have {own})",
        FLOOD + 200
    );
    let dir = tempfile::tempdir().unwrap();
    let db = fresh_db_url(dir.path());
    let mut cmd = Command::new(STATION);
    cmd.args(["--listen", "127.0.0.1:0", "--db", &db]);
    // The common limit, soft and hard: the station cannot raise it.
    unsafe {
        cmd.pre_exec(|| {
            use nix::sys::resource::{Resource, setrlimit};
            setrlimit(Resource::RLIMIT_NOFILE, 1024, 1024).map_err(std::io::Error::from)
        });
    }
    let (_station, base) = spawn_station_cmd(cmd).unwrap();
    let api = Api::new(base.clone());
    let addr = base.trim_start_matches("http://").to_string();

    // The table spins (manual rate).
    let (status, v) = api
        .post("/api/table/rate", Some(&json!({"axis": 1, "dps": 60.0})))
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    api.wait_station("the table spins up", Duration::from_secs(60), |v| {
        rate_of_axis1(v).abs() > 30.0
    })
    .await;

    // The flood: idle HTTP/2 connections, preface + empty SETTINGS, then silence.
    let t0 = Instant::now();
    let mut flood = Vec::with_capacity(FLOOD);
    for _ in 0..FLOOD {
        let mut s = TcpStream::connect(&addr).await.unwrap();
        s.write_all(H2_PREFACE_AND_SETTINGS).await.unwrap();
        flood.push(s);
    }
    eprintln!(
        "{FLOOD} idle HTTP/2 connections opened in {:?}",
        t0.elapsed()
    );

    // STOP, as curl sends it, answers within a second.
    let stop = format!(
        "POST /api/table/stop HTTP/1.1\r\nHost: {addr}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    );
    let t1 = Instant::now();
    let answer = tokio::time::timeout(Duration::from_secs(1), async {
        let mut s = TcpStream::connect(&addr).await?;
        s.write_all(stop.as_bytes()).await?;
        let mut buf = Vec::new();
        s.read_to_end(&mut buf).await?;
        Ok::<_, std::io::Error>(String::from_utf8_lossy(&buf).to_string())
    })
    .await;
    let took = t1.elapsed();
    let answer = answer
        .unwrap_or_else(|_| {
            panic!("STOP got no answer within 1 s under {FLOOD} idle HTTP/2 connections")
        })
        .unwrap();
    assert!(answer.starts_with("HTTP/1.1 202"), "{answer}");
    eprintln!(
        "STOP answered in {took:?}, {:?} after the flood began",
        t0.elapsed()
    );

    // The idle connections are closed within a few seconds (never held for a minute).
    let deadline = Instant::now() + Duration::from_secs(15);
    let mut open = 0;
    for s in &mut flood {
        if !closed_by(s, deadline).await {
            open += 1;
        }
    }
    assert_eq!(open, 0, "idle HTTP/2 connections still open 15 s on");
    drop(flood);

    // The table came to rest.
    api.wait_station("the table comes to rest", Duration::from_secs(60), |v| {
        rate_of_axis1(v) == 0.0
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_connections_close_after_a_few_seconds_and_a_live_sse_stream_does_not() {
    let st = InProcess::start(&["--sim-speed", "1"]).await.unwrap();
    let api = st.api();
    let addr = st.base.trim_start_matches("http://").to_string();
    // A live run (real time) and its event stream.
    let id = api
        .start_run(&json!({"kind": "noise", "duration_s": 60}))
        .await
        .unwrap();
    let sse = st
        .http
        .get(format!("{}/api/runs/{id}/events", st.base))
        .send()
        .await
        .unwrap();
    assert_eq!(sse.status(), 200);
    let mut events = sse.bytes_stream();

    // Idle: HTTP/2 silent, HTTP/1 after one answered request (keep-alive).
    let mut h2 = TcpStream::connect(&addr).await.unwrap();
    h2.write_all(H2_PREFACE_AND_SETTINGS).await.unwrap();
    let mut h1 = TcpStream::connect(&addr).await.unwrap();
    h1.write_all(format!("GET /healthz HTTP/1.1\r\nHost: {addr}\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let t0 = Instant::now();
    let deadline = t0 + Duration::from_secs(15);
    assert!(
        closed_by(&mut h2, deadline).await,
        "an idle HTTP/2 connection held 15 s"
    );
    assert!(
        closed_by(&mut h1, deadline).await,
        "an idle HTTP/1 connection held 15 s"
    );
    eprintln!("idle connections closed within {:?}", t0.elapsed());

    // The SSE stream lives on past the idle timeout, events still arriving.
    let until = Instant::now().max(t0 + server::http::IDLE_TIMEOUT + Duration::from_secs(2));
    let mut got = 0;
    while Instant::now() < until || got == 0 {
        let next = tokio::time::timeout(Duration::from_secs(5), events.next())
            .await
            .expect("the SSE stream stays live");
        let chunk = next.expect("the SSE stream is not closed").unwrap();
        if String::from_utf8_lossy(&chunk).contains("event: progress") {
            got += 1;
        }
    }
    let (status, _) = api
        .post(&format!("/api/runs/{id}/abort"), None)
        .await
        .unwrap();
    assert_eq!(status, 202);
    api.wait_end(&id, Duration::from_secs(60)).await.unwrap();
    st.shutdown().await;
}
