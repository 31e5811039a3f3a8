//! The PostgreSQL engine (service-contract.md "A lab of stations: PostgreSQL"): one
//! database shared by the stations of a lab, `--db postgres://USER:PASS@HOST:PORT/DB`.
//! Opening it creates the database when it does not exist (through the server's
//! `postgres` maintenance database) and migrates it (`migrations/postgres/`; sqlx holds
//! an advisory lock while it migrates, so stations starting together migrate once).
//! A pool of read connections, the writer's own connection ([`writer::PgTarget`]), and
//! the SQL by table or concern as SQLite's: [`runs`], [`steps`], [`samples`] (the same
//! compact chunks, as `bytea`), [`events`], [`units`], [`ledger`], and [`lock`] (one
//! running station per station id: an advisory lock on a connection of its own).

pub mod events;
pub mod ledger;
pub mod lock;
pub mod runs;
pub mod samples;
pub mod steps;
pub mod units;
pub(crate) mod writer;

use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use sqlx::postgres::{PgConnectOptions, PgPoolOptions};
use sqlx::{ConnectOptions, Connection, PgPool};

use super::{Result, StorageError};

/// Read connections of the pool.
const POOL_CONNECTIONS: u32 = 4;
/// How long a request waits for a pooled connection (or a new one) before it fails: a
/// database that does not answer is named within this, never waited on for ever.
const ACQUIRE_TIMEOUT: Duration = Duration::from_secs(10);

/// An open PostgreSQL database.
#[derive(Debug, Clone)]
pub struct PgDb {
    pub(crate) pool: PgPool,
    /// How to connect (boxed in an `Arc`: it is large, and every clone shares it).
    pub(crate) options: Arc<PgConnectOptions>,
    /// The connection holding this station's id ([`lock`]), once taken.
    pub(crate) station: Arc<tokio::sync::Mutex<Option<lock::StationLock>>>,
    /// The task keeping it ([`lock::keep`]), stopped on close.
    pub(crate) keeper: Arc<std::sync::Mutex<Option<tokio::task::JoinHandle<()>>>>,
    /// Why the database does not answer now (`None`: it does), as [`lock::keep`] last
    /// found.
    unreachable: Arc<std::sync::Mutex<Option<String>>>,
}

/// Whether `url` names a PostgreSQL database.
pub fn is_postgres_url(url: &str) -> bool {
    url.starts_with("postgres://") || url.starts_with("postgresql://")
}

/// `url` with its password (if any) replaced by `***`, for logs and errors.
pub fn redacted(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let authority = &rest[..rest.find(['/', '?']).unwrap_or(rest.len())];
    match authority.rfind('@').map(|at| (&rest[..at], &rest[at..])) {
        Some((userinfo, host)) if userinfo.contains(':') => {
            let user = userinfo.split(':').next().unwrap_or_default();
            format!("{scheme}://{user}:***{host}")
        }
        _ => url.to_string(),
    }
}

impl PgDb {
    /// Connects, creating the database if it does not exist, and migrates it.
    pub async fn open(url: &str) -> Result<PgDb> {
        let options = PgConnectOptions::from_str(url)?;
        create_if_missing(&options).await?;
        let pool = PgPoolOptions::new()
            .max_connections(POOL_CONNECTIONS)
            .acquire_timeout(ACQUIRE_TIMEOUT)
            .connect_with(options.clone())
            .await?;
        sqlx::migrate!("../migrations/postgres").run(&pool).await?;
        Ok(PgDb {
            pool,
            options: Arc::new(options),
            station: Arc::default(),
            keeper: Arc::default(),
            unreachable: Arc::default(),
        })
    }

