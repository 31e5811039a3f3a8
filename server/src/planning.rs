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
use crate::error::{ApiError, ErrorBody, JsonBody};
use crate::model::result::NoiseResult;
use crate::run::RunError;

/// `POST /api/plan/predict` body.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PredictRequest {
    pub plan: Option<Plan>,
    pub imu: Option<ImuLayout>,
    /// Predict a rank-deficient plan too (default false: 422); the body then has
    /// `observable: false`, null figures for blind components and a `blind` list.
    pub allow_unobservable: Option<bool>,
    /// The noise model to predict with (default: the station's `--noise-*` flags).
    pub noise: Option<NoiseInput>,
    /// Predict with this unit's latest completed noise run.
    pub serial: Option<String>,
    /// What to predict (default `["lever_arms"]`); with `accelerometer_model` or
    /// `gyro_model` the body has `model`, and a plan that leaves one of their figures
    /// null is 422 naming it (unless `allow_unobservable`).
    pub estimate: Option<Vec<calib_solver::model::Estimate>>,
}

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
    /// Gyro angle random walk, °/√h (the model's gyro figures; default the station's
    /// `--noise-gyro-arw-deg-rth`).
    pub gyro_arw_deg_rth: Option<f64>,
}

/// The noise model used, and where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct NoiseUsed {
    pub white_ug_rthz: f64,
    pub bias_walk_ug_rts: f64,
    /// Gyro angle random walk, °/√h (a noise run: the largest over its gyros).
    pub gyro_arw_deg_rth: f64,
    /// `request`, `noise_run` or `station` (the `--noise-*` flags).
    pub source: String,
    /// The noise run's id when `source` is `noise_run`.
    pub run: Option<String>,
}

impl From<NoiseUsed> for crate::model::StoredNoise {
    fn from(n: NoiseUsed) -> Self {
        crate::model::StoredNoise {
            white_ug_rthz: n.white_ug_rthz,
            bias_walk_ug_rts: n.bias_walk_ug_rts,
            source: n.source,
            run: n.run,
        }
    }
}

