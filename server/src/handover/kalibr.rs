//! `GET /api/runs/{id}/kalibr-imu.yaml` (service-contract.md, "The IMU's whole error
//! model"): the unit in the IMU YAML the Kalibr toolbox (ethz-asl/kalibr) reads, with the
//! intrinsics of its `scale-misalignment-size-effect` model.
//!
//! - Noise, from the unit's latest completed noise run, in Kalibr's continuous-time
//!   units: `accelerometer_noise_density` = N·1e-6·g (m/s²/√Hz),
//!   `accelerometer_random_walk` = K·1e-6·g (m/s³/√Hz), `gyroscope_noise_density` = ARW
//!   (°/√h) · π/180 / 60 (rad/s/√Hz), `gyroscope_random_walk` = RRW (°/h/√h) · π/180 /
//!   3600 / 60 (rad/s²/√Hz); each the largest over the unit's three sensors (Kalibr has
//!   one figure per kind). A random walk the noise run did not resolve (0 or null) is
//!   written as twice its standard uncertainty, never 0 (Kalibr refuses 0), and said so
//!   in a comment; with no uncertainty either it is a 409.
//! - Intrinsics (Kalibr's `IccScaledMisalignedSizeEffectImu`): a reads
//!   `M_a·a_i + b`, a gyro `M_g·C_gyro_i·ω_i + A·a_i + b`, M lower-triangular, in
//!   Kalibr's IMU frame i. The station's model reads S·x_П + b (rows of S the sensitive
//!   vectors (1 + scale_factor)·axis, instrument frame П), so S_a = M_a·Q (rows of Q
//!   orthonormal: Gram–Schmidt of S_a's rows, i.e. frame i has x along accelerometer 1's
//!   axis, y in the plane of accelerometers 1 and 2), and S_g·Qᵀ = M_g·C_gyro_i likewise.
//!   `A` (g-sensitivity) is not measured: zeros. The size effect: `rx_i` = 0 (Kalibr
//!   keeps it fixed), `ry_i`, `rz_i` = Q·(ρ_y − ρ_x), Q·(ρ_z − ρ_x) in m. Q itself is
//!   printed as a comment (`R_i_instrument`), so the frame can be tied back to П.

