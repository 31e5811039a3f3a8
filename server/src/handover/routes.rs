//! The handover's HTTP routes: `calibration.json`, `certificate.pdf`, the unit's
//! repeatability, deleting a run and dropping a completed run's raw samples.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::RunMetadata;
use crate::AppState;
use crate::error::{ApiError, ErrorBody, JsonBody, parse_id};
use crate::model::RunState;
use crate::model::result::RunResult;
use crate::storage::RunRow;
use calib_solver::Calibration;

/// The handover's reads (merged into the API's reads, `api::Access::Read`).
pub fn reads() -> axum::Router<AppState> {
    axum::Router::new()
        .route("/api/runs/{id}/calibration.json", get(calibration_json))
        .route(
            "/api/runs/{id}/kalibr-imu.yaml",
            get(super::kalibr::kalibr_imu_yaml),
        )
        .route("/api/runs/{id}/certificate.pdf", get(certificate_pdf))
        .route("/api/units/{serial}/repeatability", get(repeatability))
}

/// The handover's writes (merged into the API's writes, `api::Access::Write`).
pub fn writes() -> axum::Router<AppState> {
    axum::Router::new()
        .route("/api/runs/{id}", delete(delete_run))
        .route("/api/runs/{id}/samples", delete(drop_samples))
        .route("/api/runs/{id}/amendments", post(create_amendment))
}

/// `GET /api/runs?serial=SN&station=NAME`.
#[derive(Debug, Clone, Default, Deserialize, utoipa::IntoParams)]
pub struct ListQuery {
    /// Only the runs of the unit with this serial number.
    pub serial: Option<String>,
    /// Only the runs made by the station with this id (`--station-id`); a station
    /// that made none lists none.
    pub station: Option<String>,
}

/// The run's state as the API reports it (live while it is the active run).
pub async fn effective_state(state: &AppState, row: &RunRow) -> RunState {
    match state.runs.progress(row.id).await {
        Some(p) => p.state,
        None => row.state,
    }
}

/// A completed run's row, metadata and result (augmented), or 404/409.
pub async fn completed(
    state: &AppState,
    id: &str,
) -> Result<(RunRow, RunMetadata, RunResult), ApiError> {
    let id = parse_id(id)?;
    let row = state
        .store
        .run(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("run \"{id}\"")))?;
    let run_state = effective_state(state, &row).await;
    if run_state != RunState::Completed {
        return Err(ApiError::Conflict(format!(
            "run {id} is {run_state}; what it hands over exists once it is completed"
        )));
    }
    let stored = state.store.result(id).await?.ok_or_else(|| {
        ApiError::Internal(anyhow::anyhow!("run {id} completed without a result"))
    })?;
    let meta = state.store.metadata(id).await?;
    let result = super::served_result(stored, &meta);
    Ok((row, meta, result))
}

// ---------------------------------------------------------------------------------
// calibration.json

/// `calibration.json`: the file an INS loads (metres, from П).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct CalibrationFile {
    /// `imu-calibration/1` (a superset of `lever-arm-calibration/1`'s members).
    pub format: String,
    pub run: String,
    pub unit: super::Unit,
    /// When the run finished (UTC, RFC 3339).
    pub date: Option<String>,
    /// `instrument`: the instrument frame П of the unit's drawing.
    pub frame: String,
    pub accelerometers: Vec<CalibrationAccelerometer>,
    /// The error model in SI (null for a result solved before the model existed).
    pub model: Option<CalibrationModel>,
}

/// The error model as an INS applies it (docs/calibration-file.md): a sensor reads
/// `bias + scale_factor·(axis · x)`, x the specific force (m/s²) or inertial rate (rad/s).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct CalibrationModel {
    pub accelerometers: Vec<CalibrationSensor>,
    pub gyros: Vec<CalibrationSensor>,
}

