//! A run's result as stored (`results.result_json`) and as served.
//!
//! [`StoredResult`] is what storage decodes a stored result into, once: a lever-arm
//! run's [`Calibration`] (calib-solver's own serde type, with the contract's field
//! names) or a noise run's [`NoiseResult`] (`"kind": "noise"`). The certificate, the
//! calibration file, the verdict and `GET /api/runs/{id}/result` all work from these.
//! [`RunResult`] is the served body: a lever-arm calibration gains what the handover
//! adds ([`CalibrationResult`]: the verdict and the goodness-of-fit words,
//! `handover::served_result`). Adding a result field: add it to the solver's type (or
//! [`NoiseResult`]) with `#[serde(default)]` if older rows lack it; it is then stored,
//! decoded and served with no change here.

use calib_solver::Calibration;
use calib_solver::acceptance::{Acceptance, FitCheck};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// A run's result as stored: decoded once, where it is read from the database.
#[derive(Debug, Clone, PartialEq)]
pub enum StoredResult {
    LeverArm(Box<Calibration>),
    Noise(NoiseResult),
}

/// A stored result that does not decode: names the run's kind, the member that failed
/// (its JSON path, `accelerometers[1].rho_mm`; `.` for the whole) and serde's words.
#[derive(Debug, thiserror::Error)]
#[error("the stored {kind} result does not decode at `{path}`: {source}")]
pub struct DecodeError {
    pub kind: &'static str,
    pub path: String,
    #[source]
    pub source: serde_json::Error,
}

impl StoredResult {
    /// Decodes `results.result_json`: `"kind": "noise"` is a noise run's Allan analysis,
    /// anything else a lever-arm calibration.
    pub fn from_json(json: &str) -> Result<StoredResult, DecodeError> {
        #[derive(Deserialize)]
        struct Kind {
            kind: Option<String>,
        }
        let kind = decode::<Kind>("run", json)?.kind;
        if kind.as_deref() == Some("noise") {
            decode("noise", json).map(StoredResult::Noise)
        } else {
            decode("lever-arm", json).map(|c| StoredResult::LeverArm(Box::new(c)))
        }
    }

    /// The JSON stored for it (as the run task writes it).
    pub fn to_json(&self) -> String {
        match self {
            StoredResult::LeverArm(c) => serde_json::to_string(c),
            StoredResult::Noise(n) => serde_json::to_string(n),
        }
        .expect("a result serialises")
    }

    pub fn lever_arm(&self) -> Option<&Calibration> {
        match self {
            StoredResult::LeverArm(c) => Some(c),
            StoredResult::Noise(_) => None,
        }
    }

    pub fn noise(&self) -> Option<&NoiseResult> {
        match self {
            StoredResult::Noise(n) => Some(n),
            StoredResult::LeverArm(_) => None,
        }
    }
}

/// `json` as a `T`, or what failed and where.
fn decode<T: serde::de::DeserializeOwned>(
    kind: &'static str,
    json: &str,
) -> Result<T, DecodeError> {
    let de = &mut serde_json::Deserializer::from_str(json);
    let value = serde_path_to_error::deserialize(&mut *de).map_err(|e| DecodeError {
        kind,
        path: e.path().to_string(),
        source: e.into_inner(),
    })?;
    de.end().map_err(|source| DecodeError {
        kind,
        path: ".".into(),
        source,
    })?;
    Ok(value)
}

/// `GET /api/runs/{id}/result`: a lever-arm run's calibration with the verdict and the
/// goodness of fit, or a noise run's Allan analysis (`"kind": "noise"`).
#[derive(Debug, Clone, Serialize, ToSchema)]
#[serde(untagged)]
pub enum RunResult {
    LeverArm(Box<CalibrationResult>),
    Noise(NoiseResult),
}

impl RunResult {
    pub fn lever_arm(&self) -> Option<&CalibrationResult> {
        match self {
            RunResult::LeverArm(c) => Some(c),
            RunResult::Noise(_) => None,
        }
    }

    pub fn noise(&self) -> Option<&NoiseResult> {
        match self {
            RunResult::Noise(n) => Some(n),
            RunResult::LeverArm(_) => None,
        }
    }
}

