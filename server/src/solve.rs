//! The bridge to `calib-solver`: the run's persisted step statistics → `solve`, and
//! plan prediction with the station's noise model and Type B inputs.

use calib_solver::geometry::TableGeometry;
use calib_solver::{ImuLayout, Plan, PositionData, SolveInput, StaticStats};

use crate::AppState;
use crate::model::{StepRow, StepStats};

/// Solves the lever arms and the error model from a run's steps (every one finished, its statistics in
/// [`StepRow::stats`]) with the run's noise model and Type B inputs.
pub fn solve_steps(
    plan: &Plan,
    imu: &ImuLayout,
    geometry: &TableGeometry,
    steps: &[StepRow],
    noise: &calib_solver::NoiseModel,
    type_b: &calib_solver::TypeBInputs,
    site_latitude_deg: Option<f64>,
) -> Result<calib_solver::Calibration, String> {
    let mut positions = Vec::with_capacity(plan.positions.len());
    for k in 1..=plan.positions.len() as i64 {
        let mut statics: Vec<(f64, StaticStats)> = Vec::new();
        let mut rotation = None;
        for row in steps.iter().filter(|r| r.position == k) {
            let stats = row
                .stats
                .as_ref()
                .ok_or_else(|| format!("step {} has no statistics", row.index))?;
            match stats {
                StepStats::Static(s) => statics.push((row.azimuth_deg.unwrap_or(0.0), s.clone())),
                StepStats::Rotation(r) => rotation = Some(r.clone()),
                StepStats::Noise { .. } => {}
            }
        }
        statics.sort_by(|a, b| a.0.total_cmp(&b.0));
        let rotation = rotation.ok_or_else(|| format!("position {k} has no rotation step"))?;
        positions.push(PositionData {
            statics: statics.into_iter().map(|(_, s)| s).collect(),
            rotation,
        });
    }
    let input = SolveInput {
        plan: plan.clone(),
        imu: imu.clone(),
        geometry: *geometry,
        noise: *noise,
        type_b: *type_b,
        positions,
        site_latitude_deg,
    };
    calib_solver::solve(&input).map_err(|e| e.to_string())
}

/// The prediction of a valid plan with the given noise model (a request's `noise` or a
/// unit's noise run) and the station's Type B inputs; a blind component's `std_mm`,
/// `expanded_mm` and `random_std_mm` are `None` (the solver states no figure for it).
pub fn predict_with_noise(
    state: &AppState,
    plan: &Plan,
    imu: &ImuLayout,
    geometry: &TableGeometry,
    noise: &calib_solver::NoiseModel,
) -> Result<calib_solver::Prediction, String> {
    calib_solver::predict::predict_allowing_unobservable(
        plan,
        imu,
        geometry,
        noise,
        &state.config.type_b(),
    )
    .map_err(|e| e.to_string())
}
