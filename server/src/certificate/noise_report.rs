//! A noise run's noise report (`GET /api/runs/{id}/certificate.pdf` of a noise run):
//! the unit, the recording, each accelerometer's and gyro's fitted noise figures with
//! their uncertainties (IEEE Std 952 convention), and the Allan deviation plots — never
//! lever arms (a noise run measures none). Issued and kept like a certificate.

use serde_json::Value;

use super::layout::{BLACK, CONTENT_W, Doc, MARGIN_X};
use super::plot::{SERIES_COLORS, Series};
use super::{CertificateInput, decorator, layout, or_dash, plot, record};

fn fig(v: &Value, u: &Value, decimals: usize) -> String {
    match (v.as_f64(), u.as_f64()) {
        (Some(v), Some(u)) => format!("{v:.decimals$} ± {u:.decimals$}"),
        (Some(v), None) => format!("{v:.decimals$}"),
        _ => "not resolved".into(),
    }
}

pub fn render(c: &CertificateInput) -> anyhow::Result<Vec<u8>> {
    let mut d = Doc::new();
    let heading = match c.issue.as_ref().and_then(|i| i.amendment.as_ref()) {
        Some((n, replaces, _)) => format!("Noise report — amendment {n} of {replaces}"),
        None => "Noise report".to_string(),
    };
    d.text_at(MARGIN_X, d.y, 17.0, true, BLACK, &heading);
    d.y += 20.0;
    d.text_at(
        MARGIN_X,
        d.y,
        10.5,
        false,
        BLACK,
        "IMU noise at rest: Allan deviation and fitted noise terms (not a lever-arm calibration)",
    );
    d.y += 18.0;
    record::issue_block(&mut d, c);

    d.heading("1. Item and recording");
    let unit = c.meta.unit.clone().unwrap_or_default();
    d.field("Run id", &c.id.to_string());
    d.field("Label", &or_dash(c.label.as_deref()));
    d.field("Unit model", &or_dash(unit.model.as_deref()));
    d.field("Unit serial", &or_dash(unit.serial.as_deref()));
    d.field("Operator", &or_dash(c.meta.operator.as_deref()));
    d.field("Started (UTC)", &or_dash(c.started_at.as_deref()));
    d.field("Finished (UTC)", &or_dash(c.finished_at.as_deref()));
    let r = &c.result;
    d.field(
        "Recording",
        &format!(
            "{} s of sample clock at {} Hz, {} samples, {} lost; τ0 = {} s",
            super::num(&r["duration_s"], 0),
            super::num(&r["rate_hz"], 0),
            super::num(&r["samples"], 0),
            super::num(&r["lost"], 0),
            r["tau0_s"].as_f64().map_or("—".into(), |t| t.to_string())
        ),
    );
    d.field(
        "Table (*IDN?)",
        c.station
            .table_identity
            .as_deref()
            .unwrap_or("not recorded"),
    );
    d.field("Software", &c.software);
    record::traceability_fields(&mut d, c);

    d.heading("2. Accelerometers");
    d.paragraph(
        &format!(
            "Convention: {}. Figures with their standard uncertainty; \"not resolved\": the \
             recording is too short or too quiet to fit the term.",
            r["convention"]
                .as_str()
                .unwrap_or("IEEE Std 952 Allan variance")
        ),
        8.5,
        false,
    );
    d.gap(4.0);
    let cols = [0.0, 50.0, 180.0, 310.0];
    d.row(
        &cols,
        &[
            "Accel.",
            "white noise N, µg/√Hz",
            "bias walk K, µg/√s",
            "bias instability B, µg",
        ]
        .map(String::from),
        true,
    );
    let accs = r["accelerometers"].as_array().cloned().unwrap_or_default();
    for a in &accs {
        d.row(
            &cols,
            &[
                super::num(&a["index"], 0),
                fig(&a["white_ug_rthz"], &a["white_ug_rthz_u"], 3),
                fig(&a["bias_walk_ug_rts"], &a["bias_walk_ug_rts_u"], 4),
                fig(&a["bias_instability_ug"], &a["bias_instability_ug_u"], 3),
            ],
            false,
        );
    }
    d.heading("3. Gyros");
    let cols = [0.0, 50.0, 180.0, 310.0];
    d.row(
        &cols,
        &[
            "Gyro",
            "angle random walk, °/√h",
            "bias instability, °/h",
            "rate random walk, °/h/√h",
        ]
        .map(String::from),
        true,
    );
    let gyros = r["gyros"].as_array().cloned().unwrap_or_default();
    for g in &gyros {
        d.row(
            &cols,
            &[
                super::num(&g["index"], 0),
                fig(&g["arw_deg_rth"], &g["arw_deg_rth_u"], 4),
                fig(
                    &g["bias_instability_deg_h"],
                    &g["bias_instability_deg_h_u"],
                    4,
                ),
                fig(
                    &g["rate_random_walk_deg_h_rth"],
                    &g["rate_random_walk_deg_h_rth_u"],
                    4,
                ),
            ],
            false,
        );
    }

    d.heading("4. Allan deviation");
    d.paragraph(
        "Overlapping Allan deviation at octave τ, both axes log10 (τ in s; accelerometers in \
         µg, gyros in °/h).",
        8.5,
        false,
    );
    d.gap(6.0);
    let (w, h) = (CONTENT_W / 2.0 - 8.0, 170.0);
    let series = |list: &[Value], key: &str| -> Vec<Series> {
        list.iter()
            .enumerate()
            .map(|(i, s)| Series {
                name: super::num(&s["index"], 0),
                color: SERIES_COLORS[i % 3],
                points: s["allan"]
                    .as_array()
                    .map(|pts| {
                        pts.iter()
                            .filter_map(|p| {
                                let (t, a) = (p["tau_s"].as_f64()?, p[key].as_f64()?);
                                (t > 0.0 && a > 0.0).then(|| (t.log10(), a.log10()))
                            })
                            .collect()
                    })
                    .unwrap_or_default(),
                markers: true,
                dashed: false,
            })
            .collect()
    };
    d.need(h + 8.0);
    let y = d.y;
    for op in plot::plot(
        MARGIN_X,
        y,
        w,
        h,
        "Accelerometers",
        "log10 τ, s",
        "log10 ADEV, µg",
        &series(&accs, "adev_ug"),
    ) {
        d.push(op);
    }
    for op in plot::plot(
        MARGIN_X + w + 16.0,
        y,
        w,
        h,
        "Gyros",
        "log10 τ, s",
        "log10 ADEV, °/h",
        &series(&gyros, "adev_deg_h"),
    ) {
        d.push(op);
    }
    d.y = y + h + 8.0;
    d.paragraph(
        "The figures in full precision are the run's result JSON (GET /api/runs/{id}/result). \
         A noise run measures no lever arms and hands over no calibration file.",
        8.0,
        false,
    );

    let fonts = super::fonts_for(&mut d, c)?;
    let decorate = decorator("Noise report", c);
    let mut metadata = krilla::metadata::Metadata::new()
        .title(format!("Noise report, run {}", c.id))
        .creator(c.software.clone())
        .language("en".into());
    if let Some(op) = &c.meta.operator {
        metadata = metadata.authors(vec![op.clone()]);
    }
    layout::render(&d.pages, decorate, metadata, &fonts)
}
