//! Line plots as vector paths (PDF path operators, no images): a frame, ticks with
//! labels, one polyline (and point markers) per series, a legend.

use super::layout::{BLACK, Color, GREY, LIGHT, Op, text_width};

pub struct Series {
    pub name: String,
    pub color: Color,
    pub points: Vec<(f64, f64)>,
    /// Draw the points as markers (measured values) or only a line (a fitted curve).
    pub markers: bool,
    pub dashed: bool,
}

pub const SERIES_COLORS: [Color; 3] = [Color(31, 119, 180), Color(214, 39, 40), Color(44, 160, 44)];

/// "Nice" tick values covering [lo, hi].
fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = (hi - lo).abs().max(1e-300);
    let raw = span / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() * step;
    let mut out = Vec::new();
    let mut v = first;
    while v <= hi + step * 1e-9 && out.len() < 20 {
        out.push(if v.abs() < step * 1e-9 { 0.0 } else { v });
        v += step;
    }
    out
}

fn tick_label(v: f64, step: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    if step.abs() < 1e-3 {
        // Sub-µm scatter (an ideal IMU): scientific notation says it plainly.
        return format!("{v:.1e}");
    }
    let mut decimals = 0usize;
    while decimals < 6 {
        let scaled = step * 10f64.powi(decimals as i32);
        if scaled.round() != 0.0 && (scaled - scaled.round()).abs() < 1e-6 * scaled.abs() {
            break;
        }
        decimals += 1;
    }
    format!("{v:.decimals$}")
}

/// The ops of one plot in the box (x, y, w, h) (top left, points).
#[allow(clippy::too_many_arguments)]
pub fn plot(
    x: f32,
    y: f32,
    w: f32,
    h: f32,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Vec<Op> {
    let mut ops = Vec::new();
    let text = |ops: &mut Vec<Op>, x: f32, y: f32, size: f32, color: Color, t: &str| {
        ops.push(Op::Text {
            x,
            y,
            size,
            bold: false,
            color,
            text: t.to_string(),
        })
    };
    // The plotting area inside the box: room for the title, tick labels and legend.
    let (l, r, t, b) = (x + 42.0, x + w - 6.0, y + 16.0, y + h - 30.0);
    ops.push(Op::Text {
        x,
        y: y + 9.0,
        size: 8.5,
        bold: true,
        color: BLACK,
        text: title.to_string(),
    });
    let finite: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .collect();
    ops.push(Op::Path {
        points: vec![(l, t), (r, t), (r, b), (l, b)],
        width: 0.5,
        color: GREY,
        closed: true,
        dash: false,
    });
    if finite.is_empty() {
        text(&mut ops, l + 6.0, (t + b) / 2.0, 8.0, GREY, "no data");
        return ops;
    }
    let (mut x0, mut x1) = finite
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.0), b.max(p.0))
        });
    let (mut y0, mut y1) = finite
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.1), b.max(p.1))
        });
    if x1 - x0 <= 0.0 {
        x0 -= 0.5;
        x1 += 0.5;
    }
    if y1 - y0 <= f64::EPSILON * y0.abs().max(1e-12) {
        let pad = y0.abs().max(1e-6) * 0.1;
        y0 -= pad;
        y1 += pad;
    }
    let pad = (y1 - y0) * 0.08;
    y0 -= pad;
    y1 += pad;
    let sx = |v: f64| l + ((v - x0) / (x1 - x0)) as f32 * (r - l);
    let sy = |v: f64| b - ((v - y0) / (y1 - y0)) as f32 * (b - t);

    let yt = ticks(y0, y1, 4);
    let ystep = if yt.len() > 1 { yt[1] - yt[0] } else { 1.0 };
    for v in &yt {
        let py = sy(*v);
        ops.push(Op::Path {
            points: vec![(l, py), (r, py)],
            width: 0.25,
            color: LIGHT,
            closed: false,
            dash: false,
        });
        let s = tick_label(*v, ystep);
        text(
            &mut ops,
            l - 3.0 - text_width(&s, 6.5),
            py + 2.2,
            6.5,
            GREY,
            &s,
        );
    }
    let xt = ticks(x0, x1, 6);
    let xstep = if xt.len() > 1 { xt[1] - xt[0] } else { 1.0 };
    for v in &xt {
        let px = sx(*v);
        ops.push(Op::Path {
            points: vec![(px, b), (px, b + 3.0)],
            width: 0.5,
            color: GREY,
            closed: false,
            dash: false,
        });
        let s = tick_label(*v, xstep);
        text(
            &mut ops,
            px - text_width(&s, 6.5) / 2.0,
            b + 10.0,
            6.5,
            GREY,
            &s,
        );
    }
    text(
        &mut ops,
        r - text_width(x_label, 7.0),
        b + 19.0,
        7.0,
        GREY,
        x_label,
    );
    text(&mut ops, l, t - 2.0, 6.5, GREY, y_label);

    for s in series {
        let pts: Vec<(f32, f32)> = s
            .points
            .iter()
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .map(|&(a, b)| (sx(a), sy(b)))
            .collect();
        if pts.len() >= 2 {
            ops.push(Op::Path {
                points: pts.clone(),
                width: if s.markers { 0.6 } else { 0.9 },
                color: s.color,
                closed: false,
                dash: s.dashed,
            });
        }
        if s.markers {
            for (px, py) in pts {
                let d = 1.4;
                ops.push(Op::Path {
                    points: vec![
                        (px - d, py - d),
                        (px + d, py - d),
                        (px + d, py + d),
                        (px - d, py + d),
                    ],
                    width: 0.6,
                    color: s.color,
                    closed: true,
                    dash: false,
                });
            }
        }
    }
    // Legend under the x axis, left.
    let mut lx = l;
    for s in series.iter().filter(|s| !s.name.is_empty()) {
        let ly = b + 26.0;
        ops.push(Op::Path {
            points: vec![(lx, ly - 2.5), (lx + 10.0, ly - 2.5)],
            width: 1.2,
            color: s.color,
            closed: false,
            dash: s.dashed,
        });
        text(&mut ops, lx + 12.0, ly, 6.5, BLACK, &s.name);
        lx += 16.0 + text_width(&s.name, 6.5);
    }
    ops
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_cover_the_range_with_round_steps() {
        assert_eq!(ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let t = ticks(-0.013, 0.021, 4);
        assert!(
            t.first().unwrap() >= &-0.013 && t.last().unwrap() <= &0.021,
            "{t:?}"
        );
        assert_eq!(tick_label(0.25, 0.25), "0.25");
        assert_eq!(tick_label(45.0, 45.0), "45");
        assert_eq!(tick_label(-0.02, 0.01), "-0.02");
        assert_eq!(tick_label(4e-7, 2e-7), "4.0e-7");
    }

    #[test]
    fn a_plot_is_paths_and_text_only() {
        let ops = plot(
            0.0,
            0.0,
            200.0,
            120.0,
            "t",
            "x",
            "y",
            &[Series {
                name: "a".into(),
                color: SERIES_COLORS[0],
                points: vec![(0.0, 1.0), (1.0, 2.0), (2.0, 1.5)],
                markers: true,
                dashed: false,
            }],
        );
        let paths = ops.iter().filter(|o| matches!(o, Op::Path { .. })).count();
        assert!(paths > 5, "{paths} paths");
    }
}