use axum::extract::{Path, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use calib_solver::model::{BiasFigure, ErrorModel, SensorModel};

use crate::AppState;
use crate::error::{ApiError, ErrorBody};
use crate::model::result::NoiseResult;

/// Standard gravity, the µg unit's g (the noise run's convention).
const G: f64 = calib_solver::geometry::G;

/// A lever-arm result's accelerometer, as far as the size effect needs it.
#[derive(Debug, Clone)]
pub struct Arm {
    pub rho_mm: [f64; 3],
}

type M3 = [[f64; 3]; 3];

/// S = L·Q, L lower-triangular with a positive diagonal, Q's rows orthonormal
/// (Gram–Schmidt of S's rows in order).
fn lq(s: &M3) -> Result<(M3, M3), String> {
    let dot = |a: &[f64; 3], b: &[f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let mut l = [[0.0; 3]; 3];
    let mut q = [[0.0; 3]; 3];
    for i in 0..3 {
        let mut v = s[i];
        for j in 0..i {
            l[i][j] = dot(&s[i], &q[j]);
            for c in 0..3 {
                v[c] -= l[i][j] * q[j][c];
            }
        }
        let n = dot(&v, &v).sqrt();
        let floor = 1e-6 * dot(&s[i], &s[i]).sqrt();
        if n.is_nan() || n <= floor {
            return Err(format!(
                "sensitive vector {} lies in the plane of the others",
                i + 1
            ));
        }
        l[i][i] = n;
        q[i] = v.map(|x| x / n);
    }
    Ok((l, q))
}

fn mul_t(a: &M3, b: &M3) -> M3 {
    std::array::from_fn(|r| std::array::from_fn(|c| (0..3).map(|k| a[r][k] * b[c][k]).sum()))
}

fn mul_v(a: &M3, v: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|r| (0..3).map(|k| a[r][k] * v[k]).sum())
}

/// The 3×3 S of one kind of sensor, or the figure Kalibr's M needs that the plan did
/// not observe.
fn sensitivity<B: BiasFigure>(sensors: &[SensorModel<B>]) -> Result<M3, String> {
    if sensors.len() != 3 {
        return Err(format!(
            "Kalibr's model is of a three-axis IMU; the model has {} {}s",
            sensors.len(),
            B::SENSOR
        ));
    }
    let mut s = [[0.0; 3]; 3];
    for (i, m) in sensors.iter().enumerate() {
        let (Some(sf), Some(axis)) = (m.scale_factor_ppm, m.axis) else {
            let why = m
                .not_observed
                .axis
                .clone()
                .or(m.not_observed.scale_factor_ppm.clone())
                .unwrap_or_default();
            return Err(format!(
                "{} {}'s scale factor and axis (Kalibr's M) were not observed: {why}",
                B::SENSOR,
                m.index
            ));
        };
        s[i] = axis.map(|a| a * (1.0 + sf * 1e-6));
    }
    Ok(s)
}

/// The largest of `values`, or None when none is a number.
fn largest(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    values.flatten().filter(|v| v.is_finite()).reduce(f64::max)
}

/// A random walk for Kalibr: the largest resolved one, else twice the largest standard
/// uncertainty (with a comment), never 0.
fn walk(
    what: &str,
    values: Vec<(Option<f64>, Option<f64>)>,
    per_unit: f64,
    notes: &mut Vec<String>,
) -> Result<f64, String> {
    if let Some(v) = largest(values.iter().map(|v| v.0)).filter(|v| *v > 0.0) {
        return Ok(v * per_unit);
    }
    match largest(values.iter().map(|v| v.1)).filter(|u| *u > 0.0) {
        Some(u) => {
            notes.push(format!(
                "{what}: not resolved by the noise run; written as 2 × its standard \
                 uncertainty (Kalibr refuses 0)"
            ));
            Ok(2.0 * u * per_unit)
        }
        None => Err(format!(
            "the noise run resolved no {what} and gives no uncertainty for it (Kalibr \
             refuses 0): record a longer noise run"
        )),
    }
}

fn yaml_matrix(m: &M3, indent: &str) -> String {
    m.iter()
        .map(|r| format!("{indent}- [{:e}, {:e}, {:e}]\n", r[0], r[1], r[2]))
        .collect()
}

fn yaml_vec(v: &[f64; 3]) -> String {
    format!("[{:e}, {:e}, {:e}]", v[0], v[1], v[2])
}

/// The YAML of run `run` (its model and lever arms) with noise run `noise_run`'s figures.
pub fn kalibr_yaml(
    run: i64,
    model: &ErrorModel,
    arms: &[Arm],
    noise_run: i64,
    noise: &NoiseResult,
) -> Result<String, String> {
    let mut notes = Vec::new();
    let acc_n = largest(noise.accelerometers.iter().map(|a| a.white_ug_rthz))
        .ok_or("the noise run has no accelerometer white noise")?
        * 1e-6
        * G;
    let acc_k = walk(
        "accelerometer_random_walk",
        noise
            .accelerometers
            .iter()
            .map(|a| (a.bias_walk_ug_rts, a.bias_walk_ug_rts_u))
            .collect(),
        1e-6 * G,
        &mut notes,
    )?;
    let deg = std::f64::consts::PI / 180.0;
    let gyro_n = largest(noise.gyros.iter().map(|g| g.arw_deg_rth))
        .ok_or("the noise run has no gyro angle random walk")?
        * deg
        / 60.0;
    let gyro_k = walk(
        "gyroscope_random_walk",
        noise
            .gyros
            .iter()
            .map(|g| (g.rate_random_walk_deg_h_rth, g.rate_random_walk_deg_h_rth_u))
            .collect(),
        deg / 3600.0 / 60.0,
        &mut notes,
    )?;
    if !(noise.rate_hz.is_finite() && noise.rate_hz > 0.0) {
        return Err("the noise run has no IMU rate".into());
    }
    let s_a = sensitivity(&model.accelerometers)?;
    let s_g = sensitivity(&model.gyros)?;
    let (m_a, q) = lq(&s_a)?;
    let (m_g, c_gyro_i) = lq(&mul_t(&s_g, &q))?;
    if arms.len() != 3 {
        return Err(format!(
            "the size effect needs three accelerometers' lever arms; the result has {}",
            arms.len()
        ));
    }
    let rel = |i: usize| -> [f64; 3] {
        let d: [f64; 3] = std::array::from_fn(|c| (arms[i].rho_mm[c] - arms[0].rho_mm[c]) * 1e-3);
        mul_v(&q, &d)
    };
    let mut y = String::new();
    y.push_str(&format!(
        "# Kalibr IMU configuration of run {run} (turntable calibration station).\n\
         # Noise: noise run {noise_run}, continuous-time (IEEE Std 952 Allan figures), the\n\
         # largest over the three sensors. Intrinsics: Kalibr's\n\
         # scale-misalignment-size-effect model in its IMU frame i, which is the instrument\n\
         # frame rotated by R_i_instrument (x along accelerometer 1, y in the plane of\n\
         # accelerometers 1 and 2):\n"
    ));
    for r in &q {
        y.push_str(&format!("#   R_i_instrument: {}\n", yaml_vec(r)));
    }
    for n in &notes {
        y.push_str(&format!("# Note: {n}\n"));
    }
    y.push_str(&format!(
        "accelerometer_noise_density: {acc_n:e}  # m/s^2/sqrt(Hz)\n\
         accelerometer_random_walk: {acc_k:e}  # m/s^3/sqrt(Hz)\n\
         gyroscope_noise_density: {gyro_n:e}  # rad/s/sqrt(Hz)\n\
         gyroscope_random_walk: {gyro_k:e}  # rad/s^2/sqrt(Hz)\n\
         rostopic: /imu0\n\
         update_rate: {:?}  # Hz\n\
         model: scale-misalignment-size-effect\n\
         accelerometers:\n  M:\n{}  rx_i: {}  # m\n  ry_i: {}  # m\n  rz_i: {}  # m\n\
         gyroscopes:\n  M:\n{}  A:  # (rad/s)/(m/s^2): not measured\n{}  C_gyro_i:\n{}",
        noise.rate_hz,
        yaml_matrix(&m_a, "    "),
        yaml_vec(&[0.0; 3]),
        yaml_vec(&rel(1)),
        yaml_vec(&rel(2)),
        yaml_matrix(&m_g, "    "),
        yaml_matrix(&[[0.0; 3]; 3], "    "),
        yaml_matrix(&c_gyro_i, "    "),
    ));
    Ok(y)
}

#[utoipa::path(get, path = "/api/runs/{id}/kalibr-imu.yaml", params(("id" = String, Path)),
    responses((status = 200, description = "Kalibr's IMU YAML: noise from the unit's latest noise run, the scale-misalignment-size-effect intrinsics from the run's model", content_type = "application/yaml"),
        (status = 404, description = "no such run", body = ErrorBody),
        (status = 409, description = "not completed, a noise run, no model (solved before it existed) or a figure Kalibr needs not observed, no unit serial, or the unit has no completed noise run", body = ErrorBody)))]
