//! What storage takes and gives: typed rows, engine-neutral (no SQL types). Stored JSON
//! (plan, IMU layout, station record, step statistics, acceptance criterion) is decoded
//! here, once, at the storage boundary.

use calib_solver::ImuLayout;
use serde::{Deserialize, Serialize};

use crate::model::result::NoiseResult;
use crate::model::{
    EventKind, RunKind, RunMetadata, RunPlan, RunState, StationRecord, StepRow, StepStats,
};

/// A run as stored (`runs` row), its JSON decoded.
#[derive(Debug, Clone)]
pub struct RunRow {
    pub id: i64,
    pub label: Option<String>,
    pub state: RunState,
    pub kind: RunKind,
    pub error: Option<String>,
    /// The plan as accepted (`None`: a stored plan this version cannot read).
    pub plan: Option<RunPlan>,
    /// The IMU layout as accepted (`None`: unreadable by this version).
    pub imu: Option<ImuLayout>,
    /// The station description (empty when unreadable: logged).
    pub station: StationRecord,
    /// The station (`--station-id`) that made the run (`None`: a run stored before
    /// stations were recorded that no station has opened the database since).
    pub station_id: Option<String>,
    pub warmup_s: f64,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    /// Samples logged for the run (every attempt), kept by the writer.
    pub samples_logged: i64,
    /// The run's current attempt (1, then one more per resume).
    pub attempt: i64,
}

/// Everything `GET /api/runs/{id}` shows of a stored run, read in one query.
#[derive(Debug, Clone)]
pub struct RunDetail {
    pub run: RunRow,
    pub metadata: RunMetadata,
    pub fields: RunFields,
    /// Every document issued for the run, the first one first.
    pub issued: Vec<IssuedRow>,
    pub steps: StepCounts,
}

/// How far a run's steps got.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StepCounts {
    pub total: i64,
    pub done: i64,
    /// The first step not done (by index).
    pub first_open: Option<i64>,
}

/// One run of the list (`GET /api/runs`): retired runs are never listed.
#[derive(Debug, Clone)]
pub struct RunSummaryRow {
    pub id: i64,
    pub label: Option<String>,
    pub state: RunState,
    pub kind: RunKind,
    /// The station that made the run (as [`RunRow::station_id`]).
    pub station_id: Option<String>,
    pub created_at: String,
    pub finished_at: Option<String>,
    pub metadata: RunMetadata,
    /// The stored result of a run with an acceptance criterion, decoded (a completed
    /// run's verdict is listed); `None` otherwise.
    pub result: Option<crate::model::result::StoredResult>,
}

/// One log entry of a run.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct EventRow {
    pub id: i64,
    pub at: String,
    pub kind: EventKind,
    pub message: String,
}

/// One logged sample as exported.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleRow {
    pub run_id: i64,
    pub step: Option<i64>,
    pub idx: i64,
    pub ax: f64,
    pub ay: f64,
    pub az: f64,
    pub gx: f64,
    pub gy: f64,
    pub gz: f64,
    pub temp_c: f64,
    /// The run attempt that logged it (the sample clock may restart on a resume).
    pub attempt: i64,
}

/// A new run as accepted by the API: stored with all its steps and fields in one
/// transaction, in state `pending`.
#[derive(Debug, Clone)]
pub struct NewRun {
    pub label: Option<String>,
    pub kind: RunKind,
    pub plan: RunPlan,
    pub imu: ImuLayout,
    pub station: StationRecord,
    /// The station making the run (`--station-id`).
    pub station_id: String,
    pub warmup_s: f64,
    pub steps: Vec<StepRow>,
    /// Unit, operator and acceptance criterion.
    pub metadata: RunMetadata,
    /// Ambient temperature and approver for the certificate.
    pub ambient_c: Option<f64>,
    pub approver: Option<String>,
}

/// What [`super::Store::sweep_orphans`] removed: rows whose run is gone (a crash in
/// the middle of `DELETE /api/runs/{id}`, which deletes the run row first and its
/// samples after).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Swept {
    pub samples: u64,
    pub steps: u64,
    pub events: u64,
    pub results: u64,
}

