//! The calibration station: runs the procedure of `calibration-method.md` on the table,
//! logs every IMU sample to SQLite, solves the lever arms and serves the REST API of
//! `service-contract.md` (plus ARCHITECTURE.md's) and the technician's page.
//!
//! - [`config`]: flags and `STATION_*` variables.
//! - [`storage`]: SQLite (all SQL) and the writer task.
//! - [`devices`]: the table client and the IMU pump task (live stats, forwarding).
//! - [`run`]: the run manager and the procedure task.
//! - [`api`], [`web`], [`openapi`]: HTTP.

pub mod api;
pub mod config;
pub mod devices;
pub mod error;
pub mod noise_run;
pub mod openapi;
pub mod planning;
pub mod run;
pub mod run_meta;
pub mod solve;
pub mod storage;
pub mod web;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post};
use sqlx::SqlitePool;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

pub use config::Config;

/// Everything a handler needs: cheap to clone.
#[derive(Clone)]
pub struct AppState {
    pub config: Arc<Config>,
    pub pool: SqlitePool,
    pub writer: storage::Writer,
    pub devices: devices::Devices,
    pub runs: run::RunManager,
    /// Cancelled when the station shuts down (ends SSE streams and runs).
    pub shutdown: CancellationToken,
}

/// Every route of the station.
pub fn app(state: AppState) -> Router {
    let body_limit = state.config.body_limit;
    let api = Router::new()
        .route("/api/station", get(api::station))
        .route("/api/runs", get(api::list_runs).post(api::create_run))
        .route("/api/runs/{id}", get(api::get_run))
        .route("/api/runs/{id}/steps", get(api::get_steps))
        .route("/api/runs/{id}/log", get(api::get_log))
        .route("/api/runs/{id}/events", get(api::run_events))
        .route("/api/runs/{id}/result", get(api::get_result))
        .route("/api/runs/{id}/samples.csv", get(api::samples_csv))
        .route("/api/runs/{id}/abort", post(api::abort_run))
        .route("/api/runs/{id}/resume", post(api::resume_run))
        .route("/api/plan/predict", post(api::predict))
        .route("/api/plan/design", post(planning::design))
        .route("/api/units/{serial}/noise", get(planning::unit_noise))
        .route("/api/openapi.json", get(openapi::openapi_json))
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            api::require_token,
        ))
        .fallback(api_not_found);
    Router::new()
        .route("/healthz", get(api::healthz))
        .merge(api)
        .fallback(web::asset)
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(tower_http::trace::TraceLayer::new_for_http())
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
        let pool = storage::open(&config.db)
            .await
            .with_context(|| format!("opening the database {}", config.db))?;
        let interrupted = storage::mark_interrupted(&pool).await?;
        for id in &interrupted {
            tracing::warn!(
                run = id,
                "run was active when the station stopped: now interrupted"
            );
        }
        let (writer, _stats, writer_task) = storage::Writer::spawn(pool.clone(), 256);
        let shutdown = CancellationToken::new();
        let (devices, sim_side, background) =
            devices::Devices::connect(&config, sim, shutdown.clone()).await?;
        let state = AppState {
            config: Arc::new(config),
            pool,
            writer,
            devices,
            runs: run::RunManager::default(),
            shutdown,
        };
        Ok(Station {
            state,
            sim: sim_side,
            background,
            writer_task,
        })
    }

    /// Ends every run (the table left stopped), the device tasks and the writer.
    pub async fn stop(self) {
        self.state.shutdown.cancel();
        self.state.runs.wait_idle(Duration::from_secs(20)).await;
        let _ = self.state.devices.table_stop_all().await;
        let Station {
            state,
            background,
            writer_task,
            ..
        } = self;
        let _ = state.writer.flush().await;
        for t in background {
            t.abort();
        }
        drop(state);
        let _ = tokio::time::timeout(Duration::from_secs(10), writer_task).await;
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
    let router = app(state).layer(tower_http::timeout::TimeoutLayer::with_status_code(
        axum::http::StatusCode::REQUEST_TIMEOUT,
        Duration::from_secs(30),
    ));
    axum::serve(listener, router)
        .with_graceful_shutdown(async move {
            tokio::select! {
                _ = shutdown => {}
                _ = token.cancelled() => {}
            }
            token.cancel();
        })
        .await?;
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
    let listen = config.listen;
    let listener = TcpListener::bind(listen)
        .await
        .with_context(|| format!("binding {listen}"))?;
    let station = Station::start(config).await?;
    let addr = listener.local_addr()?;
    tracing::info!(
        "station ready: page and API on http://{addr}/ (table {}, IMU {}, database {})",
        station.state.config.table,
        station.state.config.imu,
        station.state.config.db
    );
    let state = station.state.clone();
    serve(listener, state, shutdown_signal()).await?;
    tracing::info!("stopping: ending runs and leaving the table stopped");
    station.stop().await;
    Ok(())
}
