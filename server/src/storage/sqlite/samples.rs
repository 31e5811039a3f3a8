//! The `sample_chunks` table (migration 0007): the writer's chunk inserts, counting,
//! streaming a run's samples in keyset pages of chunks, deleting them a few chunks at a
//! time, and the start-up conversion of the per-sample `samples` table of earlier
//! versions. The chunk bytes are [`chunks`]'s.

use std::collections::HashMap;
use std::time::Duration;

use futures::{Stream, StreamExt};
use sqlx::{FromRow, SqliteConnection, SqlitePool};
use table_driver::imu::Sample;

use crate::storage::chunks::{self, Hints};
use crate::storage::rows::{Converted, SampleRow};
use crate::storage::stored::{CHUNK_COLUMNS, StoredChunk, chunk_hints};
use crate::storage::writer::SampleOf;
use crate::storage::{Result, StorageError};

/// Chunks deleted per statement when samples go (about 20 000 samples): each delete is
/// a short write transaction, so an active run's writer is never held up for long.
const DELETE_CHUNKS: i64 = 5;
/// Chunks decoded per page of a run's stream.
const PAGE_CHUNKS: i64 = 4;
/// Rows of the per-sample table moved per transaction by [`convert_legacy`].
const CONVERT_ROWS: i64 = 4 * chunks::CHUNK_SAMPLES as i64;

/// The hints of run `run_id` (none for a run that does not exist).
pub async fn run_hints(conn: &mut SqliteConnection, run_id: i64) -> Result<Hints> {
    let row: Option<(String,)> = sqlx::query_as("SELECT station_json FROM runs WHERE id = ?")
        .bind(run_id)
        .fetch_optional(&mut *conn)
        .await?;
    Ok(row.map_or_else(Hints::default, |r| chunk_hints(&r.0)))
}

async fn insert_chunk(
    conn: &mut SqliteConnection,
    run_id: i64,
    attempt: i64,
    step: Option<i64>,
    samples: &[Sample],
    hints: Hints,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO sample_chunks (run_id, attempt, step, first_index, samples, data) \
         VALUES (?, ?, ?, ?, ?, ?)",
    )
    .bind(run_id)
    .bind(attempt)
    .bind(step)
    .bind(samples[0].index as i64)
    .bind(samples.len() as i64)
    .bind(chunks::encode(samples, hints))
    .persistent(true)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// Inserts `rows` as chunks: consecutive rows of one run and step, at most
/// [`chunks::CHUNK_SAMPLES`] each, with the run's attempt from `attempts` (1 if absent)
/// and its hints from `hints` (read and kept there when absent); `runs.samples_logged`
/// is the caller's.
pub async fn insert_rows(
    conn: &mut SqliteConnection,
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
        insert_chunk(&mut *conn, run_id, attempt, step, &samples, h).await?;
    }
    Ok(())
}

/// Samples inserted straight on one pooled connection, one transaction per call, as
/// attempt 1 (the ingest benchmark's baseline beside the writer).
pub async fn insert_direct(pool: &SqlitePool, rows: &[SampleOf]) -> Result<()> {
    use sqlx::Connection;
    let mut conn = pool.acquire().await?;
    let mut tx = conn.begin().await?;
    insert_rows(&mut tx, rows, &HashMap::new(), &mut HashMap::new()).await?;
    tx.commit().await?;
    Ok(())
}

pub async fn count(pool: &SqlitePool, run_id: i64) -> Result<i64> {
    let row: (i64,) =
        sqlx::query_as("SELECT COALESCE(SUM(samples), 0) FROM sample_chunks WHERE run_id = ?")
            .bind(run_id)
            .fetch_one(pool)
            .await?;
    Ok(row.0)
}

/// The run's samples in arrival order, streamed (a few chunks in memory at a time,
/// whatever the run's size). A chunk that cannot be decoded ends the stream with an
/// error naming it.
pub fn stream(
    pool: SqlitePool,
    run_id: i64,
) -> impl Stream<Item = Result<SampleRow>> + Send + 'static {
    // Keyset pages by chunk id: each page is one short query, so a slow HTTP client
    // never holds a read transaction (and the WAL) open for the whole export.
    futures::stream::unfold(Some((pool, 0i64)), move |state| async move {
        let (pool, after) = state?;
        let page = sqlx::query_as::<_, StoredChunk>(&format!(
            "SELECT {CHUNK_COLUMNS} FROM sample_chunks \
             WHERE run_id = ? AND id > ? ORDER BY id LIMIT ?"
        ))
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
        let (rows, whole) = StoredChunk::decode_page(run_id, page);
        Some((rows, next.filter(|_| whole)))
    })
    .map(futures::stream::iter)
    .flatten()
}

