//! A run's kind (`lever_arm` | `noise`, migration 0004) and a unit's latest noise run:
//! the SQL that stores and reads them, kept apart from storage.rs's run rows. (A run's
//! unit and operator, migration 0003, are the handover's: `handover::store`.)

use sqlx::SqlitePool;

use crate::run::RunKind;
use crate::storage;

/// Records the kind of a run just inserted (its unit and operator are the handover's
/// metadata, `handover::store::set_metadata`).
pub async fn store(pool: &SqlitePool, id: i64, kind: RunKind) -> Result<(), storage::StorageError> {
    sqlx::query("UPDATE runs SET kind = ? WHERE id = ?")
        .bind(kind)
        .bind(id)
        .execute(pool)
        .await?;
    Ok(())
}

/// The run's kind (`lever_arm` for a run unknown here, as every run before 0004).
pub async fn kind(pool: &SqlitePool, id: i64) -> Result<RunKind, storage::StorageError> {
    let row: Option<(RunKind,)> = sqlx::query_as("SELECT kind FROM runs WHERE id = ?")
        .bind(id)
        .fetch_optional(pool)
        .await?;
    Ok(row.map_or(RunKind::LeverArm, |r| r.0))
}

/// Every run's kind, by id (for the runs list).
pub async fn kinds(
    pool: &SqlitePool,
) -> Result<std::collections::HashMap<i64, RunKind>, storage::StorageError> {
    let rows: Vec<(i64, RunKind)> = sqlx::query_as("SELECT id, kind FROM runs")
        .fetch_all(pool)
        .await?;
    Ok(rows.into_iter().collect())
}

/// The latest completed noise run of unit `serial`: its id, result JSON and end time.
pub async fn latest_noise_run(
    pool: &SqlitePool,
    serial: &str,
) -> Result<Option<(i64, String, Option<String>)>, storage::StorageError> {
    Ok(sqlx::query_as(
        "SELECT runs.id, results.result_json, runs.finished_at FROM runs \
         JOIN results ON results.run_id = runs.id \
         WHERE runs.kind = 'noise' AND runs.state = 'completed' AND runs.unit_serial = ? \
         AND runs.retired_at IS NULL \
         ORDER BY runs.id DESC LIMIT 1",
    )
    .bind(serial)
    .fetch_optional(pool)
    .await?)
}
