//! The rows as the engines store them, shared by every engine: the `FromRow` types
//! their queries read (JSON columns still text), the column lists those queries select,
//! and the decoding into [`super::rows`]' typed values, once. `#[derive(FromRow)]` is
//! generic over the driver's row, so SQLite and PostgreSQL read into the same structs;
//! what differs between the engines is their SQL only (`storage/<engine>/`).

use sqlx::FromRow;

use super::chunks::{self, Hints};
use super::rows::{
    AuditEntry, EventRow, IssuedRow, NoiseRun, RunFields, RunRow, RunSummaryRow, SampleRow,
    UnitResult,
};
use super::{Result, StorageError};
use crate::model::result::StoredResult;
use crate::model::{EventKind, RunKind, RunMetadata, RunState, StepKind, StepRow, StepState, Unit};

/// Decodes a stored JSON column; one this version cannot read is logged and absent.
pub(crate) fn decode<T: serde::de::DeserializeOwned>(
    run: i64,
    what: &str,
    json: &str,
) -> Option<T> {
    serde_json::from_str(json)
        .inspect_err(|e| tracing::warn!(run, error = %e, "unreadable stored {what} of a run"))
        .ok()
}

/// Decodes run `run`'s stored result; one that does not decode names the run.
pub(crate) fn decode_result(run: i64, json: &str) -> Result<StoredResult> {
    StoredResult::from_json(json).map_err(|source| StorageError::UnreadableResult { run, source })
}

// ---------------------------------------------------------------------------------
// Runs

/// A run as stored: [`RunRow`] with its JSON still text.
#[derive(FromRow)]
pub(crate) struct StoredRun {
    id: i64,
    label: Option<String>,
    #[sqlx(try_from = "String")]
    state: RunState,
    #[sqlx(try_from = "String")]
    kind: RunKind,
    error: Option<String>,
    plan_json: String,
    imu_json: String,
    station_json: String,
    station: Option<String>,
    warmup_s: f64,
    created_at: String,
    started_at: Option<String>,
    finished_at: Option<String>,
    samples_logged: i64,
    attempt: i64,
}

pub(crate) const RUN_COLUMNS: &str = "runs.id, runs.label, runs.state, runs.kind, runs.error, \
     runs.plan_json, runs.imu_json, runs.station_json, runs.station, runs.warmup_s, runs.created_at, \
     runs.started_at, runs.finished_at, runs.samples_logged, runs.attempt";

impl StoredRun {
    pub(crate) fn decode(self) -> RunRow {
        let id = self.id;
        RunRow {
            id,
            label: self.label,
            state: self.state,
            kind: self.kind,
            error: self.error,
            plan: decode(id, "plan", &self.plan_json),
            imu: decode(id, "IMU layout", &self.imu_json),
            station: decode(id, "station description", &self.station_json).unwrap_or_default(),
            station_id: self.station,
            warmup_s: self.warmup_s,
            created_at: self.created_at,
            started_at: self.started_at,
            finished_at: self.finished_at,
            samples_logged: self.samples_logged,
            attempt: self.attempt,
        }
    }
}

/// A run's handover columns (SQLite's migration 0003).
#[derive(FromRow)]
pub(crate) struct StoredMeta {
    unit_model: Option<String>,
    unit_serial: Option<String>,
    operator: Option<String>,
    acceptance_json: Option<String>,
}

pub(crate) const META_COLUMNS: &str =
    "runs.unit_model, runs.unit_serial, runs.operator, runs.acceptance_json";

impl StoredMeta {
    pub(crate) fn decode(self, id: i64) -> RunMetadata {
        let unit = Unit {
            model: self.unit_model,
            serial: self.unit_serial,
        };
        RunMetadata {
            unit: (!unit.is_empty()).then_some(unit),
            operator: self.operator,
            acceptance: self
                .acceptance_json
                .as_deref()
                .and_then(|j| decode(id, "acceptance criterion", j)),
        }
    }
}

/// [`super::rows::RunDetail`]'s row: the run, its handover and record columns, its
/// step counts and its issued documents (a JSON array), read in one query.
#[derive(FromRow)]
pub(crate) struct StoredDetail {
    #[sqlx(flatten)]
    pub run: StoredRun,
    #[sqlx(flatten)]
    pub meta: StoredMeta,
    #[sqlx(flatten)]
    pub fields: StoredFields,
    pub steps_total: i64,
    pub steps_done: i64,
    pub first_open: Option<i64>,
    pub issued_json: String,
}

