//! Planning for the IMU at hand (service-contract.md): the noise model of a prediction
//! or design (from the request's `noise`, a unit's latest noise run by `serial`, or the
//! station's `--noise-*` flags), `POST /api/plan/predict`, `POST /api/plan/design`,
//! `GET /api/units/{serial}/noise` (the `--max-rate-dps` limit on plans is checked with
//! the rest of a plan in `crate::run::request`).

use axum::Json;
use axum::extract::{Path, State};
use calib_solver::design::{DesignLimits, DesignedPlan};
use calib_solver::{ImuLayout, NoiseModel, Plan};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::AppState;
use crate::api::PredictRequest;
use crate::error::{ApiError, ErrorBody, JsonBody};
use crate::run_meta;

/// A noise model given with a request (IEEE Std 952 convention, accelerometers).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NoiseInput {
    /// White-noise density N, µg/√Hz (ADEV = N/√τ).
    pub white_ug_rthz: f64,
    /// Bias random walk K, µg/√s (ADEV = K·√(τ/3)).
    pub bias_walk_ug_rts: f64,
    /// Bias instability (the ADEV floor), µg: informative, the prediction does not use it.
    pub bias_instability_ug: Option<f64>,
}

/// The noise model used, and where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct NoiseUsed {
    pub white_ug_rthz: f64,
    pub bias_walk_ug_rts: f64,
    /// `request`, `noise_run` or `station` (the `--noise-*` flags).
    pub source: String,
    /// The noise run's id when `source` is `noise_run`.
    pub run: Option<String>,
}

/// The figures of a unit's noise run used for planning: the largest white noise and the
/// largest bias walk over its accelerometers (the worst one limits every plan).
fn noise_from_result(result: &serde_json::Value) -> Option<(f64, f64)> {
    let accs = result["accelerometers"].as_array()?;
    let mut white: Option<f64> = None;
    let mut walk: Option<f64> = None;
    for a in accs {
        let w = a["white_ug_rthz"].as_f64()?;
        let k = a["bias_walk_ug_rts"].as_f64()?;
        white = Some(white.map_or(w, |v| v.max(w)));
        walk = Some(walk.map_or(k, |v| v.max(k)));
    }
    Some((white?, walk?))
}

/// Largest relative standard uncertainty of a bias walk K a noise run may have for the
/// design to rely on it without a warning.
pub const WALK_REL_U_MAX: f64 = 0.5;

/// How many times the white/walk crossover τ a noise run must last to resolve the walk
/// (the overlapping Allan deviation is well estimated only up to τ of about a tenth of
/// the record).
pub const WALK_DURATION_FACTOR: f64 = 10.0;

/// Why noise run `run`'s figures (its stored result) cannot be trusted to resolve the
/// bias random walk, one sentence per accelerometer concerned: K not estimated, K's
/// relative standard uncertainty above [`WALK_REL_U_MAX`], or a run shorter than
/// [`WALK_DURATION_FACTOR`] × the crossover τ = √3·N/K where white noise N and walk K
/// contribute alike (ADEV N/√τ = K·√(τ/3)).
pub fn walk_warnings(run: i64, result: &serde_json::Value) -> Vec<String> {
    let duration = result["duration_s"].as_f64();
    let mut out = Vec::new();
    for a in result["accelerometers"].as_array().into_iter().flatten() {
        let i = a["index"].as_u64().unwrap_or(0);
        let n = a["white_ug_rthz"].as_f64();
        let (Some(k), Some(n)) = (a["bias_walk_ug_rts"].as_f64().filter(|k| *k > 0.0), n) else {
            out.push(format!(
                "noise run {run} did not resolve accelerometer {i}'s bias random walk (no K \
                 estimated): the design's drift term is a guess; record a longer noise run \
                 (an hour or more)"
            ));
            continue;
        };
        let crossover_s = 3f64.sqrt() * n / k;
        let needed_s = WALK_DURATION_FACTOR * crossover_s;
        let mut why = Vec::new();
        // K's uncertainty falls about as 1/√duration.
        let mut advised_s = needed_s;
        if let Some(u) = a["bias_walk_ug_rts_u"].as_f64()
            && u / k > WALK_REL_U_MAX
        {
            if let Some(d) = duration {
                advised_s = advised_s.max(d * (u / k / WALK_REL_U_MAX).powi(2));
            }
            why.push(format!(
                "K = {k:.3} ± {u:.3} µg/√s is uncertain by {:.0} % (more than {:.0} %)",
                100.0 * u / k,
                100.0 * WALK_REL_U_MAX
            ));
        }
        if let Some(d) = duration
            && d < needed_s
        {
            why.push(format!(
                "its {d:.0} s are shorter than {WALK_DURATION_FACTOR:.0} × the τ ≈ {crossover_s:.0} s \
                 where the walk overtakes the white noise ({n:.1} µg/√Hz)"
            ));
        }
        if !why.is_empty() {
            out.push(format!(
                "noise run {run} is too short to resolve accelerometer {i}'s bias random walk: \
                 {}; the design's drift term rests on it — record a noise run of at least {:.0} s",
                why.join(", and "),
                (advised_s / 100.0).ceil() * 100.0
            ));
        }
    }
    out
}

