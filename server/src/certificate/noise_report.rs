//! A noise run's noise report (`GET /api/runs/{id}/certificate.pdf` of a noise run):
//! the unit, the recording, each accelerometer's and gyro's fitted noise figures with
//! their uncertainties (IEEE Std 952 convention), and the Allan deviation plots — never
//! lever arms (a noise run measures none). Issued and kept like a certificate.

use super::layout::{BLACK, CONTENT_W, Doc, MARGIN_X};
use super::plot::{SERIES_COLORS, Series};
use super::{CertificateInput, decorator, layout, or_dash, plot, record};

fn fig(v: Option<f64>, u: Option<f64>, decimals: usize) -> String {
    match (v, u) {
        (Some(v), Some(u)) => format!("{v:.decimals$} ± {u:.decimals$}"),
        (Some(v), None) => format!("{v:.decimals$}"),
        _ => "not resolved".into(),
    }
}

pub fn render(c: &CertificateInput) -> anyhow::Result<Vec<u8>> {
    let Some(r) = c.noise() else {
        anyhow::bail!("run {}: a noise report needs a noise run's result", c.id);
    };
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
    d.field(
        "Recording",
        &format!(
            "{} s of sample clock at {} Hz, {} samples, {} lost; τ0 = {} s",
            super::num(r.duration_s, 0),
            super::num(r.rate_hz, 0),
            r.samples,
            r.lost,
            if r.tau0_s.is_finite() {
                r.tau0_s.to_string()
            } else {
                "—".into()
            }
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
            r.convention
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
    for a in &r.accelerometers {
        d.row(
            &cols,
            &[
                a.index.to_string(),
                fig(a.white_ug_rthz, a.white_ug_rthz_u, 3),
                fig(a.bias_walk_ug_rts, a.bias_walk_ug_rts_u, 4),
                fig(a.bias_instability_ug, a.bias_instability_ug_u, 3),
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
    for g in &r.gyros {
        d.row(
            &cols,
            &[
                g.index.to_string(),
                fig(g.arw_deg_rth, g.arw_deg_rth_u, 4),
                fig(g.bias_instability_deg_h, g.bias_instability_deg_h_u, 4),
                fig(
                    g.rate_random_walk_deg_h_rth,
                    g.rate_random_walk_deg_h_rth_u,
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
    // Per sensor: its index and its Allan points (τ, ADEV).
    type Points = Vec<(f64, Option<f64>)>;
    let series = |list: Vec<(usize, Points)>| -> Vec<Series> {
        list.into_iter()
            .enumerate()
            .map(|(i, (index, points))| Series {
                name: index.to_string(),
                color: SERIES_COLORS[i % 3],
                points: points
                    .into_iter()
                    .filter_map(|(t, a)| {
                        let a = a?;
                        (t > 0.0 && a > 0.0).then(|| (t.log10(), a.log10()))
                    })
                    .collect(),
                markers: true,
                dashed: false,
            })
            .collect()
    };
    let accs = r
        .accelerometers
        .iter()
        .map(|a| {
            (
                a.index,
                a.allan.iter().map(|p| (p.tau_s, p.adev_ug)).collect(),
            )
        })
        .collect();
    let gyros = r
        .gyros
        .iter()
        .map(|g| {
            (
                g.index,
                g.allan.iter().map(|p| (p.tau_s, p.adev_deg_h)).collect(),
            )
        })
        .collect();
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
        &series(accs),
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
        &series(gyros),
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
