//! REST API and SSE: `service-contract.md` plus ARCHITECTURE.md's "REST API beyond".

use std::convert::Infallible;
use std::time::Duration;

use axum::Json;
use axum::extract::{Path, Request, State};
use axum::http::{StatusCode, header};
use axum::middleware::Next;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use calib_solver::ImuLayout;
use futures::{Stream, StreamExt};
use serde::Serialize;
use utoipa::ToSchema;

use crate::AppState;
use crate::error::{ApiError, ErrorBody, JsonBody, parse_id};
use crate::model::result::RunResult;
use crate::model::{RunKind, RunPlan, RunState, StepKind, StepRow, StepState};
use crate::run::RunProgress;
use crate::storage;

// ---------------------------------------------------------------------------------
// Bodies

/// A run's refusal, at the HTTP edge: each kind is its status.
impl From<crate::run::RunError> for ApiError {
    fn from(e: crate::run::RunError) -> Self {
        use crate::run::RunError;
        match e {
            RunError::Invalid { field, message } => ApiError::Invalid { field, message },
            RunError::Conflict(m) => ApiError::Conflict(m),
            RunError::NotFound(m) => ApiError::NotFound(m),
            RunError::Unavailable(m) => ApiError::Unavailable(m),
            RunError::Storage(e) => e.into(),
            RunError::Internal(e) => ApiError::Internal(e),
        }
    }
}

pub use crate::run::request::CreateRun;

pub use crate::planning::PredictRequest;

/// `GET /healthz`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Health {
    /// Always `ok`.
    pub status: &'static str,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ProgressView {
    pub fraction: f64,
    pub step: String,
    pub eta_s: Option<f64>,
    pub step_index: Option<i64>,
    pub steps_total: i64,
    /// Samples this run has received so far (live runs only).
    pub samples: Option<u64>,
}

/// `GET /api/runs/{id}`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RunView {
    pub id: String,
    pub label: Option<String>,
    /// `pending`, `running`, `solving`, `completed`, `failed`, `aborted`, `interrupted`.
    pub state: RunState,
    /// The station (`--station-id`) that made the run.
    #[schema(required = true)]
    pub station: Option<String>,
    pub progress: ProgressView,
    pub error: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    /// The plan as accepted (null when this version cannot read the stored one).
    pub plan: Option<RunPlan>,
    /// The IMU layout as accepted (null when unreadable by this version).
    pub imu: Option<ImuLayout>,
    pub warmup_s: f64,
    /// The run was started with the operator's opt-in to a rank-deficient plan.
    pub allow_unobservable: bool,
    /// Samples logged to the database for this run (every attempt); null while the
    /// run is active (see `progress.samples`).
    pub samples_logged: Option<i64>,
    /// `unit`, `operator`, `acceptance` as given with the run.
    #[serde(flatten)]
    pub handover: crate::handover::RunMetadata,
    pub kind: RunKind,
    /// The document issued for the run (certificate, or a noise run's noise report):
    /// number, SHA-256 of its PDF, issue date, amendments. Null before it is first
    /// fetched (`GET /api/runs/{id}/certificate.pdf` issues it).
    #[schema(required = true)]
    pub certificate: Option<crate::ledger::CertificateView>,
    /// Why no certificate can be issued for this run (the fields it lacks); null when
    /// one can be or has been.
    #[schema(required = true)]
    pub certificate_unavailable: Option<String>,
    /// Set once the run is retired (hidden from listings, kept whole).
    #[schema(required = true)]
    pub retired: Option<crate::ledger::Retired>,
    /// Ambient temperature during the run, °C, as given with it.
    #[schema(required = true)]
    pub ambient_c: Option<f64>,
    /// Who approves the run's certificate, as given with it.
    #[schema(required = true)]
    pub approver: Option<String>,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RunSummary {
    pub id: String,
    pub label: Option<String>,
    pub state: RunState,
    /// The station (`--station-id`) that made the run.
    #[schema(required = true)]
    pub station: Option<String>,
    pub created_at: String,
    pub finished_at: Option<String>,
    /// `unit`, `operator`, `acceptance` as given with the run.
    #[serde(flatten)]
    pub handover: crate::handover::RunMetadata,
    pub kind: RunKind,
    /// A completed run's verdict against its acceptance criterion (`pass`, `fail`,
    /// `inconclusive`, as its result's `acceptance.verdict`); null without a criterion
    /// or a result.
    #[schema(required = true)]
    pub verdict: Option<calib_solver::acceptance::Verdict>,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StepView {
    pub index: i64,
    /// 1-based plan position.
    pub position: i64,
    pub gamma_deg: f64,
    pub beta_deg: f64,
    /// `static` or `rotation`.
    pub kind: StepKind,
    pub azimuth_deg: Option<f64>,
    /// `pending`, `running` or `done`.
    pub state: StepState,
    pub first_index: Option<i64>,
    pub last_index: Option<i64>,
    pub samples: i64,
    pub lost: i64,
}

impl From<StepRow> for StepView {
    fn from(s: StepRow) -> Self {
        StepView {
            index: s.index,
            position: s.position,
            gamma_deg: s.gamma_deg,
            beta_deg: s.beta_deg,
            kind: s.kind,
            azimuth_deg: s.azimuth_deg,
            state: s.state,
            first_index: s.first_index,
            last_index: s.last_index,
            samples: s.samples,
            lost: s.lost,
        }
    }
}

// ---------------------------------------------------------------------------------
// Auth

/// Which token a route asks for: every router of the API is wrapped in
/// [`require_token`] with one (`app` in lib.rs), so no path list decides.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Reads, and what computes without changing anything (`POST /api/plan/predict`,
    /// `/design`): open, or with `--read-token` the read token or the API token.
    Read,
    /// Everything that changes the station, its table or its records (`POST /api/table/stop`
    /// included): with `--api-token`, that token.
    Write,
}

