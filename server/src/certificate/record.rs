//! What every issued document states about itself and the lab (ledger/): its number and
//! issue date (an amendment: the document it replaces and why), the laboratory, method
//! and the table's traceability from `--lab-config`, the ambient temperature, the
//! approver, the noise run the drift term used, the wiring — and **SIMULATED** on every
//! page when a simulator produced the data.

use super::layout::{Color, Doc, MARGIN_X, Op, PAGE_H, PAGE_W, text_width};
use super::{CertificateInput, or_dash};
use crate::model::StationRecord;
use table_driver::transport::DeviceSpec;

/// The red of the SIMULATED marking.
pub const RED: Color = Color(200, 20, 20);

/// Whether a simulator produced the run's data: the built-in simulator (`--table sim`
/// or `--imu sim`), or a table whose `*IDN?` answer is the project's `table-sim`'s
/// (maker `SIMTABLE`, or a model naming `SIM`).
pub fn is_simulated(st: &StationRecord) -> bool {
    st.table == Some(DeviceSpec::Sim)
        || st.imu == Some(DeviceSpec::Sim)
        || st
            .table_identity
            .as_deref()
            .is_some_and(is_simulator_identity)
}

/// `SIMTABLE,3AX-SIM,0001,1.0` and the like.
pub fn is_simulator_identity(idn: &str) -> bool {
    let mut parts = idn.split(',').map(str::trim);
    let maker = parts.next().unwrap_or("");
    let model = parts.next().unwrap_or("");
    maker.eq_ignore_ascii_case("SIMTABLE") || model.to_ascii_uppercase().contains("SIM")
}

/// The ops every page of a simulated run's document carries: a red band under the
/// header and a large marking in the foot margin.
pub fn simulated_ops() -> Vec<Op> {
    let text = "SIMULATED — produced by a simulator, not a measurement of a real unit";
    vec![
        Op::Text {
            x: PAGE_W - MARGIN_X - text_width("SIMULATED", 14.0),
            y: 40.0,
            size: 14.0,
            bold: true,
            color: RED,
            text: "SIMULATED".into(),
        },
        Op::Text {
            x: MARGIN_X,
            y: PAGE_H - 44.0,
            size: 9.0,
            bold: true,
            color: RED,
            text: text.into(),
        },
    ]
}

/// The heading lines: document number, issue, amendment, lab.
pub fn issue_block(d: &mut Doc, c: &CertificateInput) {
    if let Some(issue) = &c.issue {
        d.field("Certificate no.", &issue.number);
        d.field("Issued (UTC)", &issue.issued_at);
        if let Some((n, replaces, reason)) = &issue.amendment {
            d.field(
                "Amendment",
                &format!(
                    "amendment {n}: this document replaces certificate {replaces}, which it \
                     amends; reason: {reason}"
                ),
            );
        }
    }
    if c.simulated {
        d.need(16.0);
        d.text_at(
            MARGIN_X,
            d.y,
            11.0,
            true,
            RED,
            "SIMULATED: the table and/or IMU were a simulator; no real unit was measured.",
        );
        d.y += 16.0;
    }
    let lab = c.lab.clone().unwrap_or_default();
    d.field(
        "Laboratory",
        &lab.lab
            .name
            .clone()
            .unwrap_or_else(|| "not configured (--lab-config)".into()),
    );
    d.field("Address", &or_dash(lab.lab.address.as_deref()));
    let method = match (&lab.method.name, &lab.method.revision) {
        (Some(n), Some(r)) => format!("{n}, revision {r}"),
        (Some(n), None) => format!("{n} (no revision given)"),
        (None, Some(r)) => format!("revision {r}"),
        (None, None) => "not configured (--lab-config [method])".into(),
    };
    d.field("Method", &method);
}

/// Equipment, conditions and inputs the result rests on.
pub fn traceability_fields(d: &mut Doc, c: &CertificateInput) {
    let lab = c.lab.clone().unwrap_or_default();
    let table_cal = match (&lab.table.certificate, &lab.table.due) {
        (Some(cert), Some(due)) => format!("calibration certificate {cert}, due {due}"),
        (Some(cert), None) => format!("calibration certificate {cert} (no due date given)"),
        (None, Some(due)) => format!("calibration due {due} (no certificate id given)"),
        (None, None) => "not stated (--lab-config [table])".into(),
    };
    d.field("Table traceability", &table_cal);
    d.field(
        "Ambient temperature",
        &c.ambient_c
            .map(|t| format!("{t:.1} °C"))
            .unwrap_or_else(|| "not recorded".into()),
    );
    if let Some(g) = &c.station.geometry {
        let axis = |name: &str, a: &calib_solver::geometry::AxisMap| {
            format!(
                "{name} → controller axis {} (sign {:+}, zero offset {}°)",
                a.controller_axis, a.sign, a.zero_offset_deg
            )
        };
        d.field(
            "Wiring",
            &[
                axis("outer", &g.outer),
                axis("middle", &g.middle),
                axis("inner", &g.inner),
            ]
            .join("; "),
        );
    }
    if c.kind_is_lever_arm {
        let noise = match &c.station.noise {
            Some(n) => match (&n.source[..], &n.run) {
                ("noise_run", Some(run)) => format!(
                    "the unit's noise run {run}: white noise {:.3} µg/√Hz, bias random walk \
                     {:.4} µg/√s",
                    n.white_ug_rthz, n.bias_walk_ug_rts
                ),
                (source, _) => format!(
                    "{source}: white noise {:.3} µg/√Hz, bias random walk {:.4} µg/√s",
                    n.white_ug_rthz, n.bias_walk_ug_rts
                ),
            },
            None => "the station's --noise-* settings (the unit had no noise run)".into(),
        };
        d.field("Noise model", &noise);
    }
    d.field("Approver", &or_dash(c.approver.as_deref()));
}
/// A note when some characters could not be printed in any font at hand.
pub fn font_note(d: &mut Doc, missing: &[char]) {
    if missing.is_empty() {
        return;
    }
    let list: String = missing.iter().take(20).collect();
    d.paragraph(
        &format!(
            "Note: no font on this station covers the characters “{list}”; they print as \
             boxes. Install fonts covering them (Debian: fonts-noto-cjk, fonts-thai-tlwg) and \
             amend the certificate."
        ),
        8.0,
        false,
    );
}
