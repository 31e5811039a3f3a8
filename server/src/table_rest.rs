//! A table found moving with no run of this station's own is brought to rest
//! (issue 19): at start-up (a station killed mid-spin leaves the controller spinning)
//! and whenever the table link comes back after a loss (the run that drove it has
//! failed; nothing of this station drives the table any more).
//!
//! The check holds the run slot ([`crate::run::RunManager::when_idle`]) so no run starts
//! meanwhile: each axis's `VEL?` and `STAT?` are read, and if any axis moves (the
//! moving bit, or a rate of at least [`MOVING_DPS`]) `STOP ALL` is sent (`ABORT` if that
//! fails). It is logged (a `tracing` warning), written as a `table` event on the runs
//! this start marked `interrupted`, and shown in `GET /api/station` as
//! `table.found_moving` (the latest such stop since the station started).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Serialize;
use table_driver::table::{Axis, AxisSel, TableError, TableHandle};
use utoipa::ToSchema;

use crate::AppState;
use crate::storage::Write;

/// A rate this large (deg/s) is motion, whatever the status bits say.
pub const MOVING_DPS: f64 = 0.01;

/// How long a check waits for a run that is still ending (its link lost) to let go.
const ENDING_WAIT: Duration = Duration::from_secs(15);

/// `table.found_moving` in `GET /api/station`: the table was found moving with no run
/// of this station's own, and stopped.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct FoundMoving {
    /// What moved and what the station did, in words.
    pub message: String,
    /// The table connection it was found on (1: the first since start-up).
    pub link: u64,
    /// The axes found moving (controller axes 1..3).
    pub axes: Vec<u8>,
    /// Whether the stop was accepted (`STOP ALL`, or `ABORT` after it failed).
    pub stopped: bool,
    /// The runs this start marked `interrupted`, whose log records the stop.
    pub interrupted_runs: Vec<String>,
}

/// The latest [`FoundMoving`] (cheap to clone; in [`AppState`]).
#[derive(Debug, Clone, Default)]
pub struct TableRest {
    last: Arc<Mutex<Option<FoundMoving>>>,
}