impl StoredDetail {
    pub(crate) fn decode(self, id: i64) -> Result<super::rows::RunDetail> {
        let mut issued: Vec<IssuedRow> = serde_json::from_str(&self.issued_json)?;
        // (The engines' JSON aggregates keep the documents' order; this makes it certain.)
        issued.sort_by_key(|d| d.amendment);
        Ok(super::rows::RunDetail {
            metadata: self.meta.decode(id),
            run: self.run.decode(),
            fields: self.fields.decode(),
            issued,
            steps: super::rows::StepCounts {
                total: self.steps_total,
                done: self.steps_done,
                first_open: self.first_open,
            },
        })
    }
}

/// One run of the list, as stored.
#[derive(FromRow)]
pub(crate) struct StoredSummary {
    id: i64,
    label: Option<String>,
    #[sqlx(try_from = "String")]
    state: RunState,
    #[sqlx(try_from = "String")]
    kind: RunKind,
    station: Option<String>,
    created_at: String,
    finished_at: Option<String>,
    #[sqlx(flatten)]
    meta: StoredMeta,
    result_json: Option<String>,
}

impl StoredSummary {
    /// The list's row; a result that does not decode is left out and handed to
    /// `unreadable`.
    pub(crate) fn decode(self, unreadable: &mut (dyn FnMut(StorageError) + Send)) -> RunSummaryRow {
        RunSummaryRow {
            metadata: self.meta.decode(self.id),
            result: self
                .result_json
                .as_deref()
                .and_then(|json| decode_result(self.id, json).map_err(&mut *unreadable).ok()),
            id: self.id,
            label: self.label,
            state: self.state,
            kind: self.kind,
            station_id: self.station,
            created_at: self.created_at,
            finished_at: self.finished_at,
        }
    }
}

// ---------------------------------------------------------------------------------
// Steps and events

/// A step as stored: [`StepRow`] with its statistics still JSON.
#[derive(FromRow)]
pub(crate) struct StoredStep {
    idx: i64,
    position: i64,
    gamma_deg: f64,
    beta_deg: f64,
    #[sqlx(try_from = "String")]
    kind: StepKind,
    azimuth_deg: Option<f64>,
    #[sqlx(try_from = "String")]
    state: StepState,
    first_index: Option<i64>,
    last_index: Option<i64>,
    samples: i64,
    lost: i64,
    stats_json: Option<String>,
}

pub(crate) const STEP_COLUMNS: &str = "idx, position, gamma_deg, beta_deg, kind, azimuth_deg, \
     state, first_index, last_index, samples, lost, stats_json";

impl StoredStep {
    pub(crate) fn decode(self, run_id: i64) -> StepRow {
        // A statistics record this version cannot read counts as absent (the step is
        // shown; a solve names it as lacking statistics).
        let stats = self.stats_json.as_deref().and_then(|j| {
            serde_json::from_str(j)
                .inspect_err(|e| {
                    tracing::warn!(run = run_id, step = self.idx, error = %e, "unreadable step statistics")
                })
                .ok()
        });
        StepRow {
            index: self.idx,
            position: self.position,
            gamma_deg: self.gamma_deg,
            beta_deg: self.beta_deg,
            kind: self.kind,
            azimuth_deg: self.azimuth_deg,
            state: self.state,
            first_index: self.first_index,
            last_index: self.last_index,
            samples: self.samples,
            lost: self.lost,
            stats,
        }
    }
}

#[derive(FromRow)]
pub(crate) struct StoredEvent {
    id: i64,
    at: String,
    kind: String,
    message: String,
}

impl StoredEvent {
    pub(crate) fn decode(self) -> EventRow {
        EventRow {
            id: self.id,
            at: self.at,
            kind: EventKind::parse(&self.kind),
            message: self.message,
        }
    }
}

// ---------------------------------------------------------------------------------
// Units

/// A unit's completed lever-arm run with its result, as stored.
#[derive(FromRow)]
pub(crate) struct StoredUnitResult {
    id: i64,
    station: Option<String>,
    label: Option<String>,
    finished_at: Option<String>,
    result_json: String,
}

impl StoredUnitResult {
    /// The runs' lever-arm results decoded (one that does not decode fails the whole,
    /// naming its run; a noise result among them is left out).
    pub(crate) fn decode_all(rows: Vec<StoredUnitResult>) -> Result<Vec<UnitResult>> {
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            if let StoredResult::LeverArm(result) = decode_result(r.id, &r.result_json)? {
                out.push(UnitResult {
                    id: r.id,
                    station_id: r.station,
                    label: r.label,
                    finished_at: r.finished_at,
                    result: *result,
                });
            }
        }
        Ok(out)
    }
}

/// A unit's latest noise run from `(id, result_json, finished_at)`.
pub(crate) fn decode_noise_run(
    (id, json, finished_at): (i64, String, Option<String>),
) -> Result<NoiseRun> {
    match decode_result(id, &json)? {
        StoredResult::Noise(result) => Ok(NoiseRun {
            id,
            result,
            finished_at,
        }),
        StoredResult::LeverArm(_) => Err(StorageError::Fault(format!(
            "noise run {id}'s stored result is a lever-arm calibration"
        ))),
    }
}

