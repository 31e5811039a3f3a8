//! Giving a deleted run's space back to the file system: [`prepare`] puts the database
//! in incremental auto-vacuum mode at start-up, [`reclaim`] frees pages in short steps.

use sqlx::SqlitePool;

use crate::storage::Result;

/// Pages freed per `incremental_vacuum` statement: each is a short write (4 KiB pages),
/// so an active run's writer is never held up for long.
const VACUUM_PAGES: i64 = 4096;
/// `PRAGMA auto_vacuum` value of incremental mode.
const INCREMENTAL: i64 = 2;

/// Puts the database in incremental auto-vacuum mode, so deleting a run can free its
/// pages in short steps (`PRAGMA incremental_vacuum`) without a full VACUUM holding the
/// file while a run writes. Switching an existing file takes one VACUUM, done here at
/// start-up, once (a migration cannot: VACUUM refuses to run inside its transaction).
pub async fn prepare(pool: &SqlitePool) -> Result<()> {
    let mut conn = pool.acquire().await?;
    let (mode,): (i64,) = sqlx::query_as("PRAGMA auto_vacuum")
        .fetch_one(&mut *conn)
        .await?;
    if mode != INCREMENTAL {
        tracing::info!("switching the database to incremental auto-vacuum (one VACUUM)");
        sqlx::query("PRAGMA auto_vacuum = INCREMENTAL")
            .execute(&mut *conn)
            .await?;
        sqlx::query("VACUUM").execute(&mut *conn).await?;
    }
    Ok(())
}

/// Gives free pages back to the file system: incremental vacuum in short steps, then
/// a WAL checkpoint that truncates the log. Returns the freed page count.
pub async fn reclaim(pool: &SqlitePool) -> Result<i64> {
    let mut conn = pool.acquire().await?;
    let (mode,): (i64,) = sqlx::query_as("PRAGMA auto_vacuum")
        .fetch_one(&mut *conn)
        .await?;
    let mut freed = 0;
    if mode == INCREMENTAL {
        loop {
            let (before,): (i64,) = sqlx::query_as("PRAGMA freelist_count")
                .fetch_one(&mut *conn)
                .await?;
            if before == 0 {
                break;
            }
            sqlx::query(&format!("PRAGMA incremental_vacuum({VACUUM_PAGES})"))
                .execute(&mut *conn)
                .await?;
            let (after,): (i64,) = sqlx::query_as("PRAGMA freelist_count")
                .fetch_one(&mut *conn)
                .await?;
            freed += before - after;
            if after >= before {
                break;
            }
        }
    } else {
        // A database [`prepare`] could not convert at start-up (e.g. no room for the
        // VACUUM's copy then): a full VACUUM, which also converts it.
        sqlx::query("PRAGMA auto_vacuum = INCREMENTAL")
            .execute(&mut *conn)
            .await?;
        sqlx::query("VACUUM").execute(&mut *conn).await?;
    }
    sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
        .execute(&mut *conn)
        .await?;
    Ok(freed)
}
