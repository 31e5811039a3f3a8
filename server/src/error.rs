//! The HTTP layer's one error type: each variant is one status; the body is
//! `{"error": "<words>", "field": "<name or null>"}`. Internal errors are logged and
//! answered with a generic message, never leaked.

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
            ApiError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }
}

/// A run's refusal, at the HTTP edge: each kind is its status.
impl From<crate::run::RunError> for ApiError {
    fn from(e: crate::run::RunError) -> Self {
        use crate::run::RunError;
        match e {
            RunError::Invalid { field, message } => ApiError::Invalid { field, message },
            RunError::Conflict(m) => ApiError::Conflict(m),
            RunError::NotFound(m) => ApiError::NotFound(m),
            RunError::Unavailable(m) => ApiError::Unavailable(m),
            RunError::Storage(e) => ApiError::Internal(e.into()),
            RunError::Internal(e) => ApiError::Internal(e),
        }
    }
}

impl From<crate::storage::StorageError> for ApiError {
    fn from(e: crate::storage::StorageError) -> Self {
        ApiError::Internal(e.into())
    }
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
            ApiError::Internal(e) => {
                tracing::error!(error = ?e, "internal error");
                ErrorBody {
                    error: "internal error (see the station's log)".into(),
                    field: None,
                }
            }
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
        let de = &mut serde_json::Deserializer::from_slice(&bytes);
        match serde_path_to_error::deserialize(&mut *de) {
            Ok(v) => match de.end() {
                Ok(()) => Ok(JsonBody(v)),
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