/// The token check of a router of `access` routes (`Authorization: Bearer <token>`);
/// the page's files and `/healthz` are outside every such router and stay open.
pub async fn require_token(
    State((state, access)): State<(AppState, Access)>,
    req: Request,
    next: Next,
) -> Result<Response, ApiError> {
    let api = state.config.api_token.as_deref();
    let accepted: Vec<&str> = match access {
        Access::Write => api.into_iter().collect(),
        Access::Read => match state.config.read_token.as_deref() {
            Some(read) => [Some(read), api].into_iter().flatten().collect(),
            None => Vec::new(),
        },
    };
    if !accepted.is_empty() {
        // Every Authorization value is looked at (the guard refuses two on every
        // route but STOP, where any one with the token will do).
        let ok = req
            .headers()
            .get_all(header::AUTHORIZATION)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .filter_map(bearer_token)
            .any(|g| {
                accepted
                    .iter()
                    .any(|t| constant_time_eq(g.as_bytes(), t.as_bytes()))
            });
        if !ok {
            return Err(ApiError::Unauthorized);
        }
    }
    Ok(next.run(req).await)
}

/// The credentials of `Authorization: Bearer <token>`; the scheme is case-insensitive
/// (RFC 7235).
fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.trim_start().split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

// ---------------------------------------------------------------------------------
// Handlers

#[utoipa::path(get, path = "/healthz",
    responses((status = 200, description = "alive", body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health { status: "ok" })
}

#[utoipa::path(get, path = "/api/station",
    responses((status = 200, description = "devices, connection, counters", body = crate::station_view::StationView)))]
pub async fn station(State(state): State<AppState>) -> Json<crate::station_view::StationView> {
    Json(crate::station_view::StationView::read(&state).await)
}

/// Period of the `station` events of `GET /api/station/events` (10 Hz, as a vendor's
/// table GUI shows its axes).
pub const STATION_EVERY: Duration = Duration::from_millis(100);

#[utoipa::path(get, path = "/api/station/events",
    responses((status = 200, description = "SSE: a `station` event (data: the `StationView` schema, as `GET /api/station`) every 100 ms, the table's axes read afresh; the stream ends when the station shuts down", content_type = "text/event-stream")))]
pub async fn station_events(
    State(state): State<AppState>,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let shutdown = state.shutdown.clone();
    let mut tick = tokio::time::interval(STATION_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let stream = futures::stream::unfold((state, tick), |(state, mut tick)| async move {
        tick.tick().await;
        let view = crate::station_view::StationView::read(&state).await;
        let event = Event::default()
            .event("station")
            .json_data(view)
            .unwrap_or_default();
        Some((Ok(event), (state, tick)))
    })
    .take_until(async move { shutdown.cancelled().await });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10)))
}

