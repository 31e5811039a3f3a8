//! The record's routes: amendments, retiring a run, the audit log.

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::Deserialize;
use utoipa::ToSchema;

use super::audit::AuditNote;
use super::store;
use crate::AppState;
use crate::api::{RunView, parse_id, run_view};
use crate::error::{ApiError, ErrorBody, JsonBody};
use crate::storage;

pub fn routes() -> axum::Router<AppState> {
    axum::Router::new()
        .route("/api/runs/{id}/amendments", post(create_amendment))
        .route(
            "/api/runs/{id}/amendments/{n}/certificate.pdf",
            get(amendment_pdf),
        )
        .route("/api/runs/{id}/retire", post(retire))
        .route("/api/audit", get(audit))
}

/// Longest reason accepted, characters.
pub const MAX_REASON: usize = 1000;

/// `POST /api/runs/{id}/retire` body.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RetireRequest {
    /// Why the run is withdrawn from use (kept with it and in the audit log).
    pub reason: String,
}

/// `POST /api/runs/{id}/amendments` body.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AmendmentRequest {
    /// What the amendment corrects and why (stated on it).
    pub reason: String,
    /// Who approves the amended certificate (default: the run's approver).
    pub approver: Option<String>,
}

fn check_reason(reason: &str) -> Result<String, ApiError> {
    let r = reason.trim();
    if r.is_empty() {
        return Err(ApiError::invalid(
            "reason",
            "reason must say why (it is kept on record)",
        ));
    }
    if r.chars().count() > MAX_REASON {
        return Err(ApiError::invalid(
            "reason",
            format!("reason must be at most {MAX_REASON} characters"),
        ));
    }
    if r.chars().any(|c| c.is_control() && c != '\n') {
        return Err(ApiError::invalid(
            "reason",
            "reason must not contain control characters",
        ));
    }
    Ok(r.to_string())
}

fn with_note(mut response: Response, note: AuditNote) -> Response {
    response.extensions_mut().insert(note);
    response
}

#[utoipa::path(post, path = "/api/runs/{id}/retire", params(("id" = String, Path)),
    request_body = RetireRequest, security(("bearer" = [])),
    responses((status = 200, description = "retired: hidden from listings, kept whole (its certificate and samples too)", body = RunView),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, description = "the run is active, or already retired", body = ErrorBody),
        (status = 422, description = "no reason given", body = ErrorBody)))]
pub async fn retire(
    State(state): State<AppState>,
    Path(id): Path<String>,
    JsonBody(req): JsonBody<RetireRequest>,
) -> Result<Response, ApiError> {
    let id = parse_id(&id)?;
    let reason = check_reason(&req.reason)?;
    if storage::run(&state.pool, id).await?.is_none() {
        return Err(ApiError::NotFound(format!("run \"{id}\"")));
    }
    let at = super::utc_now();
    let done = state
        .runs
        .when_not_active(id, store::retire(&state.pool, id, &at, &reason))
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
    Ok(with_note(
        body,
        AuditNote {
            run: Some(id),
            reason: Some(reason),
            detail: Some("run retired: hidden from listings, kept with its record".into()),
        },
    ))
}

#[utoipa::path(post, path = "/api/runs/{id}/amendments", params(("id" = String, Path)),
    request_body = AmendmentRequest, security(("bearer" = [])),
    responses((status = 201, description = "the amendment issued: a new numbered document stating the one it replaces and why", body = super::AmendmentView),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, description = "no certificate issued yet, or the run is not completed", body = ErrorBody),
        (status = 422, description = "no reason given, or a bad approver", body = ErrorBody)))]
pub async fn create_amendment(
    State(state): State<AppState>,
    Path(id): Path<String>,
    JsonBody(req): JsonBody<AmendmentRequest>,
) -> Result<Response, ApiError> {
    let reason = check_reason(&req.reason)?;
    let approver = crate::handover::clean_text("approver", &req.approver)?;
    let num = parse_id(&id)?;
    let index = crate::handover::routes::amend(&state, &id, &reason, approver).await?;
    let issued = store::issued(&state.pool, num).await?;
    let view = super::view(num, &issued)
        .and_then(|c| c.amendments.into_iter().find(|a| a.amendment == index))
        .ok_or_else(|| ApiError::Internal(anyhow::anyhow!("amendment {index} not stored")))?;
    let detail = format!(
        "amendment {} issued, replacing {}",
        view.number, view.amends
    );
    Ok(with_note(
        (StatusCode::CREATED, Json(view)).into_response(),
        AuditNote {
            run: Some(num),
            reason: Some(reason),
            detail: Some(detail),
        },
    ))
}

#[utoipa::path(get, path = "/api/runs/{id}/amendments/{n}/certificate.pdf",
    params(("id" = String, Path), ("n" = i64, Path, description = "the amendment, 1 for the first")),
    responses((status = 200, description = "the amendment's PDF, as issued", content_type = "application/pdf"),
        (status = 404, body = ErrorBody)))]
pub async fn amendment_pdf(
    State(state): State<AppState>,
    Path((id, n)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let id = parse_id(&id)?;
    let n: i64 = n
        .parse()
        .ok()
        .filter(|n| *n >= 1)
        .ok_or_else(|| ApiError::NotFound(format!("amendment {n:?} of run {id}")))?;
    let pdf = store::pdf(&state.pool, id, n)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("amendment {n} of run {id}")))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/pdf".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("inline; filename=\"run-{id}-amendment-{n}.pdf\""),
            ),
        ],
        pdf,
    )
        .into_response())
}

/// `GET /api/audit` query.
#[derive(Debug, Clone, Default, Deserialize, utoipa::IntoParams)]
pub struct AuditQuery {
    /// Only entries older than this entry id (paging back).
    pub before: Option<i64>,
    /// At most this many entries (default 200, at most 1000).
    pub limit: Option<i64>,
}

#[utoipa::path(get, path = "/api/audit", params(AuditQuery),
    responses((status = 200, description = "every mutating request, newest first", body = [store::AuditEntry])))]
pub async fn audit(
    State(state): State<AppState>,
    Query(q): Query<AuditQuery>,
) -> Result<Json<Vec<store::AuditEntry>>, ApiError> {
    let limit = q.limit.unwrap_or(200).clamp(1, 1000);
    Ok(Json(store::audit(&state.pool, q.before, limit).await?))
}