impl TableRest {
    /// The latest stop of a table found moving, if any since start-up.
    pub fn last(&self) -> Option<FoundMoving> {
        self.last.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    fn set(&self, f: FoundMoving) {
        *self.last.lock().unwrap_or_else(|e| e.into_inner()) = Some(f);
    }
}

/// One axis found moving.
struct Moving {
    axis: Axis,
    rate_dps: f64,
    words: String,
}

/// Reads every axis; the ones that move.
async fn moving_axes(table: &TableHandle) -> Result<Vec<Moving>, TableError> {
    let mut out = Vec::new();
    for a in Axis::ALL {
        let rate = table.rate(a).await?;
        let st = table.status(a).await?;
        if st.moving() || rate.abs() >= MOVING_DPS {
            let mode = table
                .snapshot()
                .axes
                .get(a.index())
                .and_then(|s| s.mode)
                .map(|m| format!(", {} mode", m.as_str()))
                .unwrap_or_default();
            out.push(Moving {
                axis: a,
                rate_dps: rate,
                words: format!("axis {} at {rate:.3} °/s{mode}", a.number()),
            });
        }
    }
    Ok(out)
}

/// `STOP ALL`, else `ABORT`; the words of what was done.
async fn stop_all(table: &TableHandle) -> (bool, String) {
    let t = Duration::from_secs(5);
    match tokio::time::timeout(t, table.stop(AxisSel::All)).await {
        Ok(Ok(())) => (true, "STOP ALL sent".into()),
        other => {
            let why = match other {
                Ok(Err(e)) => e.to_string(),
                _ => "no reply within 5 s".into(),
            };
            match tokio::time::timeout(t, table.abort()).await {
                Ok(Ok(())) => (true, format!("STOP ALL failed ({why}); ABORT sent")),
                Ok(Err(e)) => (false, format!("STOP ALL failed ({why}); ABORT failed: {e}")),
                Err(_) => (
                    false,
                    format!("STOP ALL failed ({why}); ABORT got no reply"),
                ),
            }
        }
    }
}

/// Checks the table now and stops it if it moves while no run is active. `when` is
/// "at start-up" or "after the table link came back"; `interrupted` the runs this
/// start marked `interrupted` (they get the event). Returns what was found, if anything
/// moved.
pub async fn bring_to_rest(
    state: &AppState,
    when: &str,
    interrupted: &[i64],
) -> Option<FoundMoving> {
    let table = state.devices.table.clone();
    if !table.is_connected() {
        return None;
    }
    let link = table.snapshot().link;
    let started = tokio::time::Instant::now();
    let checked = loop {
        let check = async {
            // A reply the line still held from before (a protocol error) or a slow
            // controller: read again, a few times.
            let mut moving = moving_axes(&table).await;
            for _ in 0..4 {
                if matches!(
                    moving,
                    Err(TableError::Protocol(_) | TableError::Timeout { .. })
                ) {
                    tokio::time::sleep(Duration::from_millis(300)).await;
                    moving = moving_axes(&table).await;
                }
            }
            let moving = moving?;
            if moving.is_empty() {
                return Ok(None);
            }
            // Stop first, then tell.
            let (stopped, did) = stop_all(&table).await;
            Ok::<_, TableError>(Some((moving, stopped, did)))
        };
        match state.runs.when_idle(check).await {
            Ok(r) => break r,
            // A run still ending (its link lost, its task stopping): wait for it, up
            // to a bound; a run started since is this station's own.
            Err(id) if started.elapsed() < ENDING_WAIT => {
                tracing::debug!(run = id, "table check waits for the run to end");
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(id) => {
                tracing::info!(
                    run = id,
                    "table check {when} skipped: run {id} is active and drives the table"
                );
                return None;
            }
        }
    };
    let (moving, stopped, did) = match checked {
        Ok(Some(x)) => x,
        Ok(None) => return None,
        Err(e) => {
            tracing::warn!(error = %e, "table check {when}: could not read the axes");
            return None;
        }
    };
    let what: Vec<&str> = moving.iter().map(|m| m.words.as_str()).collect();
    let message = format!(
        "{when} the table was found moving with no run of this station ({}): {did}",
        what.join("; ")
    );
    tracing::warn!(
        link,
        axes = ?moving.iter().map(|m| (m.axis.number(), m.rate_dps)).collect::<Vec<_>>(),
        "{message}"
    );
    for &id in interrupted {
        let _ = state
            .writer
            .send(Write::Event {
                run_id: id,
                kind: crate::model::EventKind::Table,
                message: message.clone(),
            })
            .await;
    }
    if !interrupted.is_empty() {
        // In the run's log before the station says it is ready.
        let _ = tokio::time::timeout(Duration::from_secs(5), state.writer.flush()).await;
    }
    let found = FoundMoving {
        message,
        link,
        axes: moving.iter().map(|m| m.axis.number()).collect(),
        stopped,
        interrupted_runs: interrupted.iter().map(|id| id.to_string()).collect(),
    };
    state.table_rest.set(found.clone());
    Some(found)
}

/// Watches the table link: each new connection after `checked_link` is checked
/// ([`bring_to_rest`] "after the table link came back"); `interrupted` are the runs
/// this start marked `interrupted` when the table was not connected at start-up (the
/// first connection's stop goes into their log). Ends on shutdown.
pub async fn watch_links(state: AppState, mut checked_link: u64, mut interrupted: Vec<i64>) {
    let mut rx = state.devices.table.subscribe();
    loop {
        tokio::select! {
            r = rx.changed() => if r.is_err() { return },
            _ = state.shutdown.cancelled() => return,
        }
        let (connected, link) = {
            let s = rx.borrow_and_update();
            (s.connected, s.link)
        };
        if connected && link != checked_link {
            checked_link = link;
            let when = if link == 1 {
                "when the table first connected"
            } else {
                "after the table link came back"
            };
            bring_to_rest(&state, when, &std::mem::take(&mut interrupted)).await;
        }
    }
}
