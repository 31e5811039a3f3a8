//! SQLite storage: every SQL string of the station lives here.
//!
//! Reads go through the pool (WAL lets them run beside the writer). Every write made
//! while the station runs goes through one writer task ([`Writer`]) fed by a bounded
//! channel: samples are buffered and flushed in multi-row inserts inside one
//! transaction per batch, and the other writes (steps, events, states, results) are
//! applied in order with them, so a step is never on disk before its samples.

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use futures::{Stream, StreamExt};
use serde::{Deserialize, Serialize};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{FromRow, QueryBuilder, Sqlite, SqlitePool};
use table_driver::imu::Sample;
use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinHandle;

/// Columns bound per sample row.
const SAMPLE_COLUMNS: usize = 10;
/// Rows per multi-row insert: 10 000 binds, well under SQLite's limit of 32 766.
pub const SAMPLE_ROWS_PER_INSERT: usize = 1000;

#[derive(Debug, thiserror::Error)]
pub enum StorageError {
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("creating the database directory {path}: {source}")]
    Dir {
        path: String,
        source: std::io::Error,
    },
    #[error("stored JSON: {0}")]
    Json(#[from] serde_json::Error),
    #[error("the storage writer has stopped")]
    WriterGone,
}

pub type Result<T, E = StorageError> = std::result::Result<T, E>;

/// Opens (creating the file and its directory if missing) and migrates the database.
pub async fn open(url: &str) -> Result<SqlitePool> {
    let options = SqliteConnectOptions::from_str(url)?
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(SqliteSynchronous::Normal)
        .foreign_keys(true)
        .busy_timeout(Duration::from_secs(10));
    let filename = options.get_filename();
    if let Some(dir) = filename.parent()
        && !dir.as_os_str().is_empty()
        && !is_memory(filename)
    {
        std::fs::create_dir_all(dir).map_err(|source| StorageError::Dir {
            path: dir.display().to_string(),
            source,
        })?;
    }
    let pool = SqlitePoolOptions::new()
        .max_connections(4)
        .connect_with(options)
        .await?;
    sqlx::migrate!("../migrations").run(&pool).await?;
    Ok(pool)
}

fn is_memory(path: &Path) -> bool {
    path.to_str()
        .is_some_and(|p| p == ":memory:" || p.is_empty())
}

// ---------------------------------------------------------------------------------
// Rows

#[derive(Debug, Clone, FromRow)]
pub struct RunRow {
    pub id: i64,
    pub label: Option<String>,
    pub state: String,
    pub error: Option<String>,
    pub plan_json: String,
    pub imu_json: String,
    pub station_json: String,
    pub warmup_s: f64,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
}

#[derive(Debug, Clone, FromRow)]
pub struct RunSummaryRow {
    pub id: i64,
    pub label: Option<String>,
    pub state: String,
    pub created_at: String,
    pub finished_at: Option<String>,
}

#[derive(Debug, Clone, PartialEq, FromRow, Serialize, Deserialize)]
pub struct StepRow {
    #[sqlx(rename = "idx")]
    pub index: i64,
    pub position: i64,
    pub gamma_deg: f64,
    pub beta_deg: f64,
    pub kind: String,
    pub azimuth_deg: Option<f64>,
    pub state: String,
    pub first_index: Option<i64>,
    pub last_index: Option<i64>,
    pub samples: i64,
    pub lost: i64,
    pub stats_json: Option<String>,
}

#[derive(Debug, Clone, FromRow, Serialize, utoipa::ToSchema)]
pub struct EventRow {
    pub id: i64,
    pub at: String,
    pub kind: String,
    pub message: String,
}

/// One logged sample as exported.
#[derive(Debug, Clone, FromRow)]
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
}

/// A new run as accepted by the API.
#[derive(Debug, Clone)]
pub struct NewRun {
    pub label: Option<String>,
    pub plan_json: String,
    pub imu_json: String,
    pub station_json: String,
    pub warmup_s: f64,
    pub steps: Vec<StepRow>,
}

// ---------------------------------------------------------------------------------
// Reads (and the few writes made outside a run: creation, start-up recovery)

