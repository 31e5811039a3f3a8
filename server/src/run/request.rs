//! What a run request must satisfy (`POST /api/runs`, service-contract.md and
//! ARCHITECTURE.md "REST API beyond"), each refusal naming its field, and the steps a
//! plan measures. Plain inputs only: the station's limits come in as [`Limits`].

use calib_solver::geometry::TableGeometry;
use calib_solver::observability::BlindSpot;
use calib_solver::{ImuLayout, Plan};
use table_driver::table::acl::AxisLimits;

use super::RunError;
use crate::model::{RunKind, StepKind, StepRow, StepState};

/// Default and limits of a noise run's `duration_s`, s of the sample clock.
pub const DEFAULT_DURATION_S: f64 = 3600.0;
pub const MIN_DURATION_S: f64 = 10.0;
pub const MAX_DURATION_S: f64 = 86_400.0;
/// Longest warm-up, s.
pub const MAX_WARMUP_S: f64 = 7200.0;
/// Longest label, characters.
pub const MAX_LABEL: usize = 200;

/// The station's limits a plan is checked against.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// The IMU's sample rate (`--imu-rate`), Hz.
    pub rate_hz: f64,
    /// `--max-rate-dps`.
    pub max_rate_dps: f64,
    pub geometry: TableGeometry,
}

/// The request's kind (`kind`, default `lever_arm`; an unknown one is refused naming
/// `kind` when the body is read), refusing a `duration_s` on a lever-arm run.
pub fn kind(kind: Option<RunKind>, duration_s: Option<f64>) -> Result<RunKind, RunError> {
    match kind {
        None | Some(RunKind::LeverArm) => {
            if duration_s.is_some() {
                return Err(RunError::invalid(
                    "duration_s",
                    "duration_s is for noise runs (\"kind\": \"noise\"); a lever-arm run's \
                     length follows from its plan",
                ));
            }
            Ok(RunKind::LeverArm)
        }
        Some(RunKind::Noise) => Ok(RunKind::Noise),
    }
}

/// A noise run's "plan" as stored with it: the IMU at rest for `duration_s` of the
/// sample clock.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct NoisePlan {
    /// Always `noise`.
    pub kind: RunKind,
    pub duration_s: f64,
}

/// `warmup_s`: 0 to 7200 s.
pub fn check_warmup(warmup_s: f64) -> Result<(), RunError> {
    if !(warmup_s.is_finite() && (0.0..=MAX_WARMUP_S).contains(&warmup_s)) {
        return Err(RunError::invalid(
            "warmup_s",
            "warmup_s must be ≥ 0 and ≤ 7200",
        ));
    }
    Ok(())
}

/// `label`: at most 200 characters.
pub fn check_label(label: Option<&str>) -> Result<(), RunError> {
    if let Some(l) = label
        && l.chars().count() > MAX_LABEL
    {
        return Err(RunError::invalid(
            "label",
            "label must be at most 200 characters",
        ));
    }
    Ok(())
}

/// A noise run's `duration_s` (default 3600 s, 10 s to 24 h).
pub fn noise_duration(duration_s: Option<f64>) -> Result<f64, RunError> {
    let d = duration_s.unwrap_or(DEFAULT_DURATION_S);
    if !(d.is_finite() && (MIN_DURATION_S..=MAX_DURATION_S).contains(&d)) {
        return Err(RunError::invalid(
            "duration_s",
            format!(
                "duration_s must be ≥ {MIN_DURATION_S} and ≤ {MAX_DURATION_S} s (24 h) of the \
                 sample clock; {DEFAULT_DURATION_S} s is the default"
            ),
        ));
    }
    Ok(d)
}

/// `--max-rate-dps`: the table's limit on a plan's rate.
pub fn check_max_rate(plan: &Plan, max: f64) -> Result<(), RunError> {
    if plan.rate_dps > max {
        return Err(RunError::invalid(
            "plan.rate_dps",
            format!(
                "plan.rate_dps {} °/s is above the table's limit of {max} °/s (--max-rate-dps)",
                plan.rate_dps
            ),
        ));
    }
    Ok(())
}

