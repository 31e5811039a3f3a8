//! Storage: every SQL string of the station lives under this directory, behind one
//! seam, [`Store`], that the rest of the server calls with typed values
//! ([`rows`], [`crate::model`]) and that never answers in HTTP terms.
//!
//! - [`Store`] (cheap to clone) holds the engine: `enum Engine { Sqlite(..),
//!   Postgres(..) }`, chosen by the `--db` URL. Each method dispatches on it to the
//!   engine's SQL, which lives in `storage/<engine>/` by table or concern, the same
//!   modules in each ([`sqlite`]: `runs`, `steps`, `samples`, `events`, `units`,
//!   `ledger`, `space`, `lock`; [`postgres`], a lab's database shared by its stations:
//!   the same but `space`, with `lock` the station id's advisory lock).
//! - [`stored`]: the rows as stored (`FromRow`, generic over the driver) and their
//!   decoding, shared by the engines: only the SQL differs between them.
//! - [`writer`]: the one writer task (batching, retries, published faults, the database
//!   file check) is engine-agnostic; an engine supplies its connection and the SQL of a
//!   batch ([`writer::Target`], the same enum shape).
//! - [`rows`]: what storage takes and gives; stored JSON is decoded there, once.
//!
//! Why an enum and not a trait: the station runs one engine at a time, chosen by the
//! `--db` URL at start-up; an enum keeps `Store` a plain `Clone` value with inherent
//! `async fn`s (no `dyn` boxing of futures, no generic parameter spreading through
//! `AppState`, the run and every handler), and adding an engine is one variant whose
//! every missing arm the compiler names. A trait would pay those costs for
//! extensibility outside this crate that nobody needs.
//!
//! Reads go through the engine's pool beside the writer. The few writes made outside a
//! run's writer are here too: creating a run (one transaction), start-up recovery,
//! deleting a run or its samples, the record's documents, retirements and audit log.

pub mod chunks;
pub mod postgres;
pub mod rows;
pub mod sqlite;
pub(crate) mod stored;
pub mod writer;

use std::sync::Arc;

use futures::StreamExt;
use futures::stream::BoxStream;
use tokio::task::JoinHandle;

use crate::model::result::StoredResult;
use crate::model::{RunMetadata, StepRow};
pub use rows::{
    AuditEntry, Converted, EventRow, IssuedRow, NewAudit, NewIssued, NewRun, NoiseRun, Reopened,
    RunDetail, RunFields, RunRow, RunSummaryRow, SampleRow, StepCounts, StepDone, Swept,
    UnitResult,
};
pub use sqlite::lock::DbLock;
pub use writer::{SampleOf, Write, Writer, WriterStats};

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
    /// Run `run`'s stored result does not decode into its typed value (written by a
    /// version whose result this one cannot read, or damaged): which run, and why.
    #[error("run {run}: {source}")]
    UnreadableResult {
        run: i64,
        #[source]
        source: crate::model::result::DecodeError,
    },
    /// A stored sample chunk that cannot be decoded (which one, and why).
    #[error("{0}")]
    Chunk(String),
    #[error("the storage writer has stopped")]
    WriterGone,
    /// A write failed; the reason as the writer published it.
    #[error("{0}")]
    Fault(String),
    /// Another running station holds this station id on the lab database.
    #[error(
        "station id {station:?} is in use by another running station on this database{}: \
         each station of a lab needs its own --station-id",
        if holder.is_empty() { String::new() } else { format!(" ({holder})") }
    )]
    StationHeld { station: String, holder: String },
}

pub type Result<T, E = StorageError> = std::result::Result<T, E>;

/// The station's database: cheap to clone (the engine's pool is shared).
#[derive(Debug, Clone)]
pub struct Store {
    engine: Engine,
    /// The runs whose unreadable stored result a listing has already logged (once each).
    unreadable_logged: Arc<std::sync::Mutex<std::collections::BTreeSet<i64>>>,
}

/// The engine behind a [`Store`].
#[derive(Debug, Clone)]
enum Engine {
    Sqlite(sqlite::SqliteDb),
    Postgres(postgres::PgDb),
}

/// `on!(self, module::function(args))`: the engine's `module::function(pool, args)`,
/// awaited (each engine has the same modules and functions).
macro_rules! on {
    ($store:expr, $module:ident :: $function:ident ( $($arg:expr),* )) => {
        match &$store.engine {
            Engine::Sqlite(db) => sqlite::$module::$function(&db.pool $(, $arg)*).await,
            Engine::Postgres(db) => postgres::$module::$function(&db.pool $(, $arg)*).await,
        }
    };
}

