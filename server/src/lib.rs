//! The calibration station: runs the procedure of `calibration-method.md` on the table,
//! logs every IMU sample to SQLite, solves the lever arms and serves the REST API of
//! `service-contract.md` (plus ARCHITECTURE.md's) and the technician's page.
//!
//! - [`model`]: the domain types every layer shares (imports nothing of the server).
//! - [`config`]: flags and `STATION_*` variables.
//! - [`storage`]: every SQL string, behind the [`storage::Store`] seam (SQLite engine,
//!   one station per database file), and the writer task.
//! - [`devices`]: the table client and the IMU pump task (live stats, forwarding).
//! - [`run`]: the run manager, request checks, and the run tasks (lever-arm procedure,
//!   noise run) on a shared sample source, recorder and progress; [`solve`]: steps →
//!   solver, predictions; [`planning`]: plan design, noise models.
//! - [`api`], [`station_view`], [`table_api`] (manual table control), [`web`],
//!   [`openapi`]: HTTP, behind [`guard`] and served by [`http`].
//! - [`table_geometry`]: `--table-geometry`, the table's wiring.
//! - [`handover`], [`certificate`]: run metadata, verdict, calibration file, unit
//!   history, deleting; the certificate PDF.
//! - [`ledger`]: the lab's record: issued certificates and amendments, retiring runs,
//!   the audit log, `--lab-config`.

pub mod api;
pub mod certificate;
pub mod config;
pub mod devices;
pub mod error;
pub mod guard;
pub mod handover;
pub mod http;
pub mod ledger;
pub mod model;
pub mod openapi;
pub mod planning;
pub mod run;
pub mod samples_parquet;
pub mod solve;
pub mod station_view;
pub mod storage;
pub mod table_api;
pub mod table_geometry;
pub mod table_rest;
pub mod web;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

pub use config::Config;

/// Everything a handler needs: cheap to clone.
#[derive(Clone)]
pub struct AppState {
    pub config: Arc<Config>,
    /// The database (every read, and the writes made outside a run's writer).
    pub store: storage::Store,
    pub writer: storage::Writer,
    pub devices: devices::Devices,
    pub runs: run::RunManager,
    /// Cancelled when the station shuts down (ends SSE streams and runs).
    pub shutdown: CancellationToken,
    /// The latest stop of a table found moving with no run of this station's own.
    pub table_rest: table_rest::TableRest,
}

impl AppState {
    /// What the run manager uses of the station.
    pub fn run_deps(&self) -> run::RunDeps {
        run::RunDeps {
            config: self.config.clone(),
            store: self.store.clone(),
            writer: self.writer.clone(),
            devices: self.devices.clone(),
            shutdown: self.shutdown.clone(),
        }
    }
}

/// Every route of the station.
pub fn app(state: AppState) -> Router {
    let body_limit = state.config.body_limit;
    let auth =
        |access| axum::middleware::from_fn_with_state((state.clone(), access), api::require_token);
    // Reads, and what computes without changing anything: `Access::Read`.
    let reads = Router::new()
        .route("/api/station", get(api::station))
        .route("/api/station/events", get(api::station_events))
        .route("/api/runs", get(api::list_runs))
        .route("/api/runs/{id}", get(api::get_run))
        .route("/api/runs/{id}/steps", get(api::get_steps))
        .route("/api/runs/{id}/log", get(api::get_log))
        .route("/api/runs/{id}/events", get(api::run_events))
        .route("/api/runs/{id}/result", get(api::get_result))
        .route(
            "/api/runs/{id}/samples.csv",
            get(api::samples_csv).layer(tower_http::compression::CompressionLayer::new()),
        )
        .route("/api/runs/{id}/samples.parquet", get(api::samples_parquet))
        .route("/api/plan/predict", post(api::predict))
        .route("/api/plan/design", post(planning::design))
        .route("/api/units/{serial}/noise", get(planning::unit_noise))
        .route("/api/openapi.json", get(openapi::openapi_json))
        .merge(handover::routes::reads())
        .merge(ledger::routes::reads())
        .route_layer(auth(api::Access::Read));
    // What changes the station, its table or its records: `Access::Write`.
    let writes = Router::new()
        .route("/api/runs", post(api::create_run))
        .route("/api/runs/{id}/abort", post(api::abort_run))
        .route("/api/runs/{id}/resume", post(api::resume_run))
        .route("/api/runs/{id}/retire", post(api::retire))
        .route("/api/table/move", post(table_api::table_move))
        .route("/api/table/rate", post(table_api::table_rate))
        .route("/api/table/stop", post(table_api::table_stop))
        .route("/api/table/home", post(table_api::table_home))
        .route("/api/table/park", post(table_api::table_park))
        .route("/api/table/clear", post(table_api::table_clear))
        .merge(handover::routes::writes())
        .route_layer(auth(api::Access::Write));
    let api = reads.merge(writes).fallback(api_not_found);
    Router::new()
        .route("/healthz", get(api::healthz))
        .merge(api)
        .fallback(web::asset)
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .layer(guard::GuardLayer::new(guard::GuardConfig::from_config(
            &state.config,
        )))
        // Outermost: the guard's and the token check's refusals are audited too.
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            ledger::audit::layer,
        ))
        .with_state(state)
}