/// One sensor of the model; a figure the plan did not observe is null.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct CalibrationSensor {
    pub index: u64,
    /// Accelerometers: m/s².
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bias_mps2: Option<Option<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bias_expanded_mps2: Option<Option<f64>>,
    /// Gyros: rad/s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bias_rps: Option<Option<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bias_expanded_rps: Option<Option<f64>>,
    /// s = 1 + scale_factor_ppm·1e-6 (dimensionless; 1 = perfect).
    pub scale_factor: Option<f64>,
    /// Expanded uncertainty of s (dimensionless).
    pub scale_factor_expanded: Option<f64>,
    /// Unit sensitive axis, instrument frame.
    pub axis: Option<[f64; 3]>,
    /// Half-angle of the 95 % cone about `axis`, rad.
    pub axis_cone95_rad: Option<f64>,
    pub coverage_factor: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct CalibrationAccelerometer {
    pub index: u64,
    /// Sensitive axis (unit vector, instrument frame).
    pub axis: [f64; 3],
    /// ρ from П, m.
    pub rho_m: [f64; 3],
    /// Expanded uncertainty of ρ, m (null: unobservable component).
    pub expanded_m: [Option<f64>; 3],
    pub coverage_factor: f64,
}

/// The calibration file of a completed lever-arm run's result.
pub fn calibration_file(row: &RunRow, meta: &RunMetadata, result: &Calibration) -> CalibrationFile {
    let accelerometers = result
        .accelerometers
        .iter()
        .map(|a| CalibrationAccelerometer {
            index: a.index as u64,
            axis: a.axis,
            rho_m: a.rho_mm.map(|v| v / 1000.0),
            expanded_m: a.expanded_mm.map(|u| u.map(|u| u / 1000.0)),
            coverage_factor: a.coverage_factor,
        })
        .collect();
    CalibrationFile {
        format: "imu-calibration/1".into(),
        run: row.id.to_string(),
        unit: meta.unit.clone().unwrap_or_default(),
        date: row.finished_at.clone(),
        frame: "instrument".into(),
        accelerometers,
        model: result.model.as_ref().map(calibration_model),
    }
}

/// `result.model` in the calibration file's SI members.
fn calibration_model(m: &calib_solver::model::ErrorModel) -> CalibrationModel {
    let rps = |v: Option<f64>| v.map(|v| v * std::f64::consts::PI / 648_000.0);
    CalibrationModel {
        accelerometers: m
            .accelerometers
            .iter()
            .map(|s| CalibrationSensor {
                bias_mps2: Some(s.bias.bias_mps2),
                bias_expanded_mps2: Some(s.bias.bias_expanded_mps2),
                ..calibration_sensor(s)
            })
            .collect(),
        gyros: m
            .gyros
            .iter()
            .map(|s| CalibrationSensor {
                bias_rps: Some(rps(s.bias.bias_dph)),
                bias_expanded_rps: Some(rps(s.bias.bias_expanded_dph)),
                ..calibration_sensor(s)
            })
            .collect(),
    }
}

/// The members an accelerometer and a gyro share in the file (SI); the bias members,
/// which differ by kind, left out (`None`) for the caller to set.
fn calibration_sensor<B>(s: &calib_solver::model::SensorModel<B>) -> CalibrationSensor {
    let ppm = |v: Option<f64>| v.map(|v| v * 1e-6);
    CalibrationSensor {
        index: s.index as u64,
        bias_mps2: None,
        bias_expanded_mps2: None,
        bias_rps: None,
        bias_expanded_rps: None,
        scale_factor: ppm(s.scale_factor_ppm).map(|v| 1.0 + v),
        scale_factor_expanded: ppm(s.scale_factor_expanded_ppm),
        axis: s.axis,
        axis_cone95_rad: s.axis_cone95_mrad.map(|v| v * 1e-3),
        coverage_factor: s.coverage_factor,
    }
}

