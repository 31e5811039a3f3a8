//! The handover's SQL: run metadata (migration 0003), a unit's runs, deleting a run or
//! its raw samples and giving the space back to the file system ([`prepare`] puts the
//! database in incremental auto-vacuum mode at start-up).

use std::collections::HashMap;

use sqlx::{FromRow, SqlitePool};

use super::{RunMetadata, Unit};
use crate::storage::Result;

/// Rows deleted per statement when samples go: each delete is a short write
/// transaction, so an active run's writer is never held up for long.
const DELETE_CHUNK: i64 = 20_000;
/// Pages freed per `incremental_vacuum` statement, for the same reason (4 KiB pages).
const VACUUM_PAGES: i64 = 4096;

#[derive(Debug, Clone, FromRow)]
struct MetaRow {
    id: i64,
    unit_model: Option<String>,
    unit_serial: Option<String>,
    operator: Option<String>,
    acceptance_json: Option<String>,
}

impl MetaRow {
    fn into_meta(self) -> RunMetadata {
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
                .and_then(|j| serde_json::from_str(j).ok()),
        }
    }
}

/// Stores the metadata given with run `id`.
pub async fn set_metadata(pool: &SqlitePool, id: i64, meta: &RunMetadata) -> Result<()> {
    let acceptance = meta
        .acceptance
        .as_ref()
        .map(serde_json::to_string)
        .transpose()?;
    sqlx::query(
        "UPDATE runs SET unit_model = ?, unit_serial = ?, operator = ?, acceptance_json = ? \
         WHERE id = ?",
    )
    .bind(meta.unit.as_ref().and_then(|u| u.model.as_deref()))
    .bind(meta.serial())
    .bind(meta.operator.as_deref())
    .bind(acceptance)
    .bind(id)
    .execute(pool)
    .await?;
    Ok(())
}

/// The metadata of run `id` (default when the run does not exist).
pub async fn metadata(pool: &SqlitePool, id: i64) -> Result<RunMetadata> {
    let row: Option<MetaRow> = sqlx::query_as(
        "SELECT id, unit_model, unit_serial, operator, acceptance_json FROM runs WHERE id = ?",
    )
    .bind(id)
    .fetch_optional(pool)
    .await?;
    Ok(row.map(MetaRow::into_meta).unwrap_or_default())
}

/// The metadata of every run (of the unit `serial` only, when given), by run id.
pub async fn metadata_all(
    pool: &SqlitePool,
    serial: Option<&str>,
) -> Result<HashMap<i64, RunMetadata>> {
    let rows: Vec<MetaRow> = match serial {
        Some(s) => {
            sqlx::query_as(
                "SELECT id, unit_model, unit_serial, operator, acceptance_json FROM runs \
                 WHERE unit_serial = ?",
            )
            .bind(s)
            .fetch_all(pool)
            .await?
        }
        None => {
            sqlx::query_as(
                "SELECT id, unit_model, unit_serial, operator, acceptance_json FROM runs",
            )
            .fetch_all(pool)
            .await?
        }
    };
    Ok(rows.into_iter().map(|r| (r.id, r.into_meta())).collect())
}

/// A completed lever-arm run of a unit with its result JSON.
#[derive(Debug, Clone, FromRow)]
pub struct UnitResult {
    pub id: i64,
    pub label: Option<String>,
    pub finished_at: Option<String>,
    pub result_json: String,
}

/// Whether any run names the unit `serial`.
pub async fn unit_known(pool: &SqlitePool, serial: &str) -> Result<bool> {
    let row: Option<(i64,)> = sqlx::query_as("SELECT id FROM runs WHERE unit_serial = ? LIMIT 1")
        .bind(serial)
        .fetch_optional(pool)
        .await?;
    Ok(row.is_some())
}

/// The unit's completed lever-arm runs with their results, oldest first.
pub async fn unit_results(pool: &SqlitePool, serial: &str) -> Result<Vec<UnitResult>> {
    Ok(sqlx::query_as(
        "SELECT r.id, r.label, r.finished_at, res.result_json FROM runs r \
         JOIN results res ON res.run_id = r.id \
         WHERE r.unit_serial = ? AND r.state = 'completed' AND r.kind = 'lever_arm' \
         AND r.retired_at IS NULL \
         ORDER BY r.id",
    )
    .bind(serial)
    .fetch_all(pool)
    .await?)
}