async fn api_not_found(uri: axum::http::Uri) -> error::ApiError {
    error::ApiError::NotFound(uri.path().to_string())
}

/// A started station: its state, and what tests need from a built-in simulator.
pub struct Station {
    pub state: AppState,
    /// The built-in simulator's truth and fault injection (`None` on hardware).
    pub sim: Option<devices::SimSide>,
    background: Vec<tokio::task::JoinHandle<()>>,
    writer_task: tokio::task::JoinHandle<()>,
    /// This process's hold on the database (released when the station is dropped).
    _db_lock: Option<storage::DbLock>,
}

impl Station {
    /// Opens the database (marking runs a crash left active `interrupted`), connects
    /// the devices and starts the background tasks.
    pub async fn start(config: Config) -> anyhow::Result<Station> {
        Self::start_with(config, None).await
    }

    /// As [`Station::start`], with a built-in simulator description overriding
    /// `--sim-config` (tests and benchmarks).
    pub async fn start_with(
        config: Config,
        sim: Option<table_driver::sim::SimConfig>,
    ) -> anyhow::Result<Station> {
        Self::start_locked(config, sim, None).await
    }

    /// As [`Station::start_with`] with the database lock already taken (`None`: take
    /// it now, before anything touches the database or the devices).
    pub async fn start_locked(
        config: Config,
        sim: Option<table_driver::sim::SimConfig>,
        db_lock: Option<storage::DbLock>,
    ) -> anyhow::Result<Station> {
        check_config(&config)?;
        let db_lock = match db_lock {
            Some(l) => Some(l),
            None => storage::DbLock::acquire(&config.db)?,
        };
        let db = storage::postgres::redacted(&config.db);
        let store = storage::Store::open(&config.db)
            .await
            .with_context(|| format!("opening the database {db}"))?;
        // On a lab database: this station's id, before anything changes a run (a second
        // station with a held id exits here, before its devices).
        let station_id = config.station_id();
        store
            .hold_station(&station_id)
            .await
            .with_context(|| format!("the database {db}"))?;
        let interrupted = store.mark_interrupted(&station_id).await?;
        // Runs of a database written before runs named their station: this one's.
        let adopted = store.adopt_unnamed_runs(&station_id).await?;
        if adopted > 0 {
            tracing::info!(
                runs = adopted,
                station = %station_id,
                "runs stored before stations were recorded are named as this station's"
            );
        }
        if let Err(e) = store.prepare_space().await {
            tracing::warn!(error = %e, "incremental auto-vacuum not enabled; deletes use VACUUM");
        }
        // A database of an earlier version: its sample rows into chunks, before the
        // writer or any request touches samples.
        let converted = store
            .convert_legacy_samples(None)
            .await
            .context("converting the samples of earlier runs into chunks")?;
        if converted.samples > 0 {
            match store.reclaim_space().await {
                Ok(pages) => tracing::info!(
                    freed_pages = pages,
                    "space of the old sample rows given back"
                ),
                Err(e) => {
                    tracing::warn!(error = %e, "samples converted, but the space was not given back")
                }
            }
        }
        for id in &interrupted {
            tracing::warn!(
                run = id,
                "run was active when the station stopped: now interrupted"
            );
        }
        let (writer, _stats, writer_task) = store.spawn_writer(256);
        let shutdown = CancellationToken::new();
        let (devices, sim_side, mut background) =
            devices::Devices::connect(&config, sim, shutdown.clone()).await?;
        let state = AppState {
            config: Arc::new(config),
            store,
            writer,
            devices,
            runs: run::RunManager::default(),
            shutdown,
            table_rest: table_rest::TableRest::default(),
        };
        // A table left moving (a station killed mid-spin) is stopped before anything
        // else may use it; one that connects later, or again, is checked then.
        let table = state.devices.table.snapshot();
        let (checked, pending) = if state.devices.table.is_connected() {
            table_rest::bring_to_rest(&state, "at start-up", &interrupted).await;
            (table.link, Vec::new())
        } else {
            (0, interrupted)
        };
        background.push(tokio::spawn(table_rest::watch_links(
            state.clone(),
            checked,
            pending,
        )));
        background.push(tokio::spawn(sweep_orphans(state.store.clone())));
        Ok(Station {
            state,
            sim: sim_side,
            background,
            writer_task,
            _db_lock: db_lock,
        })
    }