/// Inserts a run in state `pending` with all its steps, returns its id.
pub async fn insert_run(pool: &SqlitePool, run: &NewRun) -> Result<i64> {
    let mut tx = pool.begin().await?;
    let id: (i64,) = sqlx::query_as(
        "INSERT INTO runs (label, state, plan_json, imu_json, station_json, warmup_s) \
         VALUES (?, 'pending', ?, ?, ?, ?) RETURNING id",
    )
    .bind(&run.label)
    .bind(&run.plan_json)
    .bind(&run.imu_json)
    .bind(&run.station_json)
    .bind(run.warmup_s)
    .fetch_one(&mut *tx)
    .await?;
    for chunk in run.steps.chunks(500) {
        let mut qb: QueryBuilder<Sqlite> = QueryBuilder::new(
            "INSERT INTO steps (run_id, idx, position, gamma_deg, beta_deg, kind, azimuth_deg, state) ",
        );
        qb.push_values(chunk, |mut b, s| {
            b.push_bind(id.0)
                .push_bind(s.index)
                .push_bind(s.position)
                .push_bind(s.gamma_deg)
                .push_bind(s.beta_deg)
                .push_bind(&s.kind)
                .push_bind(s.azimuth_deg)
                .push_bind(&s.state);
        });
        qb.build().execute(&mut *tx).await?;
    }
    tx.commit().await?;
    Ok(id.0)
}

/// Marks runs a crash left active as `interrupted`; returns their ids.
pub async fn mark_interrupted(pool: &SqlitePool) -> Result<Vec<i64>> {
    let rows: Vec<(i64,)> = sqlx::query_as(
        "UPDATE runs SET state = 'interrupted', \
         error = 'the station stopped while the run was active' \
         WHERE state IN ('pending', 'running', 'solving') RETURNING id",
    )
    .fetch_all(pool)
    .await?;
    sqlx::query(
        "UPDATE steps SET state = 'pending' WHERE state = 'running' \
         AND run_id IN (SELECT id FROM runs WHERE state = 'interrupted')",
    )
    .execute(pool)
    .await?;
    Ok(rows.into_iter().map(|r| r.0).collect())
}

pub async fn run(pool: &SqlitePool, id: i64) -> Result<Option<RunRow>> {
    Ok(sqlx::query_as::<_, RunRow>(
        "SELECT id, label, state, error, plan_json, imu_json, station_json, warmup_s, \
         created_at, started_at, finished_at FROM runs WHERE id = ?",
    )
    .bind(id)
    .fetch_optional(pool)
    .await?)
}

pub async fn runs(pool: &SqlitePool) -> Result<Vec<RunSummaryRow>> {
    Ok(sqlx::query_as::<_, RunSummaryRow>(
        "SELECT id, label, state, created_at, finished_at FROM runs ORDER BY id DESC",
    )
    .fetch_all(pool)
    .await?)
}

pub async fn steps(pool: &SqlitePool, run_id: i64) -> Result<Vec<StepRow>> {
    Ok(sqlx::query_as::<_, StepRow>(
        "SELECT idx, position, gamma_deg, beta_deg, kind, azimuth_deg, state, first_index, \
         last_index, samples, lost, stats_json FROM steps WHERE run_id = ? ORDER BY idx",
    )
    .bind(run_id)
    .fetch_all(pool)
    .await?)
}

pub async fn events(pool: &SqlitePool, run_id: i64) -> Result<Vec<EventRow>> {
    Ok(sqlx::query_as::<_, EventRow>(
        "SELECT id, at, kind, message FROM events WHERE run_id = ? ORDER BY id",
    )
    .bind(run_id)
    .fetch_all(pool)
    .await?)
}

pub async fn result_json(pool: &SqlitePool, run_id: i64) -> Result<Option<String>> {
    let row: Option<(String,)> = sqlx::query_as("SELECT result_json FROM results WHERE run_id = ?")
        .bind(run_id)
        .fetch_optional(pool)
        .await?;
    Ok(row.map(|r| r.0))
}

