//! SQLite storage: every SQL string of the station lives here.
//!
//! Reads go through the pool (WAL lets them run beside the writer). Every write made
//! while the station runs goes through one writer task ([`Writer`]) fed by a bounded
//! channel: samples are buffered and flushed in multi-row inserts inside one
//! transaction per batch, and the other writes (steps, events, states, results) are
//! applied in order with them, so a step is never on disk before its samples.
//!
//! The writer survives its own failures (service-contract.md "storage faults end
//! cleanly and recover"): a failed batch is rolled back, its connection closed (a new one
//! is opened for the next batch), the reason published ([`Writer::fault_since`], which
//! fails the active run naming it), and the batch's run states and events are kept and
//! retried every second until the database accepts them, so a run's `failed` reaches
//! the disk once space returns. Before every batch the writer checks that the database
//! file is still the one it opened (device and inode): a removed or replaced file fails
//! the batch instead of writing into a file nobody will see again.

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

use crate::run::{RunState, StepKind, StepState, StepStats};

/// Read connections of the pool.
const POOL_CONNECTIONS: u32 = 4;
/// Columns bound per sample row.
const SAMPLE_COLUMNS: usize = 11;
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
    /// A write failed; the reason as the writer published it.
    #[error("{0}")]
    Fault(String),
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
    // The read connections are opened once and kept: if the database file is removed
    // under a run, the station can still show that run's end (a new connection could
    // not open the file any more).
    let pool = SqlitePoolOptions::new()
        .max_connections(POOL_CONNECTIONS)
        .idle_timeout(None)
        .max_lifetime(None)
        .connect_with(options)
        .await?;
    sqlx::migrate!("../migrations").run(&pool).await?;
    // One at a time, once the file is in WAL mode (opened together on a new file they
    // race for the journal-mode switch: "database is locked").
    let mut held = Vec::with_capacity(POOL_CONNECTIONS as usize);
    for _ in 0..POOL_CONNECTIONS {
        held.push(pool.acquire().await?);
    }
    drop(held);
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
    pub state: RunState,
    pub error: Option<String>,
    pub plan_json: String,
    pub imu_json: String,
    pub station_json: String,
    pub warmup_s: f64,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    /// Samples logged for the run (every attempt), kept by the writer.
    pub samples_logged: i64,
    /// The run's current attempt (1, then one more per resume).
    pub attempt: i64,
}

