//! The writer task, engine-agnostic: every write made while the station runs goes
//! through it, fed by a bounded channel. Samples are buffered and flushed (as compact
//! chunks, [`super::chunks`]: a flush commits what it has, so a crash loses nothing
//! committed) in one transaction per batch with the other writes (steps, events, states, results) in
//! order, so a step is never on disk before its samples. The engine's part (its own
//! connection, the batch's SQL, what kind of failure a database error is) is
//! [`Target`]; everything else here (batching, retries, the published fault, the
//! database file check) is the same for every engine.
//!
//! The writer survives its own failures (service-contract.md "storage faults end
//! cleanly and recover"): a failed batch is rolled back, its connection closed (a new one
//! is opened for the next batch), the reason published ([`Writer::fault_since`], which
//! fails the active run naming it), and the batch's run states and events are kept and
//! retried every second until the database accepts them, so a run's `failed` reaches
//! the disk once space returns. Before every batch the writer checks that the database
//! file (for an engine with one) is still the one it opened (device and inode): a
//! removed or replaced file fails the batch instead of writing into a file nobody will
//! see again.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use table_driver::imu::Sample;
use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinHandle;

use super::rows::{Reopened, StepDone};
use super::{Engine, Result, StorageError, Store, postgres, sqlite};
use crate::model::{EventKind, RunState};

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
        kind: EventKind,
        message: String,
    },
    /// State change; `started` sets started_at, terminal states set finished_at (and
    /// the step being worked on is pending again).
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

/// One buffered sample: run, step, sample.
pub type SampleOf = (i64, Option<i64>, Sample);

/// Cloneable handle to the writer task.
#[derive(Clone, Debug)]
pub struct Writer {
    tx: mpsc::Sender<Write>,
    health: Arc<Health>,
}

/// The writer's failures, shared with its handles.
#[derive(Debug, Default)]
struct Health {
    /// Failed batches so far.
    faults: AtomicU64,
    /// The reason of the last one ("database or disk is full", "the database file … was
    /// removed").
    last: std::sync::Mutex<Option<String>>,
    /// The database file and its (device, inode) when the writer started (engines
    /// with a file).
    file: Option<(PathBuf, (u64, u64))>,
}

impl Health {
    fn record(&self, reason: &str) {
        *self.last.lock().unwrap_or_else(|e| e.into_inner()) = Some(reason.to_string());
        self.faults.fetch_add(1, Ordering::SeqCst);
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
    pub samples_written: AtomicU64,
    pub batches: AtomicU64,
    pub errors: AtomicU64,
}

/// What kind of failure a batch met.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Fault {
    /// The disk or the connection: may pass later unchanged.
    Transient,
    /// The database file is gone or replaced: not tried again at once.
    File,
    /// The database refused a write (a constraint): never tried again.
    Refused,
}

/// The engine's side of the writer: its own connection (opened on demand, closed
/// after a failure) and the SQL of a batch and of a resume's reopening.
pub(crate) enum Target {
    Sqlite(sqlite::writer::SqliteTarget),
    Postgres(postgres::writer::PgTarget),
}

impl Target {
    /// The database file to watch, if the engine has one.
    fn file(&self) -> Option<PathBuf> {
        match self {
            Target::Sqlite(t) => t.file(),
            Target::Postgres(_) => None,
        }
    }

    /// The kept writes, the samples (counted per run, each with its run's attempt)
    /// and the other writes in one transaction; on failure the connection is closed and
    /// the words and kind of the failure returned.
    async fn write_batch(
        &mut self,
        retry: &[Write],
        rows: &[SampleOf],
        ops: &[Write],
        attempts: &mut HashMap<i64, i64>,
    ) -> Result<(), (String, Fault)> {
        match self {
            Target::Sqlite(t) => t.write_batch(retry, rows, ops, attempts).await,
            Target::Postgres(t) => t.write_batch(retry, rows, ops, attempts).await,
        }
    }

    /// A resume's reopening in one transaction of its own.
    async fn reopen(&mut self, run_id: i64, positions: &[i64]) -> Result<Reopened, String> {
        match self {
            Target::Sqlite(t) => t.reopen(run_id, positions).await,
            Target::Postgres(t) => t.reopen(run_id, positions).await,
        }
    }

    /// Closes the connection (bounded).
    async fn close(&mut self) {
        match self {
            Target::Sqlite(t) => t.close().await,
            Target::Postgres(t) => t.close().await,
        }
    }
}

