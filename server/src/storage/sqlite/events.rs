//! The `events` table: a run's log (entries are written by the writer, `writer.rs`).

use sqlx::SqlitePool;

use crate::storage::Result;
use crate::storage::rows::EventRow;
use crate::storage::stored::StoredEvent;

pub async fn events(pool: &SqlitePool, run_id: i64) -> Result<Vec<EventRow>> {
    let rows: Vec<StoredEvent> =
        sqlx::query_as("SELECT id, at, kind, message FROM events WHERE run_id = ? ORDER BY id")
            .bind(run_id)
            .fetch_all(pool)
            .await?;
    Ok(rows.into_iter().map(StoredEvent::decode).collect())
}