#[utoipa::path(get, path = "/api/runs/{id}/calibration.json", params(("id" = String, Path)),
    responses((status = 200, description = "the file an INS loads (docs/calibration-file.md)", body = CalibrationFile),
        (status = 404, body = ErrorBody), (status = 409, description = "not completed, or a noise run (it has no calibration file)", body = ErrorBody)))]
pub async fn calibration_json(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let (row, meta, result) = completed(&state, &id).await?;
    let Some(calibration) = result.lever_arm() else {
        return Err(ApiError::Conflict(
            "a noise run has no calibration file: it measures the IMU's noise, not its lever \
             arms (its noise report is certificate.pdf, its figures the result JSON)"
                .into(),
        ));
    };
    let file = calibration_file(&row, &meta, &calibration.calibration);
    let body = serde_json::to_string_pretty(&file).map_err(anyhow::Error::from)?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/json".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"run-{}-calibration.json\"", row.id),
            ),
        ],
        body,
    )
        .into_response())
}

// ---------------------------------------------------------------------------------
// certificate.pdf

#[utoipa::path(get, path = "/api/runs/{id}/certificate.pdf", params(("id" = String, Path)),
    responses((status = 200, description = "the calibration certificate (a noise run: its noise report), issued the first time it is fetched and the same bytes ever after", content_type = "application/pdf"),
        (status = 404, body = ErrorBody), (status = 409, description = "not completed, or no certificate can be issued (the reason named: unit serial, model or operator missing)", body = ErrorBody)))]
pub async fn certificate_pdf(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let (row, meta, result) = completed(&state, &id).await?;
    let kind = row.kind;
    if state.store.pdf(row.id, 0).await?.is_none()
        && let Some(why) = crate::ledger::unavailable(kind, &meta)
    {
        return Err(ApiError::Conflict(why));
    }
    let input = document_input(&state, &row, &meta, &result, kind).await?;
    let doc_kind = doc_kind(kind);
    let approver = input.approver.clone();
    let pdf = crate::ledger::issue_or_get(&state, &row, doc_kind, approver, move |issue| {
        draw(input, issue)
    })
    .await?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/pdf".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("inline; filename=\"run-{}-certificate.pdf\"", row.id),
            ),
        ],
        pdf,
    )
        .into_response())
}

fn doc_kind(kind: crate::model::RunKind) -> &'static str {
    match kind {
        crate::model::RunKind::Noise => "noise_report",
        crate::model::RunKind::LeverArm => "certificate",
    }
}

/// What a run's document states, from the run as it is now.
async fn document_input(
    state: &AppState,
    row: &RunRow,
    meta: &RunMetadata,
    result: &RunResult,
    kind: crate::model::RunKind,
) -> Result<crate::certificate::CertificateInput, ApiError> {
    let events = state.store.events(row.id).await?;
    let fields = state.store.run_fields(row.id).await?;
    let mut input = crate::certificate::CertificateInput::new(row, meta, result, &events);
    input.lab = state.config.lab_config.as_ref().map(|l| l.config.clone());
    input.ambient_c = fields.ambient_c;
    input.approver = fields.approver;
    input.kind_is_lever_arm = kind == crate::model::RunKind::LeverArm;
    input.font_dir = state.config.font_dir.clone();
    Ok(input)
}

fn draw(
    mut input: crate::certificate::CertificateInput,
    issue: crate::ledger::Issue,
) -> anyhow::Result<Vec<u8>> {
    if issue.approver.is_some() {
        input.approver = issue.approver.clone();
    }
    input.issue = Some(issue);
    if input.kind_is_lever_arm {
        crate::certificate::render(&input)
    } else {
        crate::certificate::noise_report::render(&input)
    }
}

/// `POST /api/runs/{id}/amendments` (the record's, `crate::ledger`; here beside the
/// document it amends).
#[utoipa::path(post, path = "/api/runs/{id}/amendments", params(("id" = String, Path)),
    request_body = crate::ledger::routes::AmendmentRequest, security(("bearer" = [])),
    responses((status = 201, description = "the amendment issued: a new numbered document stating the one it replaces and why", body = crate::ledger::AmendmentView),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, description = "no certificate issued yet, or the run is not completed", body = ErrorBody),
        (status = 422, description = "no reason given, or a bad approver", body = ErrorBody)))]