#[utoipa::path(get, path = "/api/runs", params(crate::handover::routes::ListQuery),
    responses((status = 200, description = "runs, newest first", body = [RunSummary])))]
pub async fn list_runs(
    State(state): State<AppState>,
    axum::extract::Query(q): axum::extract::Query<crate::handover::routes::ListQuery>,
) -> Result<Json<Vec<RunSummary>>, ApiError> {
    // Retired runs are kept, never listed (GET /api/runs/{id} still shows them).
    let rows = state
        .store
        .runs(q.serial.as_deref(), q.station.as_deref())
        .await?;
    let mut out = Vec::with_capacity(rows.len());
    for r in rows {
        let handover = r.metadata;
        let live = state.runs.progress(r.id).await;
        let run_state = live.map_or(r.state, |p| p.state);
        let verdict = match (&r.result, run_state) {
            (Some(result), RunState::Completed) => result
                .lever_arm()
                .and_then(|c| crate::handover::verdict(c, &handover)),
            _ => None,
        };
        out.push(RunSummary {
            id: r.id.to_string(),
            label: r.label,
            state: run_state,
            station: r.station_id,
            created_at: r.created_at,
            finished_at: r.finished_at,
            handover,
            kind: r.kind,
            verdict,
        });
    }
    Ok(Json(out))
}

#[utoipa::path(post, path = "/api/runs", request_body = CreateRun,
    security(("bearer" = [])),
    responses(
        (status = 201, description = "run started", body = RunView),
        (status = 400, description = "the body is not JSON", body = ErrorBody),
        (status = 401, description = "token missing or wrong", body = ErrorBody),
        (status = 413, description = "body too large", body = ErrorBody),
        (status = 409, description = "another run is active, or the storage failed", body = ErrorBody),
        (status = 422, description = "invalid request (field named)", body = ErrorBody),
        (status = 503, description = "a device is disconnected (named)", body = ErrorBody)))]
pub async fn create_run(
    State(state): State<AppState>,
    JsonBody(req): JsonBody<CreateRun>,
) -> Result<Response, ApiError> {
    let id = state.runs.start(&state.run_deps(), req).await?;
    let mut response = (StatusCode::CREATED, Json(run_view(&state, id).await?)).into_response();
    // The audit entry names the run created.
    response
        .extensions_mut()
        .insert(crate::ledger::audit::AuditNote {
            run: Some(id),
            ..Default::default()
        });
    Ok(response)
}

/// The run's body: the stored run (one query), with live progress while it is active.
pub async fn run_view(state: &AppState, id: i64) -> Result<RunView, ApiError> {
    let storage::RunDetail {
        run: row,
        metadata: handover,
        fields,
        issued,
        steps,
    } = state
        .store
        .run_detail(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("run \"{id}\"")))?;
    let live = state.runs.progress(id).await;
    let kind = row.kind;
    let ledger = crate::ledger::run_ledger(id, kind, &handover, fields, &issued);
    // While the run is active its writes are still in flight: count what is on disk
    // only once it has ended.
    let samples_logged = if live.as_ref().is_some_and(|p| !p.state.is_terminal()) {
        None
    } else {
        // Kept with the run by the writer (same transaction as the samples): O(1).
        Some(row.samples_logged)
    };
    let (run_state, error, progress) = match live {
        Some(p) => (p.state, p.error.clone(), progress_view(&p)),
        None => {
            let storage::StepCounts {
                total,
                done,
                first_open,
            } = steps;
            let fraction = if row.state == RunState::Completed {
                1.0
            } else if total > 0 {
                done as f64 / total as f64
            } else {
                0.0
            };
            let step = match row.state {
                RunState::Completed | RunState::Pending => row.state.to_string(),
                s => match first_open {
                    Some(i) => format!("{s} at step {}/{total}", i + 1),
                    None => s.to_string(),
                },
            };
            (
                row.state,
                row.error.clone(),
                ProgressView {
                    fraction,
                    step,
                    eta_s: None,
                    step_index: first_open,
                    steps_total: total,
                    samples: None,
                },
            )
        }
    };
    Ok(RunView {
        id: row.id.to_string(),
        label: row.label,
        state: run_state,
        station: row.station_id,
        progress,
        error,
        created_at: row.created_at,
        started_at: row.started_at,
        finished_at: row.finished_at,
        plan: row.plan,
        imu: row.imu,
        warmup_s: row.warmup_s,
        allow_unobservable: row.station.allow_unobservable.unwrap_or(false),
        samples_logged,
        certificate: ledger.certificate,
        certificate_unavailable: ledger.certificate_unavailable,
        retired: ledger.retired,
        ambient_c: ledger.ambient_c,
        approver: ledger.approver,
        handover,
        kind,
    })
}

