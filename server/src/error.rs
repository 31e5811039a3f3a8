//! The HTTP edge's shared vocabulary: its one error type (each variant is one status;
//! the body is `{"error": "<words>", "field": "<name or null>"}`; internal errors are
//! logged and answered with a generic message, never leaked), the JSON body extractor
//! and the run id of a path. It imports only what lies below the edge (`model`,
//! `storage`), so every module with routes may use it; the run's refusals are mapped
//! to statuses where the run is called (`impl From<RunError> for ApiError`, `api`).

use axum::Json;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The request is well-formed but invalid; `field` names what is wrong.
    #[error("{message}")]
    Invalid {
        field: Option<String>,
        message: String,
    },
    /// The body is not the JSON the endpoint takes.
    #[error("{0}")]
    BadRequest(String),
    #[error("request body too large: {0}")]
    TooLarge(String),
    #[error("{0} not found")]
    NotFound(String),
    /// The request conflicts with the station's state (a run active, not completed…).
    #[error("{0}")]
    Conflict(String),
    #[error("missing or wrong bearer token")]
    Unauthorized,
    /// A device the request needs is disconnected (named in the message).
    #[error("{0}")]
    Unavailable(String),
    /// The database refused or failed (disk full, I/O error, file gone): `503` naming
    /// the storage and the reason, never a bare `500`.
    #[error("storage: {0}")]
    Storage(String),
    /// A stored value this version cannot read (a run's result that does not decode):
    /// `500` naming the run and what failed (never the generic internal words).
    #[error("{0}")]
    Unreadable(String),
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

impl ApiError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        ApiError::Invalid {
            field: Some(field.into()),
            message: message.into(),
        }
    }

    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::Invalid { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Unavailable(_) | ApiError::Storage(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(e) if storage_cause(e).is_some() => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Unreadable(_) | ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }
}

/// A validator's refusal naming the field: `422`.
impl From<crate::model::FieldError> for ApiError {
    fn from(e: crate::model::FieldError) -> Self {
        ApiError::Invalid {
            field: e.field,
            message: e.message,
        }
    }
}

/// Run ids in paths are canonical decimals: `1`, never `01`, `+1` or ` 1` (404
/// otherwise). Every route taking `{id}` parses it here.
pub fn parse_id(id: &str) -> Result<i64, ApiError> {
    let canonical = !id.is_empty()
        && id.bytes().all(|b| b.is_ascii_digit())
        && (id == "0" || !id.starts_with('0'));
    match id.parse::<i64>() {
        Ok(v) if canonical => Ok(v),
        _ => Err(ApiError::NotFound(format!(
            "run {id:?} (run ids are decimal numbers without sign or leading zeros)"
        ))),
    }
}

impl From<crate::storage::StorageError> for ApiError {
    fn from(e: crate::storage::StorageError) -> Self {
        if let crate::storage::StorageError::UnreadableResult { .. } = e {
            tracing::error!(error = %e, "unreadable stored result");
            return ApiError::Unreadable(e.to_string());
        }
        tracing::error!(error = %e, "storage error");
        ApiError::Storage(e.to_string())
    }
}

/// The storage failure behind an internal error, if that is what it is.
fn storage_cause(e: &anyhow::Error) -> Option<String> {
    e.chain().find_map(|c| {
        if c.downcast_ref::<crate::storage::StorageError>().is_some() {
            Some(c.to_string())
        } else {
            None
        }
    })
}

/// The error body (also used in the OpenAPI document).
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: String,
    /// The offending field's JSON path (422), null otherwise.
    #[schema(required = true)]
    pub field: Option<String>,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let body = match &self {
            ApiError::Internal(e) => match storage_cause(e) {
                Some(cause) => {
                    tracing::error!(error = ?e, "storage error");
                    ErrorBody {
                        error: format!("storage: {cause}"),
                        field: None,
                    }
                }
                None => {
                    tracing::error!(error = ?e, "internal error");
                    ErrorBody {
                        error: "internal error (see the station's log)".into(),
                        field: None,
                    }
                }
            },
            ApiError::Invalid { field, message } => ErrorBody {
                error: message.clone(),
                field: field.clone(),
            },
            other => ErrorBody {
                error: other.to_string(),
                field: None,
            },
        };
        let mut resp = (status, Json(body)).into_response();
        if status == StatusCode::UNAUTHORIZED {
            resp.headers_mut().insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer"),
            );
        }
        resp
    }
}

/// JSON body extractor whose rejections use [`ApiError`] (naming the problem, with the
/// JSON path where serde gives one).
pub struct JsonBody<T>(pub T);