/// The noise model of a request: `noise`, else `serial`'s latest noise run, else the flags.
pub async fn resolve_noise(
    state: &AppState,
    noise: Option<NoiseInput>,
    serial: Option<&str>,
) -> Result<(NoiseModel, NoiseUsed), ApiError> {
    let rate_hz = state.config.imu_rate;
    match (noise, serial) {
        (Some(_), Some(_)) => Err(ApiError::invalid(
            "noise",
            "give either noise or serial, not both",
        )),
        (Some(n), None) => {
            for (f, v) in [
                ("noise.white_ug_rthz", n.white_ug_rthz),
                ("noise.bias_walk_ug_rts", n.bias_walk_ug_rts),
                (
                    "noise.bias_instability_ug",
                    n.bias_instability_ug.unwrap_or(0.0),
                ),
            ] {
                if !(v.is_finite() && (0.0..1e6).contains(&v)) {
                    return Err(ApiError::invalid(
                        f,
                        format!("{f} must be a number ≥ 0 (and below 10⁶)"),
                    ));
                }
            }
            Ok((
                NoiseModel {
                    rate_hz,
                    noise_density_ug_rthz: n.white_ug_rthz,
                    bias_random_walk_ug_rts: n.bias_walk_ug_rts,
                },
                NoiseUsed {
                    white_ug_rthz: n.white_ug_rthz,
                    bias_walk_ug_rts: n.bias_walk_ug_rts,
                    source: "request".into(),
                    run: None,
                },
            ))
        }
        (None, Some(serial)) => {
            let serial = serial.trim();
            if serial.is_empty() {
                return Err(ApiError::invalid("serial", "serial must not be empty"));
            }
            let Some((id, json, _)) = run_meta::latest_noise_run(&state.pool, serial).await? else {
                return Err(ApiError::invalid(
                    "serial",
                    format!(
                        "unit {serial:?} has no completed noise run: record one (POST /api/runs \
                         with \"kind\": \"noise\" and this unit.serial) or give noise"
                    ),
                ));
            };
            let v: serde_json::Value = serde_json::from_str(&json).map_err(anyhow::Error::from)?;
            let (white, walk) = noise_from_result(&v).ok_or_else(|| {
                ApiError::Internal(anyhow::anyhow!("noise run {id} has no figures"))
            })?;
            Ok((
                NoiseModel {
                    rate_hz,
                    noise_density_ug_rthz: white,
                    bias_random_walk_ug_rts: walk,
                },
                NoiseUsed {
                    white_ug_rthz: white,
                    bias_walk_ug_rts: walk,
                    source: "noise_run".into(),
                    run: Some(id.to_string()),
                },
            ))
        }
        (None, None) => {
            let n = state.config.noise();
            Ok((
                n,
                NoiseUsed {
                    white_ug_rthz: n.noise_density_ug_rthz,
                    bias_walk_ug_rts: n.bias_random_walk_ug_rts,
                    source: "station".into(),
                    run: None,
                },
            ))
        }
    }
}

/// The noise model a lever-arm run of unit `serial` is solved with: its latest noise
/// run's, stored in the run's station record (`None`: the station's flags).
pub async fn noise_for_unit(
    state: &AppState,
    serial: Option<&str>,
) -> Result<Option<NoiseUsed>, ApiError> {
    let Some(serial) = serial else {
        return Ok(None);
    };
    match resolve_noise(state, None, Some(serial)).await {
        Ok((_, used)) => Ok(Some(used)),
        Err(ApiError::Invalid { .. }) => Ok(None),
        Err(e) => Err(e),
    }
}