pub async fn kalibr_imu_yaml(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let (row, meta, result) = super::routes::completed(&state, &id).await?;
    if row.kind == crate::model::RunKind::Noise {
        return Err(ApiError::Conflict(
            "a noise run has no Kalibr IMU file: it gives the noise figures of the lever-arm \
             runs' files"
                .into(),
        ));
    }
    let Some(calibration) = result.lever_arm().map(|c| &c.calibration) else {
        return Err(ApiError::Internal(anyhow::anyhow!(
            "run {}'s result is not a lever-arm calibration",
            row.id
        )));
    };
    let Some(model) = calibration.model.clone() else {
        return Err(ApiError::Conflict(format!(
            "run {} has no error model (solved before the station computed one)",
            row.id
        )));
    };
    let arms: Vec<Arm> = calibration
        .accelerometers
        .iter()
        .map(|a| Arm { rho_mm: a.rho_mm })
        .collect();
    let Some(serial) = meta.unit.as_ref().and_then(|u| u.serial.clone()) else {
        return Err(ApiError::Conflict(format!(
            "run {} names no unit serial: Kalibr's noise figures come from the unit's latest \
             noise run",
            row.id
        )));
    };
    let Some(crate::storage::NoiseRun {
        id: noise_id,
        result: noise,
        ..
    }) = state.store.latest_noise_run(&serial).await?
    else {
        return Err(ApiError::Conflict(format!(
            "unit {serial:?} has no completed noise run: record one (POST /api/runs with \
             \"kind\": \"noise\") for Kalibr's noise densities and random walks"
        )));
    };
    let yaml = kalibr_yaml(row.id, &model, &arms, noise_id, &noise)
        .map_err(|why| ApiError::Conflict(format!("run {}: {why}", row.id)))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/yaml".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"run-{}-kalibr-imu.yaml\"", row.id),
            ),
        ],
        yaml,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lq_rebuilds_the_sensitivity_with_a_lower_triangular_m_and_a_rotation() {
        let s = [
            [1.0003, 0.0004, -0.0003],
            [0.0005, 0.99975, 0.0002],
            [-0.0002, 0.0006, 1.00012],
        ];
        let (l, q) = lq(&s).unwrap();
        assert!(l[0][1] == 0.0 && l[0][2] == 0.0 && l[1][2] == 0.0, "{l:?}");
        let qqt = mul_t(&q, &q);
        for r in 0..3 {
            for c in 0..3 {
                let want = if r == c { 1.0 } else { 0.0 };
                assert!((qqt[r][c] - want).abs() < 1e-12);
                let lq: f64 = (0..3).map(|k| l[r][k] * q[k][c]).sum();
                assert!((lq - s[r][c]).abs() < 1e-12);
            }
        }
        // A proper rotation.
        let det = q[0][0] * (q[1][1] * q[2][2] - q[1][2] * q[2][1])
            - q[0][1] * (q[1][0] * q[2][2] - q[1][2] * q[2][0])
            + q[0][2] * (q[1][0] * q[2][1] - q[1][1] * q[2][0]);
        assert!((det - 1.0).abs() < 1e-12, "{det}");
    }

    #[test]
    fn an_unresolved_walk_is_never_zero_and_none_at_all_is_an_error() {
        let mut notes = Vec::new();
        let v = walk("x", vec![(Some(0.0), Some(0.5))], 1.0, &mut notes).unwrap();
        assert_eq!(v, 1.0);
        assert_eq!(notes.len(), 1);
        assert!(walk("x", vec![(None, None)], 1.0, &mut notes).is_err());
    }
}