/// Sets every step of `position` back to `pending` (window and statistics cleared) so a
/// resumed run measures the whole position again; its logged samples stay. Returns the
/// number of steps that had been done.
pub async fn reopen_position(pool: &SqlitePool, run_id: i64, position: i64) -> Result<u64> {
    let r = sqlx::query(
        "UPDATE steps SET state = 'pending', first_index = NULL, last_index = NULL, \
         samples = 0, lost = 0, stats_json = NULL, finished_at = NULL \
         WHERE run_id = ? AND position = ? AND state = 'done'",
    )
    .bind(run_id)
    .bind(position)
    .execute(pool)
    .await?;
    Ok(r.rows_affected())
}

/// Records an event outside a run task (e.g. when a run is resumed).
pub async fn insert_event(pool: &SqlitePool, run_id: i64, kind: &str, message: &str) -> Result<()> {
    sqlx::query("INSERT INTO events (run_id, kind, message) VALUES (?, ?, ?)")
        .bind(run_id)
        .bind(kind)
        .bind(message)
        .execute(pool)
        .await?;
    Ok(())
}

pub async fn sample_count(pool: &SqlitePool, run_id: i64) -> Result<i64> {
    let row: (i64,) = sqlx::query_as("SELECT COUNT(*) FROM samples WHERE run_id = ?")
        .bind(run_id)
        .fetch_one(pool)
        .await?;
    Ok(row.0)
}

/// The run's samples in arrival order, streamed from SQLite (never all in memory).
pub fn samples(
    pool: &SqlitePool,
    run_id: i64,
) -> impl Stream<Item = Result<SampleRow>> + Send + 'static {
    let pool = pool.clone();
    async_stream_samples(pool, run_id)
}

fn async_stream_samples(
    pool: SqlitePool,
    run_id: i64,
) -> impl Stream<Item = Result<SampleRow>> + Send + 'static {
    // Keyset pages by rowid: each page is one short query, so a slow HTTP client never
    // holds a read transaction (and the WAL) open for the whole export.
    const PAGE: i64 = 5000;
    futures::stream::unfold(Some((pool, 0i64)), move |state| async move {
        let (pool, after) = state?;
        let page: Result<Vec<(i64, SampleRow)>> = sqlx::query_as::<_, PagedSample>(
            "SELECT rowid AS rid, run_id, step, idx, ax, ay, az, gx, gy, gz, temp_c \
             FROM samples WHERE run_id = ? AND rowid > ? ORDER BY rowid LIMIT ?",
        )
        .bind(run_id)
        .bind(after)
        .bind(PAGE)
        .fetch_all(&pool)
        .await
        .map(|rows| rows.into_iter().map(|r| (r.rid, r.sample)).collect())
        .map_err(StorageError::from);
        match page {
            Err(e) => Some((vec![Err(e)], None)),
            Ok(rows) if rows.is_empty() => None,
            Ok(rows) => {
                let last = rows.last().map(|r| r.0).unwrap_or(after);
                let next = if (rows.len() as i64) < PAGE {
                    None
                } else {
                    Some((pool, last))
                };
                Some((rows.into_iter().map(|r| Ok(r.1)).collect(), next))
            }
        }
    })
    .map(futures::stream::iter)
    .flatten()
}

#[derive(FromRow)]
struct PagedSample {
    rid: i64,
    #[sqlx(flatten)]
    sample: SampleRow,
}

// ---------------------------------------------------------------------------------
// The writer task

/// A step's record when it finishes.
#[derive(Debug, Clone)]
pub struct StepDone {
    pub index: i64,
    pub first_index: i64,
    pub last_index: i64,
    pub samples: i64,
    pub lost: i64,
    pub stats_json: String,
}

/// What the writer task applies, in order.
#[derive(Debug)]
pub enum Write {
    Samples {
        run_id: i64,
        step: Option<i64>,
        samples: Vec<Sample>,
    },
    StepRunning {
        run_id: i64,
        index: i64,
    },
    StepDone {
        run_id: i64,
        step: StepDone,
    },
    Event {
        run_id: i64,
        kind: String,
        message: String,
    },
    /// State change; `started` sets started_at, terminal states set finished_at.
    State {
        run_id: i64,
        state: String,
        error: Option<String>,
        started: bool,
        finished: bool,
    },
    Result {
        run_id: i64,
        result_json: String,
    },
    /// Flushes everything before it and replies once it is on disk.
    Flush(oneshot::Sender<Result<(), String>>),
}