/// Deletes the samples of run `id` in short chunks; returns how many went.
pub async fn delete_samples(pool: &SqlitePool, id: i64) -> Result<u64> {
    let mut total = 0;
    loop {
        // Each chunk and the run's `samples_logged` (issue 9's counter, read by
        // `GET /api/runs/{id}`) change together, so the count stays what is on disk.
        let mut tx = pool.begin().await?;
        let r = sqlx::query(
            "DELETE FROM samples WHERE rowid IN \
             (SELECT rowid FROM samples WHERE run_id = ? LIMIT ?)",
        )
        .bind(id)
        .bind(DELETE_CHUNK)
        .execute(&mut *tx)
        .await?;
        let n = r.rows_affected();
        if n > 0 {
            sqlx::query("UPDATE runs SET samples_logged = MAX(samples_logged - ?, 0) WHERE id = ?")
                .bind(n as i64)
                .bind(id)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        total += n;
        if n == 0 {
            return Ok(total);
        }
    }
}

/// Deletes run `id` with its steps, events and result (foreign keys cascade), not its
/// samples ([`delete_samples`] next); returns false when there was no such run. The run
/// row goes first, in one statement: once it is gone nothing shows a half-deleted run
/// (the deletion is all-or-nothing); samples left behind by a crash in between belong
/// to no run, are never shown, and the next start-up sweeps them
/// (`storage::sweep_orphans`) and gives the space back.
pub async fn delete_run_row(pool: &SqlitePool, id: i64) -> Result<bool> {
    let r = sqlx::query("DELETE FROM runs WHERE id = ?")
        .bind(id)
        .execute(pool)
        .await?;
    Ok(r.rows_affected() > 0)
}

/// `PRAGMA auto_vacuum` value of incremental mode.
const INCREMENTAL: i64 = 2;

/// Puts the database in incremental auto-vacuum mode, so deleting a run can free its
/// pages in short steps (`PRAGMA incremental_vacuum`) without a full VACUUM holding the
/// file while a run writes. Switching an existing file takes one VACUUM, done here at
/// start-up, once (a migration cannot: VACUUM refuses to run inside its transaction).
pub async fn prepare(pool: &SqlitePool) -> Result<()> {
    let mut conn = pool.acquire().await?;
    let (mode,): (i64,) = sqlx::query_as("PRAGMA auto_vacuum")
        .fetch_one(&mut *conn)
        .await?;
    if mode != INCREMENTAL {
        tracing::info!("switching the database to incremental auto-vacuum (one VACUUM)");
        sqlx::query("PRAGMA auto_vacuum = INCREMENTAL")
            .execute(&mut *conn)
            .await?;
        sqlx::query("VACUUM").execute(&mut *conn).await?;
    }
    Ok(())
}

/// Gives free pages back to the file system: incremental vacuum in short steps, then
/// a WAL checkpoint that truncates the log. Returns the freed page count.
pub async fn reclaim(pool: &SqlitePool) -> Result<i64> {
    let mut conn = pool.acquire().await?;
    let (mode,): (i64,) = sqlx::query_as("PRAGMA auto_vacuum")
        .fetch_one(&mut *conn)
        .await?;
    let mut freed = 0;
    if mode == INCREMENTAL {
        loop {
            let (before,): (i64,) = sqlx::query_as("PRAGMA freelist_count")
                .fetch_one(&mut *conn)
                .await?;
            if before == 0 {
                break;
            }
            sqlx::query(&format!("PRAGMA incremental_vacuum({VACUUM_PAGES})"))
                .execute(&mut *conn)
                .await?;
            let (after,): (i64,) = sqlx::query_as("PRAGMA freelist_count")
                .fetch_one(&mut *conn)
                .await?;
            freed += before - after;
            if after >= before {
                break;
            }
        }
    } else {
        // A database [`prepare`] could not convert at start-up (e.g. no room for the
        // VACUUM's copy then): a full VACUUM, which also converts it.
        sqlx::query("PRAGMA auto_vacuum = INCREMENTAL")
            .execute(&mut *conn)
            .await?;
        sqlx::query("VACUUM").execute(&mut *conn).await?;
    }
    sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
        .execute(&mut *conn)
        .await?;
    Ok(freed)
}