/// `POST /api/plan/predict` with the request's noise model (the body gains `noise`).
pub async fn predict(state: &AppState, req: PredictRequest) -> Result<PredictResponse, ApiError> {
    let plan = req.plan.unwrap_or_default();
    let imu = req.imu.unwrap_or_default();
    let allow = req.allow_unobservable.unwrap_or(false);
    crate::run::validate(state, &plan, &imu, allow)?;
    let (noise, used) = resolve_noise(state, req.noise, req.serial.as_deref()).await?;
    let prediction = crate::solve::predict_with_noise(
        state,
        &plan,
        &imu,
        &calib_solver::TableGeometry::default(),
        &noise,
    )
    .map_err(|e| ApiError::invalid("plan", e))?;
    Ok(PredictResponse {
        prediction,
        noise: used,
    })
}

/// `POST /api/plan/predict`'s answer: the prediction (a blind component's figures null)
/// and the noise model it was made with.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PredictResponse {
    #[serde(flatten)]
    pub prediction: calib_solver::Prediction,
    pub noise: NoiseUsed,
}

/// `POST /api/plan/design` body.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DesignRequest {
    /// Longest predicted duration of the plan, s (≤ 86400).
    pub time_budget_s: f64,
    pub imu: Option<ImuLayout>,
    pub noise: Option<NoiseInput>,
    /// Design for this unit's latest completed noise run.
    pub serial: Option<String>,
}

/// `POST /api/plan/design` answer.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct DesignResponse {
    /// Valid for `POST /api/runs` as it stands.
    pub plan: Plan,
    /// As `POST /api/plan/predict` answers for this plan.
    pub predicted: PredictResponse,
    /// Largest expanded U (k = 2) over all components, mm.
    pub worst_expanded_mm: f64,
    /// What limits U: `limiting.term` is `white_noise`, `bias_drift` or `type_b`, with
    /// the shares of the worst component's variance and a sentence.
    pub limiting: calib_solver::design::Limiting,
    /// The default plan under the same model: worst U, duration, whether it fits.
    pub default_plan: calib_solver::design::DefaultComparison,
    pub noise: NoiseUsed,
    pub max_rate_dps: f64,
    /// Candidate plans predicted, and the time the design took.
    pub candidates: usize,
    pub design_ms: f64,
    /// What to doubt in this design, in words: a unit's noise run too short to resolve
    /// the bias random walk (its K uncertain by more than 50 %, or the run shorter than
    /// 10 × the white/walk crossover τ). Empty when nothing is.
    pub warnings: Vec<String>,
}

#[utoipa::path(post, path = "/api/plan/design", request_body = DesignRequest,
    responses((status = 200, description = "the plan of least worst U within the budget", body = DesignResponse),
        (status = 422, description = "invalid request, a unit without a noise run (`serial`), or no plan fits the budget", body = ErrorBody)))]
pub async fn design(
    State(state): State<AppState>,
    JsonBody(req): JsonBody<DesignRequest>,
) -> Result<Json<DesignResponse>, ApiError> {
    let imu = req.imu.unwrap_or_default();
    imu.validate()
        .map_err(|e| ApiError::invalid(e.field.clone(), e.to_string()))?;
    let (noise, used) = resolve_noise(&state, req.noise, req.serial.as_deref()).await?;
    let limits = DesignLimits {
        max_rate_dps: state.config.max_rate_dps,
        ..DesignLimits::default()
    };
    let type_b = state.config.type_b();
    let budget = req.time_budget_s;
    let imu2 = imu.clone();
    let started = std::time::Instant::now();
    let designed: DesignedPlan = tokio::task::spawn_blocking(move || {
        calib_solver::design::design(
            &imu2,
            &calib_solver::TableGeometry::default(),
            &noise,
            &type_b,
            budget,
            &limits,
        )
    })
    .await
    .map_err(|e| ApiError::Internal(e.into()))?
    .map_err(|e| match e {
        calib_solver::design::DesignError::Invalid(p) => {
            ApiError::invalid(p.field.clone(), p.to_string())
        }
        e => ApiError::invalid("time_budget_s", e.to_string()),
    })?;
    let design_ms = started.elapsed().as_secs_f64() * 1e3;
    let warnings = match (&used.run, req.serial.as_deref()) {
        (Some(_), Some(serial)) => {
            match run_meta::latest_noise_run(&state.pool, serial.trim()).await? {
                Some((id, json, _)) => serde_json::from_str(&json)
                    .map(|v| walk_warnings(id, &v))
                    .unwrap_or_default(),
                None => Vec::new(),
            }
        }
        _ => Vec::new(),
    };
    // The plan is checked exactly as POST /api/runs will check it.
    crate::run::validate(&state, &designed.plan, &imu, false)?;
    let prediction = crate::solve::predict_with_noise(
        &state,
        &designed.plan,
        &imu,
        &calib_solver::TableGeometry::default(),
        &noise,
    )
    .map_err(|e| ApiError::invalid("plan", e))?;
    Ok(Json(DesignResponse {
        plan: designed.plan,
        predicted: PredictResponse {
            prediction,
            noise: used.clone(),
        },
        worst_expanded_mm: designed.worst_expanded_mm,
        limiting: designed.limiting,
        default_plan: designed.default_plan,
        noise: used,
        max_rate_dps: state.config.max_rate_dps,
        candidates: designed.candidates,
        design_ms,
        warnings,
    }))
}