fn progress_view(p: &RunProgress) -> ProgressView {
    ProgressView {
        fraction: p.fraction,
        step: p.step.clone(),
        eta_s: p.eta_s,
        step_index: p.step_index,
        steps_total: p.steps_total,
        samples: Some(p.samples),
    }
}

#[utoipa::path(get, path = "/api/runs/{id}", params(("id" = String, Path)),
    responses((status = 200, body = RunView), (status = 404, body = ErrorBody)))]
pub async fn get_run(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<RunView>, ApiError> {
    Ok(Json(run_view(&state, parse_id(&id)?).await?))
}

#[utoipa::path(get, path = "/api/runs/{id}/steps", params(("id" = String, Path)),
    responses((status = 200, body = [StepView]), (status = 404, body = ErrorBody)))]
pub async fn get_steps(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Vec<StepView>>, ApiError> {
    let id = parse_id(&id)?;
    ensure_run(&state, id).await?;
    let steps = state.store.steps(id).await?;
    Ok(Json(steps.into_iter().map(StepView::from).collect()))
}

#[utoipa::path(get, path = "/api/runs/{id}/log", params(("id" = String, Path)),
    responses((status = 200, description = "the run's events, oldest first", body = [storage::EventRow]), (status = 404, body = ErrorBody)))]
pub async fn get_log(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Vec<storage::EventRow>>, ApiError> {
    let id = parse_id(&id)?;
    ensure_run(&state, id).await?;
    Ok(Json(state.store.events(id).await?))
}

async fn ensure_run(state: &AppState, id: i64) -> Result<storage::RunRow, ApiError> {
    state
        .store
        .run(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("run \"{id}\"")))
}

#[utoipa::path(get, path = "/api/runs/{id}/result", params(("id" = String, Path)),
    responses((status = 200, description = "a lever-arm run's calibration, with the verdict and goodness of fit, or a noise run's Allan analysis", body = RunResult),
        (status = 404, body = ErrorBody), (status = 409, description = "not completed", body = ErrorBody),
        (status = 500, description = "the stored result does not decode (the run and the member named)", body = ErrorBody)))]
pub async fn get_result(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<RunResult>, ApiError> {
    let id = parse_id(&id)?;
    let row = ensure_run(&state, id).await?;
    let live = state.runs.progress(id).await;
    let run_state = live.map_or(row.state, |p| p.state);
    if run_state != RunState::Completed {
        return Err(ApiError::Conflict(format!(
            "run {id} is {run_state}; its result exists once it is completed"
        )));
    }
    let stored = state.store.result(id).await?.ok_or_else(|| {
        ApiError::Internal(anyhow::anyhow!("run {id} completed without a result"))
    })?;
    let meta = state.store.metadata(id).await?;
    Ok(Json(crate::handover::served_result(stored, &meta)))
}

#[utoipa::path(post, path = "/api/runs/{id}/abort", params(("id" = String, Path)),
    security(("bearer" = [])),
    responses((status = 202, description = "abort requested: the run ends `aborted` shortly", body = RunView),
        (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody), (status = 409, description = "not active", body = ErrorBody)))]
pub async fn abort_run(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<RunView>), ApiError> {
    let id = parse_id(&id)?;
    ensure_run(&state, id).await?;
    state.runs.abort(id).await?;
    // The procedure publishes `aborted` as soon as it sees the request (the table is
    // then stopped): give it a moment so the answer usually shows it.
    if let Some(mut rx) = state.runs.subscribe(id).await {
        let _ = tokio::time::timeout(
            Duration::from_secs(1),
            rx.wait_for(|p| p.state.is_terminal()),
        )
        .await;
    }
    Ok((StatusCode::ACCEPTED, Json(run_view(&state, id).await?)))
}

