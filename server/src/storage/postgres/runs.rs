//! The `runs` table (with `results`) on PostgreSQL, as SQLite's (`sqlite/runs.rs`):
//! creating a run with its steps and fields in one transaction, reading one run (whole,
//! for `GET /api/runs/{id}`, in one query), the list (every station's, by unit, by
//! station), start-up recovery of this station's runs, deleting a run row and sweeping
//! what a crash left of deleted runs.

use sqlx::{PgPool, Postgres, QueryBuilder};

use crate::model::RunMetadata;
use crate::model::result::StoredResult;
use crate::storage::rows::{NewRun, RunDetail, RunRow, RunSummaryRow, Swept};
use crate::storage::stored::{
    FIELD_COLUMNS, META_COLUMNS, RUN_COLUMNS, StoredDetail, StoredMeta, StoredRun, StoredSummary,
    decode_result,
};
use crate::storage::{Result, StorageError};

/// Inserts a run in state `pending` with its kind, handover metadata, record fields
/// and all its steps, in one transaction; returns its id.
pub async fn create(pool: &PgPool, run: &NewRun) -> Result<i64> {
    let acceptance = run
        .metadata
        .acceptance
        .as_ref()
        .map(serde_json::to_string)
        .transpose()?;
    let mut tx = pool.begin().await?;
    let (id,): (i64,) = sqlx::query_as(
        "INSERT INTO runs (label, state, kind, plan_json, imu_json, station_json, station, \
         warmup_s, unit_model, unit_serial, operator, acceptance_json, ambient_c, approver) \
         VALUES ($1, 'pending', $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13) RETURNING id",
    )
    .bind(&run.label)
    .bind(run.kind.as_str())
    .bind(serde_json::to_string(&run.plan)?)
    .bind(serde_json::to_string(&run.imu)?)
    .bind(serde_json::to_string(&run.station)?)
    .bind(&run.station_id)
    .bind(run.warmup_s)
    .bind(run.metadata.unit.as_ref().and_then(|u| u.model.as_deref()))
    .bind(run.metadata.serial())
    .bind(run.metadata.operator.as_deref())
    .bind(acceptance)
    .bind(run.ambient_c)
    .bind(run.approver.as_deref())
    .fetch_one(&mut *tx)
    .await?;
    for chunk in run.steps.chunks(500) {
        let mut qb: QueryBuilder<Postgres> = QueryBuilder::new(
            "INSERT INTO steps (run_id, idx, position, gamma_deg, beta_deg, kind, azimuth_deg, state) ",
        );
        qb.push_values(chunk, |mut b, s| {
            b.push_bind(id)
                .push_bind(s.index)
                .push_bind(s.position)
                .push_bind(s.gamma_deg)
                .push_bind(s.beta_deg)
                .push_bind(s.kind.as_str())
                .push_bind(s.azimuth_deg)
                .push_bind(s.state.as_str());
        });
        qb.build().execute(&mut *tx).await?;
    }
    tx.commit().await?;
    Ok(id)
}

/// Marks the runs of `station` a crash left active as `interrupted`; returns their ids.
/// Only this station's: the lab's other stations are running theirs (and the caller
/// holds `station`'s lock, so no other station with this id is).
pub async fn mark_interrupted(pool: &PgPool, station: &str) -> Result<Vec<i64>> {
    let rows: Vec<(i64,)> = sqlx::query_as(
        "UPDATE runs SET state = 'interrupted', \
         error = 'the station stopped while the run was active' \
         WHERE state IN ('pending', 'running', 'solving') AND station = $1 RETURNING id",
    )
    .bind(station)
    .fetch_all(pool)
    .await?;
    let ids: Vec<i64> = rows.into_iter().map(|r| r.0).collect();
    sqlx::query("UPDATE steps SET state = 'pending' WHERE state = 'running' AND run_id = ANY($1)")
        .bind(&ids)
        .execute(pool)
        .await?;
    Ok(ids)
}

/// Sample chunks deleted per statement by [`sweep_orphans`] (about 260 000 samples, a
/// few MB): each is a short write transaction, so a run's writer is never held up for
/// long.
const SWEEP_CHUNKS: i64 = 64;

/// Deletes every sample, step, event and result whose run no longer exists, samples
/// [`SWEEP_CHUNKS`] chunks at a time (the station runs this at start-up, in the
/// background).
/// Run ids are never reused (an identity column), so an orphan never joins a later run.
pub async fn sweep_orphans(pool: &PgPool) -> Result<Swept> {
    let mut swept = Swept::default();
    // The distinct run ids of the samples, one index seek each.
    let mut after = i64::MIN;
    loop {
        let next: Option<(i64,)> = sqlx::query_as(
            "SELECT run_id FROM sample_chunks WHERE run_id > $1 ORDER BY run_id LIMIT 1",
        )
        .bind(after)
        .fetch_optional(pool)
        .await?;
        let Some((run_id,)) = next else { break };
        after = run_id;
        let exists: Option<(i64,)> = sqlx::query_as("SELECT id FROM runs WHERE id = $1")
            .bind(run_id)
            .fetch_optional(pool)
            .await?;
        if exists.is_some() {
            continue;
        }
        loop {
            let gone: Vec<(i64,)> = sqlx::query_as(
                "DELETE FROM sample_chunks WHERE id IN \
                 (SELECT id FROM sample_chunks WHERE run_id = $1 LIMIT $2) \
                 AND NOT EXISTS (SELECT 1 FROM runs WHERE id = $1) RETURNING samples",
            )
            .bind(run_id)
            .bind(SWEEP_CHUNKS)
            .fetch_all(pool)
            .await?;
            swept.samples += gone.iter().map(|g| g.0 as u64).sum::<u64>();
            if gone.is_empty() {
                break;
            }
        }
    }
    for (table, n) in [
        ("steps", &mut swept.steps),
        ("events", &mut swept.events),
        ("results", &mut swept.results),
    ] {
        let r = sqlx::query(&format!(
            "DELETE FROM {table} WHERE run_id NOT IN (SELECT id FROM runs)"
        ))
        .execute(pool)
        .await?;
        *n = r.rows_affected();
    }
    Ok(swept)
}

