//! A refusal naming what is wrong: the validators' answer below the HTTP edge (the
//! handover's text fields and criterion, a run request's fields), mapped by the edge to
//! `422 {"error": message, "field": field}` and by the run to `RunError::Invalid`.

/// A field of a request is invalid; `field` is its JSON path (`unit.serial`,
/// `plan.positions[2].beta_deg`), `None` for the body as a whole.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct FieldError {
    pub field: Option<String>,
    pub message: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        FieldError {
            field: Some(field.into()),
            message: message.into(),
        }
    }
}
