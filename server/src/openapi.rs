//! The OpenAPI document of the REST API (utoipa), served at `/api/openapi.json`: every
//! body a named schema (the solver's types derive `ToSchema` behind its `openapi`
//! feature), string enums for states, the bearer scheme on mutating routes, the error
//! body with the statuses served. `tests/tests/openapi.rs` validates real responses
//! against it.
//!
//! The station view is built as JSON elsewhere; the schema-only types below describe it
//! (what is served, field by field). Run and step states and step kinds are the real
//! enums (`crate::run`), named `RunStateName`, `StepStateName`, `StepKindName` here.

#![allow(dead_code)] // schema-only types: described, never built

use axum::Json;
use serde::Serialize;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::{ContentBuilder, HttpMethod, RefOr, ResponseBuilder};
use utoipa::{Modify, OpenApi, ToSchema};

use crate::api;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "Turntable calibration station",
        description = "Lever-arm calibration of an IMU's accelerometers on a three-axis table."
    ),
    modifiers(&BearerScheme),
    paths(
        api::healthz,
        api::station,
        api::list_runs,
        api::create_run,
        api::get_run,
        api::get_steps,
        api::get_log,
        api::run_events,
        api::get_result,
        api::samples_csv,
        api::abort_run,
        api::resume_run,
        api::predict,
        crate::handover::routes::calibration_json,
        crate::handover::routes::certificate_pdf,
        crate::handover::routes::repeatability,
        crate::handover::routes::delete_run,
        crate::handover::routes::drop_samples,
        crate::planning::design,
        crate::planning::unit_noise,
    ),
    components(schemas(
        api::CreateRun,
        api::PredictRequest,
        api::RunView,
        api::RunSummary,
        api::ProgressView,
        api::StepView,
        crate::error::ErrorBody,
        crate::storage::EventRow,
        calib_solver::Calibration,
        CalibrationResult,
        GoodnessOfFit,
        calib_solver::acceptance::Criterion,
        calib_solver::acceptance::Acceptance,
        calib_solver::acceptance::ComponentVerdict,
        calib_solver::acceptance::Verdict,
        calib_solver::acceptance::FitCheck,
        calib_solver::acceptance::FitConsistency,
        calib_solver::Prediction,
        calib_solver::NoiseModel,
        calib_solver::TypeBInputs,
        calib_solver::TableGeometry,
        Health,
        StationView,
        crate::run::RunState,
        crate::run::StepKind,
        crate::run::StepState,
        crate::handover::Unit,
        crate::handover::RunMetadata,
        crate::handover::routes::CalibrationFile,
        crate::handover::routes::CalibrationAccelerometer,
        crate::handover::routes::Repeatability,
        crate::handover::routes::RepeatabilityAccelerometer,
        crate::handover::routes::RepeatabilityRun,
        crate::planning::DesignRequest,
        crate::planning::DesignResponse,
        crate::planning::NoiseInput,
        crate::planning::NoiseUsed,
        crate::planning::UnitNoise,
        crate::planning::PredictResponse,
        crate::planning::RunPlan,
        crate::planning::NoisePlan,
        crate::planning::RunResult,
        crate::planning::NoiseResult,
        crate::planning::NoiseAccelerometer,
        crate::planning::NoiseGyro,
        crate::planning::AllanPointUg,
        crate::planning::AllanPointDegH,
        calib_solver::design::Limiting,
        calib_solver::design::Shares,
        calib_solver::design::DefaultComparison,
        crate::handover::routes::RepeatabilityRunAccelerometer,
    ))
)]
pub struct ApiDoc;

/// The security scheme named by the mutating routes' `security(("bearer" = []))`.
pub const BEARER: &str = "bearer";

struct BearerScheme;

impl Modify for BearerScheme {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            BEARER,
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "`Authorization: Bearer <token>` on every mutating request when the \
                         station runs with `--api-token`; without it, none is asked.",
                    ))
                    .build(),
            ),
        );
    }
}

/// What the HTTP guard (`guard.rs`) answers before any handler runs, on every route:
/// `403` for a rebound `Host` (any method) or a foreign `Origin`/`Sec-Fetch-Site`
/// (mutating methods), `415` for a mutating request whose body is not
/// `application/json`; and `500` (the generic error body) wherever a handler can fail
/// inside. Added to each operation so no route's list can forget them.
struct GuardAnswers;