pub async fn run(pool: &PgPool, id: i64) -> Result<Option<RunRow>> {
    let row: Option<StoredRun> =
        sqlx::query_as(&format!("SELECT {RUN_COLUMNS} FROM runs WHERE id = $1"))
            .bind(id)
            .fetch_optional(pool)
            .await?;
    Ok(row.map(StoredRun::decode))
}

/// Everything `GET /api/runs/{id}` shows of a stored run, in one query.
pub async fn detail(pool: &PgPool, id: i64) -> Result<Option<RunDetail>> {
    let row: Option<StoredDetail> = sqlx::query_as(&format!(
        "SELECT {RUN_COLUMNS}, {META_COLUMNS}, {FIELD_COLUMNS}, \
         (SELECT COUNT(*) FROM steps WHERE steps.run_id = runs.id) AS steps_total, \
         (SELECT COUNT(*) FROM steps WHERE steps.run_id = runs.id AND steps.state = 'done') \
           AS steps_done, \
         (SELECT MIN(idx) FROM steps WHERE steps.run_id = runs.id AND steps.state <> 'done') \
           AS first_open, \
         COALESCE((SELECT json_agg(json_build_object('run_id', c.run_id, 'number', c.number, \
            'kind', c.kind, 'amendment', c.amendment, 'amends', c.amends, 'reason', c.reason, \
            'approver', c.approver, 'sha256', c.sha256, 'issued_at', c.issued_at) \
            ORDER BY c.amendment) \
          FROM certificates c WHERE c.run_id = runs.id), '[]')::TEXT AS issued_json \
         FROM runs WHERE runs.id = $1"
    ))
    .bind(id)
    .fetch_optional(pool)
    .await?;
    row.map(|r| r.decode(id)).transpose()
}

/// The runs not retired, newest first (of unit `serial` only, and made by station
/// `station` only, when given), each with its result when it has one and an
/// acceptance criterion (its verdict). A result that does not decode is left out of
/// its run's row and handed to `unreadable`.
pub async fn list(
    pool: &PgPool,
    serial: Option<&str>,
    station: Option<&str>,
    unreadable: &mut (dyn FnMut(StorageError) + Send),
) -> Result<Vec<RunSummaryRow>> {
    let rows: Vec<StoredSummary> = sqlx::query_as(&format!(
        "SELECT runs.id, runs.label, runs.state, runs.kind, runs.station, runs.created_at, \
         runs.finished_at, {META_COLUMNS}, \
         CASE WHEN runs.acceptance_json IS NOT NULL THEN (SELECT result_json FROM results WHERE results.run_id = runs.id) END \
           AS result_json \
         FROM runs WHERE runs.retired_at IS NULL \
         AND ($1::TEXT IS NULL OR runs.unit_serial = $1) \
         AND ($2::TEXT IS NULL OR runs.station = $2) \
         ORDER BY runs.id DESC"
    ))
    .bind(serial)
    .bind(station)
    .fetch_all(pool)
    .await?;
    Ok(rows
        .into_iter()
        .map(|r| r.decode(&mut *unreadable))
        .collect())
}

/// The handover metadata of run `id` (default when the run does not exist).
pub async fn metadata(pool: &PgPool, id: i64) -> Result<RunMetadata> {
    let row: Option<StoredMeta> =
        sqlx::query_as(&format!("SELECT {META_COLUMNS} FROM runs WHERE id = $1"))
            .bind(id)
            .fetch_optional(pool)
            .await?;
    Ok(row.map(|r| r.decode(id)).unwrap_or_default())
}

/// The run's result, decoded (`None` before it has one).
pub async fn result(pool: &PgPool, run_id: i64) -> Result<Option<StoredResult>> {
    let row: Option<(String,)> =
        sqlx::query_as("SELECT result_json FROM results WHERE run_id = $1")
            .bind(run_id)
            .fetch_optional(pool)
            .await?;
    row.map(|r| decode_result(run_id, &r.0)).transpose()
}

/// Deletes run `id` with its steps, events and result (foreign keys cascade), not its
/// samples (`samples::delete` next); returns false when there was no such run. The
/// run row goes first, in one statement: once it is gone nothing shows a half-deleted
/// run (the deletion is all-or-nothing); samples left behind by a crash in between
/// belong to no run, are never shown, and the next start-up sweeps them
/// ([`sweep_orphans`]) and gives the space back.
pub async fn delete(pool: &PgPool, id: i64) -> Result<bool> {
    let r = sqlx::query("DELETE FROM runs WHERE id = $1")
        .bind(id)
        .execute(pool)
        .await?;
    Ok(r.rows_affected() > 0)
}
