//! What a run hands over (service-contract.md "What a run hands over"): the unit,
//! operator and acceptance criterion given with a run, the verdict and goodness-of-fit
//! words added to its result, `calibration.json`, the unit's history
//! (`?serial=`, repeatability) and deleting a run or its raw samples.
//!
//! The certificate PDF is [`crate::certificate`]. The metadata's SQL is storage's
//! (`storage::Store::metadata`, stored with the run by `Store::create_run`).

pub mod kalibr;
pub mod routes;

use calib_solver::Calibration;
use calib_solver::acceptance::{self, Criterion, Measured};

use crate::model::FieldError;
use crate::model::result::{CalibrationResult, GoodnessOfFit, RunResult, StoredResult};

pub use crate::model::handover::{MAX_TEXT, RunMetadata, Unit, clean_text};

impl RunMetadata {
    /// Validates the request's fields for an IMU of `accelerometers` accelerometers
    /// (422 naming the field); blank strings count as not given.
    pub fn from_request(
        unit: Option<&Unit>,
        operator: Option<&String>,
        acceptance: Option<&Criterion>,
        accelerometers: usize,
    ) -> Result<RunMetadata, FieldError> {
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
                .map_err(|e| FieldError::new(e.field, e.message))?;
        }
        Ok(RunMetadata {
            unit,
            operator,
            acceptance: acceptance.cloned(),
        })
    }
}

/// A lever-arm result as served: `goodness_of_fit` when the fit has χ² figures, and
/// `acceptance` (the verdict) when the run has a criterion with one nominal per
/// accelerometer.
pub fn augment(calibration: Calibration, meta: &RunMetadata) -> CalibrationResult {
    let checks: Vec<acceptance::FitCheck> = calibration
        .chi2
        .accelerometers
        .iter()
        .map(|c| acceptance::fit_check(c.index, c.chi2, c.dof))
        .collect();
    let goodness_of_fit = (!checks.is_empty()).then(|| GoodnessOfFit {
        summary: acceptance::fit_summary(&checks),
        p_low: acceptance::P_LOW,
        p_high: acceptance::P_HIGH,
        accelerometers: checks,
    });
    let acceptance = evaluate(&calibration, meta);
    CalibrationResult {
        calibration,
        acceptance,
        goodness_of_fit,
    }
}

/// The result `GET /api/runs/{id}/result` serves for a stored one.
pub fn served_result(stored: StoredResult, meta: &RunMetadata) -> RunResult {
    match stored {
        StoredResult::LeverArm(c) => RunResult::LeverArm(Box::new(augment(*c, meta))),
        StoredResult::Noise(n) => RunResult::Noise(n),
    }
}

/// The verdict against the run's criterion: `None` without one, or when the result
/// does not have one ρ per nominal.
fn evaluate(calibration: &Calibration, meta: &RunMetadata) -> Option<acceptance::Acceptance> {
    let criterion = meta.acceptance.as_ref()?;
    let measured = measured(calibration);
    (measured.len() == criterion.nominal_rho_mm.len())
        .then(|| acceptance::evaluate(criterion, &measured))
}

/// The run's overall verdict against its acceptance criterion (as its result's
/// `acceptance.verdict`): `None` without a criterion, or when the result does not have
/// one ρ per nominal.
pub fn verdict(calibration: &Calibration, meta: &RunMetadata) -> Option<acceptance::Verdict> {
    evaluate(calibration, meta).map(|a| a.verdict)
}

/// ρ, U and k per accelerometer as the result states them.
pub fn measured(calibration: &Calibration) -> Vec<Measured> {
    calibration
        .accelerometers
        .iter()
        .map(|a| Measured {
            rho_mm: a.rho_mm,
            expanded_mm: a.expanded_mm,
            coverage_factor: a.coverage_factor,
        })
        .collect()
}

/// What `samples.csv` adds to each row from the run's steps: `step_kind, position,
/// azimuth_deg` by step index (empty cells during warm-up, before any step).
pub fn step_columns(steps: &[crate::model::StepRow]) -> std::collections::HashMap<i64, String> {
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
