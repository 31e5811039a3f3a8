//! The `steps` table: a run's steps in order, and a resume's reopening of a position
//! (the other step writes are the writer's, `writer.rs`).

use sqlx::SqlitePool;

use crate::model::StepRow;
use crate::storage::Result;
use crate::storage::stored::{STEP_COLUMNS, StoredStep};

pub async fn steps(pool: &SqlitePool, run_id: i64) -> Result<Vec<StepRow>> {
    let rows = sqlx::query_as::<_, StoredStep>(&format!(
        "SELECT {STEP_COLUMNS} FROM steps WHERE run_id = ? ORDER BY idx"
    ))
    .bind(run_id)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(|r| r.decode(run_id)).collect())
}

/// Sets every step of `position` back to `pending` (window and statistics cleared) so a
/// resumed run measures the whole position again; its logged samples stay. Returns the
/// number of steps that had been done.
pub async fn reopen_position<'e>(
    ex: impl sqlx::SqliteExecutor<'e>,
    run_id: i64,
    position: i64,
) -> Result<u64> {
    let r = sqlx::query(
        "UPDATE steps SET state = 'pending', first_index = NULL, last_index = NULL, \
         samples = 0, lost = 0, stats_json = NULL, finished_at = NULL, attempt = NULL \
         WHERE run_id = ? AND position = ? AND state = 'done'",
    )
    .bind(run_id)
    .bind(position)
    .execute(ex)
    .await?;
    Ok(r.rows_affected())
}