impl<S, T> axum::extract::FromRequest<S> for JsonBody<T>
where
    T: serde::de::DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: axum::extract::Request, state: &S) -> Result<Self, ApiError> {
        let bytes = axum::body::Bytes::from_request(req, state)
            .await
            .map_err(|e| match e.status() {
                StatusCode::PAYLOAD_TOO_LARGE => ApiError::TooLarge(e.body_text()),
                _ => ApiError::BadRequest(e.body_text()),
            })?;
        if bytes.iter().all(u8::is_ascii_whitespace) {
            // An empty body means "every field default".
            return serde_json::from_str("{}")
                .map(JsonBody)
                .map_err(|e| ApiError::BadRequest(format!("empty body: {e}")));
        }
        // A body is one JSON object: serde would also read a struct from an array
        // (`[1]` as `{"axis": 1}`) or `null`.
        match bytes.iter().find(|b| !b.is_ascii_whitespace()) {
            Some(b'{') => {}
            Some(first) => {
                let what = match first {
                    b'[' => "an array",
                    b'n' => "null",
                    b'"' => "a string",
                    b't' | b'f' => "a boolean",
                    b'-' | b'0'..=b'9' => "a number",
                    _ => "not JSON",
                };
                return Err(ApiError::Invalid {
                    field: None,
                    message: format!(
                        "the request body must be a JSON object ({{\"field\": value, …}}), got {what}"
                    ),
                });
            }
            None => unreachable!("a body of whitespace is handled above"),
        }
        let de = &mut serde_json::Deserializer::from_slice(&bytes);
        match serde_path_to_error::deserialize(&mut *de) {
            Ok(v) => match de.end() {
                Ok(()) => {
                    // Text fields never carry control characters (NUL, CR, LF, TAB, ESC,
                    // DEL, C1): they end up in logs, certificates and CSV files.
                    let value: serde_json::Value = serde_json::from_slice(&bytes)
                        .map_err(|e| ApiError::BadRequest(format!("malformed JSON: {e}")))?;
                    if let Some((path, c)) = control_character(&value, &mut String::new()) {
                        let field = if path.is_empty() {
                            ".".to_string()
                        } else {
                            path
                        };
                        return Err(ApiError::Invalid {
                            message: format!(
                                "{field}: control character U+{:04X} refused in a text field",
                                c as u32
                            ),
                            field: Some(field),
                        });
                    }
                    Ok(JsonBody(v))
                }
                // `{"label": "x"} garbage`: one JSON value, nothing after it.
                Err(e) => Err(ApiError::BadRequest(format!(
                    "malformed JSON: {e} after the body's JSON value"
                ))),
            },
            Err(err) => {
                let path = err.path().to_string();
                let inner = err.into_inner();
                if inner.is_data() {
                    Err(ApiError::Invalid {
                        field: (path != ".").then_some(path.clone()),
                        message: format!("{path}: {inner}"),
                    })
                } else {
                    Err(ApiError::BadRequest(format!("malformed JSON: {inner}")))
                }
            }
        }
    }
}

/// The first string (or member name) in `v` holding a control character (Unicode Cc:
/// C0, DEL, C1), with its path as serde_path_to_error writes it (`unit.serial`,
/// `plan.positions[0]`).
fn control_character(v: &serde_json::Value, path: &mut String) -> Option<(String, char)> {
    use serde_json::Value;
    let bad = |s: &str| s.chars().find(|c| c.is_control());
    match v {
        Value::String(s) => bad(s).map(|c| (path.clone(), c)),
        Value::Array(items) => items.iter().enumerate().find_map(|(i, item)| {
            let len = path.len();
            path.push_str(&format!("[{i}]"));
            let found = control_character(item, path);
            path.truncate(len);
            found
        }),
        Value::Object(members) => members.iter().find_map(|(k, item)| {
            let len = path.len();
            if !path.is_empty() {
                path.push('.');
            }
            path.push_str(k);
            let found = bad(k)
                .map(|c| (path.clone(), c))
                .or_else(|| control_character(item, path));
            path.truncate(len);
            found
        }),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_characters_are_found_with_their_path() {
        let v = serde_json::json!({"label": "ok", "unit": {"serial": "SN\u{1b}[31m"}});
        assert_eq!(
            control_character(&v, &mut String::new()),
            Some(("unit.serial".into(), '\u{1b}'))
        );
        let v = serde_json::json!({"plan": {"positions": [{}, {"x": "a\nb"}]}});
        assert_eq!(
            control_character(&v, &mut String::new()),
            Some(("plan.positions[1].x".into(), '\n'))
        );
        for c in ['\0', '\r', '\t', '\u{7f}', '\u{85}', '\u{9f}'] {
            let v = serde_json::json!({ "operator": format!("J.{c}Doe") });
            assert!(control_character(&v, &mut String::new()).is_some(), "{c:?}");
        }
        let v = serde_json::json!({"label": "unit 0042 — ρ, 東京, ไทย"});
        assert_eq!(control_character(&v, &mut String::new()), None);
    }
}
