//! The lab's record (service-contract.md "STOP is never refused; an issued certificate
//! never changes"; ISO/IEC 17025 §7.5, §7.8, §7.11):
//!
//! - A run's certificate (a noise run's noise report) is **issued** the first time it is
//!   fetched: drawn once, numbered `<station id>-<sequence>` (`--station-id`), its PDF
//!   bytes and SHA-256 stored (migration 0006) and served for ever after. Nothing done to
//!   the run later (dropping samples, resuming, re-solving, a new software version)
//!   reaches those bytes. A correction is a new numbered **amendment**
//!   (`POST /api/runs/{id}/amendments {"reason"}`) that states the document it replaces.
//! - A run with an issued document, or a noise run a certificate cites, is never
//!   deleted (409 naming the certificate); `POST /api/runs/{id}/retire {"reason"}` hides it
//!   from listings and keeps it whole.
//! - [`audit`]: every mutating request is written to the audit log (`GET /api/audit`).
//!
//! The SQL is storage's (`storage::Store`'s record methods); routes in [`routes`].

pub mod audit;
pub mod lab;
pub mod routes;

use serde::Serialize;
use sha2::{Digest, Sha256};
use tokio::sync::Mutex;
use utoipa::ToSchema;

use crate::AppState;
use crate::error::ApiError;
use crate::model::{RunKind, RunMetadata};
use crate::storage::{IssuedRow, NewIssued, RunFields, RunRow};

/// One station issues one document at a time (the sequence is read, the document
/// drawn with its number, then stored): two first fetches of a run's certificate get
/// the same document, and no two documents share a number.
static ISSUING: Mutex<()> = Mutex::const_new(());

/// `certificate` in `GET /api/runs/{id}`: the document issued for the run.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct CertificateView {
    /// `<station id>-<sequence>`, unique across the lab's stations.
    pub number: String,
    /// `certificate` (a calibration run's) or `noise_report` (a noise run's).
    pub kind: String,
    /// SHA-256 of the PDF bytes `GET /api/runs/{id}/certificate.pdf` serves, hex.
    pub sha256: String,
    /// When it was issued (UTC, RFC 3339).
    pub issued_at: String,
    /// The approver it names, when one was given.
    #[schema(required = true)]
    pub approver: Option<String>,
    /// Its amendments, oldest first (each replaces the one before it).
    pub amendments: Vec<AmendmentView>,
}

/// One amendment of a run's certificate.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct AmendmentView {
    /// 1 for the first amendment, then 2, …
    pub amendment: i64,
    pub number: String,
    pub sha256: String,
    pub issued_at: String,
    /// The number of the document this one replaces.
    pub amends: String,
    pub reason: String,
    #[schema(required = true)]
    pub approver: Option<String>,
    /// Where its PDF is served.
    pub pdf: String,
}

/// `retired` in `GET /api/runs/{id}`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Retired {
    pub at: String,
    pub reason: String,
}

/// The record's part of a run's body.
#[derive(Debug, Clone, Default)]
pub struct RunLedger {
    pub certificate: Option<CertificateView>,
    pub certificate_unavailable: Option<String>,
    pub retired: Option<Retired>,
    pub ambient_c: Option<f64>,
    pub approver: Option<String>,
}

pub(crate) fn view(run_id: i64, rows: &[IssuedRow]) -> Option<CertificateView> {
    let first = rows.iter().find(|r| r.amendment == 0)?;
    Some(CertificateView {
        number: first.number.clone(),
        kind: first.kind.clone(),
        sha256: first.sha256.clone(),
        issued_at: first.issued_at.clone(),
        approver: first.approver.clone(),
        amendments: rows
            .iter()
            .filter(|r| r.amendment > 0)
            .map(|r| AmendmentView {
                amendment: r.amendment,
                number: r.number.clone(),
                sha256: r.sha256.clone(),
                issued_at: r.issued_at.clone(),
                amends: r.amends.clone().unwrap_or_default(),
                reason: r.reason.clone().unwrap_or_default(),
                approver: r.approver.clone(),
                pdf: format!(
                    "/api/runs/{run_id}/amendments/{}/certificate.pdf",
                    r.amendment
                ),
            })
            .collect(),
    })
}

/// Why no certificate can be issued for a run with this metadata, naming the missing
/// fields (None: one can). A noise run's report needs none of them.
pub fn unavailable(kind: RunKind, meta: &RunMetadata) -> Option<String> {
    if kind == RunKind::Noise {
        return None;
    }
    let missing = missing_fields(meta);
    (!missing.is_empty()).then(|| {
        format!(
            "no calibration certificate can be issued for this run: it names no {} \
             (a certificate states the unit's serial and model and the operator)",
            missing.join(", no ")
        )
    })
}

/// The fields a certificate needs that `meta` lacks, by their JSON path.
pub fn missing_fields(meta: &RunMetadata) -> Vec<&'static str> {
    let unit = meta.unit.clone().unwrap_or_default();
    let mut missing = Vec::new();
    if unit.serial.is_none() {
        missing.push("unit.serial");
    }
    if unit.model.is_none() {
        missing.push("unit.model");
    }
    if meta.operator.is_none() {
        missing.push("operator");
    }
    missing
}