/// The controller's own ceilings (Acutrol3000 `:LIM:ABS? n`, `None` per axis when the
/// controller gives none): every position's β and γ on their controller axes within a
/// limited axis's travel, and the plan's rate within the spun axis's rate ceiling;
/// `422` naming the limit rather than letting the controller clamp the command.
pub fn check_controller_limits(
    plan: &Plan,
    geometry: &TableGeometry,
    limits: &[Option<AxisLimits>; 3],
) -> Result<(), RunError> {
    let wrap = wrap_deg;
    for (k, p) in plan.positions.iter().enumerate() {
        let c = geometry.controller_deg(0.0, p.beta_deg, p.gamma_deg);
        for (m, what) in [(geometry.middle, "beta_deg"), (geometry.inner, "gamma_deg")] {
            let i = usize::from(m.controller_axis.clamp(1, 3) - 1);
            let Some(l) = limits[i] else { continue };
            let (Some(lo), Some(hi)) = (l.low_deg, l.high_deg) else {
                continue;
            };
            let deg = wrap(c[i]);
            if !(lo..=hi).contains(&deg) {
                let (side, lim) = if deg > hi { ("high", hi) } else { ("low", lo) };
                return Err(RunError::invalid(
                    format!("plan.positions[{k}].{what}"),
                    format!(
                        "plan.positions[{k}].{what} puts controller axis {} at {deg}°, beyond \
                         the controller's {side} position limit {lim}° (:LIM:ABS? {})",
                        l.axis, l.axis
                    ),
                ));
            }
        }
    }
    let outer = usize::from(geometry.outer.controller_axis.clamp(1, 3) - 1);
    if let Some(l) = limits[outer]
        && plan.rate_dps > l.rate_dps
    {
        return Err(RunError::invalid(
            "plan.rate_dps",
            format!(
                "plan.rate_dps {} °/s is above the controller's rate limit {} °/s on axis {} \
                 (:LIM:ABS? {})",
                plan.rate_dps, l.rate_dps, l.axis, l.axis
            ),
        ));
    }
    Ok(())
}

/// An angle in (−180°, 180°], as a limited axis's travel is stated.
fn wrap_deg(d: f64) -> f64 {
    let w = (d + 180.0).rem_euclid(360.0) - 180.0;
    if w == -180.0 { 180.0 } else { w }
}

/// The β travel ±B the controller allows (`:LIM:ABS?` of the middle axis, through the
/// table geometry's sign and zero offset): the largest B, in 0.5° steps up to 180°,
/// such that every β in [−B, B] stays within the axis's limits. `None` when the
/// controller gives no limits for that axis (the station's protocol: its own ±180°).
pub fn beta_travel_deg(geometry: &TableGeometry, limits: &[Option<AxisLimits>; 3]) -> Option<f64> {
    let i = usize::from(geometry.middle.controller_axis.clamp(1, 3) - 1);
    let l = limits[i]?;
    let (lo, hi) = (l.low_deg?, l.high_deg?);
    let within =
        |beta: f64| (lo..=hi).contains(&wrap_deg(geometry.controller_deg(0.0, beta, 0.0)[i]));
    let mut b = 0.0;
    while b < 180.0 && within(b + 0.5) && within(-(b + 0.5)) {
        b += 0.5;
    }
    Some(b)
}

/// The controller's rate ceiling on the spun (outer) axis, °/s, when it gives one.
pub fn rate_ceiling_dps(geometry: &TableGeometry, limits: &[Option<AxisLimits>; 3]) -> Option<f64> {
    let i = usize::from(geometry.outer.controller_axis.clamp(1, 3) - 1);
    limits[i].map(|l| l.rate_dps)
}

/// Checks a plan and layout as `POST /api/runs` does: ranges (naming the field), the
/// sample clock, and observability (naming the accelerometer and direction). With
/// `allow_unobservable` (the operator's opt-in) a rank-deficient plan passes; the blind
/// spots are returned (empty when the plan sees everything).
pub fn validate(
    plan: &Plan,
    imu: &ImuLayout,
    allow_unobservable: bool,
    limits: &Limits,
) -> Result<Vec<BlindSpot>, RunError> {
    plan.validate()
        .map_err(|e| RunError::invalid(e.field.clone(), e.to_string()))?;
    check_max_rate(plan, limits.max_rate_dps)?;
    imu.validate()
        .map_err(|e| RunError::invalid(e.field.clone(), e.to_string()))?;
    let rate_hz = limits.rate_hz;
    if calib_solver::plan::window_samples(plan.static_dwell_s, rate_hz) == 0 {
        return Err(RunError::invalid(
            "plan.static_dwell_s",
            format!("plan.static_dwell_s is shorter than one sample at {rate_hz} Hz"),
        ));
    }
    if rate_hz * 360.0 / plan.rate_dps < 4.0 {
        return Err(RunError::invalid(
            "plan.rate_dps",
            format!("plan.rate_dps gives fewer than 4 samples per revolution at {rate_hz} Hz"),
        ));
    }
    match calib_solver::observability::check(plan, imu, &limits.geometry) {
        Ok(_) => Ok(Vec::new()),
        Err(e) if allow_unobservable => Ok(e.blind),
        Err(e) => Err(RunError::Invalid {
            field: Some("plan.positions".into()),
            message: format!(
                "the plan is rank-deficient: {e} (set allow_unobservable to run it anyway)"
            ),
        }),
    }
}