pub async fn create_amendment(
    State(state): State<AppState>,
    Path(id): Path<String>,
    JsonBody(req): JsonBody<crate::ledger::routes::AmendmentRequest>,
) -> Result<Response, ApiError> {
    let reason = crate::ledger::routes::check_reason(&req.reason)?;
    let approver = super::clean_text("approver", &req.approver)?;
    let num = parse_id(&id)?;
    let index = amend(&state, &id, &reason, approver).await?;
    let issued = state.store.issued(num).await?;
    let view = crate::ledger::view(num, &issued)
        .and_then(|c| c.amendments.into_iter().find(|a| a.amendment == index))
        .ok_or_else(|| ApiError::Internal(anyhow::anyhow!("amendment {index} not stored")))?;
    let detail = format!(
        "amendment {} issued, replacing {}",
        view.number, view.amends
    );
    Ok(crate::ledger::routes::with_note(
        (StatusCode::CREATED, Json(view)).into_response(),
        crate::ledger::audit::AuditNote {
            run: Some(num),
            reason: Some(reason),
            detail: Some(detail),
        },
    ))
}

/// Issues the next amendment of run `id`'s document: drawn from the run as it is now,
/// stating the document it replaces and `reason`. Returns the amendment's index.
pub async fn amend(
    state: &AppState,
    id: &str,
    reason: &str,
    approver: Option<String>,
) -> Result<i64, ApiError> {
    let (row, meta, result) = completed(state, id).await?;
    let kind = row.kind;
    if let Some(why) = crate::ledger::unavailable(kind, &meta) {
        return Err(ApiError::Conflict(why));
    }
    let input = document_input(state, &row, &meta, &result, kind).await?;
    let approver = approver.or_else(|| input.approver.clone());
    crate::ledger::amend(state, &row, reason, approver, move |issue| {
        draw(input, issue)
    })
    .await
}

// ---------------------------------------------------------------------------------
// Repeatability

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Repeatability {
    pub serial: String,
    /// The unit's completed lever-arm runs, oldest first.
    pub runs: Vec<String>,
    pub accelerometers: Vec<RepeatabilityAccelerometer>,
    /// Each run's ρ and U per accelerometer (for a side-by-side view).
    pub per_run: Vec<RepeatabilityRun>,
    /// The station (`--station-id`) that made each of `runs`, by run id.
    pub run_stations: std::collections::BTreeMap<String, Option<String>>,
    /// The En numbers of each pair of `runs` made by different stations (older run
    /// first), per accelerometer both measured.
    pub en: Vec<RepeatabilityEn>,
}

