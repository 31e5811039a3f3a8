//! The `sample_chunks` table on PostgreSQL: the same compact chunks as SQLite's
//! ([`chunks`]), as `bytea`; the writer's chunk inserts, counting, streaming a run's
//! samples in keyset pages, deleting them a few chunks at a time. (No conversion of
//! per-sample rows: no PostgreSQL database ever had them.)

use std::collections::HashMap;

use futures::{Stream, StreamExt};
use sqlx::{PgConnection, PgPool};
use table_driver::imu::Sample;

use crate::storage::chunks::{self, Hints};
use crate::storage::rows::SampleRow;
use crate::storage::stored::{StoredChunk, chunk_hints};
use crate::storage::writer::SampleOf;
use crate::storage::{Result, StorageError};

/// Chunks deleted per statement when samples go (as SQLite's).
const DELETE_CHUNKS: i64 = 5;
/// Chunks decoded per page of a run's stream.
const PAGE_CHUNKS: i64 = 4;

/// The hints of run `run_id` (none for a run that does not exist).
async fn run_hints(conn: &mut PgConnection, run_id: i64) -> Result<Hints> {
    let row: Option<(String,)> = sqlx::query_as("SELECT station_json FROM runs WHERE id = $1")
        .bind(run_id)
        .fetch_optional(&mut *conn)
        .await?;
    Ok(row.map_or_else(Hints::default, |r| chunk_hints(&r.0)))
}

/// Inserts `rows` as chunks (as SQLite's `insert_rows`): consecutive rows of one run
/// and step, at most [`chunks::CHUNK_SAMPLES`] each, with the run's attempt and hints.
pub async fn insert_rows(
    conn: &mut PgConnection,
    rows: &[SampleOf],
    attempts: &HashMap<i64, i64>,
    hints: &mut HashMap<i64, Hints>,
) -> Result<()> {
    let mut rest = rows;
    while let Some(&(run_id, step, _)) = rest.first() {
        let same = rest
            .iter()
            .take(chunks::CHUNK_SAMPLES)
            .take_while(|(r, s, _)| *r == run_id && *s == step)
            .count();
        let (group, tail) = rest.split_at(same);
        rest = tail;
        let h = match hints.get(&run_id) {
            Some(h) => *h,
            None => {
                let h = run_hints(&mut *conn, run_id).await?;
                hints.insert(run_id, h);
                h
            }
        };
        let samples: Vec<Sample> = group.iter().map(|r| r.2).collect();
        let attempt = attempts.get(&run_id).copied().unwrap_or(1);
        sqlx::query(
            "INSERT INTO sample_chunks (run_id, attempt, step, first_index, samples, data) \
             VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(run_id)
        .bind(attempt)
        .bind(step)
        .bind(samples[0].index as i64)
        .bind(samples.len() as i64)
        .bind(chunks::encode(&samples, h))
        .execute(&mut *conn)
        .await?;
    }
    Ok(())
}

/// Samples inserted straight, one transaction per call, as attempt 1 (the ingest
/// benchmark's baseline beside the writer).
pub async fn insert_direct(pool: &PgPool, rows: &[SampleOf]) -> Result<()> {
    let mut tx = pool.begin().await?;
    insert_rows(&mut tx, rows, &HashMap::new(), &mut HashMap::new()).await?;
    tx.commit().await?;
    Ok(())
}

pub async fn count(pool: &PgPool, run_id: i64) -> Result<i64> {
    let row: (i64,) = sqlx::query_as(
        "SELECT COALESCE(SUM(samples), 0)::BIGINT FROM sample_chunks WHERE run_id = $1",
    )
    .bind(run_id)
    .fetch_one(pool)
    .await?;
    Ok(row.0)
}

/// The run's samples in arrival order, streamed in keyset pages of chunks (a few
/// chunks in memory at a time). A chunk that cannot be decoded ends the stream with an
/// error naming it.
pub fn stream(pool: PgPool, run_id: i64) -> impl Stream<Item = Result<SampleRow>> + Send + 'static {
    futures::stream::unfold(Some((pool, 0i64)), move |state| async move {
        let (pool, after) = state?;
        let page = sqlx::query_as::<_, StoredChunk>(
            "SELECT id, step, attempt, data FROM sample_chunks \
             WHERE run_id = $1 AND id > $2 ORDER BY id LIMIT $3",
        )
        .bind(run_id)
        .bind(after)
        .bind(PAGE_CHUNKS)
        .fetch_all(&pool)
        .await;
        let page = match page {
            Err(e) => return Some((vec![Err(StorageError::from(e))], None)),
            Ok(page) if page.is_empty() => return None,
            Ok(page) => page,
        };
        let last = page.last().map_or(after, |c| c.id);
        let next = (page.len() as i64 == PAGE_CHUNKS).then_some((pool, last));
        let (rows, ok) = StoredChunk::decode_page(run_id, page);
        Some((rows, next.filter(|_| ok)))
    })
    .map(futures::stream::iter)
    .flatten()
}

/// Deletes the samples of run `id` a few chunks at a time; returns how many went.
pub async fn delete(pool: &PgPool, id: i64) -> Result<u64> {
    let mut total = 0;
    loop {
        // Each group of chunks and the run's `samples_logged` change together.
        let mut tx = pool.begin().await?;
        let gone: Vec<(i64,)> = sqlx::query_as(
            "DELETE FROM sample_chunks WHERE id IN \
             (SELECT id FROM sample_chunks WHERE run_id = $1 LIMIT $2) RETURNING samples",
        )
        .bind(id)
        .bind(DELETE_CHUNKS)
        .fetch_all(&mut *tx)
        .await?;
        let n: u64 = gone.iter().map(|g| g.0 as u64).sum();
        if n > 0 {
            sqlx::query(
                "UPDATE runs SET samples_logged = GREATEST(samples_logged - $1, 0) WHERE id = $2",
            )
            .bind(n as i64)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        total += n;
        if gone.is_empty() {
            return Ok(total);
        }
    }
}