impl Modify for GuardAnswers {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let error = || {
            ContentBuilder::new()
                .schema(Some(RefOr::Ref(utoipa::openapi::Ref::from_schema_name(
                    "ErrorBody",
                ))))
                .build()
        };
        let answer = |description: &str| {
            ResponseBuilder::new()
                .description(description)
                .content("application/json", error())
                .build()
        };
        for (path, item) in openapi.paths.paths.iter_mut() {
            let ops = [
                (HttpMethod::Get, &mut item.get),
                (HttpMethod::Post, &mut item.post),
                (HttpMethod::Delete, &mut item.delete),
                (HttpMethod::Put, &mut item.put),
                (HttpMethod::Patch, &mut item.patch),
            ];
            for (method, op) in ops {
                let Some(op) = op.as_mut() else { continue };
                let mutating = method != HttpMethod::Get;
                let responses = &mut op.responses.responses;
                responses.entry("403".into()).or_insert_with(|| {
                    RefOr::T(answer(if mutating {
                        "refused by the guard: a foreign Origin or Sec-Fetch-Site: \
                         cross-site, or a Host that is not the station's"
                    } else {
                        "refused by the guard: a Host that is not the station's"
                    }))
                });
                if mutating {
                    responses.entry("415".into()).or_insert_with(|| {
                        RefOr::T(answer(
                            "refused by the guard: a body whose Content-Type is not \
                             application/json",
                        ))
                    });
                }
                if path != "/healthz" {
                    responses.entry("500".into()).or_insert_with(|| {
                        RefOr::T(answer("internal error (details in the station's log)"))
                    });
                }
            }
        }
    }
}

pub async fn openapi_json() -> Json<utoipa::openapi::OpenApi> {
    Json(document())
}

/// The whole document: [`ApiDoc`] with the table routes merged in, and the guard's
/// answers on every operation (also the merged ones).
pub fn document() -> utoipa::openapi::OpenApi {
    let mut doc = ApiDoc::openapi();
    doc.merge(crate::table_api::TableApiDoc::openapi());
    GuardAnswers.modify(&mut doc);
    optional_bodies(&mut doc);
    doc
}

/// A request body whose schema requires no member may be left out: an empty body is
/// every field's default (`error::JsonBody`).
fn optional_bodies(doc: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::{Required, schema::Schema};
    let schemas = doc
        .components
        .as_ref()
        .map(|c| c.schemas.clone())
        .unwrap_or_default();
    let all_optional = |name: &str| matches!(schemas.get(name), Some(RefOr::T(Schema::Object(o))) if o.required.is_empty());
    for item in doc.paths.paths.values_mut() {
        for op in [&mut item.post, &mut item.put, &mut item.patch] {
            let Some(body) = op.as_mut().and_then(|o| o.request_body.as_mut()) else {
                continue;
            };
            let optional = body.content.values().all(|c| {
                matches!(&c.schema, Some(RefOr::Ref(r))
                    if all_optional(r.ref_location.trim_start_matches("#/components/schemas/")))
            });
            if optional {
                body.required = Some(Required::False);
            }
        }
    }
}

/// `GET /api/runs/{id}/result`: the solver's [`calib_solver::Calibration`] with what the
/// handover adds (`handover::augment_result`).
#[derive(Serialize, ToSchema)]
pub struct CalibrationResult {
    #[serde(flatten)]
    calibration: calib_solver::Calibration,
    /// The verdict by ILAC-G8's guarded rule; present when the run has an acceptance
    /// criterion.
    #[schema(nullable = false)]
    #[serde(skip_serializing_if = "Option::is_none")]
    acceptance: Option<calib_solver::acceptance::Acceptance>,
    /// The χ² check of each accelerometer's fit in numbers and words; present when the
    /// fit has χ² figures.
    #[schema(nullable = false)]
    #[serde(skip_serializing_if = "Option::is_none")]
    goodness_of_fit: Option<GoodnessOfFit>,
}

/// The result's `goodness_of_fit`.
#[derive(Serialize, ToSchema)]
pub struct GoodnessOfFit {
    /// One sentence over every accelerometer.
    summary: String,
    /// Below this p-value the residuals are too large for the stated noise.
    p_low: f64,
    /// Above this p-value the residuals are suspiciously small.
    p_high: f64,
    accelerometers: Vec<calib_solver::acceptance::FitCheck>,
}