// ---------------------------------------------------------------------------------
// The record

#[derive(FromRow)]
pub(crate) struct StoredIssued {
    run_id: i64,
    number: String,
    kind: String,
    amendment: i64,
    amends: Option<String>,
    reason: Option<String>,
    approver: Option<String>,
    sha256: String,
    issued_at: String,
}

pub(crate) const ISSUED_COLUMNS: &str =
    "run_id, number, kind, amendment, amends, reason, approver, sha256, issued_at";

impl StoredIssued {
    pub(crate) fn decode(self) -> IssuedRow {
        IssuedRow {
            run_id: self.run_id,
            number: self.number,
            kind: self.kind,
            amendment: self.amendment,
            amends: self.amends,
            reason: self.reason,
            approver: self.approver,
            sha256: self.sha256,
            issued_at: self.issued_at,
        }
    }
}

/// The record's columns of a run.
#[derive(FromRow)]
pub(crate) struct StoredFields {
    retired_at: Option<String>,
    retired_reason: Option<String>,
    ambient_c: Option<f64>,
    approver: Option<String>,
}

pub(crate) const FIELD_COLUMNS: &str =
    "runs.retired_at, runs.retired_reason, runs.ambient_c, runs.approver";

impl StoredFields {
    pub(crate) fn decode(self) -> RunFields {
        RunFields {
            retired_at: self.retired_at,
            retired_reason: self.retired_reason,
            ambient_c: self.ambient_c,
            approver: self.approver,
        }
    }
}

#[derive(FromRow)]
pub(crate) struct StoredAudit {
    id: i64,
    at: String,
    who: String,
    method: String,
    path: String,
    status: i64,
    run: Option<i64>,
    reason: Option<String>,
    detail: Option<String>,
}

pub(crate) const AUDIT_COLUMNS: &str =
    "id, at, who, method, path, status, run_id AS run, reason, detail";

impl StoredAudit {
    pub(crate) fn decode(self) -> AuditEntry {
        AuditEntry {
            id: self.id,
            at: self.at,
            who: self.who,
            method: self.method,
            path: self.path,
            status: self.status,
            run: self.run,
            reason: self.reason,
            detail: self.detail,
        }
    }
}

// ---------------------------------------------------------------------------------
// Samples

/// The chunk codec's hints for a run: the conversions its IMU decoder applied (from the
/// run's station JSON), so the device's float32 words are found and kept. Wrong hints
/// cost space, never exactness.
pub fn chunk_hints(station_json: &str) -> Hints {
    // A description this version cannot read gives the default hints (still exact).
    let r: crate::model::StationRecord = serde_json::from_str(station_json).unwrap_or_default();
    match r.imu_format {
        Some(table_driver::imu::ImuFormat::Vnimu) => Hints::default(),
        _ => Hints::kvh(
            r.imu_gyro != Some(table_driver::imu::GyroWords::Rate),
            r.imu_rate_hz.unwrap_or(1000.0),
        ),
    }
}

/// One stored chunk of a run's samples (its bytes: [`chunks`]).
#[derive(FromRow)]
pub(crate) struct StoredChunk {
    pub id: i64,
    step: Option<i64>,
    attempt: i64,
    data: Vec<u8>,
}

pub(crate) const CHUNK_COLUMNS: &str = "id, step, attempt, data";

impl StoredChunk {
    /// A page of run `run_id`'s chunks as its sample rows, in order, and whether every
    /// chunk decoded: one that does not ends the page with an error naming it.
    pub(crate) fn decode_page(
        run_id: i64,
        page: Vec<StoredChunk>,
    ) -> (Vec<Result<SampleRow>>, bool) {
        let mut rows = Vec::with_capacity(page.len() * chunks::CHUNK_SAMPLES);
        for c in page {
            match chunks::decode(&c.data) {
                Ok(samples) => rows.extend(samples.into_iter().map(|s| {
                    Ok(SampleRow {
                        run_id,
                        step: c.step,
                        idx: s.index as i64,
                        ax: s.accel_mps2[0],
                        ay: s.accel_mps2[1],
                        az: s.accel_mps2[2],
                        gx: s.gyro_radps[0],
                        gy: s.gyro_radps[1],
                        gz: s.gyro_radps[2],
                        temp_c: s.temperature_c,
                        attempt: c.attempt,
                    })
                })),
                Err(e) => {
                    tracing::error!(run = run_id, chunk = c.id, error = %e, "unreadable sample chunk");
                    rows.push(Err(StorageError::Chunk(format!("chunk {}: {e}", c.id))));
                    return (rows, false);
                }
            }
        }
        (rows, true)
    }
}
