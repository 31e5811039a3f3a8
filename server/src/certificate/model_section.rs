//! The certificate's error-model section (service-contract.md, "The IMU's whole error
//! model"): every model figure with its expanded uncertainty U and coverage factor k, the
//! verification — the run's own statics and rotations corrected with the model and the
//! lever arms, residuals before and after, listed and plotted — and the velocity error the
//! measured lever arms remove under a stated vibration (calibration-method.md:
//! Δv ≈ 2π²·θ0²·ν²·t·ρ).
//!
//! It reads typed values: `result.model` as calib-solver's [`ErrorModel`], the residuals
//! and static fits as its [`PositionResidual`] and [`PositionStaticFit`], the plan as its
//! [`calib_solver::Plan`]. A result without a model (solved before the station computed one) prints a
//! line saying so.
//!
//! "Before" is the reading a nominal unit would explain (zero bias, unit scale, nominal
//! axis; for the rotations' Â − Â0 no lever arm); "after" is what is left with the model
//! and the lever arms: for the accelerometers' statics c_k − b − g·(ω̂_k, s·e), for the
//! gyros' rotations Δ_k − ω·(ω̂_k, u) (Δ_k = rotation mean − static constant), for the
//! lever arms Â − Â0 − (W, ρ0).

use calib_solver::geometry::spin_axis_p;
use calib_solver::model::{BiasFigure, DPH, ErrorModel, SensorModel};
use calib_solver::solve::{PositionResidual, PositionStaticFit};
use nalgebra::Vector3;

use super::CertificateInput;
use super::layout::{CONTENT_W, Doc, MARGIN_X};
use super::plot::{self, SERIES_COLORS, Series};

/// The vibration the Δv example states: θ0 (rad), ν (Hz), t (s).
pub const VIBRATION: (f64, f64, f64) = (1e-3, 20.0, 60.0);

/// Δv ≈ 2π²·θ0²·ν²·t·ρ, m/s, for an arm ρ in m (calibration-method.md).
pub fn size_effect_dv(theta0: f64, nu: f64, t: f64, rho_m: f64) -> f64 {
    2.0 * std::f64::consts::PI.powi(2) * theta0 * theta0 * nu * nu * t * rho_m
}

/// The lever-arm calibration the document states (`None` for a noise run's).
fn calibration(c: &CertificateInput) -> Option<&calib_solver::Calibration> {
    c.result.lever_arm().map(|r| &r.calibration)
}

fn fig(v: Option<f64>, decimals: usize) -> String {
    v.filter(|v| v.is_finite())
        .map(|v| format!("{v:.decimals$}"))
        .unwrap_or_else(|| "n/o".into())
}

/// One row per figure of one sensor: value, U, k.
fn sensor_rows<B: BiasFigure>(d: &mut Doc, s: &SensorModel<B>, bias_decimals: usize) {
    let cols = [0.0, 120.0, 230.0, 330.0, 390.0];
    let (b, _, bu) = s.bias.figures();
    let k = format!("{:.2}", s.coverage_factor);
    let name = format!("{} {}", B::SENSOR, s.index);
    d.row(
        &cols,
        &[
            name.clone(),
            format!("bias, {}", B::UNIT),
            fig(b, bias_decimals),
            fig(bu, bias_decimals),
            k.clone(),
        ],
        false,
    );
    d.row(
        &cols,
        &[
            String::new(),
            "scale factor, ppm".into(),
            fig(s.scale_factor_ppm, 1),
            fig(s.scale_factor_expanded_ppm, 1),
            k.clone(),
        ],
        false,
    );
    let axis = s
        .axis
        .map(|a| format!("({:.6}, {:.6}, {:.6})", a[0], a[1], a[2]))
        .unwrap_or_else(|| "n/o".into());
    d.row(
        &cols,
        &[
            String::new(),
            "axis (cone 95 %, mrad)".into(),
            axis,
            fig(s.axis_cone95_mrad, 3),
            k,
        ],
        false,
    );
    let n = &s.not_observed;
    for why in [&n.bias_mps2, &n.bias_dph, &n.scale_factor_ppm, &n.axis]
        .into_iter()
        .flatten()
    {
        d.paragraph(&format!("  n/o: {why}"), 7.5, false);
    }
}

/// Residuals before/after per position, one series pair per sensor.
struct Verification {
    title: &'static str,
    unit: &'static str,
    /// Per sensor: (before, after) per position.
    sensors: Vec<(String, Vec<(f64, f64)>)>,
}