    /// Why the database does not answer now; `None` when it does.
    pub fn unreachable(&self) -> Option<String> {
        self.unreachable
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    pub(crate) fn mark_unreachable(&self, reason: String) {
        let mut u = self.unreachable.lock().unwrap_or_else(|e| e.into_inner());
        if u.as_deref() != Some(reason.as_str()) {
            tracing::error!(reason = %reason, "the lab database does not answer");
            *u = Some(reason);
        }
    }

    pub(crate) fn mark_reachable(&self) {
        let mut u = self.unreachable.lock().unwrap_or_else(|e| e.into_inner());
        if u.take().is_some() {
            tracing::info!("the lab database answers again; this station's id is held again");
        }
    }

    pub(crate) fn writer_target(&self) -> writer::PgTarget {
        writer::PgTarget::new(&self.options)
    }

    /// Closes the pool and lets go of the station id.
    pub async fn close(&self) {
        if let Some(keeper) = self.keeper.lock().unwrap_or_else(|e| e.into_inner()).take() {
            keeper.abort();
        }
        if let Some(held) = self.station.lock().await.take() {
            held.release().await;
        }
        self.pool.close().await;
    }
}

/// Creates the database `options` names when the server does not have it, connected
/// to the server's `postgres` maintenance database. Two stations creating it at once:
/// the second finds it made.
async fn create_if_missing(options: &PgConnectOptions) -> Result<()> {
    let Some(name) = options.get_database().map(str::to_string) else {
        return Ok(()); // The user's own database, which the server's setup makes.
    };
    let mut conn = match options.clone().database("postgres").connect().await {
        Ok(c) => c,
        // No maintenance database to reach (or no right to): the database itself may
        // exist all the same; connecting to it next says what is wrong if not.
        Err(sqlx::Error::Database(e)) => {
            tracing::debug!(error = %e, "the maintenance database is not reachable");
            return Ok(());
        }
        Err(e) => return Err(e.into()),
    };
    let exists: Option<(i32,)> = sqlx::query_as("SELECT 1 FROM pg_database WHERE datname = $1")
        .bind(&name)
        .fetch_optional(&mut conn)
        .await?;
    if exists.is_none() {
        let create = format!("CREATE DATABASE \"{}\"", name.replace('"', "\"\""));
        match sqlx::raw_sql(&create).execute(&mut conn).await {
            Ok(_) => tracing::info!(database = %name, "lab database created"),
            // 42P04 duplicate_database; 23505 when the two creations race in the catalog.
            Err(sqlx::Error::Database(e))
                if matches!(e.code().as_deref(), Some("42P04" | "23505")) => {}
            Err(e) => return Err(e.into()),
        }
    }
    let _ = conn.close().await;
    Ok(())
}

/// Whether a failed batch may succeed later unchanged: the connection or the server
/// (SQLSTATE classes 08 connection exception, 53 insufficient resources, 57P operator
/// intervention such as a restart; serialization failures and deadlocks), as opposed
/// to a write the database refuses (a constraint), which is never retried.
pub(crate) fn is_transient(e: &StorageError) -> bool {
    match e {
        StorageError::Db(sqlx::Error::Database(d)) => d.code().is_some_and(|c| {
            c.starts_with("08")
                || c.starts_with("53")
                || c.starts_with("57P")
                || c == "40001"
                || c == "40P01"
        }),
        StorageError::Db(
            sqlx::Error::Io(_)
            | sqlx::Error::Tls(_)
            | sqlx::Error::Protocol(_)
            | sqlx::Error::PoolTimedOut
            | sqlx::Error::PoolClosed
            | sqlx::Error::WorkerCrashed,
        ) => true,
        StorageError::Db(_) => false,
        _ => true,
    }
}

/// The words of a storage error for the run's `error`.
pub(crate) fn fault_reason(e: &StorageError) -> String {
    match e {
        StorageError::Db(sqlx::Error::Database(d)) => format!("the lab database: {}", d.message()),
        StorageError::Db(sqlx::Error::Io(io)) => {
            format!("the lab database is unreachable: {io}")
        }
        StorageError::Db(sqlx::Error::PoolTimedOut) => {
            "the lab database is unreachable: no connection within 10 s".into()
        }
        other => format!("the lab database: {other}"),
    }
}