/// Cloneable handle to the writer task.
#[derive(Clone, Debug)]
pub struct Writer {
    tx: mpsc::Sender<Write>,
}

/// Counters of the writer task, read by the ingest benchmark (the station drops them).
#[derive(Debug, Default)]
pub struct WriterStats {
    pub samples_written: std::sync::atomic::AtomicU64,
    pub batches: std::sync::atomic::AtomicU64,
    pub errors: std::sync::atomic::AtomicU64,
}

impl Writer {
    /// Starts the writer task on its own connection of `pool`. `capacity` bounds the
    /// channel (in messages); senders wait when it is full, so nothing is dropped.
    pub fn spawn(
        pool: SqlitePool,
        capacity: usize,
    ) -> (Writer, std::sync::Arc<WriterStats>, JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(capacity);
        let stats = std::sync::Arc::new(WriterStats::default());
        let task = tokio::spawn(writer_task(pool, rx, stats.clone()));
        (Writer { tx }, stats, task)
    }

    pub async fn send(&self, w: Write) -> Result<()> {
        self.tx.send(w).await.map_err(|_| StorageError::WriterGone)
    }

    /// Waits until every write sent before this call is committed; an error if any
    /// write since the previous flush failed (those writes are lost, and now known).
    pub async fn flush(&self) -> Result<()> {
        let (tx, rx) = oneshot::channel();
        self.send(Write::Flush(tx)).await?;
        match rx.await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(StorageError::Db(sqlx::Error::Protocol(e))),
            Err(_) => Err(StorageError::WriterGone),
        }
    }
}

/// Rows buffered before a flush, and the longest a buffered row waits.
const FLUSH_ROWS: usize = 8 * SAMPLE_ROWS_PER_INSERT;
const FLUSH_AFTER: Duration = Duration::from_millis(200);

struct PendingSamples {
    rows: Vec<(i64, Option<i64>, Sample)>,
}

async fn writer_task(
    pool: SqlitePool,
    mut rx: mpsc::Receiver<Write>,
    stats: std::sync::Arc<WriterStats>,
) {
    let mut pending = PendingSamples {
        rows: Vec::with_capacity(FLUSH_ROWS),
    };
    // Other writes waiting to go into the same transaction as the samples before them.
    let mut ops: Vec<Write> = Vec::new();
    let mut deadline: Option<tokio::time::Instant> = None;
    // The first write failure since the last `Flush`, reported to its sender.
    let mut failed: Option<String> = None;
    loop {
        let msg = match deadline {
            Some(d) => tokio::select! {
                m = rx.recv() => m,
                _ = tokio::time::sleep_until(d) => {
                    if let Err(e) = flush(&pool, &mut pending, &mut ops, &stats).await {
                        failed.get_or_insert(e);
                    }
                    deadline = None;
                    continue;
                }
            },
            None => rx.recv().await,
        };
        let Some(msg) = msg else {
            let _ = flush(&pool, &mut pending, &mut ops, &stats).await;
            return;
        };
        match msg {
            Write::Samples {
                run_id,
                step,
                samples,
            } => {
                pending
                    .rows
                    .extend(samples.into_iter().map(|s| (run_id, step, s)));
            }
            Write::Flush(reply) => {
                let r = flush(&pool, &mut pending, &mut ops, &stats).await;
                deadline = None;
                let r = match failed.take() {
                    Some(e) => Err(e),
                    None => r,
                };
                let _ = reply.send(r);
                continue;
            }
            other => ops.push(other),
        }
        if pending.rows.len() >= FLUSH_ROWS || ops.len() >= 64 {
            if let Err(e) = flush(&pool, &mut pending, &mut ops, &stats).await {
                failed.get_or_insert(e);
            }
            deadline = None;
        } else if deadline.is_none() {
            deadline = Some(tokio::time::Instant::now() + FLUSH_AFTER);
        }
    }
}