fn verification(c: &CertificateInput, m: &ErrorModel) -> Vec<Verification> {
    let mut out = Vec::new();
    let Some(plan) = c.plan.as_ref() else {
        return out;
    };
    let spin: Vec<Vector3<f64>> = plan
        .positions
        .iter()
        .map(|p| spin_axis_p(p.beta_deg.to_radians(), p.gamma_deg.to_radians()))
        .collect();
    let g = c
        .station
        .type_b
        .as_ref()
        .map_or(calib_solver::TypeBInputs::default().gravity_mps2, |t| {
            t.gravity_mps2
        });
    let omega = plan.rate_dps.to_radians();
    let fits: Vec<PositionStaticFit> = calibration(c)
        .map(|cal| cal.static_fit.clone())
        .unwrap_or_default();
    let nominal = |i: usize| Vector3::ith(i.min(2), 1.0);
    let se = |sf: Option<f64>, axis: Option<[f64; 3]>| -> Option<Vector3<f64>> {
        Some(Vector3::from(axis?) * (1.0 + sf? * 1e-6))
    };
    // Accelerometers' statics: c_k − g·(ω̂_k, e) before; the model's fit residual after.
    let mut acc = Vec::new();
    for (i, a) in m.accelerometers.iter().enumerate() {
        let (Some(b), Some(u)) = (a.bias.bias_mps2, se(a.scale_factor_ppm, a.axis)) else {
            continue;
        };
        let e = c
            .imu
            .as_ref()
            .and_then(|imu| imu.accelerometers.get(i).map(|x| Vector3::from(x.axis)))
            .unwrap_or_else(|| nominal(i));
        let pts: Vec<(f64, f64)> = fits
            .iter()
            .zip(&spin)
            .filter_map(|(f, w)| {
                let c0 = f.accelerometers.get(i)?.constant_mps2;
                Some((c0 - g * w.dot(&e), c0 - b - g * w.dot(&u)))
            })
            .collect();
        acc.push((format!("accel. {}", a.index), pts));
    }
    if !acc.is_empty() {
        out.push(Verification {
            title: "Accelerometers, statics",
            unit: "mm/s²",
            sensors: acc,
        });
    }
    // Gyros' rotations: the model's residual after; before adds back ω·(ω̂_k, u − e).
    let mut gyr = Vec::new();
    for (j, gm) in m.gyros.iter().enumerate() {
        let (Some(u), Some(fit)) = (
            se(gm.scale_factor_ppm, gm.axis),
            m.goodness_of_fit
                .iter()
                .find(|f| f.sensor == "gyro" && f.index == gm.index),
        ) else {
            continue;
        };
        let e = nominal(j);
        let pts: Vec<(f64, f64)> = fit
            .residuals
            .iter()
            .zip(&spin)
            .map(|(r, w)| (r + omega * w.dot(&(u - e)), *r))
            .collect();
        gyr.push((format!("gyro {}", gm.index), pts));
    }
    if !gyr.is_empty() {
        out.push(Verification {
            title: "Gyros, rotations",
            unit: "°/h",
            sensors: gyr,
        });
    }
    // Lever arms: Â − Â0 before, Â − Â0 − (W, ρ0) after.
    let res: Vec<PositionResidual> = calibration(c)
        .map(|cal| cal.residuals.clone())
        .unwrap_or_default();
    let n_acc = res.first().map_or(0, |p| p.accelerometers.len());
    let arms: Vec<(String, Vec<(f64, f64)>)> = (0..n_acc)
        .map(|i| {
            (
                format!("accel. {}", i + 1),
                res.iter()
                    .filter_map(|p| {
                        let e = p.accelerometers.get(i)?;
                        Some((e.delta_mps2, e.residual_mps2))
                    })
                    .collect(),
            )
        })
        .collect();
    if !arms.is_empty() {
        out.push(Verification {
            title: "Rotations with the lever arms",
            unit: "mm/s²",
            sensors: arms,
        });
    }
    out
}

/// Per-unit scale of a verification's values for printing.
fn shown(v: &Verification, x: f64) -> f64 {
    if v.unit == "°/h" { x / DPH } else { x * 1e3 }
}

