//! A station on the built-in simulator without a socket: requests go through the
//! station's `Router` with `tower::ServiceExt::oneshot` (the HTTP guard, body limits,
//! token check and handlers all run; only the TCP server is left out).

use std::time::Duration;

use anyhow::{Context, Result, bail};
use axum::Router;
use axum::body::Body;
use axum::http::{HeaderMap, Method, Request, StatusCode};
use serde_json::Value;
use server::{Config, Station};
use table_driver::sim::{FaultHandle, SimConfig, SimMonitor, SimTruth};
use tower::ServiceExt;

/// The `Host` every request carries unless a test sets another (the station listens on
/// loopback, so the guard checks it).
pub const HOST: &str = "localhost";

/// One answer: status, headers, body bytes.
#[derive(Debug)]
pub struct Reply {
    pub status: StatusCode,
    pub headers: HeaderMap,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn status(&self) -> u16 {
        self.status.as_u16()
    }

    /// The body as JSON (a string value if it is not JSON).
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|_| Value::String(String::from_utf8_lossy(&self.body).into_owned()))
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).and_then(|v| v.to_str().ok())
    }
}

/// A started station (no listener) with its simulator's truth and handles; a fresh
/// database in a temporary directory.
pub struct OneShot {
    pub router: Router,
    pub truth: SimTruth,
    pub faults: FaultHandle,
    pub monitor: SimMonitor,
    /// Sent as `Authorization: Bearer …` on mutating requests made by [`OneShot::post`].
    pub token: Option<String>,
    station: Option<Station>,
    _dir: tempfile::TempDir,
}

impl OneShot {
    /// Starts a station on the default simulator; `extra` are more command-line flags.
    pub async fn start(extra: &[&str]) -> Result<OneShot> {
        Self::start_with(extra, SimConfig::default()).await
    }

    pub async fn start_with(extra: &[&str], sim: SimConfig) -> Result<OneShot> {
        let dir = tempfile::tempdir()?;
        let db = format!("sqlite://{}/station.db", dir.path().display());
        let mut args = vec!["server", "--db", &db, "--listen", "127.0.0.1:0"];
        args.extend_from_slice(extra);
        let config = Config::parse_from_env_free(args);
        let token = config.api_token.clone();
        let station = Station::start_with(config, Some(sim)).await?;
        let side = station.sim.as_ref().context("built-in simulator")?;
        Ok(OneShot {
            router: server::app(station.state.clone()),
            truth: side.truth.clone(),
            faults: side.faults.clone(),
            monitor: side.monitor.clone(),
            token,
            station: Some(station),
            _dir: dir,
        })
    }

    /// The station's state (its database pool, devices, runs).
    pub fn state(&self) -> &server::AppState {
        &self.station.as_ref().expect("a started station").state
    }

    /// Sends `req` through the router (a `Host` added when it has none).
    pub async fn send(&self, mut req: Request<Body>) -> Reply {
        if !req.headers().contains_key("host") {
            req.headers_mut()
                .insert("host", HOST.parse().expect("a header value"));
        }
        let resp = self
            .router
            .clone()
            .oneshot(req)
            .await
            .expect("the router is infallible");
        let (parts, body) = resp.into_parts();
        let body = axum::body::to_bytes(body, usize::MAX)
            .await
            .expect("the body is read")
            .to_vec();
        Reply {
            status: parts.status,
            headers: parts.headers,
            body,
        }
    }

    pub async fn get(&self, path: &str) -> Reply {
        let req = Request::get(path).body(Body::empty()).expect("a request");
        self.send(req).await
    }

    /// A `POST` with a JSON body (or none), and the token if one is set.
    pub async fn post(&self, path: &str, body: Option<&Value>) -> Reply {
        let mut b = Request::builder().method(Method::POST).uri(path);
        if let Some(t) = &self.token {
            b = b.header("authorization", format!("Bearer {t}"));
        }
        let req = match body {
            Some(v) => b
                .header("content-type", "application/json")
                .body(Body::from(v.to_string())),
            None => b.body(Body::empty()),
        };
        self.send(req.expect("a request")).await
    }

    /// Starts a run, expecting 201; returns its id.
    pub async fn start_run(&self, body: &Value) -> Result<String> {
        let r = self.post("/api/runs", Some(body)).await;
        if r.status() != 201 {
            bail!("POST /api/runs: {} {}", r.status(), r.text());
        }
        Ok(r.json()["id"].as_str().context("id")?.to_string())
    }

    pub async fn run(&self, id: &str) -> Result<Value> {
        let r = self.get(&format!("/api/runs/{id}")).await;
        if r.status() != 200 {
            bail!("GET /api/runs/{id}: {} {}", r.status(), r.text());
        }
        Ok(r.json())
    }

    /// Polls the run until `pred` holds (or `timeout` passes).
    pub async fn wait_run(
        &self,
        id: &str,
        timeout: Duration,
        pred: impl Fn(&Value) -> bool,
    ) -> Result<Value> {
        crate::poll_run(id, timeout, || self.run(id), pred).await
    }

    /// Waits for a terminal state and returns the run body.
    pub async fn wait_end(&self, id: &str, timeout: Duration) -> Result<Value> {
        self.wait_run(id, timeout, crate::has_ended).await
    }

    /// Ends the run (the table left stopped), the device tasks and the writer.
    pub async fn shutdown(mut self) {
        // The router holds the station's state (the writer's sender): dropped first, so
        // the writer ends as soon as it has flushed.
        self.router = Router::new();
        if let Some(st) = self.station.take() {
            st.stop().await;
        }
    }
}