#[derive(Debug, Clone, FromRow)]
pub struct RunSummaryRow {
    pub id: i64,
    pub label: Option<String>,
    pub state: RunState,
    pub created_at: String,
    pub finished_at: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRow {
    pub index: i64,
    pub position: i64,
    pub gamma_deg: f64,
    pub beta_deg: f64,
    pub kind: StepKind,
    pub azimuth_deg: Option<f64>,
    pub state: StepState,
    pub first_index: Option<i64>,
    pub last_index: Option<i64>,
    pub samples: i64,
    pub lost: i64,
    /// A finished step's statistics (decoded from `stats_json` here, once).
    pub stats: Option<StepStats>,
}

/// A step as stored: [`StepRow`] with its statistics still JSON.
#[derive(FromRow)]
struct StoredStep {
    idx: i64,
    position: i64,
    gamma_deg: f64,
    beta_deg: f64,
    kind: StepKind,
    azimuth_deg: Option<f64>,
    state: StepState,
    first_index: Option<i64>,
    last_index: Option<i64>,
    samples: i64,
    lost: i64,
    stats_json: Option<String>,
}

impl StoredStep {
    fn decode(self, run_id: i64) -> StepRow {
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
    /// The run attempt that logged it (the sample clock may restart on a resume).
    pub attempt: i64,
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
                .push_bind(s.kind)
                .push_bind(s.azimuth_deg)
                .push_bind(s.state);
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

/// What [`sweep_orphans`] removed: rows whose run is gone (a crash in the middle of
/// `DELETE /api/runs/{id}`, which deletes the run row first and its samples after).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Swept {
    pub samples: u64,
    pub steps: u64,
    pub events: u64,
    pub results: u64,
}

impl Swept {
    pub fn is_empty(&self) -> bool {
        *self == Swept::default()
    }
}

/// Rows deleted per statement by [`sweep_orphans`]: each chunk is a short write
/// transaction, so a run's writer is never held up for long.
const SWEEP_CHUNK: i64 = 20_000;

/// Deletes every sample, step, event and result whose run no longer exists, samples in
/// chunks of [`SWEEP_CHUNK`] (the station runs this at start-up, in the background).
/// Run ids are never reused (`AUTOINCREMENT`), so an orphan never joins a later run.
pub async fn sweep_orphans(pool: &SqlitePool) -> Result<Swept> {
    let mut swept = Swept::default();
    // The distinct run ids of the samples, one index seek each.
    let mut after = i64::MIN;
    loop {
        let next: Option<(i64,)> =
            sqlx::query_as("SELECT run_id FROM samples WHERE run_id > ? ORDER BY run_id LIMIT 1")
                .bind(after)
                .fetch_optional(pool)
                .await?;
        let Some((run_id,)) = next else { break };
        after = run_id;
        let exists: Option<(i64,)> = sqlx::query_as("SELECT id FROM runs WHERE id = ?")
            .bind(run_id)
            .fetch_optional(pool)
            .await?;
        if exists.is_some() {
            continue;
        }
        loop {
            let r = sqlx::query(
                "DELETE FROM samples WHERE rowid IN \
                 (SELECT rowid FROM samples WHERE run_id = ? LIMIT ?) \
                 AND NOT EXISTS (SELECT 1 FROM runs WHERE id = ?)",
            )
            .bind(run_id)
            .bind(SWEEP_CHUNK)
            .bind(run_id)
            .execute(pool)
            .await?;
            swept.samples += r.rows_affected();
            if r.rows_affected() == 0 {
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

pub async fn run(pool: &SqlitePool, id: i64) -> Result<Option<RunRow>> {
    Ok(sqlx::query_as::<_, RunRow>(
        "SELECT id, label, state, error, plan_json, imu_json, station_json, warmup_s, \
         created_at, started_at, finished_at, samples_logged, attempt FROM runs WHERE id = ?",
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
    let rows = sqlx::query_as::<_, StoredStep>(
        "SELECT idx, position, gamma_deg, beta_deg, kind, azimuth_deg, state, first_index, \
         last_index, samples, lost, stats_json FROM steps WHERE run_id = ? ORDER BY idx",
    )
    .bind(run_id)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(|r| r.decode(run_id)).collect())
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

/// Starts a new attempt of run `id` (a resume): its samples from now on carry the
/// returned attempt number.
pub async fn begin_attempt<'e>(ex: impl sqlx::SqliteExecutor<'e>, run_id: i64) -> Result<i64> {
    let row: (i64,) =
        sqlx::query_as("UPDATE runs SET attempt = attempt + 1 WHERE id = ? RETURNING attempt")
            .bind(run_id)
            .fetch_one(ex)
            .await?;
    Ok(row.0)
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
            "SELECT rowid AS rid, run_id, step, idx, ax, ay, az, gx, gy, gz, temp_c, attempt \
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
    pub stats: StepStats,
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
        state: RunState,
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
    /// A resume of run `run_id` (after everything before it, in its own transaction):
    /// every done step of `positions` back to pending, then a new attempt; replies what
    /// it did once it is on disk ([`Writer::reopen`]).
    Reopen {
        run_id: i64,
        positions: Vec<i64>,
        reply: oneshot::Sender<Result<Reopened, String>>,
    },
}

/// What [`Writer::reopen`] did: the run's new attempt number and, per position, how
/// many of its steps had been done (and are pending again).
#[derive(Debug, Clone, PartialEq)]
pub struct Reopened {
    pub attempt: i64,
    pub positions: Vec<(i64, u64)>,
}

/// Cloneable handle to the writer task.
#[derive(Clone, Debug)]
pub struct Writer {
    tx: mpsc::Sender<Write>,
    health: std::sync::Arc<Health>,
}

/// The writer's failures, shared with its handles.
#[derive(Debug, Default)]
struct Health {
    /// Failed batches so far.
    faults: std::sync::atomic::AtomicU64,
    /// The reason of the last one ("database or disk is full", "the database file … was
    /// removed").
    last: std::sync::Mutex<Option<String>>,
    /// The database file and its (device, inode) when the writer started.
    file: Option<(std::path::PathBuf, (u64, u64))>,
}

impl Health {
    fn record(&self, reason: &str) {
        *self.last.lock().unwrap_or_else(|e| e.into_inner()) = Some(reason.to_string());
        self.faults
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    }

    /// Whether the database path still names the file the writer opened.
    fn check_file(&self) -> Result<(), String> {
        use std::os::unix::fs::MetadataExt;
        let Some((path, id)) = &self.file else {
            return Ok(());
        };
        match std::fs::metadata(path) {
            Ok(m) if (m.dev(), m.ino()) == *id => Ok(()),
            Ok(_) => Err(format!(
                "the database file {} was replaced by another file",
                path.display()
            )),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                Err(format!("the database file {} was removed", path.display()))
            }
            Err(e) => Err(format!("the database file {}: {e}", path.display())),
        }
    }
}

/// Counters of the writer task, read by the ingest benchmark (the station drops them).
#[derive(Debug, Default)]
pub struct WriterStats {
    pub samples_written: std::sync::atomic::AtomicU64,
    pub batches: std::sync::atomic::AtomicU64,
    pub errors: std::sync::atomic::AtomicU64,
}

impl Writer {
    /// Starts the writer task on its own connection to `pool`'s database. `capacity`
    /// bounds the channel (in messages); senders wait when it is full, so nothing is
    /// dropped.
    pub fn spawn(
        pool: SqlitePool,
        capacity: usize,
    ) -> (Writer, std::sync::Arc<WriterStats>, JoinHandle<()>) {
        use std::os::unix::fs::MetadataExt;
        let (tx, rx) = mpsc::channel(capacity);
        let stats = std::sync::Arc::new(WriterStats::default());
        // Reconnections never create a database: a missing file is a fault to report.
        let options = (*pool.connect_options())
            .clone()
            .create_if_missing(false)
            .busy_timeout(WRITER_BUSY_TIMEOUT);
        let path = options.get_filename().to_path_buf();
        let file = (!is_memory(&path))
            .then(|| std::fs::metadata(&path).ok())
            .flatten()
            .map(|m| (path, (m.dev(), m.ino())));
        let health = std::sync::Arc::new(Health {
            file,
            ..Health::default()
        });
        let batcher = Batcher {
            options,
            conn: None,
            pending: PendingSamples {
                rows: Vec::with_capacity(FLUSH_ROWS),
            },
            ops: Vec::new(),
            retry: Vec::new(),
            retry_at: None,
            attempts: std::collections::HashMap::new(),
            stats: stats.clone(),
            health: health.clone(),
        };
        let task = tokio::spawn(writer_task(batcher, rx));
        (Writer { tx, health }, stats, task)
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
            Ok(Err(e)) => Err(StorageError::Fault(e)),
            Err(_) => Err(StorageError::WriterGone),
        }
    }

    /// Starts a new attempt of run `run_id` for a resume, after every write sent before:
    /// the done steps of `positions` are pending again (their samples stay logged) and
    /// the run's samples from now on carry the returned attempt number.
    pub async fn reopen(&self, run_id: i64, positions: Vec<i64>) -> Result<Reopened> {
        let (tx, rx) = oneshot::channel();
        self.send(Write::Reopen {
            run_id,
            positions,
            reply: tx,
        })
        .await?;
        match rx.await {
            Ok(Ok(r)) => Ok(r),
            Ok(Err(e)) => Err(StorageError::Fault(e)),
            Err(_) => Err(StorageError::WriterGone),
        }
    }

    /// Failed batches so far (a run takes this as its baseline when it starts).
    pub fn fault_count(&self) -> u64 {
        self.health.faults.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// The reason of the latest failure if a batch failed after `count` were seen.
    pub fn fault_since(&self, count: u64) -> Option<String> {
        (self.fault_count() > count).then(|| {
            self.health
                .last
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .clone()
                .unwrap_or_else(|| "a write failed".into())
        })
    }

    /// Whether the database file is still the one the station opened (not removed or
    /// replaced); the error says what happened to it.
    pub fn check_file(&self) -> Result<(), String> {
        self.health.check_file()
    }
}

/// Rows buffered before a flush, and the longest a buffered row waits.
const FLUSH_ROWS: usize = 8 * SAMPLE_ROWS_PER_INSERT;
const FLUSH_AFTER: Duration = Duration::from_millis(200);
/// How often the writes kept from a failed batch are tried again.
const RETRY_EVERY: Duration = Duration::from_secs(1);
/// Run states and events kept for retry at most (the oldest go first beyond).
const RETRY_KEEP: usize = 10_000;
/// The writer's wait for a lock held by another connection of the station.
const WRITER_BUSY_TIMEOUT: Duration = Duration::from_secs(5);

struct PendingSamples {
    rows: Vec<(i64, Option<i64>, Sample)>,
}

/// The writer task's state: what is buffered, what is kept from failed batches, and
/// its connection (closed after a failure, opened again for the next batch).
struct Batcher {
    options: SqliteConnectOptions,
    conn: Option<sqlx::SqliteConnection>,
    pending: PendingSamples,
    /// Other writes waiting to go into the same transaction as the samples before them.
    ops: Vec<Write>,
    /// Run states and events of failed batches, applied first in the next batch.
    retry: Vec<Write>,
    retry_at: Option<tokio::time::Instant>,
    /// Current attempt of each run seen (forgotten on every state change of the run).
    attempts: std::collections::HashMap<i64, i64>,
    stats: std::sync::Arc<WriterStats>,
    health: std::sync::Arc<Health>,
}

async fn writer_task(mut b: Batcher, mut rx: mpsc::Receiver<Write>) {
    let mut deadline: Option<tokio::time::Instant> = None;
    // The first write failure since the last `Flush`, reported to its sender.
    let mut failed: Option<String> = None;
    loop {
        let wake = match (deadline, b.retry_at) {
            (Some(a), Some(r)) => Some(a.min(r)),
            (a, r) => a.or(r),
        };
        let msg = match wake {
            Some(d) => tokio::select! {
                m = rx.recv() => m,
                _ = tokio::time::sleep_until(d) => {
                    if let Err(e) = b.flush().await {
                        failed.get_or_insert(e);
                    }
                    deadline = None;
                    continue;
                }
            },
            None => rx.recv().await,
        };
        let Some(msg) = msg else {
            let _ = b.flush().await;
            if !b.retry.is_empty() {
                tracing::error!(
                    writes = b.retry.len(),
                    "storage writer stopping with run states/events the database never took"
                );
            }
            if let Some(c) = b.conn.take() {
                let _ =
                    tokio::time::timeout(Duration::from_secs(2), sqlx::Connection::close(c)).await;
            }
            return;
        };
        match msg {
            Write::Samples {
                run_id,
                step,
                samples,
            } => {
                b.pending
                    .rows
                    .extend(samples.into_iter().map(|s| (run_id, step, s)));
            }
            Write::Reopen {
                run_id,
                positions,
                reply,
            } => {
                let r = match b.flush().await {
                    Ok(()) => b.reopen(run_id, &positions).await,
                    Err(e) => Err(e),
                };
                deadline = None;
                let _ = reply.send(r);
                continue;
            }
            Write::Flush(reply) => {
                let r = b.flush().await;
                deadline = None;
                let r = match failed.take() {
                    Some(e) => Err(e),
                    None => r,
                };
                let _ = reply.send(r);
                continue;
            }
            other => {
                if let Write::State { run_id, .. } = &other {
                    // A resume starts a new attempt: read it again.
                    b.attempts.remove(run_id);
                }
                b.ops.push(other)
            }
        }
        if b.pending.rows.len() >= FLUSH_ROWS || b.ops.len() >= 64 {
            if let Err(e) = b.flush().await {
                failed.get_or_insert(e);
            }
            deadline = None;
        } else if deadline.is_none() {
            deadline = Some(tokio::time::Instant::now() + FLUSH_AFTER);
        }
    }
}

/// Whether a failed batch may succeed later unchanged: the disk or the file (full, I/O,
/// read-only, locked, cannot open, gone), as opposed to a write the database refuses
/// (a constraint), which is never retried.
fn is_transient(e: &StorageError) -> bool {
    match e {
        StorageError::Db(sqlx::Error::Database(d)) => {
            let code = d.code().and_then(|c| c.parse::<i64>().ok()).unwrap_or(0);
            // SQLITE_BUSY, LOCKED, READONLY, IOERR, FULL, CANTOPEN (primary codes).
            matches!(code & 0xff, 5 | 6 | 8 | 10 | 13 | 14)
        }
        StorageError::Db(
            sqlx::Error::Io(_) | sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed,
        ) => true,
        StorageError::Db(_) => false,
        _ => true,
    }
}

/// The words of a storage error for the run's `error` ("database or disk is full").
fn fault_reason(e: &StorageError) -> String {
    match e {
        StorageError::Db(sqlx::Error::Database(d)) => d.message().to_string(),
        StorageError::Db(sqlx::Error::Io(io)) => format!("I/O error: {io}"),
        other => other.to_string(),
    }
}

impl Batcher {
    /// Writes the kept writes, the buffered samples then the other writes in one
    /// transaction. A failed transaction is rolled back, its connection closed, and
    /// tried once more on a new connection; if it fails again the reason is published
    /// (the active run fails naming it), the samples and step records are lost (logged
    /// and counted: the station reports it, it never hides it) and the run states and
    /// events are kept for the next try, every [`RETRY_EVERY`].
    async fn flush(&mut self) -> Result<(), String> {
        use std::sync::atomic::Ordering::Relaxed;
        if self.pending.rows.is_empty() && self.ops.is_empty() && self.retry.is_empty() {
            return Ok(());
        }
        let mut last_err = String::new();
        let mut kind = Fault::Transient;
        for attempt in 0..2 {
            match self.try_batch().await {
                Ok(()) => {
                    self.stats
                        .samples_written
                        .fetch_add(self.pending.rows.len() as u64, Relaxed);
                    self.stats.batches.fetch_add(1, Relaxed);
                    if !self.retry.is_empty() {
                        tracing::info!(
                            writes = self.retry.len(),
                            "storage accepts writes again: the run states and events kept \
                             since the fault are on disk"
                        );
                    }
                    self.pending.rows.clear();
                    self.ops.clear();
                    self.retry.clear();
                    self.retry_at = None;
                    return Ok(());
                }
                Err((e, fault)) => {
                    if attempt == 0 && fault == Fault::Transient && self.retry_at.is_none() {
                        tracing::warn!(error = %e, "storage write failed, retrying");
                    }
                    last_err = e;
                    kind = fault;
                    if fault != Fault::Transient {
                        break;
                    }
                }
            }
        }
        let was_retrying = self.retry_at.is_some();
        if !was_retrying || !self.pending.rows.is_empty() || !self.ops.is_empty() {
            tracing::error!(
                error = %last_err,
                samples = self.pending.rows.len(),
                other = self.ops.len(),
                "storage write failed twice: these samples and step records are lost; run \
                 states and events are kept and retried"
            );
            self.stats.errors.fetch_add(1, Relaxed);
            self.health.record(&last_err);
        }
        self.pending.rows.clear();
        if kind == Fault::Refused {
            // The database refused one of these writes: trying it again cannot help
            // (the run states and events kept from earlier faults are tried alone).
            self.ops.clear();
        }
        let kept = self
            .ops
            .drain(..)
            .filter(|w| matches!(w, Write::State { .. } | Write::Event { .. }));
        self.retry.extend(kept);
        if self.retry.len() > RETRY_KEEP {
            let excess = self.retry.len() - RETRY_KEEP;
            self.retry.drain(..excess);
        }
        self.retry_at = (!self.retry.is_empty()).then(|| tokio::time::Instant::now() + RETRY_EVERY);
        Err(last_err)
    }

    /// A resume's reopening ([`Write::Reopen`]) in one transaction of its own; on
    /// failure the connection is closed (nothing is kept for retry: the resume fails).
    async fn reopen(&mut self, run_id: i64, positions: &[i64]) -> Result<Reopened, String> {
        self.health.check_file()?;
        if self.conn.is_none() {
            use sqlx::ConnectOptions;
            let c = self
                .options
                .connect()
                .await
                .map_err(|e| fault_reason(&StorageError::Db(e)))?;
            self.conn = Some(c);
        }
        let conn = self.conn.as_mut().expect("connected");
        // The samples of the new attempt carry its number: read it again.
        self.attempts.remove(&run_id);
        let r = reopen_in(conn, run_id, positions).await;
        if r.is_err()
            && let Some(c) = self.conn.take()
        {
            let _ = tokio::time::timeout(Duration::from_secs(2), sqlx::Connection::close(c)).await;
        }
        r.map_err(|e| fault_reason(&e))
    }

    /// One transaction; on failure the connection is closed.
    async fn try_batch(&mut self) -> Result<(), (String, Fault)> {
        self.health.check_file().map_err(|e| (e, Fault::File))?;
        if self.conn.is_none() {
            use sqlx::ConnectOptions;
            let c = self
                .options
                .connect()
                .await
                .map_err(|e| (fault_reason(&StorageError::Db(e)), Fault::Transient))?;
            self.conn = Some(c);
        }
        let conn = self.conn.as_mut().expect("connected");
        let r = write_batch(
            conn,
            &self.retry,
            &self.pending.rows,
            &self.ops,
            &mut self.attempts,
        )
        .await;
        if let Err(e) = r {
            // The connection may be left in any state (a transaction half rolled back,
            // a lock held): close it, a new one takes the next batch.
            if let Some(c) = self.conn.take() {
                let _ =
                    tokio::time::timeout(Duration::from_secs(2), sqlx::Connection::close(c)).await;
            }
            let kind = if is_transient(&e) {
                Fault::Transient
            } else {
                Fault::Refused
            };
            return Err((fault_reason(&e), kind));
        }
        Ok(())
    }
}

/// What kind of failure a batch met.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fault {
    /// The disk or the connection: may pass later unchanged.
    Transient,
    /// The database file is gone or replaced: not tried again at once.
    File,
    /// The database refused a write (a constraint): never tried again.
    Refused,
}

async fn reopen_in(
    conn: &mut sqlx::SqliteConnection,
    run_id: i64,
    positions: &[i64],
) -> Result<Reopened> {
    use sqlx::Connection;
    let mut tx = conn.begin().await?;
    let mut reopened = Vec::with_capacity(positions.len());
    for &p in positions {
        reopened.push((p, reopen_position(&mut *tx, run_id, p).await?));
    }
    let attempt = begin_attempt(&mut *tx, run_id).await?;
    tx.commit().await?;
    Ok(Reopened {
        attempt,
        positions: reopened,
    })
}

async fn write_batch(
    conn: &mut sqlx::SqliteConnection,
    retry: &[Write],
    rows: &[(i64, Option<i64>, Sample)],
    ops: &[Write],
    attempts: &mut std::collections::HashMap<i64, i64>,
) -> Result<()> {
    use sqlx::Connection;
    let mut tx = conn.begin().await?;
    match fill_batch(&mut tx, retry, rows, ops, attempts).await {
        Ok(()) => {
            tx.commit().await?;
            Ok(())
        }
        Err(e) => {
            let _ = tx.rollback().await;
            // Attempts read inside the rolled-back transaction are still right (they are
            // not written here), but read them again anyway after a failure.
            attempts.clear();
            Err(e)
        }
    }
}

async fn fill_batch(
    conn: &mut sqlx::SqliteConnection,
    retry: &[Write],
    rows: &[(i64, Option<i64>, Sample)],
    ops: &[Write],
    attempts: &mut std::collections::HashMap<i64, i64>,
) -> Result<()> {
    for op in retry {
        apply(&mut *conn, op).await?;
    }
    // Rows of a batch mostly belong to one run: count them per run in arrival order.
    let mut per_run: Vec<(i64, i64)> = Vec::new();
    for (run_id, _, _) in rows {
        match per_run.last_mut() {
            Some((r, n)) if r == run_id => *n += 1,
            _ => match per_run.iter_mut().find(|(r, _)| r == run_id) {
                Some((_, n)) => *n += 1,
                None => per_run.push((*run_id, 1)),
            },
        }
    }
    for (run_id, _) in &per_run {
        if !attempts.contains_key(run_id) {
            let a: Option<(i64,)> = sqlx::query_as("SELECT attempt FROM runs WHERE id = ?")
                .bind(run_id)
                .fetch_optional(&mut *conn)
                .await?;
            attempts.insert(*run_id, a.map_or(1, |a| a.0));
        }
    }
    insert_rows(&mut *conn, rows, attempts).await?;
    for (run_id, n) in &per_run {
        sqlx::query("UPDATE runs SET samples_logged = samples_logged + ? WHERE id = ?")
            .bind(n)
            .bind(run_id)
            .execute(&mut *conn)
            .await?;
    }
    for op in ops {
        apply(&mut *conn, op).await?;
    }
    Ok(())
}

/// Multi-row inserts of samples, [`SAMPLE_ROWS_PER_INSERT`] rows per statement (as
/// attempt 1; `runs.samples_logged` is the writer's, not updated here).
pub async fn insert_sample_rows(
    conn: &mut sqlx::SqliteConnection,
    rows: &[(i64, Option<i64>, Sample)],
) -> Result<()> {
    insert_rows(conn, rows, &std::collections::HashMap::new()).await
}

async fn insert_rows(
    conn: &mut sqlx::SqliteConnection,
    rows: &[(i64, Option<i64>, Sample)],
    attempts: &std::collections::HashMap<i64, i64>,
) -> Result<()> {
    const _: () = assert!(SAMPLE_ROWS_PER_INSERT * SAMPLE_COLUMNS < 32766);
    for chunk in rows.chunks(SAMPLE_ROWS_PER_INSERT) {
        let mut qb: QueryBuilder<Sqlite> = QueryBuilder::new(
            "INSERT INTO samples (run_id, step, idx, ax, ay, az, gx, gy, gz, temp_c, attempt) ",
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
                .push_bind(s.temperature_c)
                .push_bind(attempts.get(run_id).copied().unwrap_or(1));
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
            let stats_json = serde_json::to_string(&step.stats)?;
            sqlx::query(
                "UPDATE steps SET state = 'done', first_index = ?, last_index = ?, samples = ?, \
                 lost = ?, stats_json = ?, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now'), \
                 attempt = (SELECT attempt FROM runs WHERE id = steps.run_id) \
                 WHERE run_id = ? AND idx = ?",
            )
            .bind(step.first_index)
            .bind(step.last_index)
            .bind(step.samples)
            .bind(step.lost)
            .bind(stats_json)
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
            .bind(*state)
            .bind(error)
            .bind(started)
            .bind(finished)
            .bind(run_id)
            .execute(&mut *conn)
            .await?;
            if *finished || *state == RunState::Interrupted {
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
        Write::Samples { .. } | Write::Flush(_) | Write::Reopen { .. } => {}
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
    async fn the_writer_keeps_the_sample_count_and_attempt_with_the_run() {
        let dir = tempfile::tempdir().unwrap();
        let pool = open(&format!("sqlite://{}/t.db", dir.path().display()))
            .await
            .unwrap();
        let run_id = insert_run(&pool, &new_run()).await.unwrap();
        let (writer, _stats, task) = Writer::spawn(pool.clone(), 4);
        let send = |from: u64| Write::Samples {
            run_id,
            step: Some(0),
            samples: (from..from + 1500).map(sample).collect(),
        };
        writer.send(send(0)).await.unwrap();
        writer.flush().await.unwrap();
        assert_eq!(
            run(&pool, run_id).await.unwrap().unwrap().samples_logged,
            1500
        );
        // A resume: the same indices again, as attempt 2.
        assert_eq!(begin_attempt(&pool, run_id).await.unwrap(), 2);
        writer
            .send(Write::State {
                run_id,
                state: RunState::Running,
                error: None,
                started: true,
                finished: false,
            })
            .await
            .unwrap();
        writer.send(send(0)).await.unwrap();
        writer.flush().await.unwrap();
        let row = run(&pool, run_id).await.unwrap().unwrap();
        assert_eq!(row.samples_logged, 3000);
        assert_eq!(sample_count(&pool, run_id).await.unwrap(), 3000);
        let rows: Vec<SampleRow> = samples(&pool, run_id)
            .map(|r| r.unwrap())
            .collect::<Vec<_>>()
            .await;
        let ids: std::collections::HashSet<_> =
            rows.iter().map(|r| (r.step, r.idx, r.attempt)).collect();
        assert_eq!(
            ids.len(),
            3000,
            "no two samples share step, index and attempt"
        );
        assert_eq!(rows[0].attempt, 1);
        assert_eq!(rows[2999].attempt, 2);
        drop(writer);
        task.await.unwrap();
    }

    #[tokio::test]
    async fn a_resume_reopens_done_steps_after_earlier_writes_as_a_new_attempt() {
        let dir = tempfile::tempdir().unwrap();
        let pool = open(&format!("sqlite://{}/t.db", dir.path().display()))
            .await
            .unwrap();
        let step = |index: i64, position: i64, kind: StepKind| StepRow {
            index,
            position,
            gamma_deg: 0.0,
            beta_deg: 0.0,
            kind,
            azimuth_deg: (kind == StepKind::Static).then_some(0.0),
            state: StepState::Pending,
            first_index: None,
            last_index: None,
            samples: 0,
            lost: 0,
            stats: None,
        };
        let run_id = insert_run(
            &pool,
            &NewRun {
                steps: vec![
                    step(0, 1, StepKind::Static),
                    step(1, 1, StepKind::Rotation),
                    step(2, 2, StepKind::Static),
                    step(3, 2, StepKind::Rotation),
                ],
                ..new_run()
            },
        )
        .await
        .unwrap();
        let (writer, _stats, task) = Writer::spawn(pool.clone(), 4);
        let stats = StepStats::Noise { block_samples: 1 };
        for index in 0..3 {
            writer
                .send(Write::StepDone {
                    run_id,
                    step: StepDone {
                        index,
                        first_index: 0,
                        last_index: 9,
                        samples: 10,
                        lost: 0,
                        stats: stats.clone(),
                    },
                })
                .await
                .unwrap();
        }
        // Not flushed: the reopening comes after those writes all the same.
        let r = writer.reopen(run_id, vec![2]).await.unwrap();
        assert_eq!(
            r,
            Reopened {
                attempt: 2,
                positions: vec![(2, 1)]
            }
        );
        let rows = steps(&pool, run_id).await.unwrap();
        let states: Vec<StepState> = rows.iter().map(|s| s.state).collect();
        use StepState::{Done, Pending};
        assert_eq!(states, vec![Done, Done, Pending, Pending]);
        assert_eq!(rows[1].stats, Some(stats));
        assert_eq!((rows[2].stats.as_ref(), rows[2].samples), (None, 0));
        assert_eq!(run(&pool, run_id).await.unwrap().unwrap().attempt, 2);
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
        assert_eq!(
            run(&pool, id).await.unwrap().unwrap().state,
            RunState::Interrupted
        );
        assert!(mark_interrupted(&pool).await.unwrap().is_empty());
    }
}
