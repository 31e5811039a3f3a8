//! The SQLite engine: one database file in WAL mode, a pool of kept read connections
//! (WAL lets them read beside the writer), the writer's own connection
//! ([`writer::SqliteTarget`]), and the SQL by table or concern: [`runs`], [`steps`],
//! [`samples`], [`events`], [`units`], [`ledger`], [`space`] (giving space back),
//! [`lock`] (one station per database file).

pub mod events;
pub mod ledger;
pub mod lock;
pub mod runs;
pub mod samples;
pub mod space;
pub mod steps;
pub mod units;
pub(crate) mod writer;

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use sqlx::SqlitePool;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};

use super::{Result, StorageError};

/// Read connections of the pool.
const POOL_CONNECTIONS: u32 = 4;

/// An open SQLite database.
#[derive(Debug, Clone)]
pub struct SqliteDb {
    pub(crate) pool: SqlitePool,
}

impl SqliteDb {
    /// Opens (creating the file and its directory if missing) and migrates the database.
    pub async fn open(url: &str) -> Result<SqliteDb> {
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
        sqlx::migrate!("../migrations/sqlite").run(&pool).await?;
        // One at a time, once the file is in WAL mode (opened together on a new file they
        // race for the journal-mode switch: "database is locked").
        let mut held = Vec::with_capacity(POOL_CONNECTIONS as usize);
        for _ in 0..POOL_CONNECTIONS {
            held.push(pool.acquire().await?);
        }
        drop(held);
        Ok(SqliteDb { pool })
    }

    pub(crate) fn writer_target(&self) -> writer::SqliteTarget {
        writer::SqliteTarget::new(&self.pool.connect_options())
    }
}

pub(crate) fn is_memory(path: &Path) -> bool {
    path.to_str()
        .is_some_and(|p| p == ":memory:" || p.is_empty())
}

/// Whether a failed batch may succeed later unchanged: the disk or the file (full, I/O,
/// read-only, locked, cannot open, gone), as opposed to a write the database refuses
/// (a constraint), which is never retried.
pub(crate) fn is_transient(e: &StorageError) -> bool {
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
pub(crate) fn fault_reason(e: &StorageError) -> String {
    match e {
        StorageError::Db(sqlx::Error::Database(d)) => d.message().to_string(),
        StorageError::Db(sqlx::Error::Io(io)) => format!("I/O error: {io}"),
        other => other.to_string(),
    }
}