impl Writer {
    /// Starts the writer task on its own connection to `store`'s database. `capacity`
    /// bounds the channel (in messages); senders wait when it is full, so nothing is
    /// dropped.
    pub fn spawn(store: &Store, capacity: usize) -> (Writer, Arc<WriterStats>, JoinHandle<()>) {
        use std::os::unix::fs::MetadataExt;
        let (tx, rx) = mpsc::channel(capacity);
        let stats = Arc::new(WriterStats::default());
        let target = match &store.engine {
            Engine::Sqlite(db) => Target::Sqlite(db.writer_target()),
            Engine::Postgres(db) => Target::Postgres(db.writer_target()),
        };
        let file = target.file().and_then(|path| {
            std::fs::metadata(&path)
                .ok()
                .map(|m| (path, (m.dev(), m.ino())))
        });
        let health = Arc::new(Health {
            file,
            ..Health::default()
        });
        let batcher = Batcher {
            target,
            rows: Vec::with_capacity(FLUSH_ROWS),
            ops: Vec::new(),
            retry: Vec::new(),
            retry_at: None,
            attempts: HashMap::new(),
            stats: stats.clone(),
            health: health.clone(),
            unreported: None,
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
        self.health.faults.load(Ordering::SeqCst)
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

/// Samples buffered before a flush (two full chunks, [`super::chunks`]), and the longest
/// a buffered sample waits.
const FLUSH_ROWS: usize = 2 * super::chunks::CHUNK_SAMPLES;
const FLUSH_AFTER: Duration = Duration::from_millis(200);
/// How often the writes kept from a failed batch are tried again.
const RETRY_EVERY: Duration = Duration::from_secs(1);
/// Run states and events kept for retry at most (the oldest go first beyond).
const RETRY_KEEP: usize = 10_000;

/// The writer task's state: what is buffered, what is kept from failed batches, and
/// the engine's connection.
struct Batcher {
    target: Target,
    rows: Vec<SampleOf>,
    /// Other writes waiting to go into the same transaction as the samples before them.
    ops: Vec<Write>,
    /// Run states and events of failed batches, applied first in the next batch.
    retry: Vec<Write>,
    retry_at: Option<tokio::time::Instant>,
    /// Current attempt of each run seen (forgotten on every state change of the run).
    attempts: HashMap<i64, i64>,
    stats: Arc<WriterStats>,
    health: Arc<Health>,
    /// The first write failure since the last `Flush`, reported to its sender; forgotten
    /// once the writes kept from it reach the database (a failure during an outage
    /// with no run is not the next run's).
    unreported: Option<String>,
}

async fn writer_task(mut b: Batcher, mut rx: mpsc::Receiver<Write>) {
    let mut deadline: Option<tokio::time::Instant> = None;
    loop {
        let wake = match (deadline, b.retry_at) {
            (Some(a), Some(r)) => Some(a.min(r)),
            (a, r) => a.or(r),
        };
        let msg = match wake {
            Some(d) => tokio::select! {
                m = rx.recv() => m,
                _ = tokio::time::sleep_until(d) => {
                    let _ = b.flush().await;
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
            b.target.close().await;
            return;
        };
        match msg {
            Write::Samples {
                run_id,
                step,
                samples,
            } => {
                b.rows
                    .extend(samples.into_iter().map(|s| (run_id, step, s)));
            }
            Write::Reopen {
                run_id,
                positions,
                reply,
            } => {
                let r = match b.flush().await {
                    Ok(()) => b.reopen(run_id, &positions).await,
                    Err(e) => {
                        b.unreported = None; // told to the resume, which fails on it
                        Err(e)
                    }
                };
                deadline = None;
                let _ = reply.send(r);
                continue;
            }
            Write::Flush(reply) => {
                let r = b.flush().await;
                deadline = None;
                let r = match b.unreported.take() {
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
        if b.rows.len() >= FLUSH_ROWS || b.ops.len() >= 64 {
            let _ = b.flush().await;
            deadline = None;
        } else if deadline.is_none() {
            deadline = Some(tokio::time::Instant::now() + FLUSH_AFTER);
        }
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
        if self.rows.is_empty() && self.ops.is_empty() && self.retry.is_empty() {
            return Ok(());
        }
        let mut last_err = String::new();
        let mut kind = Fault::Transient;
        for attempt in 0..2 {
            match self.try_batch().await {
                Ok(()) => {
                    self.stats
                        .samples_written
                        .fetch_add(self.rows.len() as u64, Relaxed);
                    self.stats.batches.fetch_add(1, Relaxed);
                    if !self.retry.is_empty() {
                        // What the failure kept is on disk now; what it lost was
                        // published (`fault_since`), so the active run failed on it.
                        self.unreported = None;
                        tracing::info!(
                            writes = self.retry.len(),
                            "storage accepts writes again: the run states and events kept \
                             since the fault are on disk"
                        );
                    }
                    self.rows.clear();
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
        if !was_retrying || !self.rows.is_empty() || !self.ops.is_empty() {
            tracing::error!(
                error = %last_err,
                samples = self.rows.len(),
                other = self.ops.len(),
                "storage write failed twice: these samples and step records are lost; run \
                 states and events are kept and retried"
            );
            self.stats.errors.fetch_add(1, Relaxed);
            self.health.record(&last_err);
        }
        self.rows.clear();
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
        self.unreported.get_or_insert_with(|| last_err.clone());
        Err(last_err)
    }

    /// A resume's reopening ([`Write::Reopen`]) in one transaction of its own; on
    /// failure the connection is closed (nothing is kept for retry: the resume fails).
    async fn reopen(&mut self, run_id: i64, positions: &[i64]) -> Result<Reopened, String> {
        self.health.check_file()?;
        // The samples of the new attempt carry its number: read it again.
        self.attempts.remove(&run_id);
        self.target.reopen(run_id, positions).await
    }

    /// One transaction; on failure the engine closes its connection.
    async fn try_batch(&mut self) -> Result<(), (String, Fault)> {
        self.health.check_file().map_err(|e| (e, Fault::File))?;
        let r = self
            .target
            .write_batch(&self.retry, &self.rows, &self.ops, &mut self.attempts)
            .await;
        if r.is_err() {
            // Attempts read inside the rolled-back transaction are still right (they are
            // not written there), but read them again anyway after a failure.
            self.attempts.clear();
        }
        r
    }
}
