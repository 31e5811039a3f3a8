//! A unit's runs on PostgreSQL (by `runs.unit_serial`), every station's: whether any
//! run names it, its completed lever-arm results and its latest noise run.

use sqlx::PgPool;

use crate::storage::Result;
use crate::storage::rows::{NoiseRun, UnitResult};
use crate::storage::stored::{StoredUnitResult, decode_noise_run};

/// Whether any run names the unit `serial`.
pub async fn known(pool: &PgPool, serial: &str) -> Result<bool> {
    let row: Option<(i64,)> = sqlx::query_as("SELECT id FROM runs WHERE unit_serial = $1 LIMIT 1")
        .bind(serial)
        .fetch_optional(pool)
        .await?;
    Ok(row.is_some())
}

/// The unit's completed lever-arm runs not retired, with their results, oldest first.
pub async fn results(pool: &PgPool, serial: &str) -> Result<Vec<UnitResult>> {
    let rows: Vec<StoredUnitResult> = sqlx::query_as(
        "SELECT r.id, r.station, r.label, r.finished_at, res.result_json FROM runs r \
         JOIN results res ON res.run_id = r.id \
         WHERE r.unit_serial = $1 AND r.state = 'completed' AND r.kind = 'lever_arm' \
         AND r.retired_at IS NULL \
         ORDER BY r.id",
    )
    .bind(serial)
    .fetch_all(pool)
    .await?;
    StoredUnitResult::decode_all(rows)
}

/// The latest completed noise run of unit `serial` not retired.
pub async fn latest_noise_run(pool: &PgPool, serial: &str) -> Result<Option<NoiseRun>> {
    let row: Option<(i64, String, Option<String>)> = sqlx::query_as(
        "SELECT runs.id, results.result_json, runs.finished_at FROM runs \
         JOIN results ON results.run_id = runs.id \
         WHERE runs.kind = 'noise' AND runs.state = 'completed' AND runs.unit_serial = $1 \
         AND runs.retired_at IS NULL \
         ORDER BY runs.id DESC LIMIT 1",
    )
    .bind(serial)
    .fetch_optional(pool)
    .await?;
    row.map(decode_noise_run).transpose()
}
