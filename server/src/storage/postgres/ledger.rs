//! The record's tables on PostgreSQL, as SQLite's (`sqlite/ledger.rs`): issued
//! documents (only ever inserted), the audit log, retired runs and the run fields a
//! certificate states. A station's sequence is its own (`UNIQUE (station, sequence)`),
//! so stations of a lab number their certificates side by side.

use sqlx::PgPool;

use crate::storage::Result;
use crate::storage::rows::{AuditEntry, IssuedRow, NewAudit, NewIssued, RunFields};
use crate::storage::stored::{ISSUED_COLUMNS, StoredAudit, StoredFields, StoredIssued};

/// Every document issued for run `id`, the first one first.
pub async fn issued(pool: &PgPool, run_id: i64) -> Result<Vec<IssuedRow>> {
    let rows: Vec<StoredIssued> = sqlx::query_as(&format!(
        "SELECT {ISSUED_COLUMNS} FROM certificates WHERE run_id = $1 ORDER BY amendment"
    ))
    .bind(run_id)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(StoredIssued::decode).collect())
}

/// The PDF of run `id`'s document `amendment` (0: the one first issued).
pub async fn pdf(pool: &PgPool, run_id: i64, amendment: i64) -> Result<Option<Vec<u8>>> {
    let row: Option<(Vec<u8>,)> =
        sqlx::query_as("SELECT pdf FROM certificates WHERE run_id = $1 AND amendment = $2")
            .bind(run_id)
            .bind(amendment)
            .fetch_optional(pool)
            .await?;
    Ok(row.map(|r| r.0))
}

/// The next sequence number of `station` (1 for its first document).
pub async fn next_sequence(pool: &PgPool, station: &str) -> Result<i64> {
    let (n,): (i64,) = sqlx::query_as(
        "SELECT COALESCE(MAX(sequence), 0) + 1 FROM certificates WHERE station = $1",
    )
    .bind(station)
    .fetch_one(pool)
    .await?;
    Ok(n)
}

pub async fn insert_issued(pool: &PgPool, d: &NewIssued<'_>) -> Result<()> {
    sqlx::query(
        "INSERT INTO certificates (run_id, station, sequence, number, kind, amendment, amends, \
         reason, approver, sha256, pdf, issued_at) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)",
    )
    .bind(d.run_id)
    .bind(d.station)
    .bind(d.sequence)
    .bind(d.number)
    .bind(d.kind)
    .bind(d.amendment)
    .bind(d.amends)
    .bind(d.reason)
    .bind(d.approver)
    .bind(d.sha256)
    .bind(d.pdf)
    .bind(d.issued_at)
    .execute(pool)
    .await?;
    Ok(())
}

/// The certificates (first issued) of lever-arm runs solved with noise run `noise_id`'s
/// noise model: `(certificate number, run id)`.
pub async fn citing(pool: &PgPool, noise_id: i64) -> Result<Vec<(String, i64)>> {
    Ok(sqlx::query_as(
        "SELECT c.number, c.run_id FROM certificates c JOIN runs r ON r.id = c.run_id \
         WHERE c.amendment = 0 AND (r.station_json::jsonb -> 'noise' ->> 'run') = $1 \
         ORDER BY c.id",
    )
    .bind(noise_id.to_string())
    .fetch_all(pool)
    .await?)
}

pub async fn run_fields(pool: &PgPool, run_id: i64) -> Result<RunFields> {
    let row: Option<StoredFields> = sqlx::query_as(
        "SELECT retired_at, retired_reason, ambient_c, approver FROM runs WHERE id = $1",
    )
    .bind(run_id)
    .fetch_optional(pool)
    .await?;
    Ok(row.map(StoredFields::decode).unwrap_or_default())
}

/// Retires run `id` (hidden from listings, kept whole); false when it already was.
pub async fn retire(pool: &PgPool, run_id: i64, at: &str, reason: &str) -> Result<bool> {
    let r = sqlx::query(
        "UPDATE runs SET retired_at = $1, retired_reason = $2 \
         WHERE id = $3 AND retired_at IS NULL",
    )
    .bind(at)
    .bind(reason)
    .bind(run_id)
    .execute(pool)
    .await?;
    Ok(r.rows_affected() > 0)
}

pub async fn insert_audit(pool: &PgPool, e: &NewAudit) -> Result<()> {
    sqlx::query(
        "INSERT INTO audit (at, who, method, path, status, run_id, reason, detail) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
    )
    .bind(&e.at)
    .bind(&e.who)
    .bind(&e.method)
    .bind(&e.path)
    .bind(e.status as i64)
    .bind(e.run)
    .bind(e.reason.as_deref())
    .bind(e.detail.as_deref())
    .execute(pool)
    .await?;
    Ok(())
}

/// The audit log, newest first: at most `limit` entries, older than `before` when given.
pub async fn audit(pool: &PgPool, before: Option<i64>, limit: i64) -> Result<Vec<AuditEntry>> {
    let rows: Vec<StoredAudit> = sqlx::query_as(
        "SELECT id, at, who, method, path, status, run_id AS run, reason, detail FROM audit \
         WHERE id < $1 ORDER BY id DESC LIMIT $2",
    )
    .bind(before.unwrap_or(i64::MAX))
    .bind(limit)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(StoredAudit::decode).collect())
}
