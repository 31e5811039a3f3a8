//! The OpenAPI document of the REST API (utoipa), served at `/api/openapi.json`: every
//! body a named schema (the solver's types derive `ToSchema` behind its `openapi`
//! feature), string enums for states, the bearer scheme on mutating routes, the error
//! body with the statuses served. `tests/tests/openapi.rs` validates real responses
//! against it.
//!
//! The station view and the run/step state names are built as JSON or strings
//! elsewhere; the schema-only types below describe them (what is served, field by field).

#![allow(dead_code)] // schema-only types: described, never built

use axum::Json;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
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
        calib_solver::Prediction,
        calib_solver::NoiseModel,
        calib_solver::TypeBInputs,
        calib_solver::TableGeometry,
        Health,
        StationView,
        RunStateName,
        StepKindName,
        StepStateName,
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

pub async fn openapi_json() -> Json<utoipa::openapi::OpenApi> {
    let mut doc = ApiDoc::openapi();
    doc.merge(crate::table_api::TableApiDoc::openapi());
    Json(doc)
}

/// `GET /healthz`.
#[derive(ToSchema)]
pub struct Health {
    /// Always `ok`.
    status: String,
}

/// A run's state (service-contract.md).
#[derive(ToSchema)]
#[schema(rename_all = "snake_case")]
pub enum RunStateName {
    Pending,
    Running,
    Solving,
    Completed,
    Failed,
    Aborted,
    Interrupted,
}

/// What a step measures: one static azimuth, or the rotation of a position.
#[derive(ToSchema)]
#[schema(rename_all = "snake_case")]
pub enum StepKindName {
    Static,
    Rotation,
}

/// A step's state.
#[derive(ToSchema)]
#[schema(rename_all = "snake_case")]
pub enum StepStateName {
    Pending,
    Running,
    Done,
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
