//! The OpenAPI document of the REST API (utoipa), served at `/api/openapi.json`.

use axum::Json;
use utoipa::OpenApi;

use crate::api;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "Turntable calibration station",
        description = "Lever-arm calibration of an IMU's accelerometers on a three-axis table."
    ),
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
        crate::planning::DesignRequest,
        crate::planning::DesignResponse,
        crate::planning::NoiseInput,
        crate::planning::NoiseUsed,
        crate::planning::UnitNoise,
        crate::run_meta::UnitInfo,
    ))
)]
pub struct ApiDoc;

pub async fn openapi_json() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}
