//! The record's SQL (migration 0006): issued documents, the audit log, retired runs and
//! the run fields a certificate states (ambient temperature, approver).

use sqlx::{FromRow, SqlitePool};

use crate::storage::Result;

/// One issued document (a certificate, a noise report, or an amendment of either).
#[derive(Debug, Clone, FromRow)]
pub struct IssuedRow {
    pub run_id: i64,
    pub number: String,
    pub kind: String,
    pub amendment: i64,
    pub amends: Option<String>,
    pub reason: Option<String>,
    pub approver: Option<String>,
    pub sha256: String,
    pub issued_at: String,
}

const ISSUED_COLUMNS: &str =
    "run_id, number, kind, amendment, amends, reason, approver, sha256, issued_at";

/// Every document issued for run `id`, the first one first.
pub async fn issued(pool: &SqlitePool, run_id: i64) -> Result<Vec<IssuedRow>> {
    Ok(sqlx::query_as(&format!(
        "SELECT {ISSUED_COLUMNS} FROM certificates WHERE run_id = ? ORDER BY amendment"
    ))
    .bind(run_id)
    .fetch_all(pool)
    .await?)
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

/// A document about to be stored.
pub struct NewIssued<'a> {
    pub run_id: i64,
    pub station: &'a str,
    pub sequence: i64,
    pub number: &'a str,
    pub kind: &'a str,
    pub amendment: i64,
    pub amends: Option<&'a str>,
    pub reason: Option<&'a str>,
    pub approver: Option<&'a str>,
    pub sha256: &'a str,
    pub pdf: &'a [u8],
    pub issued_at: &'a str,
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

/// The record's fields of a run.
#[derive(Debug, Clone, Default, FromRow)]
pub struct RunFields {
    pub retired_at: Option<String>,
    pub retired_reason: Option<String>,
    pub ambient_c: Option<f64>,
    pub approver: Option<String>,
}

pub async fn run_fields(pool: &SqlitePool, run_id: i64) -> Result<RunFields> {
    let row: Option<RunFields> = sqlx::query_as(
        "SELECT retired_at, retired_reason, ambient_c, approver FROM runs WHERE id = ?",
    )
    .bind(run_id)
    .fetch_optional(pool)
    .await?;
    Ok(row.unwrap_or_default())
}

/// Stores the ambient temperature and approver given with a new run.
pub async fn set_run_fields(
    pool: &SqlitePool,
    run_id: i64,
    ambient_c: Option<f64>,
    approver: Option<&str>,
) -> Result<()> {
    sqlx::query("UPDATE runs SET ambient_c = ?, approver = ? WHERE id = ?")
        .bind(ambient_c)
        .bind(approver)
        .bind(run_id)
        .execute(pool)
        .await?;
    Ok(())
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

/// The ids of retired runs (left out of listings).
pub async fn retired_ids(pool: &SqlitePool) -> Result<std::collections::HashSet<i64>> {
    let rows: Vec<(i64,)> = sqlx::query_as("SELECT id FROM runs WHERE retired_at IS NOT NULL")
        .fetch_all(pool)
        .await?;
    Ok(rows.into_iter().map(|r| r.0).collect())
}

/// One audit entry.
#[derive(Debug, Clone, FromRow, serde::Serialize, utoipa::ToSchema)]
pub struct AuditEntry {
    pub id: i64,
    /// When the request arrived (UTC, RFC 3339).
    pub at: String,
    /// `token` (the bearer token's holder), `page` (the station's own page, no token)
    /// or `anonymous` (no token, no page: a script, or a token that did not match).
    pub who: String,
    pub method: String,
    pub path: String,
    /// The HTTP status of the answer.
    pub status: i64,
    /// The run the request concerned, when it names one.
    #[serde(serialize_with = "id_text")]
    #[schema(value_type = Option<String>, required = true)]
    pub run: Option<i64>,
    /// The reason given with the request (retire, amendment).
    #[schema(required = true)]
    pub reason: Option<String>,
    /// What the station did, in words (e.g. how many raw samples were deleted).
    #[schema(required = true)]
    pub detail: Option<String>,
}

fn id_text<S: serde::Serializer>(v: &Option<i64>, s: S) -> std::result::Result<S::Ok, S::Error> {
    match v {
        Some(id) => s.serialize_str(&id.to_string()),
        None => s.serialize_none(),
    }
}

/// An audit entry about to be stored.
#[derive(Debug, Clone)]
pub struct NewAudit {
    pub at: String,
    pub who: String,
    pub method: String,
    pub path: String,
    pub status: u16,
    pub run: Option<i64>,
    pub reason: Option<String>,
    pub detail: Option<String>,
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
    Ok(sqlx::query_as(
        "SELECT id, at, who, method, path, status, run_id AS run, reason, detail FROM audit \
         WHERE id < ? ORDER BY id DESC LIMIT ?",
    )
    .bind(before.unwrap_or(i64::MAX))
    .bind(limit)
    .fetch_all(pool)
    .await?)
}