/// `GET /api/units/{serial}/noise` answer.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct UnitNoise {
    pub serial: String,
    /// The latest completed noise run of the unit.
    pub run: String,
    pub finished_at: Option<String>,
    /// Its result (`GET /api/runs/{run}/result`).
    #[schema(value_type = crate::run::noise::NoiseResult)]
    pub result: serde_json::Value,
}

/// A run's plan as `GET /api/runs/{id}` shows it (schema only): a lever-arm run's
/// plan, or what a noise run records.
#[derive(Serialize, ToSchema)]
#[serde(untagged)]
pub enum RunPlan {
    LeverArm(Plan),
    Noise(NoisePlan),
}

/// A noise run's "plan": the IMU at rest for `duration_s` of the sample clock.
#[derive(Serialize, ToSchema)]
pub struct NoisePlan {
    /// Always `noise`.
    pub kind: String,
    pub duration_s: f64,
}

/// `GET /api/runs/{id}/result` (schema only): a lever-arm calibration or a noise run's
/// Allan analysis (`"kind": "noise"`).
#[derive(Serialize, ToSchema)]
#[serde(untagged)]
pub enum RunResult {
    LeverArm(Box<crate::openapi::CalibrationResult>),
    Noise(crate::run::noise::NoiseResult),
}

#[utoipa::path(get, path = "/api/units/{serial}/noise", params(("serial" = String, Path)),
    responses((status = 200, body = UnitNoise),
        (status = 404, description = "the unit has no completed noise run", body = ErrorBody)))]
pub async fn unit_noise(
    State(state): State<AppState>,
    Path(serial): Path<String>,
) -> Result<Json<UnitNoise>, ApiError> {
    let Some((id, json, finished_at)) = run_meta::latest_noise_run(&state.pool, &serial).await?
    else {
        return Err(ApiError::NotFound(format!(
            "a completed noise run of unit {serial:?}"
        )));
    };
    Ok(Json(UnitNoise {
        serial,
        run: id.to_string(),
        finished_at,
        result: serde_json::from_str(&json).map_err(anyhow::Error::from)?,
    }))
}

#[cfg(test)]
mod tests {
    use super::walk_warnings;
    use serde_json::json;

    fn run(duration_s: f64, n: f64, k: Option<f64>, k_u: Option<f64>) -> serde_json::Value {
        json!({"kind": "noise", "duration_s": duration_s, "accelerometers": [
            {"index": 1, "white_ug_rthz": n, "bias_walk_ug_rts": k, "bias_walk_ug_rts_u": k_u}
        ]})
    }

    #[test]
    fn the_issues_600_s_run_warns_and_an_hour_resolving_the_walk_does_not() {
        // K = 1.5 ± 1.2 µg/√s from 600 s: 80 % relative uncertainty.
        let w = walk_warnings(4, &run(600.0, 35.0, Some(1.5), Some(1.2)));
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(
            w[0].contains("noise run 4") && w[0].contains("80 %"),
            "{w:?}"
        );
        assert!(w[0].contains("accelerometer 1"), "{w:?}");
        // An hour, K = 2 ± 0.3 (15 %), crossover √3·35/2 ≈ 30 s: resolved.
        assert!(walk_warnings(5, &run(3600.0, 35.0, Some(2.0), Some(0.3))).is_empty());
    }

    #[test]
    fn a_run_shorter_than_ten_crossovers_or_without_k_warns() {
        // 60 s against a crossover of ≈ 30 s (10 × = 303 s), K itself looking precise.
        let w = walk_warnings(2, &run(60.0, 35.0, Some(2.0), Some(0.2)));
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].contains("60 s") && w[0].contains("τ ≈ 30 s"), "{w:?}");
        let w = walk_warnings(3, &run(3600.0, 35.0, None, None));
        assert!(w.len() == 1 && w[0].contains("no K"), "{w:?}");
    }
}