/// What the start-up conversion of an earlier version's sample rows did
/// ([`crate::storage::Store::convert_legacy_samples`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Converted {
    /// Samples moved into chunks by this call.
    pub samples: u64,
    /// Samples still in the old table when the call stopped early (0 when done: the
    /// table is then gone).
    pub remaining: u64,
}

impl Swept {
    pub fn is_empty(&self) -> bool {
        *self == Swept::default()
    }
}

/// A completed lever-arm run of a unit with its result JSON.
#[derive(Debug, Clone)]
pub struct UnitResult {
    pub id: i64,
    /// The station that made the run (as [`RunRow::station_id`]).
    pub station_id: Option<String>,
    pub label: Option<String>,
    pub finished_at: Option<String>,
    /// The lever-arm calibration, decoded.
    pub result: calib_solver::Calibration,
}

/// A unit's latest completed noise run.
#[derive(Debug, Clone)]
pub struct NoiseRun {
    pub id: i64,
    /// Its result, decoded.
    pub result: NoiseResult,
    pub finished_at: Option<String>,
}

/// One issued document (a certificate, a noise report, or an amendment of either).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct IssuedRow {
    pub run_id: i64,
    pub number: String,
    pub kind: String,
    pub amendment: i64,
    pub amends: Option<String>,
    pub reason: Option<String>,
    pub approver: Option<String>,
    pub sha256: String,
    pub issued_at: String,
}

/// A document about to be stored.
pub struct NewIssued<'a> {
    pub run_id: i64,
    pub station: &'a str,
    pub sequence: i64,
    pub number: &'a str,
    pub kind: &'a str,
    pub amendment: i64,
    pub amends: Option<&'a str>,
    pub reason: Option<&'a str>,
    pub approver: Option<&'a str>,
    pub sha256: &'a str,
    pub pdf: &'a [u8],
    pub issued_at: &'a str,
}

/// The record's fields of a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunFields {
    pub retired_at: Option<String>,
    pub retired_reason: Option<String>,
    pub ambient_c: Option<f64>,
    pub approver: Option<String>,
}

/// One audit entry.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct AuditEntry {
    pub id: i64,
    /// When the request arrived (UTC, RFC 3339).
    pub at: String,
    /// `token` (the bearer token's holder), `page` (the station's own page, no token)
    /// or `anonymous` (no token, no page: a script, or a token that did not match).
    pub who: String,
    pub method: String,
    pub path: String,
    /// The HTTP status of the answer.
    pub status: i64,
    /// The run the request concerned, when it names one.
    #[serde(serialize_with = "id_text")]
    #[schema(value_type = Option<String>, required = true)]
    pub run: Option<i64>,
    /// The reason given with the request (retire, amendment).
    #[schema(required = true)]
    pub reason: Option<String>,
    /// What the station did, in words (e.g. how many raw samples were deleted).
    #[schema(required = true)]
    pub detail: Option<String>,
}

fn id_text<S: serde::Serializer>(v: &Option<i64>, s: S) -> std::result::Result<S::Ok, S::Error> {
    match v {
        Some(id) => s.serialize_str(&id.to_string()),
        None => s.serialize_none(),
    }
}

/// An audit entry about to be stored.
#[derive(Debug, Clone)]
pub struct NewAudit {
    pub at: String,
    pub who: String,
    pub method: String,
    pub path: String,
    pub status: u16,
    pub run: Option<i64>,
    pub reason: Option<String>,
    pub detail: Option<String>,
}

/// A step's record when it finishes.
#[derive(Debug, Clone)]
pub struct StepDone {
    pub index: i64,
    pub first_index: i64,
    pub last_index: i64,
    pub samples: i64,
    pub lost: i64,
    pub stats: StepStats,
}

/// What a resume's reopening did ([`super::Writer::reopen`]): the run's new attempt
/// number and, per position, how many of its steps had been done (and are pending
/// again).
#[derive(Debug, Clone, PartialEq)]
pub struct Reopened {
    pub attempt: i64,
    pub positions: Vec<(i64, u64)>,
}