/// How two stations' measurements of one accelerometer agree: En = (ρ_a − ρ_b) /
/// √(U_a² + U_b²) per component, U the expanded uncertainties (|En| ≤ 1: they agree
/// within their uncertainties, ISO/IEC 17043).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct RepeatabilityEn {
    /// Run a (the older), run b.
    pub runs: [String; 2],
    /// The stations of run a and run b.
    pub stations: [String; 2],
    /// The accelerometer's index.
    pub accelerometer: u64,
    /// En of x, y, z; null where either run's U of that component is null
    /// (unobservable) or both are zero.
    #[schema(required = true)]
    pub en: [Option<f64>; 3],
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RepeatabilityAccelerometer {
    pub index: u64,
    /// Mean of ρ (from П) over the runs, mm.
    pub mean_mm: [f64; 3],
    /// Sample standard deviation across runs, mm; null below 2 runs.
    pub std_mm: [Option<f64>; 3],
    /// Runs that measured this accelerometer.
    pub n: usize,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RepeatabilityRun {
    pub id: String,
    pub label: Option<String>,
    pub finished_at: Option<String>,
    /// `{index, rho_mm, expanded_mm}` per accelerometer, as the run's result states them.
    pub accelerometers: Vec<RepeatabilityRunAccelerometer>,
}

/// One accelerometer of one run in [`Repeatability::per_run`].
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RepeatabilityRunAccelerometer {
    pub index: u64,
    /// ρ from П, mm.
    pub rho_mm: [f64; 3],
    /// Expanded uncertainty of ρ, mm (null: unobservable component).
    #[schema(required = true)]
    pub expanded_mm: [Option<f64>; 3],
}

/// The En numbers of every pair of runs (in `per_run`'s order, older first) whose
/// stations are known and differ, per accelerometer both runs measured.
pub fn en_pairs(
    per_run: &[RepeatabilityRun],
    stations: &std::collections::BTreeMap<String, Option<String>>,
) -> Vec<RepeatabilityEn> {
    let station = |r: &RepeatabilityRun| stations.get(&r.id).cloned().flatten();
    let mut out = Vec::new();
    for (i, a) in per_run.iter().enumerate() {
        let Some(station_a) = station(a) else {
            continue;
        };
        for b in &per_run[i + 1..] {
            let Some(station_b) = station(b) else {
                continue;
            };
            if station_a == station_b {
                continue;
            }
            for acc_a in &a.accelerometers {
                let Some(acc_b) = b.accelerometers.iter().find(|x| x.index == acc_a.index) else {
                    continue;
                };
                let en: [Option<f64>; 3] = std::array::from_fn(|c| {
                    let (ua, ub) = (acc_a.expanded_mm[c]?, acc_b.expanded_mm[c]?);
                    let u = (ua * ua + ub * ub).sqrt();
                    (u > 0.0).then(|| (acc_a.rho_mm[c] - acc_b.rho_mm[c]) / u)
                });
                out.push(RepeatabilityEn {
                    runs: [a.id.clone(), b.id.clone()],
                    stations: [station_a.clone(), station_b.clone()],
                    accelerometer: acc_a.index,
                    en,
                });
            }
        }
    }
    out
}

/// Mean and sample standard deviation (n − 1) per component; std null below 2 values.
pub fn mean_std(values: &[[f64; 3]]) -> ([f64; 3], [Option<f64>; 3]) {
    let n = values.len();
    if n == 0 {
        return ([f64::NAN; 3], [None; 3]);
    }
    let mean: [f64; 3] =
        std::array::from_fn(|c| values.iter().map(|v| v[c]).sum::<f64>() / n as f64);
    let std = std::array::from_fn(|c| {
        (n >= 2).then(|| {
            let ss: f64 = values.iter().map(|v| (v[c] - mean[c]).powi(2)).sum();
            (ss / (n - 1) as f64).sqrt()
        })
    });
    (mean, std)
}

#[utoipa::path(get, path = "/api/units/{serial}/repeatability", params(("serial" = String, Path)),
    responses((status = 200, body = Repeatability), (status = 404, description = "no run names this serial", body = ErrorBody)))]