/// `GET /healthz`.
#[derive(ToSchema)]
pub struct Health {
    /// Always `ok`.
    status: String,
}

/// `GET /api/station`: the devices, their connection and counters, the active run.
#[derive(ToSchema)]
pub struct StationView {
    /// The built-in simulated table and IMU are in use.
    simulated: bool,
    /// Id of the active run; null when none is.
    #[schema(required = true)]
    active_run: Option<String>,
    table: TableView,
    imu: ImuView,
    /// The table wiring in force (`--table-geometry`).
    geometry: calib_solver::TableGeometry,
}

#[derive(ToSchema)]
pub struct TableView {
    /// `sim` or `serial:PATH[?baud=N]`.
    spec: String,
    connected: bool,
    /// The controller's `*IDN?` answer.
    #[schema(required = true)]
    identity: Option<String>,
    /// The last error reply or failed wait, as text.
    #[schema(required = true)]
    error: Option<String>,
    /// Controller axes 1, 2, 3.
    axes: Vec<AxisView>,
    /// Controller angles of axes 1, 2, 3 where a completed run and
    /// `POST /api/table/park` leave the table (`--park-deg`).
    park_deg: [f64; 3],
}

/// One controller axis as last read (null until the controller answered).
#[derive(ToSchema)]
pub struct AxisView {
    /// 1..3.
    axis: u8,
    #[schema(required = true)]
    angle_deg: Option<f64>,
    #[schema(required = true)]
    rate_dps: Option<f64>,
    /// The status byte (table-protocol.md).
    #[schema(required = true)]
    status: Option<u8>,
    #[schema(required = true)]
    mode: Option<AxisMode>,
    #[schema(required = true)]
    enabled: Option<bool>,
    #[schema(required = true)]
    in_position: Option<bool>,
    #[schema(required = true)]
    at_rate: Option<bool>,
    #[schema(required = true)]
    moving: Option<bool>,
    #[schema(required = true)]
    fault: Option<bool>,
}

#[derive(ToSchema)]
pub enum AxisMode {
    #[schema(rename = "POS")]
    Pos,
    #[schema(rename = "RATE")]
    Rate,
}

#[derive(ToSchema)]
pub struct ImuView {
    /// `sim` or `serial:PATH[?baud=N]`.
    spec: String,
    connected: bool,
    /// Why the IMU stream is not delivering (disconnected, silent, rejected frames);
    /// null while it is.
    #[schema(required = true)]
    error: Option<String>,
    format: ImuFormatName,
    /// The sample clock, Hz.
    rate_hz: f64,
    gyro: GyroWordsName,
    /// Index of the newest sample seen; null before the first.
    #[schema(required = true)]
    last_index: Option<u64>,
    /// The newest sample; null before the first.
    #[schema(required = true)]
    live: Option<LiveSample>,
    counters: ImuCounters,
}

#[derive(ToSchema)]
#[schema(rename_all = "snake_case")]
pub enum ImuFormatName {
    Kvh1750a,
    Vnimu,
}

/// KVH gyro words: delta angles (rad) or rates (rad/s).
#[derive(ToSchema)]
#[schema(rename_all = "snake_case")]
pub enum GyroWordsName {
    Delta,
    Rate,
}

/// One decoded IMU sample (also the `live` member of SSE `progress` events).
#[derive(ToSchema)]
pub struct LiveSample {
    index: u64,
    accel_mps2: [f64; 3],
    gyro_radps: [f64; 3],
    temperature_c: f64,
}

/// The IMU reader's counters (also the `counters` member of SSE `progress` events).
#[derive(ToSchema)]
pub struct ImuCounters {
    /// Samples accepted.
    frames: u64,
    /// Frames or lines that failed a check (sum of `rejected_by_reason`).
    rejected: u64,
    rejected_by_reason: RejectedByReason,
    /// Sample-clock slots with no frame.
    lost: u64,
    skipped_headers: u64,
    device_errors: u64,
    discarded_bytes: u64,
    /// Times the reader found the sample channel full and had to wait.
    consumer_full: u64,
    /// The stream ended.
    disconnected: bool,
}

#[derive(ToSchema)]
pub struct RejectedByReason {
    crc: u64,
    checksum: u64,
    parse: u64,
    invalid: u64,
}
