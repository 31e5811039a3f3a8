//! The audit log: every mutating request (`POST`, `PUT`, `PATCH`, `DELETE`, except the
//! computations `POST /api/plan/predict` and `/api/plan/design`) is written to the
//! `audit` table with who sent it, when, what, the answer's status and the reason given.
//!
//! One layer, outermost (so the guard's and the token check's refusals are recorded
//! too). The request is carried out in a task of its own and its entry written before
//! the answer goes out: a client that hangs up mid-request neither cancels what it asked
//! for half-way nor loses the entry, and an answer received means the entry is on disk.
//! A handler adds the reason, the run and what it did as an [`AuditNote`] extension
//! of its response. An entry the database refuses (disk full) is kept in memory and
//! written with the next one.

use axum::extract::{Request, State};
use axum::http::{HeaderMap, Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use crate::AppState;
use crate::storage::{NewAudit, Store};

/// What a handler tells the audit log about the request it answered.
#[derive(Debug, Clone, Default)]
pub struct AuditNote {
    pub run: Option<i64>,
    pub reason: Option<String>,
    pub detail: Option<String>,
}

/// Entries the database refused, written before the next one.
static PENDING: std::sync::Mutex<Vec<NewAudit>> = std::sync::Mutex::new(Vec::new());

/// Longest path recorded, bytes (a foreign request's path is the sender's to choose).
const MAX_PATH: usize = 512;

pub fn is_mutating(method: &Method, path: &str) -> bool {
    !matches!(*method, Method::GET | Method::HEAD | Method::OPTIONS)
        && path != "/api/plan/predict"
        && path != "/api/plan/design"
}

/// `token` when the request carries the station's bearer token, else `page` when a
/// browser on the station's own page sent it, else `anonymous`.
pub fn who(state: &AppState, headers: &HeaderMap) -> &'static str {
    if let Some(token) = state.config.api_token.as_deref() {
        let given = headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| {
                let (scheme, t) = v.trim_start().split_once(' ')?;
                scheme.eq_ignore_ascii_case("bearer").then(|| t.trim())
            });
        if given.is_some_and(|g| {
            g.len() == token.len()
                && g.bytes()
                    .zip(token.bytes())
                    .fold(0u8, |a, (x, y)| a | (x ^ y))
                    == 0
        }) {
            return "token";
        }
    }
    let same_origin = headers
        .get("sec-fetch-site")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v == "same-origin");
    if same_origin || headers.contains_key(header::ORIGIN) {
        "page"
    } else {
        "anonymous"
    }
}

/// The run a path names (`/api/runs/{id}…`).
fn run_of(path: &str) -> Option<i64> {
    let rest = path.strip_prefix("/api/runs/")?;
    let id = rest.split('/').next()?;
    crate::error::parse_id(id).ok()
}

fn clip(s: &str, max: usize) -> String {
    if s.len() <= max {
        return s.to_string();
    }
    let mut end = max;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &s[..end])
}

/// The audit layer (`axum::middleware::from_fn_with_state`).
pub async fn layer(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let path = req.uri().path().to_string();
    if !is_mutating(req.method(), &path) {
        return next.run(req).await;
    }
    let at = super::utc_now();
    let who = who(&state, req.headers()).to_string();
    let method = req.method().to_string();
    let store = state.store.clone();
    let task = tokio::spawn(async move {
        let response = next.run(req).await;
        let note = response
            .extensions()
            .get::<AuditNote>()
            .cloned()
            .unwrap_or_default();
        let entry = NewAudit {
            at,
            who,
            method,
            run: note.run.or_else(|| run_of(&path)),
            path: clip(&path, MAX_PATH),
            status: response.status().as_u16(),
            reason: note.reason,
            detail: note.detail,
        };
        write(&store, entry).await;
        response
    });
    match task.await {
        Ok(r) => r,
        Err(e) => {
            tracing::error!(error = %e, "a request's task failed");
            crate::error::ApiError::Internal(anyhow::anyhow!("the request's task failed: {e}"))
                .into_response()
        }
    }
}

/// Writes `entry` (after any the database refused before).
async fn write(store: &Store, entry: NewAudit) {
    let mut queue = std::mem::take(&mut *PENDING.lock().unwrap_or_else(|p| p.into_inner()));
    queue.push(entry);
    let mut left = Vec::new();
    for e in queue {
        if !left.is_empty() {
            left.push(e);
            continue;
        }
        if let Err(err) = store.insert_audit(&e).await {
            tracing::error!(error = %err, entry = ?e, "audit entry not written yet (kept, retried with the next)");
            left.push(e);
        }
    }
    if !left.is_empty() {
        let mut p = PENDING.lock().unwrap_or_else(|p| p.into_inner());
        left.append(&mut p);
        *p = left;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutating_requests_and_their_runs() {
        assert!(is_mutating(&Method::POST, "/api/table/stop"));
        assert!(is_mutating(&Method::DELETE, "/api/runs/3"));
        assert!(!is_mutating(&Method::GET, "/api/runs/3"));
        assert!(!is_mutating(&Method::POST, "/api/plan/predict"));
        assert_eq!(run_of("/api/runs/12/retire"), Some(12));
        assert_eq!(run_of("/api/runs/012"), None);
        assert_eq!(run_of("/api/table/stop"), None);
        assert_eq!(clip("ab", 5), "ab");
        assert_eq!(clip("abcdef", 3), "abc…");
    }
}