pub async fn repeatability(
    State(state): State<AppState>,
    Path(serial): Path<String>,
) -> Result<Json<Repeatability>, ApiError> {
    if !state.store.unit_known(&serial).await? {
        return Err(ApiError::NotFound(format!("unit with serial {serial:?}")));
    }
    let rows = state.store.unit_results(&serial).await?;
    let mut by_index: std::collections::BTreeMap<u64, Vec<[f64; 3]>> = Default::default();
    let mut per_run = Vec::with_capacity(rows.len());
    for r in &rows {
        let mut accs = Vec::new();
        for a in &r.result.accelerometers {
            let index = a.index as u64;
            by_index.entry(index).or_default().push(a.rho_mm);
            accs.push(RepeatabilityRunAccelerometer {
                index,
                rho_mm: a.rho_mm,
                expanded_mm: a.expanded_mm,
            });
        }
        per_run.push(RepeatabilityRun {
            id: r.id.to_string(),
            label: r.label.clone(),
            finished_at: r.finished_at.clone(),
            accelerometers: accs,
        });
    }
    let accelerometers = by_index
        .into_iter()
        .map(|(index, values)| {
            let (mean_mm, std_mm) = mean_std(&values);
            RepeatabilityAccelerometer {
                index,
                mean_mm,
                std_mm,
                n: values.len(),
            }
        })
        .collect();
    let run_stations = rows
        .iter()
        .map(|r| (r.id.to_string(), r.station_id.clone()))
        .collect();
    let en = en_pairs(&per_run, &run_stations);
    Ok(Json(Repeatability {
        serial,
        runs: rows.iter().map(|r| r.id.to_string()).collect(),
        accelerometers,
        per_run,
        run_stations,
        en,
    }))
}

// ---------------------------------------------------------------------------------
// Deleting

/// Gives the freed space back to the disk; the deletion itself is done and stays done
/// when this fails (logged: the pages are reused by later runs instead).
async fn reclaim(state: &AppState, id: i64) {
    match state.store.reclaim_space().await {
        Ok(pages) => tracing::info!(run = id, freed_pages = pages, "space given back"),
        Err(e) => tracing::warn!(run = id, error = %e, "deleted, but the space was not given back"),
    }
}

#[utoipa::path(delete, path = "/api/runs/{id}", params(("id" = String, Path)),
    security(("bearer" = [])),
    responses((status = 204, description = "run, steps, events, result and samples deleted"),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, description = "the run is active, has an issued certificate, or is a noise run a certificate cites (named)", body = ErrorBody)))]
pub async fn delete_run(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    let id = parse_id(&id)?;
    if state.store.run(id).await?.is_none() {
        return Err(ApiError::NotFound(format!("run \"{id}\"")));
    }
    // The record: an issued certificate, or a noise run one cites, is kept (retire it).
    if let Some(first) = state.store.issued(id).await?.first() {
        return Err(ApiError::Conflict(format!(
            "run {id} has an issued {} {}: an issued document is kept for ever; retire the \
             run instead (POST /api/runs/{id}/retire with a reason)",
            first.kind.replace('_', " "),
            first.number
        )));
    }
    let citing = state.store.citing(id).await?;
    if !citing.is_empty() {
        let list = citing
            .iter()
            .map(|(n, run)| format!("certificate {n} (run {run})"))
            .collect::<Vec<_>>()
            .join(", ");
        return Err(ApiError::Conflict(format!(
            "noise run {id} is cited by {list}: its noise model is part of that record; \
             retire the run instead (POST /api/runs/{id}/retire with a reason)"
        )));
    }
    // "Not active" and the run row's deletion under the run slot: a resume cannot
    // start the run in between. Its samples go afterwards (no run shows them any more).
    let deleted = state
        .runs
        .when_not_active(id, state.store.delete_run(id))
        .await
        .map_err(|id| {
            ApiError::Conflict(format!(
                "run {id} is active; abort it (or wait for it to end) before deleting it"
            ))
        })??;
    if !deleted {
        return Err(ApiError::NotFound(format!("run \"{id}\"")));
    }
    state.store.delete_samples(id).await?;
    reclaim(&state, id).await;
    tracing::info!(run = id, "run deleted");
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(delete, path = "/api/runs/{id}/samples", params(("id" = String, Path)),
    security(("bearer" = [])),
    responses((status = 204, description = "raw samples deleted; result, steps, log and certificate kept"),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, description = "the run is not completed", body = ErrorBody)))]
