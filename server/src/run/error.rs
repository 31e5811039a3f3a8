//! What starting, resuming or aborting a run can refuse, in the run's own words; the
//! HTTP layer maps each to its status (`impl From<RunError> for ApiError` in
//! `crate::error`).

use crate::error::ApiError;
use crate::storage::StorageError;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A field of the request is invalid; `field` is its JSON path (422).
    #[error("{message}")]
    Invalid {
        field: Option<String>,
        message: String,
    },
    /// The request conflicts with the station's or the run's state (409).
    #[error("{0}")]
    Conflict(String),
    /// No such run (404); the words name it.
    #[error("{0} not found")]
    NotFound(String),
    /// A device the run needs is disconnected, named in the words (503).
    #[error("{0}")]
    Unavailable(String),
    #[error(transparent)]
    Storage(#[from] StorageError),
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

impl RunError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        RunError::Invalid {
            field: Some(field.into()),
            message: message.into(),
        }
    }
}

/// The handover's and planning's validators answer in the API's terms: kept as they
/// are (a refusal stays a refusal, with its field and words).
impl From<ApiError> for RunError {
    fn from(e: ApiError) -> Self {
        match e {
            ApiError::Invalid { field, message } => RunError::Invalid { field, message },
            ApiError::Conflict(m) => RunError::Conflict(m),
            ApiError::NotFound(m) => RunError::NotFound(m),
            ApiError::Unavailable(m) => RunError::Unavailable(m),
            ApiError::Storage(m) => RunError::Storage(crate::storage::StorageError::Fault(m)),
            ApiError::Internal(e) => RunError::Internal(e),
            other => RunError::Internal(anyhow::anyhow!("{other}")),
        }
    }
}
