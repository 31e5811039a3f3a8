//! Shared helpers for the station's end-to-end tests: start a station (in process on
//! the built-in simulator, or as a process), start the pty simulator, talk HTTP to it,
//! wait for run and station states, and compare a result with the simulator's truth.
//! [`no_socket`]: the same station without a socket (requests through its `Router`);
//! [`raw_http`]: requests written byte for byte; [`disk`]: tmpfs and read-only mounts;
//! [`browser`]: the headless Chromium of the browser tests; [`pg`]: a throwaway
//! PostgreSQL cluster for the lab tests.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};
use server::{Config, Station};
use table_driver::sim::{FaultHandle, SimConfig, SimMonitor, SimTruth};
use tokio::sync::oneshot;

pub mod browser;
pub mod disk;
pub mod no_socket;
pub mod pg;
pub mod raw_http;

/// Where a test leaves what a person may want to look at afterwards (screenshots,
/// certificates): `tests/artifacts/<name>`.
pub fn artifact(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("artifacts")
        .join(name)
}

/// Polls run `id`'s body (`fetch`) every 50 ms until `pred` holds; fails naming the last
/// body once `timeout` has passed. Shared by [`Api`] and [`no_socket::OneShot`].
pub async fn poll_run<F, Fut>(
    id: &str,
    timeout: Duration,
    mut fetch: F,
    pred: impl Fn(&Value) -> bool,
) -> Result<Value>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<Value>>,
{
    let deadline = Instant::now() + timeout;
    loop {
        let v = fetch().await?;
        if pred(&v) {
            return Ok(v);
        }
        if Instant::now() > deadline {
            bail!("run {id}: condition not reached within {timeout:?}; last {v}");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Whether a run body shows a terminal state.
pub fn has_ended(v: &Value) -> bool {
    matches!(
        v["state"].as_str(),
        Some("completed" | "failed" | "aborted" | "interrupted")
    )
}

/// Whether a run body's progress is at step `index` (0-based) or later.
pub fn reached_step(index: i64) -> impl Fn(&Value) -> bool {
    move |v| {
        v["progress"]["step_index"]
            .as_i64()
            .is_some_and(|i| i >= index)
    }
}

/// Whether a run body's current step is named with `text` (`"rotation"`, `"azimuth"`).
pub fn in_step(text: &str) -> impl Fn(&Value) -> bool + '_ {
    move |v| {
        v["progress"]["step"]
            .as_str()
            .is_some_and(|s| s.contains(text))
    }
}

/// The short plan of the issue: 3 s dwell, 1 s settle, 12 revolutions at 180 °/s,
/// the default five positions and eight azimuths.
pub fn short_plan() -> Value {
    json!({
        "static_dwell_s": 3,
        "settle_s": 1,
        "rate_dps": 180,
        "revolutions": 12
    })
}

/// A station running in this process on the built-in simulator, served on a real
/// loopback socket.
pub struct InProcess {
    pub base: String,
    pub http: reqwest::Client,
    pub truth: SimTruth,
    pub faults: FaultHandle,
    pub monitor: SimMonitor,
    pub token: Option<String>,
    stop: Option<oneshot::Sender<()>>,
    served: Option<tokio::task::JoinHandle<()>>,
    station: Option<Station>,
    _dir: tempfile::TempDir,
}

impl InProcess {
    /// Starts a station with a fresh database; `extra` are more command-line flags.
    pub async fn start(extra: &[&str]) -> Result<InProcess> {
        Self::start_with(extra, SimConfig::default()).await
    }

    pub async fn start_with(extra: &[&str], sim: SimConfig) -> Result<InProcess> {
        let dir = tempfile::tempdir()?;
        Self::start_on(&fresh_db_url(dir.path()), extra, sim, dir).await
    }

    /// Starts a station on the database `db` (a URL); `dir` is kept until shutdown.
    pub async fn start_on(
        db: &str,
        extra: &[&str],
        sim: SimConfig,
        dir: tempfile::TempDir,
    ) -> Result<InProcess> {
        let mut args = vec!["server", "--db", db, "--listen", "127.0.0.1:0"];
        args.extend_from_slice(extra);
        let config = Config::parse_from_env_free(args);
        let token = config.api_token.clone();
        let station = Station::start_with(config, Some(sim)).await?;
        let side = station.sim.as_ref().context("built-in simulator")?;
        let (truth, faults, monitor) = (
            side.truth.clone(),
            side.faults.clone(),
            side.monitor.clone(),
        );
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let base = format!("http://{}", listener.local_addr()?);
        let (tx, rx) = oneshot::channel::<()>();
        let state = station.state.clone();
        let served = tokio::spawn(async move {
            let _ = server::serve(listener, state, async {
                let _ = rx.await;
            })
            .await;
        });
        Ok(InProcess {
            base,
            http: reqwest::Client::new(),
            truth,
            faults,
            monitor,
            token,
            stop: Some(tx),
            served: Some(served),
            station: Some(station),
            _dir: dir,
        })
    }

    /// The station's SQLite file (`None` on the lab engine, [`on_postgres`]).
    pub fn db_path(&self) -> Option<std::path::PathBuf> {
        (!on_postgres()).then(|| self._dir.path().join("station.db"))
    }

    pub fn api(&self) -> Api {
        Api {
            base: self.base.clone(),
            http: self.http.clone(),
            token: self.token.clone(),
        }
    }

    /// Graceful shutdown: the HTTP server, the run (table left stopped), the writer.
    pub async fn shutdown(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(s) = self.served.take() {
            let _ = tokio::time::timeout(Duration::from_secs(20), s).await;
        }
        if let Some(st) = self.station.take() {
            st.stop().await;
        }
    }
}

/// A small HTTP client of the station's API.
#[derive(Clone)]
pub struct Api {
    pub base: String,
    pub http: reqwest::Client,
    pub token: Option<String>,
}

impl Api {
    pub fn new(base: impl Into<String>) -> Api {
        Api {
            base: base.into(),
            http: reqwest::Client::new(),
            token: None,
        }
    }

    pub async fn get(&self, path: &str) -> Result<(u16, Value)> {
        let r = self.http.get(format!("{}{path}", self.base)).send().await?;
        let status = r.status().as_u16();
        let text = r.text().await?;
        let v = serde_json::from_str(&text).unwrap_or(Value::String(text));
        Ok((status, v))
    }

    pub async fn get_text(&self, path: &str) -> Result<(u16, String)> {
        let r = self.http.get(format!("{}{path}", self.base)).send().await?;
        Ok((r.status().as_u16(), r.text().await?))
    }

    pub async fn post(&self, path: &str, body: Option<&Value>) -> Result<(u16, Value)> {
        let mut req = self.http.post(format!("{}{path}", self.base));
        if let Some(t) = &self.token {
            req = req.bearer_auth(t);
        }
        if let Some(b) = body {
            req = req.json(b);
        }
        let r = req.send().await?;
        let status = r.status().as_u16();
        let text = r.text().await?;
        let v = serde_json::from_str(&text).unwrap_or(Value::String(text));
        Ok((status, v))
    }

    /// Starts a run, expecting 201; returns its id.
    pub async fn start_run(&self, body: &Value) -> Result<String> {
        let (status, v) = self.post("/api/runs", Some(body)).await?;
        if status != 201 {
            bail!("POST /api/runs: {status} {v}");
        }
        Ok(v["id"].as_str().context("id")?.to_string())
    }

    pub async fn run(&self, id: &str) -> Result<Value> {
        let (status, v) = self.get(&format!("/api/runs/{id}")).await?;
        if status != 200 {
            bail!("GET /api/runs/{id}: {status} {v}");
        }
        Ok(v)
    }

    /// Polls the run until `pred` holds (or `timeout` passes).
    pub async fn wait_run(
        &self,
        id: &str,
        timeout: Duration,
        pred: impl Fn(&Value) -> bool,
    ) -> Result<Value> {
        poll_run(id, timeout, || self.run(id), pred).await
    }

    /// Waits for a terminal state and returns the run body.
    pub async fn wait_end(&self, id: &str, timeout: Duration) -> Result<Value> {
        self.wait_run(id, timeout, has_ended).await
    }

    /// Polls `GET /api/station` (every 100 ms, each answer a 200) until `pred` holds
    /// for it; panics naming `what` and the last body once `timeout` has passed.
    pub async fn wait_station(
        &self,
        what: &str,
        timeout: Duration,
        pred: impl Fn(&Value) -> bool,
    ) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let (status, v) = self.get("/api/station").await.unwrap();
            assert_eq!(status, 200, "GET /api/station: {v}");
            if pred(&v) {
                return v;
            }
            assert!(Instant::now() < deadline, "{what}: not reached; last {v}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// POSTs `body` to `path` and asserts the refusal: status `status` and an `error`
    /// that contains `says`. Returns the body (for its `field`).
    pub async fn post_refused(&self, path: &str, body: &Value, status: u16, says: &str) -> Value {
        let (got, v) = self.post(path, Some(body)).await.unwrap();
        assert_eq!(got, status, "POST {path} {body}: {v}");
        let error = v["error"].as_str().unwrap_or_default();
        assert!(
            error.contains(says),
            "POST {path} {body}: the error does not say {says:?}: {v}"
        );
        v
    }
}

/// Asserts every component of every accelerometer's ρ0 is within its expanded
/// uncertainty U of the truth (and that U is a real, small number).
///
/// Use it where U is dominated by stated Type B inputs (an ideal simulated IMU): there
/// it must hold every time. With a noisy IMU, U is a ≈95 % interval per component, so
/// nine components all inside U hold only about two runs in three; use
/// [`assert_within_k_uncertainty`] there.
pub fn assert_within_uncertainty(result: &Value, truth_rho0_mm: &[[f64; 3]; 3]) {
    assert_within_k_uncertainty(result, truth_rho0_mm, 1.0);
}

/// As [`assert_within_uncertainty`] with a margin: |ρ0 − truth| ≤ k·U for every
/// component. k = 2 is a gross-error check (≈4σ) that a noisy run passes essentially
/// always, and that a window slip or a window taken while the table moves fails by far.
pub fn assert_within_k_uncertainty(result: &Value, truth_rho0_mm: &[[f64; 3]; 3], k: f64) {
    let accs = result["accelerometers"].as_array().expect("accelerometers");
    assert_eq!(accs.len(), 3, "{result}");
    let mut worst = 0.0_f64;
    for a in accs {
        let i = a["index"].as_u64().expect("index") as usize;
        let truth = truth_rho0_mm[i - 1];
        for c in 0..3 {
            let got = a["rho0_mm"][c].as_f64().expect("rho0_mm");
            let u = a["expanded_mm"][c].as_f64().expect("expanded_mm");
            assert!(
                u > 0.0 && u < 2.0,
                "accelerometer {i} component {c}: expanded uncertainty {u} mm"
            );
            worst = worst.max((got - truth[c]).abs() / u);
            assert!(
                (got - truth[c]).abs() <= k * u,
                "accelerometer {i} component {c}: ρ0 = {got:.4} mm, truth {:.4} mm, \
                 U = {u:.4} mm (allowed {k}·U)",
                truth[c]
            );
        }
    }
    eprintln!("largest |ρ0 − truth| / U = {worst:.2}");
}

/// The default simulator with a perfect IMU (no noise, bias, scale, misalignment,
/// quantisation): U is then the stated Type B part, and the station's answer must
/// fall inside it every time.
pub fn ideal_imu_sim() -> SimConfig {
    let mut cfg = SimConfig::default();
    cfg.imu = cfg.imu.ideal();
    cfg
}

/// Counts the data rows of a samples.csv body (checking its header; `#` comment
/// lines, such as the units line, are skipped).
pub fn csv_rows(csv: &str) -> usize {
    let mut lines = csv.lines().filter(|l| !l.starts_with('#'));
    let header = lines.next().unwrap_or_default();
    assert!(
        header.starts_with("run,step,index,ax,ay,az,gx,gy,gz,temp_c,attempt"),
        "CSV header: {header}"
    );
    lines.filter(|l| !l.is_empty()).count()
}

/// A child process killed when dropped.
pub struct Proc(pub Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The pty simulator (`pty-sim`) as a process: its table address (a pty path, or
/// `tcp:…`), IMU pty path and truth, as it printed them, and the rest of its standard
/// output line by line (the Acutrol3000 simulator's `INTERLOCK …` lines). Dropping
/// `lines` closes the pipe; keep it (or drain it) where the simulator prints more.
pub struct PtySim {
    pub proc: Proc,
    pub table: String,
    pub imu: String,
    pub truth: SimTruth,
    pub lines: std::io::Lines<BufReader<ChildStdout>>,
}

/// Spawns the pty simulator `exe` with `args` and reads its `TABLE=`, `IMU=` and
/// `TRUTH=` lines (its ptys, or links to them, exist then).
pub fn spawn_pty_sim(exe: &str, args: &[&str]) -> Result<PtySim> {
    let mut child = Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("spawning {exe}"))?;
    let out = child.stdout.take().context("stdout")?;
    let proc = Proc(child);
    let mut lines = BufReader::new(out).lines();
    let mut get = |key: &str| -> Result<String> {
        let l = lines
            .next()
            .with_context(|| format!("{exe} ended before printing {key}="))??;
        l.strip_prefix(&format!("{key}="))
            .map(str::to_string)
            .with_context(|| format!("{exe} printed {l:?}, not {key}=…"))
    };
    let (table, imu, truth) = (get("TABLE")?, get("IMU")?, get("TRUTH")?);
    let truth = serde_json::from_str(&truth).with_context(|| format!("TRUTH={truth}"))?;
    Ok(PtySim {
        proc,
        table,
        imu,
        truth,
        lines,
    })
}

/// The URL of a fresh SQLite database `station.db` in `dir`.
pub fn sqlite_url(dir: &std::path::Path) -> String {
    format!("sqlite://{}/station.db", dir.display())
}

/// The environment variable naming a PostgreSQL server (`postgres://USER@HOST:PORT`)
/// on which the engine-independent tests run instead of SQLite (`tests/on-postgres`).
pub const TEST_PG_ENV: &str = "STATION_TEST_PG";

/// Whether the tests run on the lab engine ([`TEST_PG_ENV`] is set).
pub fn on_postgres() -> bool {
    std::env::var_os(TEST_PG_ENV).is_some_and(|v| !v.is_empty())
}

/// A fresh database for one station of a test: a new database (the station creates it
/// on start) on [`TEST_PG_ENV`]'s server when it is set, else [`sqlite_url`]`(dir)`.
pub fn fresh_db_url(dir: &std::path::Path) -> String {
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    match std::env::var(TEST_PG_ENV) {
        Ok(server) if !server.is_empty() => {
            let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let stamp = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap_or_default()
                .as_micros();
            format!(
                "{}/t{}_{stamp}_{n}",
                server.trim_end_matches('/'),
                std::process::id()
            )
        }
        _ => sqlite_url(dir),
    }
}

/// Spawns the station binary on the database `db` (a URL), listening on a free loopback
/// port, with `extra` flags; as [`spawn_station`].
pub fn spawn_station_on(exe: &str, db: &str, extra: &[&str]) -> Result<(Proc, String)> {
    let mut args = vec!["--listen", "127.0.0.1:0", "--db", db];
    args.extend_from_slice(extra);
    spawn_station(exe, &args)
}

/// Spawns the station binary with `args`; waits for its "station ready" log line and
/// returns the process with its base URL.
pub fn spawn_station(exe: &str, args: &[&str]) -> Result<(Proc, String)> {
    let mut cmd = Command::new(exe);
    cmd.args(args);
    spawn_station_cmd(cmd)
}

/// As [`spawn_station`], for a command the caller has set up (limits, environment).
pub fn spawn_station_cmd(mut cmd: Command) -> Result<(Proc, String)> {
    let exe = cmd.get_program().to_string_lossy().to_string();
    let mut child = cmd
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("spawning {exe}"))?;
    let stderr = child.stderr.take().context("stderr")?;
    let proc = Proc(child);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut sent = false;
        for line in BufReader::new(stderr).lines() {
            let Ok(line) = line else { break };
            if !sent && let Some(i) = line.find("http://") {
                let url: String = line[i..]
                    .chars()
                    .take_while(|c| !c.is_whitespace())
                    .collect();
                let _ = tx.send(Ok(url.trim_end_matches('/').to_string()));
                sent = true;
            } else if !sent && line.starts_with("server: ") {
                let _ = tx.send(Err(line.clone()));
                sent = true;
            }
            eprintln!("[station] {line}");
        }
    });
    match rx.recv_timeout(Duration::from_secs(60)) {
        Ok(Ok(url)) => Ok((proc, url)),
        Ok(Err(line)) => bail!("station failed to start: {line}"),
        Err(_) => bail!("station did not report ready within 60 s"),
    }
}