/// Deletes the samples of run `id` a few chunks at a time; returns how many went.
pub async fn delete(pool: &SqlitePool, id: i64) -> Result<u64> {
    let mut total = 0;
    loop {
        // Each group of chunks and the run's `samples_logged` (read by
        // `GET /api/runs/{id}`) change together, so the count stays what is on disk.
        let mut tx = pool.begin().await?;
        let gone: Vec<(i64,)> = sqlx::query_as(
            "DELETE FROM sample_chunks WHERE id IN \
             (SELECT id FROM sample_chunks WHERE run_id = ? LIMIT ?) RETURNING samples",
        )
        .bind(id)
        .bind(DELETE_CHUNKS)
        .fetch_all(&mut *tx)
        .await?;
        let n: u64 = gone.iter().map(|g| g.0 as u64).sum();
        if n > 0 {
            sqlx::query("UPDATE runs SET samples_logged = MAX(samples_logged - ?, 0) WHERE id = ?")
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

/// One row of the per-sample table (migrations 0001 and 0005).
#[derive(FromRow)]
struct LegacySample {
    rid: i64,
    step: Option<i64>,
    idx: i64,
    ax: f64,
    ay: f64,
    az: f64,
    gx: f64,
    gy: f64,
    gz: f64,
    temp_c: f64,
    attempt: i64,
}

/// Moves the sample rows of a database written by an earlier version (the table
/// `samples`, a row per sample) into chunks, run by run in arrival order, then drops
/// that table. Each transaction moves up to [`CONVERT_ROWS`] rows of one run (inserts
/// their chunks, deletes the rows), so an interruption loses nothing and the next start
/// goes on from there; progress is logged every few seconds. `max_batches` bounds the
/// transactions of this call (`None`: until done).
pub async fn convert_legacy(pool: &SqlitePool, max_batches: Option<usize>) -> Result<Converted> {
    use sqlx::Connection;
    let mut conn = pool.acquire().await?;
    let exists: Option<(i64,)> =
        sqlx::query_as("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'samples'")
            .fetch_optional(&mut *conn)
            .await?;
    if exists.is_none() {
        return Ok(Converted::default());
    }
    let (total,): (i64,) = sqlx::query_as("SELECT COUNT(*) FROM samples")
        .fetch_one(&mut *conn)
        .await?;
    if total > 0 {
        tracing::info!(
            samples = total,
            "converting the samples of earlier runs into compact chunks (resumed if interrupted)"
        );
    }
    let mut done = Converted::default();
    let mut batches = 0;
    let mut logged = std::time::Instant::now();
    let mut run_hints_cache: Option<(i64, Hints)> = None;
    loop {
        if max_batches.is_some_and(|m| batches >= m) {
            let (left,): (i64,) = sqlx::query_as("SELECT COUNT(*) FROM samples")
                .fetch_one(&mut *conn)
                .await?;
            done.remaining = left as u64;
            return Ok(done);
        }
        let mut tx = conn.begin().await?;
        let next: Option<(i64,)> =
            sqlx::query_as("SELECT run_id FROM samples ORDER BY run_id LIMIT 1")
                .fetch_optional(&mut *tx)
                .await?;
        let Some((run_id,)) = next else {
            sqlx::query("DROP TABLE samples").execute(&mut *tx).await?;
            tx.commit().await?;
            if total > 0 {
                tracing::info!(samples = done.samples, "samples of earlier runs converted");
            }
            return Ok(done);
        };
        let rows = sqlx::query_as::<_, LegacySample>(
            "SELECT rowid AS rid, step, idx, ax, ay, az, gx, gy, gz, temp_c, attempt \
             FROM samples WHERE run_id = ? ORDER BY rowid LIMIT ?",
        )
        .bind(run_id)
        .bind(CONVERT_ROWS)
        .fetch_all(&mut *tx)
        .await?;
        let h = match run_hints_cache {
            Some((r, h)) if r == run_id => h,
            _ => {
                let h = run_hints(&mut tx, run_id).await?;
                run_hints_cache = Some((run_id, h));
                h
            }
        };
        let last = rows.last().map_or(i64::MIN, |r| r.rid);
        let mut rest = &rows[..];
        while let Some(first) = rest.first() {
            let same = rest
                .iter()
                .take(chunks::CHUNK_SAMPLES)
                .take_while(|r| r.step == first.step && r.attempt == first.attempt)
                .count();
            let (group, tail) = rest.split_at(same);
            rest = tail;
            let samples: Vec<Sample> = group
                .iter()
                .map(|r| Sample {
                    index: r.idx as u64,
                    accel_mps2: [r.ax, r.ay, r.az],
                    gyro_radps: [r.gx, r.gy, r.gz],
                    temperature_c: r.temp_c,
                })
                .collect();
            insert_chunk(&mut tx, run_id, first.attempt, first.step, &samples, h).await?;
        }
        sqlx::query("DELETE FROM samples WHERE run_id = ? AND rowid <= ?")
            .bind(run_id)
            .bind(last)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        done.samples += rows.len() as u64;
        batches += 1;
        if logged.elapsed() >= Duration::from_secs(2) {
            logged = std::time::Instant::now();
            tracing::info!(
                converted = done.samples,
                of = total,
                percent = format_args!("{:.1}", 100.0 * done.samples as f64 / total.max(1) as f64),
                "converting samples into chunks"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::storage::Store;
    use sqlx::{QueryBuilder, Sqlite};

    #[tokio::test]
    async fn rows_of_an_earlier_version_move_into_chunks_resumably_and_bit_exact() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}/t.db", dir.path().display());
        let store = Store::open(&url).await.unwrap();
        let pool = crate::storage::sqlite::SqliteDb::open(&url)
            .await
            .unwrap()
            .pool;
        let (run_id,): (i64,) = sqlx::query_as(
            "INSERT INTO runs (label, state, plan_json, imu_json, station_json) \
             VALUES ('old', 'completed', '{}', '{}', ?) RETURNING id",
        )
        .bind(r#"{"imu_format":"kvh1750a","imu_rate_hz":1000.0,"imu_gyro":"delta"}"#)
        .fetch_one(&pool)
        .await
        .unwrap();
        // Rows as the per-sample version wrote them: KVH words converted to SI, two
        // attempts, warm-up rows outside any step.
        let g = table_driver::sim::kinematics::STANDARD_GRAVITY;
        let n = 3 * CONVERT_ROWS as u64 + 77;
        let old: Vec<SampleRow> = (0..n)
            .map(|i| {
                let w = |k: u64| ((i * 7919 + k * 104_729) % 1000) as f32 * 1e-6;
                SampleRow {
                    run_id,
                    step: (i >= 500).then_some((i / 5000) as i64),
                    idx: (i % 20_000) as i64,
                    ax: f64::from(0.5 + w(1)) * g,
                    ay: f64::from(-0.5 + w(2)) * g,
                    az: f64::from(w(3)) * g,
                    gx: f64::from(w(4)) * 1000.0,
                    gy: f64::from(1e-3 + w(5)) * 1000.0,
                    gz: f64::from(-w(6)) * 1000.0,
                    temp_c: 40.0,
                    attempt: 1 + (i / 20_000) as i64,
                }
            })
            .collect();
        for rows in old.chunks(500) {
            let mut qb: QueryBuilder<Sqlite> = QueryBuilder::new(
                "INSERT INTO samples (run_id, step, idx, ax, ay, az, gx, gy, gz, temp_c, attempt) ",
            );
            qb.push_values(rows, |mut b, r| {
                b.push_bind(r.run_id)
                    .push_bind(r.step)
                    .push_bind(r.idx)
                    .push_bind(r.ax)
                    .push_bind(r.ay)
                    .push_bind(r.az)
                    .push_bind(r.gx)
                    .push_bind(r.gy)
                    .push_bind(r.gz)
                    .push_bind(r.temp_c)
                    .push_bind(r.attempt);
            });
            qb.build().execute(&pool).await.unwrap();
        }
        // What the old table reads back (SQLite stores an integral REAL as an integer,
        // so a -0.0 written then reads +0.0): the conversion must keep exactly that.
        let old: Vec<SampleRow> = sqlx::query_as::<_, LegacySample>(
            "SELECT rowid AS rid, step, idx, ax, ay, az, gx, gy, gz, temp_c, attempt \
             FROM samples ORDER BY rowid",
        )
        .fetch_all(&pool)
        .await
        .unwrap()
        .into_iter()
        .map(|r| SampleRow {
            run_id,
            step: r.step,
            idx: r.idx,
            ax: r.ax,
            ay: r.ay,
            az: r.az,
            gx: r.gx,
            gy: r.gy,
            gz: r.gz,
            temp_c: r.temp_c,
            attempt: r.attempt,
        })
        .collect();
        let bits = |r: &SampleRow| {
            (
                r.step,
                r.idx,
                r.attempt,
                [r.ax, r.ay, r.az, r.gx, r.gy, r.gz, r.temp_c].map(f64::to_bits),
            )
        };
        // Interrupted after two transactions: what moved and what did not add up.
        let part = store.convert_legacy_samples(Some(2)).await.unwrap();
        assert_eq!(part.samples, 2 * CONVERT_ROWS as u64);
        assert_eq!(part.samples + part.remaining, n);
        assert_eq!(
            store.sample_count(run_id).await.unwrap() as u64,
            part.samples
        );
        // Started again: the rest, then the old table is gone.
        let rest = store.convert_legacy_samples(None).await.unwrap();
        assert_eq!(rest.samples, part.remaining);
        assert_eq!(
            store.convert_legacy_samples(None).await.unwrap(),
            Converted::default()
        );
        let rows: Vec<SampleRow> = store
            .samples(run_id)
            .map(|r| r.unwrap())
            .collect::<Vec<_>>()
            .await;
        assert_eq!(rows.len() as u64, n);
        for (i, (a, b)) in rows.iter().zip(&old).enumerate() {
            assert_eq!(
                bits(a),
                bits(b),
                "row {i}: same rows, same order, same bits"
            );
        }
        // Float32 words found: well under the 8-byte floats' size.
        let (bytes,): (i64,) = sqlx::query_as("SELECT SUM(LENGTH(data)) FROM sample_chunks")
            .fetch_one(&pool)
            .await
            .unwrap();
        assert!((bytes as u64) < n * 24, "{bytes} bytes for {n} samples");
        // Dropping the run's samples removes every chunk and counts them.
        assert_eq!(store.delete_samples(run_id).await.unwrap(), n);
        assert_eq!(store.sample_count(run_id).await.unwrap(), 0);
    }
}
