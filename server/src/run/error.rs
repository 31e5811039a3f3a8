//! What starting, resuming or aborting a run (or checking a plan) can refuse, in the
//! run's own words; the HTTP edge maps each to its status (`impl From<RunError> for
//! ApiError` in `crate::api`).

use crate::model::FieldError;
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

/// A validator's refusal (the handover's text fields and criterion), field and words
/// kept.
impl From<FieldError> for RunError {
    fn from(e: FieldError) -> Self {
        RunError::Invalid {
            field: e.field,
            message: e.message,
        }
    }
}
