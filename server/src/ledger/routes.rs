//! The record's routes: amendments, retiring a run, the audit log.

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde::Deserialize;
use utoipa::ToSchema;

use super::audit::AuditNote;
use crate::AppState;
use crate::error::{ApiError, ErrorBody, parse_id};

/// The record's reads (merged into the API's reads, `api::Access::Read`).
pub fn reads() -> axum::Router<AppState> {
    axum::Router::new()
        .route(
            "/api/runs/{id}/amendments/{n}/certificate.pdf",
            get(amendment_pdf),
        )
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

pub(crate) fn check_reason(reason: &str) -> Result<String, ApiError> {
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

pub(crate) fn with_note(mut response: Response, note: AuditNote) -> Response {
    response.extensions_mut().insert(note);
    response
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
    let pdf = state
        .store
        .pdf(id, n)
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
    responses((status = 200, description = "every mutating request, newest first", body = [crate::storage::AuditEntry])))]
pub async fn audit(
    State(state): State<AppState>,
    Query(q): Query<AuditQuery>,
) -> Result<Json<Vec<crate::storage::AuditEntry>>, ApiError> {
    let limit = q.limit.unwrap_or(200).clamp(1, 1000);
    Ok(Json(state.store.audit(q.before, limit).await?))
}