/// Writes the buffered samples then the other writes in one transaction. A failed
/// transaction is retried once; if it fails again the error is logged and counted
/// (the writes are lost: the station reports it, it never hides it).
async fn flush(
    pool: &SqlitePool,
    pending: &mut PendingSamples,
    ops: &mut Vec<Write>,
    stats: &WriterStats,
) -> Result<(), String> {
    use std::sync::atomic::Ordering::Relaxed;
    if pending.rows.is_empty() && ops.is_empty() {
        return Ok(());
    }
    let mut last_err = None;
    for _attempt in 0..2 {
        match write_batch(pool, &pending.rows, ops).await {
            Ok(()) => {
                stats
                    .samples_written
                    .fetch_add(pending.rows.len() as u64, Relaxed);
                stats.batches.fetch_add(1, Relaxed);
                pending.rows.clear();
                ops.clear();
                return Ok(());
            }
            Err(e) => {
                tracing::warn!(error = %e, "storage write failed, retrying");
                last_err = Some(e);
            }
        }
    }
    let e = last_err.map(|e| e.to_string()).unwrap_or_default();
    tracing::error!(
        error = %e,
        samples = pending.rows.len(),
        other = ops.len(),
        "storage write failed twice; these writes are lost"
    );
    stats.errors.fetch_add(1, Relaxed);
    pending.rows.clear();
    ops.clear();
    Err(e)
}

async fn write_batch(
    pool: &SqlitePool,
    rows: &[(i64, Option<i64>, Sample)],
    ops: &[Write],
) -> Result<()> {
    let mut tx = pool.begin().await?;
    insert_sample_rows(&mut tx, rows).await?;
    for op in ops {
        apply(&mut tx, op).await?;
    }
    tx.commit().await?;
    Ok(())
}

/// Multi-row inserts of samples, [`SAMPLE_ROWS_PER_INSERT`] rows per statement.
pub async fn insert_sample_rows(
    conn: &mut sqlx::SqliteConnection,
    rows: &[(i64, Option<i64>, Sample)],
) -> Result<()> {
    const _: () = assert!(SAMPLE_ROWS_PER_INSERT * SAMPLE_COLUMNS < 32766);
    for chunk in rows.chunks(SAMPLE_ROWS_PER_INSERT) {
        let mut qb: QueryBuilder<Sqlite> = QueryBuilder::new(
            "INSERT INTO samples (run_id, step, idx, ax, ay, az, gx, gy, gz, temp_c) ",
        );
        qb.push_values(chunk, |mut b, (run_id, step, s)| {
            b.push_bind(*run_id)
                .push_bind(*step)
                .push_bind(s.index as i64)
                .push_bind(s.accel_mps2[0])
                .push_bind(s.accel_mps2[1])
                .push_bind(s.accel_mps2[2])
                .push_bind(s.gyro_radps[0])
                .push_bind(s.gyro_radps[1])
                .push_bind(s.gyro_radps[2])
                .push_bind(s.temperature_c);
        });
        qb.build().persistent(true).execute(&mut *conn).await?;
    }
    Ok(())
}

