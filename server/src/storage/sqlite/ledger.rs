//! The record's tables (migration 0006): issued documents, the audit log, retired runs
//! and the run fields a certificate states (ambient temperature, approver). An issued
//! document is only ever inserted, never updated or deleted.

use sqlx::SqlitePool;

use crate::storage::Result;
use crate::storage::rows::{AuditEntry, IssuedRow, NewAudit, NewIssued, RunFields};
use crate::storage::stored::{
    AUDIT_COLUMNS, FIELD_COLUMNS, ISSUED_COLUMNS, StoredAudit, StoredFields, StoredIssued,
};

/// Every document issued for run `id`, the first one first.
pub async fn issued(pool: &SqlitePool, run_id: i64) -> Result<Vec<IssuedRow>> {
    let rows: Vec<StoredIssued> = sqlx::query_as(&format!(
        "SELECT {ISSUED_COLUMNS} FROM certificates WHERE run_id = ? ORDER BY amendment"
    ))
    .bind(run_id)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(StoredIssued::decode).collect())
}

/// The PDF of run `id`'s document `amendment` (0: the one first issued).
pub async fn pdf(pool: &SqlitePool, run_id: i64, amendment: i64) -> Result<Option<Vec<u8>>> {
    let row: Option<(Vec<u8>,)> =
        sqlx::query_as("SELECT pdf FROM certificates WHERE run_id = ? AND amendment = ?")
            .bind(run_id)
            .bind(amendment)
            .fetch_optional(pool)
            .await?;
    Ok(row.map(|r| r.0))
}

/// The next sequence number of `station` (1 for its first document).
pub async fn next_sequence(pool: &SqlitePool, station: &str) -> Result<i64> {
    let (n,): (i64,) =
        sqlx::query_as("SELECT COALESCE(MAX(sequence), 0) + 1 FROM certificates WHERE station = ?")
            .bind(station)
            .fetch_one(pool)
            .await?;
    Ok(n)
}

pub async fn insert_issued(pool: &SqlitePool, d: &NewIssued<'_>) -> Result<()> {
    sqlx::query(
        "INSERT INTO certificates (run_id, station, sequence, number, kind, amendment, amends, \
         reason, approver, sha256, pdf, issued_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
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
pub async fn citing(pool: &SqlitePool, noise_id: i64) -> Result<Vec<(String, i64)>> {
    Ok(sqlx::query_as(
        "SELECT c.number, c.run_id FROM certificates c JOIN runs r ON r.id = c.run_id \
         WHERE c.amendment = 0 AND json_extract(r.station_json, '$.noise.run') = ? \
         ORDER BY c.id",
    )
    .bind(noise_id.to_string())
    .fetch_all(pool)
    .await?)
}

pub async fn run_fields(pool: &SqlitePool, run_id: i64) -> Result<RunFields> {
    let row: Option<StoredFields> =
        sqlx::query_as(&format!("SELECT {FIELD_COLUMNS} FROM runs WHERE id = ?"))
            .bind(run_id)
            .fetch_optional(pool)
            .await?;
    Ok(row.map(StoredFields::decode).unwrap_or_default())
}

/// Retires run `id` (hidden from listings, kept whole); false when it already was.
pub async fn retire(pool: &SqlitePool, run_id: i64, at: &str, reason: &str) -> Result<bool> {
    let r = sqlx::query(
        "UPDATE runs SET retired_at = ?, retired_reason = ? WHERE id = ? AND retired_at IS NULL",
    )
    .bind(at)
    .bind(reason)
    .bind(run_id)
    .execute(pool)
    .await?;
    Ok(r.rows_affected() > 0)
}

pub async fn insert_audit(pool: &SqlitePool, e: &NewAudit) -> Result<()> {
    sqlx::query(
        "INSERT INTO audit (at, who, method, path, status, run_id, reason, detail) \
         VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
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
pub async fn audit(pool: &SqlitePool, before: Option<i64>, limit: i64) -> Result<Vec<AuditEntry>> {
    let rows: Vec<StoredAudit> = sqlx::query_as(&format!(
        "SELECT {AUDIT_COLUMNS} FROM audit WHERE id < ? ORDER BY id DESC LIMIT ?"
    ))
    .bind(before.unwrap_or(i64::MAX))
    .bind(limit)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(StoredAudit::decode).collect())
}
