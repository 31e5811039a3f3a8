//! What a run hands over about its item, as validated: the unit under test, the
//! operator and the acceptance criterion (`handover` checks a request's and stores
//! them; the certificate, the record and the run view read them).

use calib_solver::acceptance::Criterion;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::FieldError;

/// The unit under test (`POST /api/runs` `unit`); both fields optional.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Unit {
    pub model: Option<String>,
    pub serial: Option<String>,
}

impl Unit {
    pub fn is_empty(&self) -> bool {
        self.model.is_none() && self.serial.is_none()
    }
}

/// Longest unit model, serial or operator name accepted, in characters.
pub const MAX_TEXT: usize = 200;

/// The run's handover metadata, as validated (and as `GET /api/runs/{id}` shows it).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunMetadata {
    /// The unit under test (null when none was given).
    pub unit: Option<Unit>,
    pub operator: Option<String>,
    /// The acceptance criterion: `{"nominal_rho_mm": [[x, y, z] per accelerometer],
    /// "tolerance_mm": t}` (null when none was given).
    pub acceptance: Option<Criterion>,
}

/// A text field as stored: trimmed, blank as not given, at most [`MAX_TEXT`]
/// characters, no control characters (422 naming the field otherwise).
pub fn clean_text(field: &str, v: &Option<String>) -> Result<Option<String>, FieldError> {
    let Some(s) = v else { return Ok(None) };
    let s = s.trim();
    if s.is_empty() {
        return Ok(None);
    }
    if s.chars().count() > MAX_TEXT {
        return Err(FieldError::new(
            field,
            format!("{field} must be at most {MAX_TEXT} characters"),
        ));
    }
    if s.chars().any(char::is_control) {
        return Err(FieldError::new(
            field,
            format!("{field} must not contain control characters (line breaks, tabs…)"),
        ));
    }
    Ok(Some(s.to_string()))
}

impl RunMetadata {
    pub fn serial(&self) -> Option<&str> {
        self.unit.as_ref().and_then(|u| u.serial.as_deref())
    }
}
