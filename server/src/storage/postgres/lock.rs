//! One running station per station id on a lab database (service-contract.md "A lab
//! of stations: PostgreSQL"): a session advisory lock, `pg_try_advisory_lock`, taken at
//! start-up on a connection of its own and held for the station's life. A second
//! station with the same id finds it held and exits at once, naming the id and the
//! connection that holds it; stations with other ids are not touched (the lock guards
//! nothing they write). The server releases the lock when the connection ends, however
//! the station ends (SIGKILL included): nothing stale is left behind.
//!
//! Each id's lock key is its row's in `stations` (created on first use), so two ids
//! never share a key; the two-key form keeps the station locks apart from the
//! single-key lock sqlx takes while it migrates.
//!
//! [`keep`] watches that connection for the station's life: it is how the station
//! learns that the lab database went away (`GET /api/station` names it unreachable)
//! and came back, and it takes the id again after the server restarted (a restart
//! releases every advisory lock).

use std::time::Duration;

use sqlx::postgres::PgConnectOptions;
use sqlx::{ConnectOptions, Connection, PgConnection};

use super::{PgDb, fault_reason};
use crate::storage::{Result, StorageError};

/// How often [`keep`] asks the database, and how long it waits for an answer.
const CHECK_EVERY: Duration = Duration::from_secs(2);
const CHECK_TIMEOUT: Duration = Duration::from_secs(5);

/// The first key of every station lock (`pg_try_advisory_lock(STATION_LOCKS, key)`).
const STATION_LOCKS: i32 = 0x5354_4e31; // "STN1"

/// The connection holding a station id.
#[derive(Debug)]
pub struct StationLock {
    conn: PgConnection,
}

impl StationLock {
    /// Takes station `station`'s lock; [`StorageError::StationHeld`] when a running
    /// station holds it.
    pub async fn take(options: &PgConnectOptions, station: &str) -> Result<StationLock> {
        let name = format!(
            "station {station} (pid {} on {})",
            std::process::id(),
            host_name()
        );
        let mut conn = options.clone().application_name(&name).connect().await?;
        sqlx::query("INSERT INTO stations (id) VALUES ($1) ON CONFLICT (id) DO NOTHING")
            .bind(station)
            .execute(&mut conn)
            .await?;
        let (key,): (i64,) = sqlx::query_as("SELECT key FROM stations WHERE id = $1")
            .bind(station)
            .fetch_one(&mut conn)
            .await?;
        let key = i32::try_from(key).map_err(|_| {
            StorageError::Fault(format!("station {station:?}: lock key {key} out of range"))
        })?;
        let (got,): (bool,) = sqlx::query_as("SELECT pg_try_advisory_lock($1, $2)")
            .bind(STATION_LOCKS)
            .bind(key)
            .fetch_one(&mut conn)
            .await?;
        if !got {
            let holder = holder(&mut conn, key).await;
            let _ = conn.close().await;
            return Err(StorageError::StationHeld {
                station: station.to_string(),
                holder,
            });
        }
        Ok(StationLock { conn })
    }

    /// Lets go of the id (closing the connection releases the lock).
    pub async fn release(self) {
        let _ = tokio::time::timeout(std::time::Duration::from_secs(2), self.conn.close()).await;
    }
}

/// Who holds lock `key`, in words ("station A (pid 1234 on lab-3) from 10.0.0.7 since
/// …"); empty when the server does not say.
async fn holder(conn: &mut PgConnection, key: i32) -> String {
    let row: std::result::Result<Option<(String, String, String)>, _> = sqlx::query_as(
        "SELECT a.application_name, COALESCE(host(a.client_addr), 'a local socket'), \
         to_char(a.backend_start AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"') \
         FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid \
         WHERE l.locktype = 'advisory' AND l.granted AND l.objsubid = 2 \
         AND l.classid::BIGINT = $1 AND l.objid::BIGINT = $2 LIMIT 1",
    )
    .bind(i64::from(STATION_LOCKS))
    .bind(i64::from(key))
    .fetch_optional(&mut *conn)
    .await;
    match row {
        Ok(Some((name, from, since))) => format!("{name}, connected from {from} since {since}"),
        _ => String::new(),
    }
}

fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "an unknown host".into())
}

/// Keeps station `station`'s id held on `db` while the station runs (spawned by
/// `Store::hold_station`, stopped when the store closes): every [`CHECK_EVERY`] its
/// connection is pinged; when that fails the database is marked unreachable with the
/// reason, and reconnecting (taking the id again) is tried on every tick until the
/// database answers.
pub(crate) async fn keep(db: PgDb, station: String) {
    let mut tick = tokio::time::interval(CHECK_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let mut held = db.station.lock().await;
        let alive = match held.as_mut() {
            Some(h) => matches!(
                tokio::time::timeout(CHECK_TIMEOUT, h.conn.ping()).await,
                Ok(Ok(()))
            ),
            None => false,
        };
        if alive {
            db.mark_reachable();
            continue;
        }
        // The connection is gone (and with it, on the server, the lock): a new one.
        *held = None;
        match tokio::time::timeout(CHECK_TIMEOUT, StationLock::take(&db.options, &station)).await {
            Ok(Ok(h)) => {
                *held = Some(h);
                db.mark_reachable();
            }
            Ok(Err(e @ StorageError::StationHeld { .. })) => db.mark_unreachable(e.to_string()),
            Ok(Err(e)) => db.mark_unreachable(fault_reason(&e)),
            Err(_) => db.mark_unreachable(format!(
                "the lab database is unreachable: no answer within {} s",
                CHECK_TIMEOUT.as_secs()
            )),
        }
    }
}