/// The section (after the checks and plots; a small hook in `render`).
pub fn model_section(d: &mut Doc, c: &CertificateInput) {
    d.heading("7b. The IMU's error model");
    let Some(m) = calibration(c).and_then(|cal| cal.model.clone()) else {
        d.paragraph(
            "This result carries no error model (solved before the station computed one).",
            8.5,
            false,
        );
        return;
    };
    d.paragraph(
        "Each sensor reads bias + (1 + scale factor)·(axis · x), x the specific force at its \
         point or the inertial rate (Earth's included), instrument frame. U = k·u with the \
         coverage factor k of the sensor (Student t at the figures' ν_eff, ≈ 95 %); the axis's \
         U is the half-angle of the 95 % cone about it. n/o: not observed by the plan (why below).",
        8.5,
        false,
    );
    let cols = [0.0, 120.0, 230.0, 330.0, 390.0];
    d.row(
        &cols,
        &[
            "sensor".into(),
            "figure".into(),
            "value".into(),
            "U".into(),
            "k".into(),
        ],
        true,
    );
    for a in &m.accelerometers {
        sensor_rows(d, a, 6);
    }
    for g in &m.gyros {
        sensor_rows(d, g, 3);
    }
    if let Some(why) = &m.not_observed.gyros {
        d.paragraph(&format!("Gyros: {why}"), 8.0, false);
    }
    let lat = m
        .earth_rate
        .site_latitude_deg
        .map_or("not given (gyro biases n/o)".to_string(), |l| {
            format!("{l:.4}°")
        });
    d.paragraph(
        &format!(
            "Earth's rate: site latitude {lat}; the horizontal rate is cancelled over the \
             azimuths; north on the table {}.",
            match (m.north_deg, m.north_std_deg) {
                (Some(n), Some(s)) => format!("{n:.1}° ± {s:.1}° (1σ, a check)"),
                _ => "not resolved".into(),
            }
        ),
        8.5,
        false,
    );
    for f in &m.goodness_of_fit {
        let p = calib_solver::acceptance::fit_check(f.index, f.chi2, f.dof);
        d.paragraph(
            &format!("Fit of {} {} ({}): {}", f.sensor, f.index, f.fit, p.words),
            8.0,
            false,
        );
    }

    // ---- Verification.
    d.gap(4.0);
    d.paragraph(
        "Verification: the run's own statics and rotations corrected with the model and the \
         lever arms. Per position, the residual before (as a nominal unit: no bias, unit \
         scale, nominal axes, no lever arm) and after; the plots show before (dashed) and after \
         (points).",
        8.5,
        false,
    );
    let ver = verification(c, &m);
    for v in &ver {
        d.paragraph(
            &format!("{} ({}), before → after:", v.title, v.unit),
            8.5,
            true,
        );
        for (name, pts) in &v.sensors {
            let cells: Vec<String> = pts
                .iter()
                .enumerate()
                .map(|(k, (b, a))| format!("{}: {:.3} → {:.3}", k + 1, shown(v, *b), shown(v, *a)))
                .collect();
            d.paragraph(&format!("{name}: {}", cells.join("; ")), 7.5, false);
        }
    }
    let (w, h) = (CONTENT_W / 2.0 - 8.0, 140.0);
    for pair in ver.chunks(2) {
        d.need(h + 8.0);
        let y = d.y;
        for (col, v) in pair.iter().enumerate() {
            let mut series = Vec::new();
            for (i, (name, pts)) in v.sensors.iter().enumerate() {
                let color = SERIES_COLORS[i % 3];
                let at = |f: fn(&(f64, f64)) -> f64| -> Vec<(f64, f64)> {
                    pts.iter()
                        .enumerate()
                        .map(|(k, p)| ((k + 1) as f64, shown(v, f(p))))
                        .collect()
                };
                series.push(Series {
                    name: String::new(),
                    color,
                    points: at(|p| p.0),
                    markers: false,
                    dashed: true,
                });
                series.push(Series {
                    name: name.clone(),
                    color,
                    points: at(|p| p.1),
                    markers: true,
                    dashed: false,
                });
            }
            let x = MARGIN_X + col as f32 * (w + 16.0);
            for op in plot::plot(x, y, w, h, v.title, "position", v.unit, &series) {
                d.push(op);
            }
        }
        d.y = y + h + 8.0;
    }

    // ---- What the lever arms are worth.
    let (theta0, nu, t) = VIBRATION;
    let arms: Vec<(usize, f64, f64)> = calibration(c)
        .map(|cal| cal.accelerometers.as_slice())
        .unwrap_or_default()
        .iter()
        .map(|arm| {
            let rho = Vector3::from(arm.rho_mm).norm() * 1e-3;
            let u = arm
                .expanded_mm
                .iter()
                .map(|u| u.unwrap_or(f64::NAN).powi(2))
                .sum::<f64>()
                .sqrt()
                * 1e-3;
            (arm.index, rho, u)
        })
        .collect();
    if !arms.is_empty() {
        d.gap(4.0);
        d.paragraph(
            &format!(
                "What the lever arms are worth (calibration-method.md): under an angular \
                 vibration θ(t) = θ0·sin(2πνt) with θ0 = {:.1} mrad and ν = {nu:.0} Hz, an \
                 uncompensated arm ρ gives a strapdown velocity error Δv ≈ 2π²·θ0²·ν²·t·ρ after \
                 t = {t:.0} s; the measured arms remove it down to what their U leaves:",
                theta0 * 1e3
            ),
            8.5,
            false,
        );
        for (i, rho, u) in arms {
            d.paragraph(
                &format!(
                    "• accelerometer {i}: |ρ| = {:.3} mm → Δv ≈ {:.4} m/s uncompensated; \
                     with the measured ρ, |U| = {:.3} mm → ≤ {:.2e} m/s",
                    rho * 1e3,
                    size_effect_dv(theta0, nu, t, rho),
                    u * 1e3,
                    size_effect_dv(theta0, nu, t, u)
                ),
                8.5,
                false,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_effect_follows_the_method_and_grows_with_the_square_of_the_frequency() {
        // 2π² · (1e-3)² · 20² · 60 · 0.05 = 0.023687 m/s.
        let dv = size_effect_dv(1e-3, 20.0, 60.0, 0.05);
        assert!((dv - 0.023_687).abs() < 1e-6, "{dv}");
        assert!((size_effect_dv(1e-3, 40.0, 60.0, 0.05) / dv - 4.0).abs() < 1e-12);
    }
}