/// A plan with its warm-up over calib-solver's 24 h of sample clock is refused naming
/// `warmup_s` (the plan alone is checked by `Plan::validate`).
pub fn check_duration(plan: &Plan, warmup_s: f64) -> Result<(), RunError> {
    let max = calib_solver::plan::MAX_DURATION_S;
    let total = plan.duration_s() + warmup_s;
    if total > max {
        return Err(RunError::invalid(
            "warmup_s",
            format!(
                "warmup_s: with its {warmup_s} s warm-up the plan takes {:.1} h of sample \
                 clock; at most {:.0} h",
                total / 3600.0,
                max / 3600.0
            ),
        ));
    }
    Ok(())
}

/// One line naming every blind accelerometer and direction.
pub fn describe_blind(blind: &[BlindSpot]) -> String {
    blind
        .iter()
        .map(|b| {
            format!(
                "accelerometer {} along ({:.3}, {:.3}, {:.3}) (rank {})",
                b.accelerometer, b.direction[0], b.direction[1], b.direction[2], b.rank
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

fn pending_step(
    index: usize,
    position: i64,
    gamma_deg: f64,
    beta_deg: f64,
    kind: StepKind,
    azimuth_deg: Option<f64>,
) -> StepRow {
    StepRow {
        index: index as i64,
        position,
        gamma_deg,
        beta_deg,
        kind,
        azimuth_deg,
        state: StepState::Pending,
        first_index: None,
        last_index: None,
        samples: 0,
        lost: 0,
        stats: None,
    }
}

/// The steps of a plan, in order: per position, one static step per azimuth, then its
/// rotation.
pub fn plan_steps(plan: &Plan) -> Vec<StepRow> {
    let mut steps = Vec::new();
    for (k, p) in plan.positions.iter().enumerate() {
        let position = k as i64 + 1;
        for n in 0..plan.azimuths {
            steps.push(pending_step(
                steps.len(),
                position,
                p.gamma_deg,
                p.beta_deg,
                StepKind::Static,
                Some(plan.azimuth_deg(n)),
            ));
        }
        steps.push(pending_step(
            steps.len(),
            position,
            p.gamma_deg,
            p.beta_deg,
            StepKind::Rotation,
            None,
        ));
    }
    steps
}

/// A noise run's one step: the recording at rest.
pub fn noise_steps() -> Vec<StepRow> {
    vec![pending_step(0, 1, 0.0, 0.0, StepKind::Static, None)]
}

/// `POST /api/runs` body: every field optional (the spec's default plan and timing).
#[derive(Debug, Clone, Default, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateRun {
    pub label: Option<String>,
    pub plan: Option<calib_solver::Plan>,
    pub imu: Option<calib_solver::ImuLayout>,
    /// IMU warm-up before the first position, s of the sample clock (default: the
    /// station's `--warmup-s`).
    pub warmup_s: Option<f64>,
    /// The operator accepts a rank-deficient plan (default false: refused with 422);
    /// the result then reports the blind components `observable: false`.
    pub allow_unobservable: Option<bool>,
    /// The unit under test: `{"model", "serial"}`, both optional.
    pub unit: Option<crate::handover::Unit>,
    /// Who runs the calibration (stated on the certificate).
    pub operator: Option<String>,
    /// `{"nominal_rho_mm": [[x, y, z] per accelerometer], "tolerance_mm": t}`: the
    /// result then carries the verdict by ILAC-G8's guarded rule.
    pub acceptance: Option<calib_solver::acceptance::Criterion>,
    /// `lever_arm` (default) or `noise` (the IMU at rest for `duration_s`; no `plan`).
    pub kind: Option<RunKind>,
    /// Noise runs: seconds of the sample clock to record (default 3600, ≤ 86400).
    pub duration_s: Option<f64>,
    /// The run is to have a calibration certificate: `unit.serial`, `unit.model` and
    /// `operator` are then required (422 naming the one missing).
    pub certificate: Option<bool>,
    /// Ambient temperature during the run, °C (−50 to 100), stated on the certificate.
    pub ambient_c: Option<f64>,
    /// Who checks and approves the certificate (stated on it).
    pub approver: Option<String>,
}

/// The record's fields of a run request: `certificate` (the fields it requires),
/// `ambient_c`, `approver`. Returns the ambient temperature and approver to store.
pub fn record_fields(
    certificate: Option<bool>,
    ambient_c: Option<f64>,
    approver: &Option<String>,
    meta: &crate::handover::RunMetadata,
) -> Result<(Option<f64>, Option<String>), RunError> {
    if certificate == Some(true)
        && let Some(field) = crate::ledger::missing_fields(meta).first()
    {
        return Err(RunError::invalid(
            *field,
            format!(
                "{field} is required for a run with \"certificate\": true (a certificate \
                 states the unit's serial and model and the operator)"
            ),
        ));
    }
    if let Some(t) = ambient_c
        && !(t.is_finite() && (-50.0..=100.0).contains(&t))
    {
        return Err(RunError::invalid(
            "ambient_c",
            "ambient_c must be a temperature in °C between -50 and 100",
        ));
    }
    let approver = crate::handover::clean_text("approver", approver)?;
    Ok((ambient_c, approver))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_plan_has_its_azimuths_then_a_rotation_per_position() {
        let plan = Plan::default();
        let steps = plan_steps(&plan);
        let per = plan.azimuths as usize + 1;
        assert_eq!(steps.len(), plan.positions.len() * per);
        for (i, s) in steps.iter().enumerate() {
            assert_eq!(s.index, i as i64);
            assert_eq!(s.position, (i / per) as i64 + 1);
            let rotation = i % per == per - 1;
            assert_eq!(s.kind == StepKind::Rotation, rotation);
            assert_eq!(s.azimuth_deg.is_none(), rotation);
            assert_eq!(s.state, StepState::Pending);
        }
    }

    #[test]
    fn controller_limits_refuse_a_plan_beyond_them_naming_the_limit() {
        let lim = |axis, travel: Option<f64>| {
            Some(AxisLimits {
                axis,
                rate_dps: 100.0,
                accel_dps2: 200.0,
                jerk_dps3: 5000.0,
                low_deg: travel.map(|t| -t),
                high_deg: travel,
                vtrip_dps: None,
            })
        };
        let limits = [lim(1, None), lim(2, Some(80.0)), lim(3, Some(170.0))];
        let g = TableGeometry::default();
        let mut plan = Plan {
            rate_dps: 90.0,
            ..Plan::default()
        };
        let worst = plan
            .positions
            .iter()
            .map(|p| p.beta_deg.abs())
            .fold(0.0, f64::max);
        if worst > 80.0 {
            let e = check_controller_limits(&plan, &g, &limits).unwrap_err();
            assert!(e.to_string().contains("(:LIM:ABS? 2)"), "{e}");
        }
        plan.positions.retain(|p| p.beta_deg.abs() <= 80.0);
        check_controller_limits(&plan, &g, &limits).unwrap();
        check_controller_limits(&plan, &g, &[None; 3]).unwrap();
        plan.positions[0].beta_deg = -81.0;
        let e = check_controller_limits(&plan, &g, &limits).unwrap_err();
        assert!(
            e.to_string()
                .contains("beyond the controller's low position limit -80° (:LIM:ABS? 2)"),
            "{e}"
        );
        plan.positions[0].beta_deg = 0.0;
        plan.rate_dps = 120.0;
        let e = check_controller_limits(&plan, &g, &limits).unwrap_err();
        assert!(
            e.to_string()
                .contains("controller's rate limit 100 °/s on axis 1"),
            "{e}"
        );
        // What the designer may use: β within ±80°, the spun axis's 100 °/s.
        assert_eq!(beta_travel_deg(&g, &limits), Some(80.0));
        assert_eq!(rate_ceiling_dps(&g, &limits), Some(100.0));
        assert_eq!(beta_travel_deg(&g, &[None; 3]), None);
        // A β zero 10° off the controller's: 10° less travel on one side.
        let mut shifted = g;
        shifted.middle.zero_offset_deg = 10.0;
        assert_eq!(beta_travel_deg(&shifted, &limits), Some(70.0));
    }

    #[test]
    fn refusals_name_their_field() {
        let field = |e: RunError| match e {
            RunError::Invalid { field, .. } => field,
            other => panic!("{other}"),
        };
        assert_eq!(
            field(kind(None, Some(60.0)).unwrap_err()).as_deref(),
            Some("duration_s")
        );
        assert_eq!(
            field(kind(Some(RunKind::LeverArm), Some(1.0)).unwrap_err()).as_deref(),
            Some("duration_s")
        );
        assert_eq!(
            kind(Some(RunKind::Noise), Some(60.0)).unwrap(),
            RunKind::Noise
        );
        // An unknown kind is refused as the body is read, naming `kind`.
        let e = serde_json::from_str::<CreateRun>(r#"{"kind": "x"}"#).unwrap_err();
        assert!(e.to_string().contains("unknown variant"), "{e}");
        assert_eq!(
            field(check_warmup(-1.0).unwrap_err()).as_deref(),
            Some("warmup_s")
        );
        assert_eq!(
            field(noise_duration(Some(5.0)).unwrap_err()).as_deref(),
            Some("duration_s")
        );
        let limits = Limits {
            rate_hz: 1000.0,
            max_rate_dps: 50.0,
            geometry: TableGeometry::default(),
        };
        let e = validate(&Plan::default(), &ImuLayout::default(), false, &limits).unwrap_err();
        assert_eq!(field(e).as_deref(), Some("plan.rate_dps"));
    }
}
