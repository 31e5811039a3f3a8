//! The PostgreSQL side of the writer task ([`crate::storage::writer`]): its own
//! connection (opened on demand, closed after a failure: a database that went away is
//! reconnected to by the next batch) and the SQL of a batch and of a resume's
//! reopening, as SQLite's (`sqlite/writer.rs`). Stations of a lab each have their own
//! writer; their batches touch only their own runs' rows, so they never wait on each
//! other.

use std::collections::HashMap;
use std::time::Duration;

use sqlx::postgres::PgConnectOptions;
use sqlx::{ConnectOptions, Connection, PgConnection};

use super::{fault_reason, is_transient, samples, steps};
use crate::model::RunState;
use crate::storage::chunks::Hints;
use crate::storage::rows::Reopened;
use crate::storage::writer::{Fault, SampleOf, Write};
use crate::storage::{Result, StorageError};

/// How long the writer waits to connect before the batch fails (and is retried).
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

pub(crate) struct PgTarget {
    options: PgConnectOptions,
    conn: Option<PgConnection>,
    /// Each run's chunk hints (its IMU conversions, which never change), read once.
    hints: HashMap<i64, Hints>,
}

impl PgTarget {
    pub(crate) fn new(options: &PgConnectOptions) -> PgTarget {
        PgTarget {
            options: options.clone(),
            conn: None,
            hints: HashMap::new(),
        }
    }

    async fn connection(&mut self) -> Result<&mut PgConnection, String> {
        if self.conn.is_none() {
            let c = match tokio::time::timeout(CONNECT_TIMEOUT, self.options.connect()).await {
                Ok(c) => c.map_err(|e| fault_reason(&StorageError::Db(e)))?,
                Err(_) => return Err(fault_reason(&StorageError::Db(sqlx::Error::PoolTimedOut))),
            };
            self.conn = Some(c);
        }
        Ok(self.conn.as_mut().expect("connected"))
    }

    pub(crate) async fn close(&mut self) {
        if let Some(c) = self.conn.take() {
            let _ = tokio::time::timeout(Duration::from_secs(2), c.close()).await;
        }
    }

    pub(crate) async fn write_batch(
        &mut self,
        retry: &[Write],
        rows: &[SampleOf],
        ops: &[Write],
        attempts: &mut HashMap<i64, i64>,
    ) -> Result<(), (String, Fault)> {
        let mut hints = std::mem::take(&mut self.hints);
        let conn = match self.connection().await {
            Ok(c) => c,
            Err(e) => {
                self.hints = hints;
                return Err((e, Fault::Transient));
            }
        };
        let r = write_batch(conn, retry, rows, ops, attempts, &mut hints).await;
        self.hints = hints;
        if let Err(e) = r {
            // The connection may be left in any state (a transaction half rolled back,
            // a lock held): close it, a new one takes the next batch.
            self.close().await;
            let kind = if is_transient(&e) {
                Fault::Transient
            } else {
                Fault::Refused
            };
            return Err((fault_reason(&e), kind));
        }
        Ok(())
    }

    pub(crate) async fn reopen(
        &mut self,
        run_id: i64,
        positions: &[i64],
    ) -> Result<Reopened, String> {
        let conn = self.connection().await?;
        let r = reopen_in(conn, run_id, positions).await;
        if r.is_err() {
            self.close().await;
        }
        r.map_err(|e| fault_reason(&e))
    }
}

async fn reopen_in(conn: &mut PgConnection, run_id: i64, positions: &[i64]) -> Result<Reopened> {
    let mut tx = conn.begin().await?;
    let mut reopened = Vec::with_capacity(positions.len());
    for &p in positions {
        reopened.push((p, steps::reopen_position(&mut *tx, run_id, p).await?));
    }
    let row: (i64,) =
        sqlx::query_as("UPDATE runs SET attempt = attempt + 1 WHERE id = $1 RETURNING attempt")
            .bind(run_id)
            .fetch_one(&mut *tx)
            .await?;
    tx.commit().await?;
    Ok(Reopened {
        attempt: row.0,
        positions: reopened,
    })
}

async fn write_batch(
    conn: &mut PgConnection,
    retry: &[Write],
    rows: &[SampleOf],
    ops: &[Write],
    attempts: &mut HashMap<i64, i64>,
    hints: &mut HashMap<i64, Hints>,
) -> Result<()> {
    let mut tx = conn.begin().await?;
    match fill_batch(&mut tx, retry, rows, ops, attempts, hints).await {
        Ok(()) => {
            tx.commit().await?;
            Ok(())
        }
        Err(e) => {
            let _ = tx.rollback().await;
            Err(e)
        }
    }
}

async fn fill_batch(
    conn: &mut PgConnection,
    retry: &[Write],
    rows: &[SampleOf],
    ops: &[Write],
    attempts: &mut HashMap<i64, i64>,
    hints: &mut HashMap<i64, Hints>,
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
            let a: Option<(i64,)> = sqlx::query_as("SELECT attempt FROM runs WHERE id = $1")
                .bind(run_id)
                .fetch_optional(&mut *conn)
                .await?;
            attempts.insert(*run_id, a.map_or(1, |a| a.0));
        }
    }
    samples::insert_rows(&mut *conn, rows, attempts, hints).await?;
    for (run_id, n) in &per_run {
        sqlx::query("UPDATE runs SET samples_logged = samples_logged + $1 WHERE id = $2")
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

async fn apply(conn: &mut PgConnection, op: &Write) -> Result<()> {
    match op {
        Write::StepRunning { run_id, index } => {
            sqlx::query("UPDATE steps SET state = 'running' WHERE run_id = $1 AND idx = $2")
                .bind(run_id)
                .bind(index)
                .execute(&mut *conn)
                .await?;
        }
        Write::StepDone { run_id, step } => {
            let stats_json = serde_json::to_string(&step.stats)?;
            sqlx::query(
                "UPDATE steps SET state = 'done', first_index = $1, last_index = $2, samples = $3, \
                 lost = $4, stats_json = $5, finished_at = station_now(), \
                 attempt = (SELECT attempt FROM runs WHERE id = steps.run_id) \
                 WHERE run_id = $6 AND idx = $7",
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
            sqlx::query("INSERT INTO events (run_id, kind, message) VALUES ($1, $2, $3)")
                .bind(run_id)
                .bind(kind.as_str())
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
                "UPDATE runs SET state = $1, error = $2, \
                 started_at = CASE WHEN $3 THEN station_now() ELSE started_at END, \
                 finished_at = CASE WHEN $4 THEN station_now() ELSE NULL END \
                 WHERE id = $5",
            )
            .bind(state.as_str())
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
                    "UPDATE steps SET state = 'pending' WHERE run_id = $1 AND state = 'running'",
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
            sqlx::query(
                "INSERT INTO results (run_id, result_json) VALUES ($1, $2) \
                 ON CONFLICT (run_id) DO UPDATE SET result_json = EXCLUDED.result_json, \
                 created_at = EXCLUDED.created_at",
            )
            .bind(run_id)
            .bind(result_json)
            .execute(&mut *conn)
            .await?;
        }
        Write::Samples { .. } | Write::Flush(_) | Write::Reopen { .. } => {}
    }
    Ok(())
}