impl Store {
    /// Opens (creating it if missing) and migrates the database at `url`:
    /// `sqlite://PATH` or `sqlite::memory:` (the file's directory created too), or a lab
    /// database `postgres://USER:PASS@HOST:PORT/DB`.
    pub async fn open(url: &str) -> Result<Store> {
        let engine = if postgres::is_postgres_url(url) {
            Engine::Postgres(postgres::PgDb::open(url).await?)
        } else {
            Engine::Sqlite(sqlite::SqliteDb::open(url).await?)
        };
        Ok(Store {
            engine,
            unreadable_logged: Arc::default(),
        })
    }

    /// Takes station id `station` for this process's life: on a lab database, the id's
    /// advisory lock ([`StorageError::StationHeld`] while a running station holds it);
    /// SQLite's file lock ([`DbLock`], taken before the database opens) covers it there.
    pub async fn hold_station(&self, station: &str) -> Result<()> {
        match &self.engine {
            Engine::Sqlite(_) => Ok(()),
            Engine::Postgres(db) => {
                let held = postgres::lock::StationLock::take(&db.options, station).await?;
                *db.station.lock().await = Some(held);
                let keeper = tokio::spawn(postgres::lock::keep(db.clone(), station.to_string()));
                *db.keeper.lock().unwrap_or_else(|e| e.into_inner()) = Some(keeper);
                Ok(())
            }
        }
    }

    /// The engine (`sqlite`, `postgres`) and why the database does not answer now
    /// (`None`: it does; SQLite's file is checked by the writer instead).
    pub fn reachability(&self) -> (&'static str, Option<String>) {
        match &self.engine {
            Engine::Sqlite(_) => ("sqlite", None),
            Engine::Postgres(db) => ("postgres", db.unreachable()),
        }
    }

    /// Closes every connection of the pool (every clone of this store), waiting for
    /// those in use to come back: when it returns, the engine has finished with its
    /// files (SQLite's last connection checkpoints the WAL into the database on close).
    pub async fn close(&self) {
        match &self.engine {
            Engine::Sqlite(db) => db.pool.close().await,
            Engine::Postgres(db) => db.close().await,
        }
    }

    /// Starts the writer task on its own connection ([`Writer::spawn`]).
    pub fn spawn_writer(&self, capacity: usize) -> (Writer, Arc<WriterStats>, JoinHandle<()>) {
        Writer::spawn(self, capacity)
    }

    // -----------------------------------------------------------------------------
    // Start-up and space

    /// Names the runs stored before stations were recorded as made by `station` (the
    /// station opening the database, at start-up); returns how many.
    pub async fn adopt_unnamed_runs(&self, station: &str) -> Result<u64> {
        match &self.engine {
            Engine::Sqlite(db) => sqlite::runs::adopt_unnamed(&db.pool, station).await,
            // A lab database's runs name their station from the start.
            Engine::Postgres(_) => Ok(0),
        }
    }

    /// Marks the runs a crash of station `station` left active as `interrupted` (their
    /// running step pending again); returns their ids. SQLite: every run of the file
    /// (it belongs to the station holding it); a lab database: `station`'s only (the
    /// other stations are running theirs).
    pub async fn mark_interrupted(&self, station: &str) -> Result<Vec<i64>> {
        match &self.engine {
            Engine::Sqlite(db) => sqlite::runs::mark_interrupted(&db.pool).await,
            Engine::Postgres(db) => postgres::runs::mark_interrupted(&db.pool, station).await,
        }
    }

    /// Deletes every sample, step, event and result whose run no longer exists, in
    /// short chunks (start-up, in the background).
    pub async fn sweep_orphans(&self) -> Result<Swept> {
        on!(self, runs::sweep_orphans())
    }

    /// Prepares the database so that deleting a run can give its space back in short
    /// steps (SQLite: incremental auto-vacuum, one VACUUM the first time).
    pub async fn prepare_space(&self) -> Result<()> {
        match &self.engine {
            Engine::Sqlite(db) => sqlite::space::prepare(&db.pool).await,
            // The server's autovacuum gives deleted rows' space back.
            Engine::Postgres(_) => Ok(()),
        }
    }