/// The largest angle random walk over a noise run's gyros, °/√h.
fn gyro_arw_of(result: &NoiseResult) -> Option<f64> {
    result
        .gyros
        .iter()
        .filter_map(|g| g.arw_deg_rth)
        .reduce(f64::max)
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
pub fn walk_warnings(run: i64, result: &NoiseResult) -> Vec<String> {
    let duration = Some(result.duration_s);
    let mut out = Vec::new();
    for a in &result.accelerometers {
        let i = a.index;
        let n = a.white_ug_rthz;
        let (Some(k), Some(n)) = (a.bias_walk_ug_rts.filter(|k| *k > 0.0), n) else {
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
        if let Some(u) = a.bias_walk_ug_rts_u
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
) -> Result<(NoiseModel, NoiseUsed), RunError> {
    let rate_hz = state.config.imu_rate;
    match (noise, serial) {
        (Some(_), Some(_)) => Err(RunError::invalid(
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
                ("noise.gyro_arw_deg_rth", n.gyro_arw_deg_rth.unwrap_or(0.0)),
            ] {
                if !(v.is_finite() && (0.0..1e6).contains(&v)) {
                    return Err(RunError::invalid(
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
                    gyro_arw_deg_rth: n
                        .gyro_arw_deg_rth
                        .unwrap_or(state.config.noise_gyro_arw_deg_rth),
                    source: "request".into(),
                    run: None,
                },
            ))
        }
        (None, Some(serial)) => {
            let serial = serial.trim();
            if serial.is_empty() {
                return Err(RunError::invalid("serial", "serial must not be empty"));
            }
            let Some(crate::storage::NoiseRun { id, result, .. }) =
                state.store.latest_noise_run(serial).await?
            else {
                return Err(RunError::invalid(
                    "serial",
                    format!(
                        "unit {serial:?} has no completed noise run: record one (POST /api/runs \
                         with \"kind\": \"noise\" and this unit.serial) or give noise"
                    ),
                ));
            };
            let (white, walk) = result.planning_figures().ok_or_else(|| {
                RunError::Internal(anyhow::anyhow!("noise run {id} has no figures"))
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
                    gyro_arw_deg_rth: gyro_arw_of(&result)
                        .unwrap_or(state.config.noise_gyro_arw_deg_rth),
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
                    gyro_arw_deg_rth: state.config.noise_gyro_arw_deg_rth,
                    source: "station".into(),
                    run: None,
                },
            ))
        }
    }
}

/// `POST /api/plan/predict` with the request's noise model (the body gains `noise`, and
/// `model` when `estimate` asks for the error model).
pub async fn predict(state: &AppState, req: PredictRequest) -> Result<PredictResponse, RunError> {
    let plan = req.plan.unwrap_or_default();
    let imu = req.imu.unwrap_or_default();
    let allow = req.allow_unobservable.unwrap_or(false);
    let estimate = estimate_of(req.estimate)?;
    crate::run::validate(&state.config, &plan, &imu, allow)?;
    let (noise, used) = resolve_noise(state, req.noise, req.serial.as_deref()).await?;
    let prediction = crate::solve::predict_with_noise(
        state,
        &plan,
        &imu,
        &calib_solver::TableGeometry::default(),
        &noise,
    )
    .map_err(|e| RunError::invalid("plan", e))?;
    let model = predicted_model(state, &plan, &imu, &noise, &used, &estimate, allow)?;
    Ok(PredictResponse {
        prediction,
        model,
        noise: used,
    })
}

/// `estimate` checked: the default `["lever_arms"]`, an empty list refused.
fn estimate_of(
    estimate: Option<Vec<calib_solver::model::Estimate>>,
) -> Result<Vec<calib_solver::model::Estimate>, RunError> {
    match estimate {
        None => Ok(vec![calib_solver::model::Estimate::LeverArms]),
        Some(e) if e.is_empty() => Err(RunError::invalid(
            "estimate",
            "estimate must name at least one of lever_arms, accelerometer_model, gyro_model",
        )),
        Some(e) => Ok(e),
    }
}

/// The plan's predicted error model when `estimate` asks for it (`None` otherwise); a
/// figure asked for that the plan leaves null is 422 on `estimate`, named with the
/// reason, unless `allow` (then it is null in the body, as in a run's result).
fn predicted_model(
    state: &AppState,
    plan: &Plan,
    imu: &ImuLayout,
    noise: &NoiseModel,
    used: &NoiseUsed,
    estimate: &[calib_solver::model::Estimate],
    allow: bool,
) -> Result<Option<calib_solver::model::ErrorModel>, RunError> {
    if estimate
        .iter()
        .all(|e| *e == calib_solver::model::Estimate::LeverArms)
    {
        return Ok(None);
    }
    let model = calib_solver::model::predict(
        plan,
        imu,
        noise,
        &calib_solver::model::GyroNoise {
            arw_deg_rth: used.gyro_arw_deg_rth,
        },
        &state.config.type_b(),
        state.config.site_latitude_deg,
    )
    .map_err(|e| RunError::invalid(e.field.clone(), e.to_string()))?;
    let missing = calib_solver::model::unobserved(&model, estimate);
    if !missing.is_empty() && !allow {
        return Err(RunError::invalid(
            "estimate",
            format!(
                "the plan does not observe what estimate asks for: {}",
                missing.join("; ")
            ),
        ));
    }
    Ok(Some(model))
}

/// `POST /api/plan/predict`'s answer: the prediction (a blind component's figures null)
/// and the noise model it was made with.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PredictResponse {
    #[serde(flatten)]
    pub prediction: calib_solver::Prediction,
    /// With `estimate` naming `accelerometer_model` or `gyro_model`: the figures the
    /// plan is expected to give, with the result's member names (`result.model`): their
    /// standard and expanded uncertainties and budgets are the prediction, the values
    /// those of the nominal unit predicted (zero bias and scale error, nominal axes).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<calib_solver::model::ErrorModel>,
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
    /// What to design for (default `["lever_arms"]`): with `accelerometer_model` the
    /// plan adds β = ±90° and 180° (±135° within a shorter travel); figures no plan
    /// observes (a gyro bias without `--site-latitude-deg`) are 422 naming them.
    pub estimate: Option<Vec<calib_solver::model::Estimate>>,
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
    /// The rate ceiling designed within, °/s: `--max-rate-dps`, or the controller's
    /// own rate limit on the spun axis when lower.
    pub max_rate_dps: f64,
    /// Candidate plans predicted, and the time the design took.
    pub candidates: usize,
    pub design_ms: f64,
    /// What to doubt in this design, in words: a unit's noise run too short to resolve
    /// the bias random walk (its K uncertain by more than 50 %, or the run shorter than
    /// 10 × the white/walk crossover τ). Empty when nothing is.
    pub warnings: Vec<String>,
}

/// What the designer may choose within: the station's `--max-rate-dps` and, where the
/// controller states its own ceilings (Acutrol3000 `:LIM:ABS?`, read at connect), the
/// spun axis's rate limit and the middle axis's travel, so that a designed plan is one
/// `POST /api/runs` accepts.
fn design_limits(state: &AppState) -> DesignLimits {
    let geometry = crate::run::geometry(&state.config);
    let controller = state.devices.table.snapshot().limits;
    let defaults = DesignLimits::default();
    let rate = crate::run::request::rate_ceiling_dps(&geometry, &controller);
    DesignLimits {
        max_rate_dps: rate.map_or(state.config.max_rate_dps, |r| {
            r.min(state.config.max_rate_dps)
        }),
        beta_limit_deg: crate::run::request::beta_travel_deg(&geometry, &controller)
            .map_or(defaults.beta_limit_deg, |b| b.min(defaults.beta_limit_deg)),
        ..defaults
    }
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
        .map_err(|e| RunError::invalid(e.field.clone(), e.to_string()))?;
    let estimate = estimate_of(req.estimate)?;
    let (noise, used) = resolve_noise(&state, req.noise, req.serial.as_deref()).await?;
    let target = calib_solver::design::Target {
        estimate: estimate.clone(),
        gyro: calib_solver::model::GyroNoise {
            arw_deg_rth: used.gyro_arw_deg_rth,
        },
        latitude_deg: state.config.site_latitude_deg,
    };
    let limits = design_limits(&state);
    let type_b = state.config.type_b();
    let budget = req.time_budget_s;
    let imu2 = imu.clone();
    let started = std::time::Instant::now();
    let designed: DesignedPlan = tokio::task::spawn_blocking(move || {
        calib_solver::design::design_for(
            &imu2,
            &calib_solver::TableGeometry::default(),
            &noise,
            &type_b,
            budget,
            &limits,
            &target,
        )
    })
    .await
    .map_err(|e| ApiError::Internal(e.into()))?
    .map_err(|e| match e {
        calib_solver::design::DesignError::Invalid(p) => {
            RunError::invalid(p.field.clone(), p.to_string())
        }
        e @ calib_solver::design::DesignError::Unobservable(_) => {
            RunError::invalid("estimate", e.to_string())
        }
        e => RunError::invalid("time_budget_s", e.to_string()),
    })?;
    let design_ms = started.elapsed().as_secs_f64() * 1e3;
    let warnings = match (&used.run, req.serial.as_deref()) {
        (Some(_), Some(serial)) => match state.store.latest_noise_run(serial.trim()).await? {
            Some(n) => walk_warnings(n.id, &n.result),
            None => Vec::new(),
        },
        _ => Vec::new(),
    };
    // The plan is checked exactly as POST /api/runs will check it.
    crate::run::validate(&state.config, &designed.plan, &imu, false)?;
    crate::run::request::check_controller_limits(
        &designed.plan,
        &crate::run::geometry(&state.config),
        &state.devices.table.snapshot().limits,
    )?;
    let prediction = crate::solve::predict_with_noise(
        &state,
        &designed.plan,
        &imu,
        &calib_solver::TableGeometry::default(),
        &noise,
    )
    .map_err(|e| RunError::invalid("plan", e))?;
    Ok(Json(DesignResponse {
        plan: designed.plan,
        predicted: PredictResponse {
            prediction,
            model: designed.model,
            noise: used.clone(),
        },
        worst_expanded_mm: designed.worst_expanded_mm,
        limiting: designed.limiting,
        default_plan: designed.default_plan,
        noise: used,
        max_rate_dps: limits.max_rate_dps,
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
    pub result: NoiseResult,
}

#[utoipa::path(get, path = "/api/units/{serial}/noise", params(("serial" = String, Path)),
    responses((status = 200, body = UnitNoise),
        (status = 404, description = "the unit has no completed noise run", body = ErrorBody)))]
pub async fn unit_noise(
    State(state): State<AppState>,
    Path(serial): Path<String>,
) -> Result<Json<UnitNoise>, ApiError> {
    let Some(crate::storage::NoiseRun {
        id,
        result,
        finished_at,
    }) = state.store.latest_noise_run(&serial).await?
    else {
        return Err(ApiError::NotFound(format!(
            "a completed noise run of unit {serial:?}"
        )));
    };
    Ok(Json(UnitNoise {
        serial,
        run: id.to_string(),
        finished_at,
        result,
    }))
}

#[cfg(test)]
mod tests {
    use super::walk_warnings;
    use crate::model::result::{NoiseAccelerometer, NoiseResult};

    fn run(duration_s: f64, n: f64, k: Option<f64>, k_u: Option<f64>) -> NoiseResult {
        NoiseResult {
            kind: "noise".into(),
            duration_s,
            rate_hz: 100.0,
            first_index: 0,
            last_index: 0,
            samples: 0,
            lost: 0,
            tau0_s: 0.01,
            convention: String::new(),
            accelerometers: vec![NoiseAccelerometer {
                index: 1,
                white_ug_rthz: Some(n),
                white_ug_rthz_u: None,
                bias_walk_ug_rts: k,
                bias_walk_ug_rts_u: k_u,
                bias_instability_ug: None,
                bias_instability_ug_u: None,
                bias_instability_ieee952_ug: None,
                reduced_chi2: None,
                allan: Vec::new(),
            }],
            gyros: Vec::new(),
        }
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