    /// Ends every run (the table left stopped), the device tasks and the writer.
    pub async fn stop(self) {
        self.state.shutdown.cancel();
        self.state.runs.wait_idle(Duration::from_secs(15)).await;
        let _ = self.state.devices.table_stop_all().await;
        let Station {
            state,
            background,
            writer_task,
            ..
        } = self;
        // Bounded whatever the writer is doing (a full disk, a vanished file).
        let _ = tokio::time::timeout(Duration::from_secs(5), state.writer.flush()).await;
        for t in background {
            t.abort();
        }
        let store = state.store.clone();
        drop(state);
        let _ = tokio::time::timeout(Duration::from_secs(5), writer_task).await;
        // Last: the database's files are final when `stop` returns.
        let _ = tokio::time::timeout(Duration::from_secs(5), store.close()).await;
    }
}

/// Serves `app(state)` on `listener` until `shutdown` resolves; then SSE streams end
/// (the state's shutdown token is cancelled) and in-flight requests get a few seconds.
pub async fn serve(
    listener: TcpListener,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let token = state.shutdown.clone();
    let router = app(state)
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(
            axum::http::StatusCode::REQUEST_TIMEOUT,
            Duration::from_secs(30),
        ))
        .layer(axum::middleware::map_response(
            |mut r: axum::response::Response| async move {
                guard::secure_headers(r.headers_mut());
                r
            },
        ));
    http::serve(listener, router, async move {
        tokio::select! {
            _ = shutdown => {}
            _ = token.cancelled() => {}
        }
        token.cancel();
    })
    .await?;
    Ok(())
}

/// Removes what a crash left of deleted runs (samples, steps, events, results of runs
/// that no longer exist) and gives the space back, in the background after start-up.
async fn sweep_orphans(store: storage::Store) {
    match store.sweep_orphans().await {
        Ok(s) if s.is_empty() => {}
        Ok(s) => {
            tracing::warn!(
                samples = s.samples,
                steps = s.steps,
                events = s.events,
                results = s.results,
                "removed the rows of runs deleted before (a crash during DELETE left them)"
            );
            match store.reclaim_space().await {
                Ok(pages) => tracing::info!(freed_pages = pages, "space given back"),
                Err(e) => tracing::warn!(error = %e, "swept, but the space was not given back"),
            }
        }
        Err(e) => tracing::warn!(error = %e, "start-up sweep of deleted runs' rows failed"),
    }
}

/// Settings no station may start with.
fn check_config(config: &Config) -> anyhow::Result<()> {
    if let Some(t) = &config.api_token
        && t.trim().is_empty()
    {
        anyhow::bail!(
            "--api-token (STATION_API_TOKEN) is empty: every mutating request would be \
             refused; give a token, or leave the flag out to run without one"
        );
    }
    match &config.read_token {
        Some(t) if t.trim().is_empty() => anyhow::bail!(
            "--read-token (STATION_READ_TOKEN) is empty: every read would be refused; give \
             a token, or leave the flag out"
        ),
        Some(_) if config.api_token.is_none() => anyhow::bail!(
            "--read-token (STATION_READ_TOKEN) without --api-token (STATION_API_TOKEN) would \
             guard the records but leave the table open to anyone: set both"
        ),
        _ => {}
    }
    Ok(())
}

/// Resolves on ctrl-c or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("ctrl-c: shutting down"),
        _ = term => tracing::info!("SIGTERM: shutting down"),
    }
}

/// The `server` binary: parse flags, start, serve until ctrl-c/SIGTERM, stop cleanly.
pub fn main_entry() -> std::process::ExitCode {
    use clap::Parser;
    let config = Config::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,sqlx=warn,tower_http=warn".into()),
        )
        .with_writer(std::io::stderr)
        // Colours only for a person at a terminal (not in a log file or a pipe).
        .with_ansi(
            std::io::IsTerminal::is_terminal(&std::io::stderr())
                && std::env::var_os("NO_COLOR").is_none(),
        )
        .init();
    let rt = match tokio::runtime::Runtime::new() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("server: cannot start the async runtime: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    match rt.block_on(run_main(config)) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("server: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

async fn run_main(config: Config) -> anyhow::Result<()> {
    check_config(&config)?;
    // The database lock comes first: a second station on a held database exits before
    // it binds, opens a device or touches the database.
    let db_lock = storage::DbLock::acquire(&config.db)?;
    // The common soft limit of 1,024 open files is few for a server: up to the hard one.
    match http::raise_nofile_limit() {
        Ok((before, after)) if before < after => {
            tracing::info!("open-file limit raised from {before} to {after}")
        }
        Ok(_) => {}
        Err(e) => tracing::warn!(error = %e, "could not raise the open-file limit"),
    }
    let listen = config.listen;
    let listener = TcpListener::bind(listen)
        .await
        .with_context(|| format!("binding {listen}"))?;
    let station = Station::start_locked(config, None, db_lock).await?;
    let addr = listener.local_addr()?;
    tracing::info!(
        "station ready: page and API on http://{addr}/ (table {}, IMU {}, database {})",
        station.state.config.table,
        station.state.config.imu,
        storage::postgres::redacted(&station.state.config.db)
    );
    let state = station.state.clone();
    serve(listener, state, shutdown_signal()).await?;
    tracing::info!("stopping: ending runs and leaving the table stopped");
    station.stop().await;
    Ok(())
}