    /// Moves the sample rows of a database of an earlier version (a row per sample)
    /// into chunks, resumably, with progress in the log; at most `max_batches`
    /// transactions (`None`: all, then the old table is dropped). Start-up, before the
    /// writer.
    pub async fn convert_legacy_samples(&self, max_batches: Option<usize>) -> Result<Converted> {
        match &self.engine {
            Engine::Sqlite(db) => sqlite::samples::convert_legacy(&db.pool, max_batches).await,
            // No lab database ever had a row per sample.
            Engine::Postgres(_) => Ok(Converted::default()),
        }
    }

    /// Gives free space back to the file system; returns the freed page count.
    pub async fn reclaim_space(&self) -> Result<i64> {
        match &self.engine {
            Engine::Sqlite(db) => sqlite::space::reclaim(&db.pool).await,
            Engine::Postgres(_) => Ok(0),
        }
    }

    // -----------------------------------------------------------------------------
    // Runs

    /// Stores a new run in state `pending` with all its steps and fields, in one
    /// transaction; returns its id.
    pub async fn create_run(&self, run: &NewRun) -> Result<i64> {
        on!(self, runs::create(run))
    }

    pub async fn run(&self, id: i64) -> Result<Option<RunRow>> {
        on!(self, runs::run(id))
    }

    /// The run with its handover metadata, record fields, issued documents and step
    /// counts, in one query (`GET /api/runs/{id}`).
    pub async fn run_detail(&self, id: i64) -> Result<Option<RunDetail>> {
        on!(self, runs::detail(id))
    }

    /// The runs not retired, newest first (of unit `serial` only, and made by station
    /// `station` only, when given). A run whose stored result does not decode is
    /// listed without it (no verdict), and logged once with its id; [`Store::result`]
    /// names what failed.
    pub async fn runs(
        &self,
        serial: Option<&str>,
        station: Option<&str>,
    ) -> Result<Vec<RunSummaryRow>> {
        let mut unreadable = |e: StorageError| {
            let StorageError::UnreadableResult { run, .. } = &e else {
                return;
            };
            let first = self
                .unreadable_logged
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .insert(*run);
            if first {
                tracing::warn!(run, error = %e, "run listed without its result, which does not decode");
            }
        };
        on!(self, runs::list(serial, station, &mut unreadable))
    }

    /// The handover metadata of run `id` (default when the run does not exist).
    pub async fn metadata(&self, id: i64) -> Result<RunMetadata> {
        on!(self, runs::metadata(id))
    }

    /// The stored result of run `id`, decoded (`None` before it has one;
    /// [`StorageError::UnreadableResult`] when it does not decode).
    pub async fn result(&self, run_id: i64) -> Result<Option<StoredResult>> {
        on!(self, runs::result(run_id))
    }

    /// Deletes run `id` with its steps, events and result, not its samples
    /// ([`Store::delete_samples`] next); false when there was no such run.
    pub async fn delete_run(&self, id: i64) -> Result<bool> {
        on!(self, runs::delete(id))
    }

    pub async fn steps(&self, run_id: i64) -> Result<Vec<StepRow>> {
        on!(self, steps::steps(run_id))
    }

    pub async fn events(&self, run_id: i64) -> Result<Vec<EventRow>> {
        on!(self, events::events(run_id))
    }

    // -----------------------------------------------------------------------------
    // Samples

    pub async fn sample_count(&self, run_id: i64) -> Result<i64> {
        on!(self, samples::count(run_id))
    }