/// A lever-arm run's result as served: the solver's [`Calibration`] with what the
/// handover adds.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct CalibrationResult {
    #[serde(flatten)]
    pub calibration: Calibration,
    /// The verdict by ILAC-G8's guarded rule; present when the run has an acceptance
    /// criterion.
    #[schema(nullable = false)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub acceptance: Option<Acceptance>,
    /// The χ² check of each accelerometer's fit in numbers and words; present when the
    /// fit has χ² figures.
    #[schema(nullable = false)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goodness_of_fit: Option<GoodnessOfFit>,
}

/// The result's `goodness_of_fit`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct GoodnessOfFit {
    /// One sentence over every accelerometer.
    pub summary: String,
    /// Below this p-value the residuals are too large for the stated noise.
    pub p_low: f64,
    /// Above this p-value the residuals are suspiciously small.
    pub p_high: f64,
    pub accelerometers: Vec<FitCheck>,
}

impl NoiseResult {
    /// The figures planning uses: the largest white noise N and the largest bias walk
    /// K over the accelerometers (the worst one limits every plan); `None` when an
    /// accelerometer lacks either.
    pub fn planning_figures(&self) -> Option<(f64, f64)> {
        let mut white: Option<f64> = None;
        let mut walk: Option<f64> = None;
        for a in &self.accelerometers {
            let w = a.white_ug_rthz?;
            let k = a.bias_walk_ug_rts?;
            white = Some(white.map_or(w, |v| v.max(w)));
            walk = Some(walk.map_or(k, |v| v.max(k)));
        }
        Some((white?, walk?))
    }
}

/// A noise run's result, as stored and served. Figures the fit cannot state
/// (non-finite) are null; every `*_u` is a standard uncertainty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct NoiseResult {
    /// Always `noise`.
    pub kind: String,
    pub duration_s: f64,
    pub rate_hz: f64,
    pub first_index: u64,
    pub last_index: u64,
    pub samples: u64,
    pub lost: u64,
    pub tau0_s: f64,
    /// The Allan convention of the figures, in words.
    pub convention: String,
    pub accelerometers: Vec<NoiseAccelerometer>,
    pub gyros: Vec<NoiseGyro>,
}

/// One accelerometer's noise figures, µg units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct NoiseAccelerometer {
    pub index: usize,
    pub white_ug_rthz: Option<f64>,
    pub white_ug_rthz_u: Option<f64>,
    pub bias_walk_ug_rts: Option<f64>,
    pub bias_walk_ug_rts_u: Option<f64>,
    pub bias_instability_ug: Option<f64>,
    pub bias_instability_ug_u: Option<f64>,
    pub bias_instability_ieee952_ug: Option<f64>,
    pub reduced_chi2: Option<f64>,
    pub allan: Vec<AllanPointUg>,
}

/// One τ of an accelerometer's overlapping Allan deviation, µg, with its 68 % band.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AllanPointUg {
    pub tau_s: f64,
    pub adev_ug: Option<f64>,
    pub adev_low_ug: Option<f64>,
    pub adev_high_ug: Option<f64>,
    pub edf: Option<f64>,
}

/// One gyro's noise figures: angle random walk °/√h, bias instability °/h, rate random
/// walk °/h/√h.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct NoiseGyro {
    pub index: usize,
    pub arw_deg_rth: Option<f64>,
    pub arw_deg_rth_u: Option<f64>,
    pub bias_instability_deg_h: Option<f64>,
    pub bias_instability_deg_h_u: Option<f64>,
    pub rate_random_walk_deg_h_rth: Option<f64>,
    pub rate_random_walk_deg_h_rth_u: Option<f64>,
    pub reduced_chi2: Option<f64>,
    pub allan: Vec<AllanPointDegH>,
}

/// One τ of a gyro's overlapping Allan deviation, °/h, with its 68 % band.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AllanPointDegH {
    pub tau_s: f64,
    pub adev_deg_h: Option<f64>,
    pub adev_low_deg_h: Option<f64>,
    pub adev_high_deg_h: Option<f64>,
    pub edf: Option<f64>,
}