async fn apply(conn: &mut sqlx::SqliteConnection, op: &Write) -> Result<()> {
    match op {
        Write::StepRunning { run_id, index } => {
            sqlx::query("UPDATE steps SET state = 'running' WHERE run_id = ? AND idx = ?")
                .bind(run_id)
                .bind(index)
                .execute(&mut *conn)
                .await?;
        }
        Write::StepDone { run_id, step } => {
            sqlx::query(
                "UPDATE steps SET state = 'done', first_index = ?, last_index = ?, samples = ?, \
                 lost = ?, stats_json = ?, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') \
                 WHERE run_id = ? AND idx = ?",
            )
            .bind(step.first_index)
            .bind(step.last_index)
            .bind(step.samples)
            .bind(step.lost)
            .bind(&step.stats_json)
            .bind(run_id)
            .bind(step.index)
            .execute(&mut *conn)
            .await?;
        }
        Write::Event {
            run_id,
            kind,
            message,
        } => {
            sqlx::query("INSERT INTO events (run_id, kind, message) VALUES (?, ?, ?)")
                .bind(run_id)
                .bind(kind)
                .bind(message)
                .execute(&mut *conn)
                .await?;
        }
        Write::State {
            run_id,
            state,
            error,
            started,
            finished,
        } => {
            sqlx::query(
                "UPDATE runs SET state = ?, error = ?, \
                 started_at = CASE WHEN ? THEN strftime('%Y-%m-%dT%H:%M:%fZ', 'now') ELSE started_at END, \
                 finished_at = CASE WHEN ? THEN strftime('%Y-%m-%dT%H:%M:%fZ', 'now') ELSE NULL END \
                 WHERE id = ?",
            )
            .bind(state)
            .bind(error)
            .bind(started)
            .bind(finished)
            .bind(run_id)
            .execute(&mut *conn)
            .await?;
            if *finished || state == "interrupted" {
                // The step being worked on when the run ended was not completed: it is
                // pending again (its samples stay logged).
                sqlx::query(
                    "UPDATE steps SET state = 'pending' WHERE run_id = ? AND state = 'running'",
                )
                .bind(run_id)
                .execute(&mut *conn)
                .await?;
            }
        }
        Write::Result {
            run_id,
            result_json,
        } => {
            sqlx::query("INSERT OR REPLACE INTO results (run_id, result_json) VALUES (?, ?)")
                .bind(run_id)
                .bind(result_json)
                .execute(&mut *conn)
                .await?;
        }
        Write::Samples { .. } | Write::Flush(_) => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(i: u64) -> Sample {
        Sample {
            index: i,
            accel_mps2: [0.1, 9.8, -0.2],
            gyro_radps: [0.0, 1.0, 0.0],
            temperature_c: 40.0,
        }
    }

    fn new_run() -> NewRun {
        NewRun {
            label: Some("t".into()),
            plan_json: "{}".into(),
            imu_json: "{}".into(),
            station_json: "{}".into(),
            warmup_s: 0.0,
            steps: vec![],
        }
    }

    #[tokio::test]
    async fn writer_keeps_every_sample_in_order_and_reports_lost_writes() {
        let dir = tempfile::tempdir().unwrap();
        let pool = open(&format!("sqlite://{}/sub/t.db", dir.path().display()))
            .await
            .unwrap();
        let run = insert_run(&pool, &new_run()).await.unwrap();
        let (writer, stats, task) = Writer::spawn(pool.clone(), 4);
        for chunk in 0..25u64 {
            let samples = (chunk * 999..(chunk + 1) * 999).map(sample).collect();
            writer
                .send(Write::Samples {
                    run_id: run,
                    step: Some(chunk as i64 % 3),
                    samples,
                })
                .await
                .unwrap();
        }
        writer.flush().await.unwrap();
        assert_eq!(sample_count(&pool, run).await.unwrap(), 25 * 999);
        let rows: Vec<SampleRow> = samples(&pool, run)
            .map(|r| r.unwrap())
            .collect::<Vec<_>>()
            .await;
        assert_eq!(rows.len(), 25 * 999);
        assert!(
            rows.windows(2).all(|w| w[1].idx == w[0].idx + 1),
            "arrival order"
        );
        assert_eq!(rows[1000].step, Some(1));

        // An event for a run that does not exist violates the foreign key: the batch
        // fails, and the next flush says so instead of pretending.
        writer
            .send(Write::Event {
                run_id: run + 100,
                kind: "x".into(),
                message: "y".into(),
            })
            .await
            .unwrap();
        assert!(writer.flush().await.is_err());
        assert_eq!(stats.errors.load(std::sync::atomic::Ordering::Relaxed), 1);
        writer.flush().await.unwrap();
        drop(writer);
        task.await.unwrap();
    }

    #[tokio::test]
    async fn runs_left_active_are_marked_interrupted() {
        let dir = tempfile::tempdir().unwrap();
        let pool = open(&format!("sqlite://{}/t.db", dir.path().display()))
            .await
            .unwrap();
        let id = insert_run(&pool, &new_run()).await.unwrap();
        assert_eq!(mark_interrupted(&pool).await.unwrap(), vec![id]);
        assert_eq!(run(&pool, id).await.unwrap().unwrap().state, "interrupted");
        assert!(mark_interrupted(&pool).await.unwrap().is_empty());
    }
}