#[utoipa::path(post, path = "/api/runs/{id}/resume", params(("id" = String, Path)),
    security(("bearer" = [])),
    responses((status = 200, body = RunView), (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody), (status = 409, description = "not resumable or another run active", body = ErrorBody),
        (status = 503, description = "a device is disconnected (named)", body = ErrorBody)))]
pub async fn resume_run(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<RunView>, ApiError> {
    let id = parse_id(&id)?;
    state.runs.resume(&state.run_deps(), id).await?;
    Ok(Json(run_view(&state, id).await?))
}

/// `POST /api/runs/{id}/retire` (the record's, `crate::ledger`): answers the run's body.
#[utoipa::path(post, path = "/api/runs/{id}/retire", params(("id" = String, Path)),
    request_body = crate::ledger::routes::RetireRequest, security(("bearer" = [])),
    responses((status = 200, description = "retired: hidden from listings, kept whole (its certificate and samples too)", body = RunView),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, description = "the run is active, or already retired", body = ErrorBody),
        (status = 422, description = "no reason given", body = ErrorBody)))]
pub async fn retire(
    State(state): State<AppState>,
    Path(id): Path<String>,
    JsonBody(req): JsonBody<crate::ledger::routes::RetireRequest>,
) -> Result<Response, ApiError> {
    let id = parse_id(&id)?;
    let reason = crate::ledger::routes::check_reason(&req.reason)?;
    if state.store.run(id).await?.is_none() {
        return Err(ApiError::NotFound(format!("run \"{id}\"")));
    }
    let at = crate::ledger::utc_now();
    let done = state
        .runs
        .when_not_active(id, state.store.retire(id, &at, &reason))
        .await
        .map_err(|id| {
            ApiError::Conflict(format!(
                "run {id} is active; abort it (or wait for it to end) before retiring it"
            ))
        })??;
    if !done {
        return Err(ApiError::Conflict(format!("run {id} is already retired")));
    }
    tracing::info!(run = id, %reason, "run retired");
    let body = Json(run_view(&state, id).await?).into_response();
    Ok(crate::ledger::routes::with_note(
        body,
        crate::ledger::audit::AuditNote {
            run: Some(id),
            reason: Some(reason),
            detail: Some("run retired: hidden from listings, kept with its record".into()),
        },
    ))
}

#[utoipa::path(get, path = "/api/runs/{id}/samples.csv", params(("id" = String, Path)),
    responses((status = 200, description = "a `# units:` comment line, then run,step,index,ax,ay,az,gx,gy,gz,temp_c,attempt,t_s,step_kind,position,azimuth_deg (gzip with Accept-Encoding)", content_type = "text/csv"),
        (status = 404, body = ErrorBody)))]
pub async fn samples_csv(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let id = parse_id(&id)?;
    let row = ensure_run(&state, id).await?;
    // The sample clock the run was measured on, and each step's kind/position/azimuth.
    let rate_hz = row.station.imu_rate_hz.unwrap_or(state.config.imu_rate);
    let step_cols = crate::handover::step_columns(&state.store.steps(id).await?);
    let mut head = crate::handover::samples_csv_units(rate_hz);
    head.push_str(
        "run,step,index,ax,ay,az,gx,gy,gz,temp_c,attempt,t_s,step_kind,position,azimuth_deg\n",
    );
    let header_line =
        futures::stream::once(async move { Ok::<_, std::io::Error>(bytes::Bytes::from(head)) });
    // Rows are grouped into chunks of ~256 to keep the per-chunk overhead low.
    let rows = state.store.samples(id).chunks(256).map(move |chunk| {
        use std::fmt::Write;
        let mut s = String::with_capacity(chunk.len() * 140);
        for r in chunk {
            let r = r.map_err(std::io::Error::other)?;
            let step = r.step.map(|v| v.to_string()).unwrap_or_default();
            let cols = r
                .step
                .and_then(|k| step_cols.get(&k))
                .map_or(",,", String::as_str);
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{},{},{},{},{cols}",
                r.run_id,
                step,
                r.idx,
                r.ax,
                r.ay,
                r.az,
                r.gx,
                r.gy,
                r.gz,
                r.temp_c,
                r.attempt,
                r.idx as f64 / rate_hz
            );
        }
        Ok(bytes::Bytes::from(s))
    });
    let body = axum::body::Body::from_stream(header_line.chain(rows));
    Ok((
        [
            (header::CONTENT_TYPE, "text/csv; charset=utf-8".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"run-{id}-samples.csv\""),
            ),
        ],
        body,
    )
        .into_response())
}