pub async fn drop_samples(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let num = parse_id(&id)?;
    let row = state
        .store
        .run(num)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("run \"{num}\"")))?;
    let run_state = effective_state(&state, &row).await;
    if run_state != RunState::Completed {
        return Err(ApiError::Conflict(format!(
            "run {num} is {run_state}; only a completed run's raw samples can be dropped \
             (its result must exist first)"
        )));
    }
    let n = state.store.delete_samples(num).await?;
    reclaim(&state, num).await;
    tracing::info!(run = num, samples = n, "raw samples dropped");
    // An audit event, outside the run's log (which an issued certificate never reads
    // again, and a later one must not state as part of the measurement).
    let mut response = StatusCode::NO_CONTENT.into_response();
    response
        .extensions_mut()
        .insert(crate::ledger::audit::AuditNote {
            run: Some(num),
            reason: None,
            detail: Some(format!(
                "{n} raw samples deleted; the result and any issued certificate are kept"
            )),
        });
    Ok(response)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An accelerometer of a run: its index, ρ and expanded U (mm).
    type Measured = (u64, [f64; 3], [Option<f64>; 3]);

    #[test]
    fn en_pairs_only_runs_of_different_stations_per_shared_accelerometer() {
        let run = |id: &str, accs: &[Measured]| RepeatabilityRun {
            id: id.into(),
            label: None,
            finished_at: None,
            accelerometers: accs
                .iter()
                .map(
                    |&(index, rho_mm, expanded_mm)| RepeatabilityRunAccelerometer {
                        index,
                        rho_mm,
                        expanded_mm,
                    },
                )
                .collect(),
        };
        let u = [Some(0.3), Some(0.4), None];
        let per_run = [
            run("1", &[(1, [10.0, 20.0, 30.0], u), (2, [0.0; 3], u)]),
            run("2", &[(1, [10.0, 20.5, 31.0], u)]),
            run(
                "3",
                &[(1, [9.0, 20.0, 30.0], [Some(0.4), Some(0.0), Some(1.0)])],
            ),
            run("4", &[(1, [0.0; 3], u)]),
        ];
        let stations = [
            ("1", Some("A")),
            ("2", Some("A")),
            ("3", Some("B")),
            ("4", None),
        ]
        .into_iter()
        .map(|(id, s)| (id.to_string(), s.map(str::to_string)))
        .collect();
        let en = en_pairs(&per_run, &stations);
        // Runs 1 and 2 share station A; run 4 has none; accelerometer 2 is run 1's only.
        let got: Vec<_> = en
            .iter()
            .map(|e| (e.runs.clone(), e.stations.clone(), e.accelerometer))
            .collect();
        let ab = || ["A".to_string(), "B".to_string()];
        assert_eq!(
            got,
            vec![
                (["1".into(), "3".into()], ab(), 1),
                (["2".into(), "3".into()], ab(), 1)
            ]
        );
        // (10 − 9)/√(0.3² + 0.4²) = 2; (20 − 20)/√(0.4² + 0²) = 0; z: run 1's U is null.
        // Run 2 against 3: (10 − 9)/0.5 = 2, (20.5 − 20)/0.4 = 1.25, null.
        for (e, want) in en
            .iter()
            .zip([[Some(2.0), Some(0.0), None], [Some(2.0), Some(1.25), None]])
        {
            for (got, want) in e.en.iter().zip(want) {
                match (*got, want) {
                    (Some(g), Some(w)) => assert!((g - w).abs() < 1e-12, "{e:?}"),
                    (g, w) => assert_eq!(g, w, "{e:?}"),
                }
            }
        }
    }

    #[test]
    fn mean_and_sample_std_across_runs() {
        let (m, s) = mean_std(&[[1.0, 2.0, 3.0], [3.0, 2.0, 5.0]]);
        assert_eq!(m, [2.0, 2.0, 4.0]);
        assert_eq!(s[0], Some(2f64.sqrt()));
        assert_eq!(s[1], Some(0.0));
        let (m, s) = mean_std(&[[1.0, 2.0, 3.0]]);
        assert_eq!(m, [1.0, 2.0, 3.0]);
        assert_eq!(s, [None; 3], "null below 2 runs");
    }
}