    /// The run's samples in arrival order, streamed (never all in memory).
    pub fn samples(&self, run_id: i64) -> BoxStream<'static, Result<SampleRow>> {
        match &self.engine {
            Engine::Sqlite(db) => sqlite::samples::stream(db.pool.clone(), run_id).boxed(),
            Engine::Postgres(db) => postgres::samples::stream(db.pool.clone(), run_id).boxed(),
        }
    }

    /// Inserts samples straight, in one transaction, as attempt 1, without the writer
    /// (and without counting them on their run): the ingest benchmark's baseline.
    pub async fn insert_samples_direct(&self, rows: &[SampleOf]) -> Result<()> {
        on!(self, samples::insert_direct(rows))
    }

    /// Deletes the samples of run `id` in short chunks (its count follows); returns how
    /// many went.
    pub async fn delete_samples(&self, id: i64) -> Result<u64> {
        on!(self, samples::delete(id))
    }

    // -----------------------------------------------------------------------------
    // Units

    /// Whether any run names the unit `serial`.
    pub async fn unit_known(&self, serial: &str) -> Result<bool> {
        on!(self, units::known(serial))
    }

    /// The unit's completed lever-arm runs not retired, with their results, oldest first.
    pub async fn unit_results(&self, serial: &str) -> Result<Vec<UnitResult>> {
        on!(self, units::results(serial))
    }

    /// The unit's latest completed noise run not retired.
    pub async fn latest_noise_run(&self, serial: &str) -> Result<Option<NoiseRun>> {
        on!(self, units::latest_noise_run(serial))
    }

    // -----------------------------------------------------------------------------
    // The record (issued documents are inserted, never changed)

    /// Every document issued for run `id`, the first one first.
    pub async fn issued(&self, run_id: i64) -> Result<Vec<IssuedRow>> {
        on!(self, ledger::issued(run_id))
    }

    /// The PDF of run `id`'s document `amendment` (0: the one first issued).
    pub async fn pdf(&self, run_id: i64, amendment: i64) -> Result<Option<Vec<u8>>> {
        on!(self, ledger::pdf(run_id, amendment))
    }

    /// The next sequence number of `station` (1 for its first document).
    pub async fn next_sequence(&self, station: &str) -> Result<i64> {
        on!(self, ledger::next_sequence(station))
    }

    pub async fn insert_issued(&self, d: &NewIssued<'_>) -> Result<()> {
        on!(self, ledger::insert_issued(d))
    }

    /// The certificates (first issued) of lever-arm runs solved with noise run
    /// `noise_id`'s noise model: `(certificate number, run id)`.
    pub async fn citing(&self, noise_id: i64) -> Result<Vec<(String, i64)>> {
        on!(self, ledger::citing(noise_id))
    }

    /// The record's fields of a run (default when the run does not exist).
    pub async fn run_fields(&self, run_id: i64) -> Result<RunFields> {
        on!(self, ledger::run_fields(run_id))
    }

    /// Retires run `id` (hidden from listings, kept whole); false when it already was.
    pub async fn retire(&self, run_id: i64, at: &str, reason: &str) -> Result<bool> {
        on!(self, ledger::retire(run_id, at, reason))
    }

    pub async fn insert_audit(&self, e: &NewAudit) -> Result<()> {
        on!(self, ledger::insert_audit(e))
    }

    /// The audit log, newest first: at most `limit` entries, older than `before`.
    pub async fn audit(&self, before: Option<i64>, limit: i64) -> Result<Vec<AuditEntry>> {
        on!(self, ledger::audit(before, limit))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{RunKind, RunPlan, RunState, StepKind, StepState, StepStats};
    use table_driver::imu::Sample;

    /// A lever-arm result with no accelerometers: the smallest that decodes.
    const EMPTY_CALIBRATION: &str = r#"{"accelerometers":[],"budget":[],"residuals":[],"chi2":{"value":0.0,"dof":0,"accelerometers":[]},"tilt":null,"per_revolution":[],"static_fit":[],"relative_arms":[],"sensitive_axes":[]}"#;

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
            kind: RunKind::LeverArm,
            plan: RunPlan::LeverArm(Default::default()),
            imu: Default::default(),
            station: Default::default(),
            station_id: "ST".into(),
            warmup_s: 0.0,
            steps: vec![],
            metadata: Default::default(),
            ambient_c: None,
            approver: None,
        }
    }

    #[tokio::test]
    async fn writer_keeps_every_sample_in_order_and_reports_lost_writes() {
        let dir = tempfile::tempdir().unwrap();
        // SQLite: the file's directory is created too.
        let url =
            lab_test_url().unwrap_or_else(|| format!("sqlite://{}/sub/t.db", dir.path().display()));
        let store = Store::open(&url).await.unwrap();
        let run = store.create_run(&new_run()).await.unwrap();
        let (writer, stats, task) = store.spawn_writer(4);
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
        assert_eq!(store.sample_count(run).await.unwrap(), 25 * 999);
        let rows: Vec<SampleRow> = store
            .samples(run)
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
                kind: crate::model::EventKind::Table,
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

    /// A write that fails while nobody flushes (the database locked between runs) and
    /// reaches the database on a retry is not the next flush's failure: the first run
    /// after an outage must not fail on it.
    #[tokio::test]
    async fn a_fault_the_writer_recovered_from_is_not_the_next_flushs() {
        use sqlx::Connection;
        if lab_test_url().is_some() {
            return; // SQLite's write lock, taken by another connection of the file.
        }
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}/t.db", dir.path().display());
        let store = temp_store(&dir).await;
        let run_id = store.create_run(&new_run()).await.unwrap();
        let (writer, _stats, task) = store.spawn_writer(4);
        // Another connection holds the write lock: the writer's batch times out twice.
        let mut blocker = sqlx::SqliteConnection::connect(&url).await.unwrap();
        sqlx::query("BEGIN EXCLUSIVE")
            .execute(&mut blocker)
            .await
            .unwrap();
        let faults = writer.fault_count();
        writer
            .send(Write::Event {
                run_id,
                kind: crate::model::EventKind::Table,
                message: "during the outage".into(),
            })
            .await
            .unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
        while writer.fault_since(faults).is_none() {
            assert!(
                std::time::Instant::now() < deadline,
                "the locked batch never failed"
            );
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        sqlx::query("ROLLBACK").execute(&mut blocker).await.unwrap();
        // The kept event reaches the database on a retry (every second).
        let logged = || async {
            store
                .events(run_id)
                .await
                .unwrap()
                .iter()
                .any(|e| e.message == "during the outage")
        };
        while !logged().await {
            assert!(
                std::time::Instant::now() < deadline,
                "the kept event never landed"
            );
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        writer.flush().await.unwrap();
        drop(writer);
        task.await.unwrap();
    }

    #[tokio::test]
    async fn the_writer_keeps_the_sample_count_and_attempt_with_the_run() {
        let dir = tempfile::tempdir().unwrap();
        let store = temp_store(&dir).await;
        let run_id = store.create_run(&new_run()).await.unwrap();
        let (writer, _stats, task) = store.spawn_writer(4);
        let send = |from: u64| Write::Samples {
            run_id,
            step: Some(0),
            samples: (from..from + 1500).map(sample).collect(),
        };
        writer.send(send(0)).await.unwrap();
        writer.flush().await.unwrap();
        assert_eq!(
            store.run(run_id).await.unwrap().unwrap().samples_logged,
            1500
        );
        // A resume: the same indices again, as attempt 2.
        assert_eq!(writer.reopen(run_id, vec![]).await.unwrap().attempt, 2);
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
        let row = store.run(run_id).await.unwrap().unwrap();
        assert_eq!(row.samples_logged, 3000);
        assert_eq!(store.sample_count(run_id).await.unwrap(), 3000);
        let rows: Vec<SampleRow> = store
            .samples(run_id)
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
        let store = temp_store(&dir).await;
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
        let run_id = store
            .create_run(&NewRun {
                steps: vec![
                    step(0, 1, StepKind::Static),
                    step(1, 1, StepKind::Rotation),
                    step(2, 2, StepKind::Static),
                    step(3, 2, StepKind::Rotation),
                ],
                ..new_run()
            })
            .await
            .unwrap();
        let (writer, _stats, task) = store.spawn_writer(4);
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
        let rows = store.steps(run_id).await.unwrap();
        let states: Vec<StepState> = rows.iter().map(|s| s.state).collect();
        use StepState::{Done, Pending};
        assert_eq!(states, vec![Done, Done, Pending, Pending]);
        assert_eq!(rows[1].stats, Some(stats));
        assert_eq!((rows[2].stats.as_ref(), rows[2].samples), (None, 0));
        assert_eq!(store.run(run_id).await.unwrap().unwrap().attempt, 2);
        drop(writer);
        task.await.unwrap();
    }

    #[tokio::test]
    async fn runs_left_active_are_marked_interrupted() {
        let dir = tempfile::tempdir().unwrap();
        let store = temp_store(&dir).await;
        let id = store.create_run(&new_run()).await.unwrap();
        assert_eq!(store.mark_interrupted("ST").await.unwrap(), vec![id]);
        assert_eq!(
            store.run(id).await.unwrap().unwrap().state,
            RunState::Interrupted
        );
        assert!(store.mark_interrupted("ST").await.unwrap().is_empty());
    }

    fn pending_step(index: i64, position: i64, kind: StepKind) -> crate::model::StepRow {
        crate::model::StepRow {
            index,
            position,
            gamma_deg: 45.0,
            beta_deg: -45.0,
            kind,
            azimuth_deg: (kind == StepKind::Static).then_some(90.0),
            state: StepState::Pending,
            first_index: None,
            last_index: None,
            samples: 0,
            lost: 0,
            stats: None,
        }
    }

    fn metadata(serial: &str) -> RunMetadata {
        RunMetadata {
            unit: Some(crate::model::Unit {
                model: Some("KVH-1750".into()),
                serial: Some(serial.into()),
            }),
            operator: Some("A. Technician".into()),
            acceptance: Some(calib_solver::acceptance::Criterion {
                nominal_rho_mm: vec![[1.0, 2.0, 3.0]],
                tolerance_mm: 0.5,
            }),
        }
    }

    /// A fresh database on the PostgreSQL server `STATION_TEST_PG` names (the lab
    /// engine's pass, `tests/on-postgres`), when it is set.
    fn lab_test_url() -> Option<String> {
        static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let server = std::env::var("STATION_TEST_PG")
            .ok()
            .filter(|s| !s.is_empty())?;
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_micros();
        Some(format!(
            "{}/unit{}_{stamp}_{n}",
            server.trim_end_matches('/'),
            std::process::id()
        ))
    }

    /// A fresh store: SQLite in `dir`, or a lab database ([`lab_test_url`]).
    async fn temp_store(dir: &tempfile::TempDir) -> Store {
        let url =
            lab_test_url().unwrap_or_else(|| format!("sqlite://{}/t.db", dir.path().display()));
        Store::open(&url).await.unwrap()
    }

    /// Raw SQL with one id bound on the store's own pool (a test's fixture, in each
    /// engine's dialect).
    async fn raw(store: &Store, sqlite: &str, postgres: &str, id: i64) {
        match &store.engine {
            Engine::Sqlite(db) => {
                sqlx::query(sqlite)
                    .bind(id)
                    .execute(&db.pool)
                    .await
                    .unwrap();
            }
            Engine::Postgres(db) => {
                sqlx::query(postgres)
                    .bind(id)
                    .execute(&db.pool)
                    .await
                    .unwrap();
            }
        }
    }

    #[tokio::test]
    async fn a_new_run_is_stored_whole_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let store = temp_store(&dir).await;
        let run = NewRun {
            kind: RunKind::Noise,
            plan: RunPlan::Noise(crate::model::NoisePlan::new(60.0)),
            imu: calib_solver::ImuLayout::default(),
            station: crate::model::StationRecord {
                imu_rate_hz: Some(1000.0),
                table_identity: Some("SIMULATED".into()),
                ..Default::default()
            },
            warmup_s: 2.5,
            steps: vec![pending_step(0, 1, StepKind::Static)],
            metadata: metadata("SN-1"),
            ambient_c: Some(21.5),
            approver: Some("Q. Manager".into()),
            ..new_run()
        };
        let id = store.create_run(&run).await.unwrap();
        let row = store.run(id).await.unwrap().unwrap();
        assert_eq!(
            (row.state, row.kind, row.warmup_s, row.attempt),
            (RunState::Pending, RunKind::Noise, 2.5, 1)
        );
        assert_eq!(row.plan, Some(run.plan.clone()));
        assert_eq!(row.imu, Some(run.imu.clone()));
        assert_eq!(row.station, run.station);
        assert_eq!(store.metadata(id).await.unwrap(), run.metadata);
        let fields = store.run_fields(id).await.unwrap();
        assert_eq!(
            (fields.ambient_c, fields.approver.as_deref()),
            (Some(21.5), Some("Q. Manager"))
        );
        assert_eq!(store.steps(id).await.unwrap(), run.steps);

        // Two steps with one index: the second insert fails, and nothing of the run
        // (not even its row) is left behind.
        let broken = NewRun {
            label: Some("broken".into()),
            steps: vec![
                pending_step(0, 1, StepKind::Static),
                pending_step(0, 1, StepKind::Rotation),
            ],
            ..new_run()
        };
        assert!(store.create_run(&broken).await.is_err());
        let listed: Vec<i64> = store
            .runs(None, None)
            .await
            .unwrap()
            .iter()
            .map(|r| r.id)
            .collect();
        assert_eq!(listed, vec![id]);
    }

    #[tokio::test]
    async fn a_run_detail_is_what_the_separate_reads_give() {
        let dir = tempfile::tempdir().unwrap();
        let store = temp_store(&dir).await;
        let id = store
            .create_run(&NewRun {
                steps: vec![
                    pending_step(0, 1, StepKind::Static),
                    pending_step(1, 1, StepKind::Rotation),
                    pending_step(2, 2, StepKind::Static),
                ],
                metadata: metadata("SN-2"),
                ambient_c: Some(20.0),
                ..new_run()
            })
            .await
            .unwrap();
        let (writer, _stats, task) = store.spawn_writer(4);
        writer
            .send(Write::StepDone {
                run_id: id,
                step: StepDone {
                    index: 0,
                    first_index: 0,
                    last_index: 9,
                    samples: 10,
                    lost: 0,
                    stats: StepStats::Noise { block_samples: 1 },
                },
            })
            .await
            .unwrap();
        writer.flush().await.unwrap();
        for (amendment, number) in [(0, "ST-1"), (1, "ST-2")] {
            store
                .insert_issued(&NewIssued {
                    run_id: id,
                    station: "ST",
                    sequence: amendment + 1,
                    number,
                    kind: "certificate",
                    amendment,
                    amends: (amendment > 0).then_some("ST-1"),
                    reason: (amendment > 0).then_some("typo in the serial"),
                    approver: None,
                    sha256: "00",
                    pdf: b"%PDF",
                    issued_at: "2026-01-01T00:00:00.000Z",
                })
                .await
                .unwrap();
        }
        assert!(
            store
                .retire(id, "2026-01-02T00:00:00.000Z", "superseded")
                .await
                .unwrap()
        );

        let d = store.run_detail(id).await.unwrap().unwrap();
        let row = store.run(id).await.unwrap().unwrap();
        assert_eq!(
            (d.run.id, d.run.state, d.run.plan),
            (row.id, row.state, row.plan)
        );
        assert_eq!(d.metadata, store.metadata(id).await.unwrap());
        assert_eq!(d.fields, store.run_fields(id).await.unwrap());
        assert_eq!(d.issued, store.issued(id).await.unwrap());
        assert_eq!(d.issued.len(), 2);
        assert_eq!(
            d.steps,
            StepCounts {
                total: 3,
                done: 1,
                first_open: Some(1)
            }
        );
        assert!(store.run_detail(id + 1).await.unwrap().is_none());
        drop(writer);
        task.await.unwrap();
    }

    #[tokio::test]
    async fn the_list_leaves_out_retired_runs_and_filters_by_unit() {
        let dir = tempfile::tempdir().unwrap();
        let store = temp_store(&dir).await;
        let a = store
            .create_run(&NewRun {
                metadata: metadata("SN-A"),
                ..new_run()
            })
            .await
            .unwrap();
        let b = store
            .create_run(&NewRun {
                metadata: RunMetadata {
                    acceptance: None,
                    ..metadata("SN-B")
                },
                ..new_run()
            })
            .await
            .unwrap();
        let retired = store.create_run(&new_run()).await.unwrap();
        store
            .retire(retired, "2026-01-01T00:00:00.000Z", "x")
            .await
            .unwrap();
        let (writer, _stats, task) = store.spawn_writer(4);
        for id in [a, b] {
            writer
                .send(Write::Result {
                    run_id: id,
                    result_json: EMPTY_CALIBRATION.into(),
                })
                .await
                .unwrap();
        }
        writer.flush().await.unwrap();
        let all = store.runs(None, None).await.unwrap();
        assert_eq!(all.iter().map(|r| r.id).collect::<Vec<_>>(), vec![b, a]);
        // Only a run with an acceptance criterion carries its result (its verdict).
        assert!(all[0].result.is_none());
        let listed = all[1]
            .result
            .as_ref()
            .expect("a result with the verdict's criterion");
        assert_eq!(
            listed.to_json(),
            StoredResult::from_json(EMPTY_CALIBRATION)
                .unwrap()
                .to_json()
        );
        assert!(listed.lever_arm().unwrap().accelerometers.is_empty());
        assert_eq!(all[1].metadata, metadata("SN-A"));
        let of_b = store.runs(Some("SN-B"), None).await.unwrap();
        assert_eq!(of_b.iter().map(|r| r.id).collect::<Vec<_>>(), vec![b]);
        drop(writer);
        task.await.unwrap();
    }

    #[tokio::test]
    async fn runs_keep_their_station_the_list_filters_on_it_and_unnamed_runs_are_adopted() {
        let dir = tempfile::tempdir().unwrap();
        let store = temp_store(&dir).await;
        let on = |station: &str| NewRun {
            station_id: station.into(),
            ..new_run()
        };
        let Engine::Sqlite(db) = &store.engine else {
            // A lab database's runs name their station from the start (NOT NULL); its
            // listing by station: tests/tests/lab_postgres.rs.
            return;
        };
        let a = store.create_run(&on("A")).await.unwrap();
        let b = store.create_run(&on("B")).await.unwrap();
        // A run stored before stations were recorded (migration 0008 leaves it NULL).
        let old = store.create_run(&on("A")).await.unwrap();
        sqlx::query("UPDATE runs SET station = NULL WHERE id = ?")
            .bind(old)
            .execute(&db.pool)
            .await
            .unwrap();
        assert_eq!(store.run(old).await.unwrap().unwrap().station_id, None);
        let ids = |rows: Vec<RunSummaryRow>| {
            rows.iter()
                .map(|r| (r.id, r.station_id.clone()))
                .collect::<Vec<_>>()
        };
        let of = |s: &str| Some(s.to_string());
        assert_eq!(
            ids(store.runs(None, Some("A")).await.unwrap()),
            vec![(a, of("A"))]
        );
        assert_eq!(
            ids(store.runs(None, Some("B")).await.unwrap()),
            vec![(b, of("B"))]
        );
        assert!(store.runs(None, Some("C")).await.unwrap().is_empty());
        // The station opening the file names the unnamed run, and only that one.
        assert_eq!(store.adopt_unnamed_runs("C").await.unwrap(), 1);
        assert_eq!(store.adopt_unnamed_runs("D").await.unwrap(), 0);
        assert_eq!(
            ids(store.runs(None, None).await.unwrap()),
            vec![(old, of("C")), (b, of("B")), (a, of("A"))]
        );
        let d = store.run_detail(b).await.unwrap().unwrap();
        assert_eq!(d.run.station_id.as_deref(), Some("B"));
    }

    #[tokio::test]
    async fn a_result_that_does_not_decode_is_listed_without_it_and_named_when_read() {
        let dir = tempfile::tempdir().unwrap();
        let store = temp_store(&dir).await;
        // With a criterion, so the list carries their results (for the verdict).
        let with_criterion = || NewRun {
            metadata: metadata("SN-A"),
            ..new_run()
        };
        let good = store.create_run(&with_criterion()).await.unwrap();
        let bad = store.create_run(&with_criterion()).await.unwrap();
        let (writer, _stats, task) = store.spawn_writer(4);
        for id in [good, bad] {
            writer
                .send(Write::Result {
                    run_id: id,
                    result_json: EMPTY_CALIBRATION.into(),
                })
                .await
                .unwrap();
        }
        writer.flush().await.unwrap();
        // What a version whose result this one cannot read leaves (a member's type changed).
        raw(
            &store,
            "UPDATE results SET result_json = json_set(result_json, '$.accelerometers', 'three') \
             WHERE run_id = ?",
            "UPDATE results SET result_json = \
             jsonb_set(result_json::jsonb, '{accelerometers}', '\"three\"')::text WHERE run_id = $1",
            bad,
        )
        .await;
        for _ in 0..2 {
            let all = store
                .runs(None, None)
                .await
                .expect("the list survives an unreadable result");
            assert_eq!(
                all.iter().map(|r| r.id).collect::<Vec<_>>(),
                vec![bad, good]
            );
            assert!(all[0].result.is_none(), "listed without its result");
            assert!(all[1].result.is_some(), "the other run keeps its result");
        }
        // Logged once, however often the list is read.
        assert_eq!(
            *store.unreadable_logged.lock().unwrap(),
            std::collections::BTreeSet::from([bad])
        );
        let e = store.result(bad).await.expect_err("reading it fails");
        assert!(
            matches!(e, StorageError::UnreadableResult { run, .. } if run == bad),
            "{e:?}"
        );
        let words = e.to_string();
        assert!(
            words.starts_with(&format!(
                "run {bad}: the stored lever-arm result does not decode at `accelerometers`: \
                 invalid type: string \"three\""
            )),
            "{words}"
        );
        assert!(store.result(good).await.unwrap().is_some());
        drop(writer);
        task.await.unwrap();
    }

    #[tokio::test]
    async fn stored_json_this_version_cannot_read_is_absent_not_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let store = temp_store(&dir).await;
        let id = store.create_run(&new_run()).await.unwrap();
        let set = "UPDATE runs SET plan_json = '{\"future\": 1}', imu_json = 'not json', \
             station_json = '[]', acceptance_json = '{}' WHERE id = ";
        raw(&store, &format!("{set}?"), &format!("{set}$1"), id).await;
        let row = store.run(id).await.unwrap().unwrap();
        assert_eq!((row.plan, row.imu), (None, None));
        assert_eq!(row.station, Default::default());
        let d = store.run_detail(id).await.unwrap().unwrap();
        assert_eq!(d.metadata.acceptance, None);
    }
}
