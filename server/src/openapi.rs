//! The OpenAPI document of the REST API (utoipa), served at `/api/openapi.json`: every
//! body a named schema (the solver's types derive `ToSchema` behind its `openapi`
//! feature), string enums for states, the bearer scheme on mutating routes, the error
//! body with the statuses served. `tests/tests/openapi.rs` validates real responses
//! against it.
//!
//! Every body is the type its handler serves (the run's result: `model::result`'s
//! `RunResult`, `CalibrationResult`, `GoodnessOfFit`, the solver's `Calibration`); run
//! and step states and step kinds are the real enums (`crate::run`), named
//! `RunStateName`, `StepStateName`, `StepKindName` here. Left to describe by schema
//! only: a run's stored plan (`RunPlan`, until the plan is decoded to a typed value).

use axum::Json;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::openapi::{ContentBuilder, HttpMethod, RefOr, ResponseBuilder};
use utoipa::{Modify, OpenApi};

use crate::api;
use crate::api::Health;
use crate::station_view::StationView;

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
        api::station_events,
        api::list_runs,
        api::create_run,
        api::get_run,
        api::get_steps,
        api::get_log,
        api::run_events,
        api::get_result,
        api::samples_csv,
        api::samples_parquet,
        api::abort_run,
        api::resume_run,
        api::predict,
        crate::handover::routes::calibration_json,
        crate::handover::kalibr::kalibr_imu_yaml,
        crate::handover::routes::certificate_pdf,
        crate::handover::routes::repeatability,
        crate::handover::routes::delete_run,
        crate::handover::routes::drop_samples,
        crate::planning::design,
        crate::planning::unit_noise,
        crate::handover::routes::create_amendment,
        crate::ledger::routes::amendment_pdf,
        api::retire,
        crate::ledger::routes::audit,
    ),
    components(schemas(
        api::CreateRun,
        api::PredictRequest,
        api::RunView,
        api::ProgressEvent,
        api::RunSummary,
        api::ProgressView,
        api::StepView,
        crate::error::ErrorBody,
        crate::storage::EventRow,
        calib_solver::Calibration,
        crate::model::result::CalibrationResult,
        crate::model::result::GoodnessOfFit,
        crate::model::result::RunResult,
        calib_solver::acceptance::Criterion,
        calib_solver::acceptance::Acceptance,
        calib_solver::acceptance::ComponentVerdict,
        calib_solver::acceptance::Verdict,
        calib_solver::acceptance::FitCheck,
        calib_solver::acceptance::FitConsistency,
        calib_solver::Prediction,
        // `SensorModel<B>` flattens its bias member: the two kinds are referenced by name.
        calib_solver::model::AccelerometerBias,
        calib_solver::model::GyroBias,
        calib_solver::NoiseModel,
        calib_solver::TypeBInputs,
        calib_solver::TableGeometry,
        Health,
        StationView,
        crate::model::RunState,
        crate::model::StepKind,
        crate::model::StepState,
        crate::model::RunKind,
        crate::handover::Unit,
        crate::handover::RunMetadata,
        crate::handover::routes::CalibrationFile,
        crate::handover::routes::CalibrationModel,
        crate::handover::routes::CalibrationSensor,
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
        crate::model::RunPlan,
        crate::model::NoisePlan,
        crate::model::NoiseKind,
        crate::model::EventKind,
        crate::model::result::NoiseResult,
        crate::model::result::NoiseAccelerometer,
        crate::model::result::NoiseGyro,
        crate::model::result::AllanPointUg,
        crate::model::result::AllanPointDegH,
        calib_solver::design::Limiting,
        calib_solver::design::Shares,
        calib_solver::design::DefaultComparison,
        crate::handover::routes::RepeatabilityRunAccelerometer,
        crate::handover::routes::RepeatabilityEn,
        crate::ledger::CertificateView,
        crate::ledger::AmendmentView,
        crate::ledger::Retired,
        crate::storage::AuditEntry,
        crate::ledger::routes::RetireRequest,
        crate::ledger::routes::AmendmentRequest,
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
/// `application/json`, `400` for a duplicated security header; `401` on `/api/*`
/// (`--read-token`); `500` (the generic error body) wherever a handler can fail inside and
/// `503` for a named storage failure. `POST /api/table/stop` gets none of the guard's. Added to each operation so no route's list can forget them.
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
                if path == "/api/table/stop" {
                    // STOP is never refused by the guard (only the token applies).
                    continue;
                }
                responses.entry("400".into()).or_insert_with(|| {
                    RefOr::T(answer(
                        "refused by the guard: Host, Origin, Content-Type, Sec-Fetch-Site \
                         or Authorization given more than once (named); or a malformed body",
                    ))
                });
                if path.starts_with("/api/") {
                    responses.entry("401".into()).or_insert_with(|| {
                        RefOr::T(answer(
                            "missing or wrong bearer token (reads too, with --read-token)",
                        ))
                    });
                }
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
                    responses.entry("503".into()).or_insert_with(|| {
                        RefOr::T(answer(
                            "storage: the database failed (disk full, I/O error), named; or \
                             a device is disconnected",
                        ))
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