#[utoipa::path(get, path = "/api/runs/{id}/samples.parquet", params(("id" = String, Path)),
    responses((status = 200, description = "the rows and columns of samples.csv, typed (int64 run, step, index, attempt, position; float64 ax..gz, temp_c, t_s, azimuth_deg, equal to the CSV's values; string step_kind): Apache Parquet, float columns byte-stream-split, zstd, streamed in row groups", content_type = "application/vnd.apache.parquet"),
        (status = 404, body = ErrorBody)))]
pub async fn samples_parquet(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let id = parse_id(&id)?;
    let row = ensure_run(&state, id).await?;
    let rate_hz = row.station.imu_rate_hz.unwrap_or(state.config.imu_rate);
    let steps = state.store.steps(id).await?;
    let file = crate::samples_parquet::ParquetSamples::new(rate_hz, &steps)
        .map_err(|e| ApiError::Internal(anyhow::anyhow!("parquet: {e}")))?;
    // Pulls sample rows until a row group is complete, then hands its bytes on: one
    // row group in memory whatever the run's size.
    let rows = state.store.samples(id);
    let body = futures::stream::unfold(Some((rows, file)), |state| async move {
        let (mut rows, mut file) = state?;
        loop {
            match rows.next().await {
                Some(Ok(r)) => match file.push(&r) {
                    Ok(Some(bytes)) => {
                        return Some((Ok(bytes::Bytes::from(bytes)), Some((rows, file))));
                    }
                    Ok(None) => {}
                    Err(e) => return Some((Err(std::io::Error::other(e)), None)),
                },
                Some(Err(e)) => return Some((Err(std::io::Error::other(e)), None)),
                None => {
                    return Some((
                        file.finish()
                            .map(bytes::Bytes::from)
                            .map_err(std::io::Error::other),
                        None,
                    ));
                }
            }
        }
    });
    Ok((
        [
            (
                header::CONTENT_TYPE,
                "application/vnd.apache.parquet".to_string(),
            ),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"run-{id}-samples.parquet\""),
            ),
        ],
        axum::body::Body::from_stream(body),
    )
        .into_response())
}

#[utoipa::path(post, path = "/api/plan/predict", request_body = PredictRequest,
    responses((status = 200, description = "predicted uncertainty", body = crate::planning::PredictResponse),
        (status = 400, description = "the body is not JSON", body = ErrorBody),
        (status = 413, description = "body too large", body = ErrorBody),
        (status = 422, description = "invalid or blind plan", body = ErrorBody)))]
pub async fn predict(
    State(state): State<AppState>,
    JsonBody(req): JsonBody<PredictRequest>,
) -> Result<Json<crate::planning::PredictResponse>, ApiError> {
    Ok(Json(crate::planning::predict(&state, req).await?))
}

// ---------------------------------------------------------------------------------
// SSE

/// Least time between two `progress` events without a step change.
const PROGRESS_EVERY: Duration = Duration::from_millis(200);

#[utoipa::path(get, path = "/api/runs/{id}/events", params(("id" = String, Path)),
    responses((status = 200, description = "SSE: `progress` events (data: the `ProgressEvent` schema), then `end` (data: `RunView`)", content_type = "text/event-stream"),
        (status = 404, body = ErrorBody)))]
pub async fn run_events(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let id = parse_id(&id)?;
    ensure_run(&state, id).await?;
    let rx = state.runs.subscribe(id).await;
    let shutdown = state.shutdown.clone();
    let stream = futures::stream::unfold(
        SseState {
            state: state.clone(),
            id,
            rx,
            last_step: None,
            last_sent: None,
            ended: false,
            done: false,
        },
        next_event,
    )
    .take_until(async move { shutdown.cancelled().await });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10))))
}