/// The record's part of run `id`'s body, from its stored record fields and issued
/// documents.
pub fn run_ledger(
    id: i64,
    kind: RunKind,
    meta: &RunMetadata,
    fields: RunFields,
    issued: &[IssuedRow],
) -> RunLedger {
    let certificate = view(id, issued);
    RunLedger {
        certificate_unavailable: if certificate.is_some() {
            None
        } else {
            unavailable(kind, meta)
        },
        certificate,
        retired: fields.retired_at.map(|at| Retired {
            at,
            reason: fields.retired_reason.unwrap_or_default(),
        }),
        ambient_c: fields.ambient_c,
        approver: fields.approver,
    }
}

/// The station's id (`--station-id`, else the host name).
pub fn station_id(state: &AppState) -> String {
    state.config.station_id()
}

/// The station whose sequence numbers run `row`'s documents: the station that made the
/// run (on a lab database any station may serve another's certificate, and its number
/// is still the making station's), else this one (a run stored before stations were
/// recorded).
fn issuing_station(state: &AppState, row: &RunRow) -> String {
    row.station_id.clone().unwrap_or_else(|| station_id(state))
}

/// Now, UTC, RFC 3339 with milliseconds (as SQLite's `strftime('%Y-%m-%dT%H:%M:%fZ')`).
pub fn utc_now() -> String {
    let d = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    let secs = d.as_secs() as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60,
        d.subsec_millis()
    )
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// What a document states about its own issue.
#[derive(Debug, Clone)]
pub struct Issue {
    pub number: String,
    pub issued_at: String,
    /// For an amendment: its index, the number it replaces and why.
    pub amendment: Option<(i64, String, String)>,
    pub approver: Option<String>,
}

/// The first-issued document of a completed run: the stored bytes, or (the first time)
/// drawn by `draw` with its number, stored, then served. `kind` is the document's kind.
pub async fn issue_or_get(
    state: &AppState,
    row: &RunRow,
    kind: &str,
    approver: Option<String>,
    draw: impl FnOnce(Issue) -> anyhow::Result<Vec<u8>> + Send + 'static,
) -> Result<Vec<u8>, ApiError> {
    let _g = ISSUING.lock().await;
    if let Some(pdf) = state.store.pdf(row.id, 0).await? {
        return Ok(pdf);
    }
    let station = issuing_station(state, row);
    let sequence = state.store.next_sequence(&station).await?;
    let issue = Issue {
        number: format!("{station}-{sequence}"),
        issued_at: utc_now(),
        amendment: None,
        approver: approver.clone(),
    };
    let stored = issue.clone();
    let pdf = tokio::task::spawn_blocking(move || draw(issue))
        .await
        .map_err(anyhow::Error::from)?
        .map_err(ApiError::Internal)?;
    let sha = sha256_hex(&pdf);
    state
        .store
        .insert_issued(&NewIssued {
            run_id: row.id,
            station: &station,
            sequence,
            number: &stored.number,
            kind,
            amendment: 0,
            amends: None,
            reason: None,
            approver: approver.as_deref(),
            sha256: &sha,
            pdf: &pdf,
            issued_at: &stored.issued_at,
        })
        .await?;
    tracing::info!(run = row.id, number = %stored.number, sha256 = %sha, "{kind} issued");
    Ok(pdf)
}

/// Issues the next amendment of run `row`'s document, drawn by `draw`; returns its
/// index. 409 when no document has been issued yet.
pub async fn amend(
    state: &AppState,
    row: &RunRow,
    reason: &str,
    approver: Option<String>,
    draw: impl FnOnce(Issue) -> anyhow::Result<Vec<u8>> + Send + 'static,
) -> Result<i64, ApiError> {
    let _g = ISSUING.lock().await;
    let issued = state.store.issued(row.id).await?;
    let Some(last) = issued.last() else {
        return Err(ApiError::Conflict(format!(
            "run {} has no issued certificate to amend: GET /api/runs/{}/certificate.pdf \
             issues it",
            row.id, row.id
        )));
    };
    let kind = last.kind.clone();
    let index = last.amendment + 1;
    let replaces = last.number.clone();
    let station = issuing_station(state, row);
    let sequence = state.store.next_sequence(&station).await?;
    let issue = Issue {
        number: format!("{station}-{sequence}"),
        issued_at: utc_now(),
        amendment: Some((index, replaces.clone(), reason.to_string())),
        approver: approver.clone(),
    };
    let stored = issue.clone();
    let pdf = tokio::task::spawn_blocking(move || draw(issue))
        .await
        .map_err(anyhow::Error::from)?
        .map_err(ApiError::Internal)?;
    let sha = sha256_hex(&pdf);
    state
        .store
        .insert_issued(&NewIssued {
            run_id: row.id,
            station: &station,
            sequence,
            number: &stored.number,
            kind: &kind,
            amendment: index,
            amends: Some(&replaces),
            reason: Some(reason),
            approver: approver.as_deref(),
            sha256: &sha,
            pdf: &pdf,
            issued_at: &stored.issued_at,
        })
        .await?;
    tracing::info!(run = row.id, number = %stored.number, amends = %replaces, "amendment issued");
    Ok(index)
}

#[cfg(test)]
mod tests {
    #[test]
    fn utc_now_is_rfc3339() {
        let s = super::utc_now();
        assert_eq!(s.len(), 24, "{s}");
        assert!(
            s.ends_with('Z') && &s[4..5] == "-" && &s[10..11] == "T",
            "{s}"
        );
        assert!(s.as_str() > "2024-01-01", "{s}");
    }

    #[test]
    fn sha256_of_abc() {
        assert_eq!(
            super::sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
