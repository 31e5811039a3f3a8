//! What a run hands over (service-contract.md "What a run hands over"): the unit,
//! operator and acceptance criterion given with a run, the verdict and goodness-of-fit
//! words added to its result, `calibration.json`, the unit's history
//! (`?serial=`, repeatability) and deleting a run or its raw samples.
//!
//! The certificate PDF is [`crate::certificate`]. This module's SQL lives in
//! [`store`] (beside `storage.rs`, which owns the rest) so the two evolve apart.

pub mod routes;
pub mod store;

use calib_solver::acceptance::{self, Criterion, Measured};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use utoipa::ToSchema;

use crate::error::ApiError;

/// The unit under test (`POST /api/runs` `unit`); both fields optional.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Unit {
    pub model: Option<String>,
    pub serial: Option<String>,
}

impl Unit {
    fn is_empty(&self) -> bool {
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

pub(crate) fn clean_text(field: &str, v: &Option<String>) -> Result<Option<String>, ApiError> {
    let Some(s) = v else { return Ok(None) };
    let s = s.trim();
    if s.is_empty() {
        return Ok(None);
    }
    if s.chars().count() > MAX_TEXT {
        return Err(ApiError::invalid(
            field,
            format!("{field} must be at most {MAX_TEXT} characters"),
        ));
    }
    if s.chars().any(char::is_control) {
        return Err(ApiError::invalid(
            field,
            format!("{field} must not contain control characters (line breaks, tabs…)"),
        ));
    }
    Ok(Some(s.to_string()))
}

impl RunMetadata {
    /// Validates the request's fields for an IMU of `accelerometers` accelerometers
    /// (422 naming the field); blank strings count as not given.
    pub fn from_request(
        unit: Option<&Unit>,
        operator: Option<&String>,
        acceptance: Option<&Criterion>,
        accelerometers: usize,
    ) -> Result<RunMetadata, ApiError> {
        let unit = match unit {
            Some(u) => {
                let u = Unit {
                    model: clean_text("unit.model", &u.model)?,
                    serial: clean_text("unit.serial", &u.serial)?,
                };
                (!u.is_empty()).then_some(u)
            }
            None => None,
        };
        let operator = clean_text("operator", &operator.cloned())?;
        if let Some(a) = acceptance {
            a.validate(accelerometers)
                .map_err(|e| ApiError::invalid(e.field, e.message))?;
        }
        Ok(RunMetadata {
            unit,
            operator,
            acceptance: acceptance.cloned(),
        })
    }

    pub fn serial(&self) -> Option<&str> {
        self.unit.as_ref().and_then(|u| u.serial.as_deref())
    }
}

/// The result body with the handover additions: `goodness_of_fit` always, and
/// `acceptance` (the verdict) when the run has a criterion.
pub fn augment_result(result: &mut Value, meta: &RunMetadata) {
    let checks: Vec<acceptance::FitCheck> = result["chi2"]["accelerometers"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|c| {
                    Some(acceptance::fit_check(
                        c["index"].as_u64()? as usize,
                        c["chi2"].as_f64()?,
                        c["dof"].as_u64()? as usize,
                    ))
                })
                .collect()
        })
        .unwrap_or_default();
    if !checks.is_empty() {
        result["goodness_of_fit"] = json!({
            "summary": acceptance::fit_summary(&checks),
            "p_low": acceptance::P_LOW,
            "p_high": acceptance::P_HIGH,
            "accelerometers": checks,
        });
    }
    if let Some(criterion) = &meta.acceptance {
        let measured = measured(result);
        if measured.len() == criterion.nominal_rho_mm.len() {
            result["acceptance"] = serde_json::to_value(acceptance::evaluate(criterion, &measured))
                .unwrap_or(Value::Null);
        }
    }
}

/// The run's overall verdict against its acceptance criterion (as its result's
/// `acceptance.verdict`): `None` without a criterion, or when the result does not have
/// one ρ per nominal.
pub fn verdict(result: &Value, meta: &RunMetadata) -> Option<acceptance::Verdict> {
    let criterion = meta.acceptance.as_ref()?;
    let measured = measured(result);
    (measured.len() == criterion.nominal_rho_mm.len())
        .then(|| acceptance::evaluate(criterion, &measured).verdict)
}

/// ρ, U and k per accelerometer as the result states them.
pub fn measured(result: &Value) -> Vec<Measured> {
    let f3 = |v: &Value| -> [f64; 3] { [0, 1, 2].map(|c| v[c].as_f64().unwrap_or(f64::NAN)) };
    result["accelerometers"]
        .as_array()
        .map(|accs| {
            accs.iter()
                .map(|a| Measured {
                    rho_mm: f3(&a["rho_mm"]),
                    expanded_mm: [0, 1, 2].map(|c| a["expanded_mm"][c].as_f64()),
                    coverage_factor: a["coverage_factor"].as_f64().unwrap_or(2.0),
                })
                .collect()
        })
        .unwrap_or_default()
}

/// The stored result JSON of run `id` with [`augment_result`]'s additions.
pub async fn augmented_result_json(
    pool: &sqlx::SqlitePool,
    id: i64,
    json: &str,
) -> Result<String, ApiError> {
    let mut v: Value = serde_json::from_str(json).map_err(anyhow::Error::from)?;
    let meta = store::metadata(pool, id).await?;
    augment_result(&mut v, &meta);
    Ok(v.to_string())
}

/// What `samples.csv` adds to each row from the run's steps: `step_kind, position,
/// azimuth_deg` by step index (empty cells during warm-up, before any step).
pub fn step_columns(steps: &[crate::storage::StepRow]) -> std::collections::HashMap<i64, String> {
    steps
        .iter()
        .map(|s| {
            let az = s.azimuth_deg.map(|a| a.to_string()).unwrap_or_default();
            (s.index, format!("{},{},{az}", s.kind, s.position))
        })
        .collect()
}

/// The comment line that opens `samples.csv`: the units of every column.
pub fn samples_csv_units(rate_hz: f64) -> String {
    format!(
        "# units: ax,ay,az m/s^2 (accelerometer channels x,y,z); gx,gy,gz rad/s; temp_c degC; \
         t_s s on the IMU sample clock (index / {rate_hz} Hz); step_kind (static|rotation), \
         position (1-based plan position), azimuth_deg (static steps) from the run's steps; \
         step and those three are empty for samples outside any step (warm-up)\n"
    )
}