struct SseState {
    state: AppState,
    id: i64,
    rx: Option<tokio::sync::watch::Receiver<RunProgress>>,
    last_step: Option<(Option<i64>, RunState)>,
    last_sent: Option<tokio::time::Instant>,
    /// The run's end was published (and sent as a `progress` event): `end` follows once
    /// it is on disk.
    ended: bool,
    done: bool,
}

/// Longest wait of the `end` event for the run's end to be on disk (its `finished_at`):
/// a run publishes its end at once but writes it once the table has stopped.
const END_WRITE_WAIT: Duration = Duration::from_secs(30);

async fn next_event(mut s: SseState) -> Option<(Result<Event, Infallible>, SseState)> {
    if s.done {
        return None;
    }
    loop {
        let Some(rx) = s.rx.as_mut() else {
            // Not active (finished, or never started): the final body, once.
            s.done = true;
            return Some((Ok(end_event(&s.state, s.id).await), s));
        };
        let p = rx.borrow_and_update().clone();
        if p.state.is_terminal() {
            if !s.ended && !end_on_disk(&s.state, s.id).await {
                // Published at once, written once the table has stopped: say so now,
                // the `end` event (the run as stored, `finished_at` set) follows.
                s.ended = true;
                let ev = progress_event(&s.state, s.id, &p).await;
                return Some((Ok(ev), s));
            }
            let deadline = tokio::time::Instant::now() + END_WRITE_WAIT;
            while !end_on_disk(&s.state, s.id).await && tokio::time::Instant::now() < deadline {
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            s.done = true;
            return Some((Ok(end_event(&s.state, s.id).await), s));
        }
        let key = (p.step_index, p.state);
        let changed = s.last_step != Some(key);
        let due = s.last_sent.is_none_or(|t| t.elapsed() >= PROGRESS_EVERY);
        if changed || due {
            s.last_step = Some(key);
            s.last_sent = Some(tokio::time::Instant::now());
            let ev = progress_event(&s.state, s.id, &p).await;
            return Some((Ok(ev), s));
        }
        // Wait for the next change, or until another progress event is due.
        let wait =
            PROGRESS_EVERY.saturating_sub(s.last_sent.map_or(Duration::ZERO, |t| t.elapsed()));
        tokio::select! {
            r = rx.changed() => {
                if r.is_err() {
                    // The run task is gone: whatever it left is final.
                    s.rx = None;
                }
            }
            _ = tokio::time::sleep(wait) => {}
        }
    }
}

/// An SSE `progress` event's data: the run body with the live progress, the IMU's
/// newest sample and its reader's counters.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ProgressEvent {
    #[serde(flatten)]
    pub run: RunView,
    /// The IMU's newest sample (10 ms means), null before the first.
    pub live: Option<crate::devices::LiveView>,
    pub counters: table_driver::imu::ImuCountersSnapshot,
}

async fn progress_event(state: &AppState, id: i64, p: &RunProgress) -> Event {
    let event = Event::default().event("progress");
    match run_view(state, id).await {
        Ok(mut run) => {
            run.state = p.state;
            run.progress = progress_view(p);
            event.json_data(ProgressEvent {
                run,
                live: state.devices.live(),
                counters: state.devices.imu_counters(),
            })
        }
        // The run's row could not be read (a storage fault): say so, keep streaming.
        Err(e) => {
            event.json_data(serde_json::json!({"id": id.to_string(), "error": e.to_string()}))
        }
    }
    .unwrap_or_default()
}

/// Whether run `id`'s end is written (its `finished_at` set; a vanished run counts).
async fn end_on_disk(state: &AppState, id: i64) -> bool {
    match state.store.run(id).await {
        Ok(Some(row)) => row.finished_at.is_some(),
        Ok(None) => true,
        // A storage fault: nothing to wait for.
        Err(_) => true,
    }
}

async fn end_event(state: &AppState, id: i64) -> Event {
    let body = match run_view(state, id).await {
        Ok(v) => serde_json::to_value(v).unwrap_or_default(),
        Err(e) => serde_json::json!({"id": id.to_string(), "error": e.to_string()}),
    };
    Event::default()
        .event("end")
        .json_data(body)
        .unwrap_or_default()
}
