//! A run's kind (`lever_arm` | `noise`, migration 0004) and its unit metadata
//! (`unit: {model, serial}`, `operator`, migration 0003): parsing, validation and the SQL
//! that stores and reads them, kept apart from storage.rs's run rows.

use sqlx::SqlitePool;

use crate::api::CreateRun;
use crate::error::ApiError;
use crate::storage;

/// The unit under test, as given with a run (service-contract.md "What a run hands over").
pub use crate::handover::Unit as UnitInfo;

/// What a run stores beside its plan: kind, unit and operator.
#[derive(Debug, Clone, PartialEq)]
pub struct RunMeta {
    pub kind: &'static str,
    pub unit_model: Option<String>,
    pub unit_serial: Option<String>,
    pub operator: Option<String>,
}

fn text(field: &str, v: &Option<String>, max: usize) -> Result<Option<String>, ApiError> {
    match v.as_deref().map(str::trim) {
        None | Some("") => Ok(None),
        Some(s) if s.chars().count() > max => Err(ApiError::invalid(
            field,
            format!("{field} must be at most {max} characters"),
        )),
        Some(s) if s.chars().any(char::is_control) => Err(ApiError::invalid(
            field,
            format!("{field} must not contain control characters"),
        )),
        Some(s) => Ok(Some(s.to_string())),
    }
}

impl RunMeta {
    /// The request's unit and operator (trimmed; empty means absent), kind `lever_arm`.
    pub fn from_request(req: &CreateRun) -> Result<RunMeta, ApiError> {
        let unit = req.unit.clone().unwrap_or_default();
        Ok(RunMeta {
            kind: "lever_arm",
            unit_model: text("unit.model", &unit.model, 200)?,
            unit_serial: text("unit.serial", &unit.serial, 100)?,
            operator: text("operator", &req.operator, 200)?,
        })
    }
}

/// Records kind, unit and operator of a run just inserted.
pub async fn store(
    pool: &SqlitePool,
    id: i64,
    meta: &RunMeta,
) -> Result<(), storage::StorageError> {
    sqlx::query(
        "UPDATE runs SET kind = ?, unit_model = ?, unit_serial = ?, operator = ? WHERE id = ?",
    )
    .bind(meta.kind)
    .bind(&meta.unit_model)
    .bind(&meta.unit_serial)
    .bind(&meta.operator)
    .bind(id)
    .execute(pool)
    .await?;
    Ok(())
}

/// The run's kind (`lever_arm` for a run unknown here, as every run before 0004).
pub async fn kind(pool: &SqlitePool, id: i64) -> Result<String, storage::StorageError> {
    let row: Option<(String,)> = sqlx::query_as("SELECT kind FROM runs WHERE id = ?")
        .bind(id)
        .fetch_optional(pool)
        .await?;
    Ok(row.map_or_else(|| "lever_arm".to_string(), |r| r.0))
}

/// Every run's kind, by id (for the runs list).
pub async fn kinds(
    pool: &SqlitePool,
) -> Result<std::collections::HashMap<i64, String>, storage::StorageError> {
    let rows: Vec<(i64, String)> = sqlx::query_as("SELECT id, kind FROM runs")
        .fetch_all(pool)
        .await?;
    Ok(rows.into_iter().collect())
}

/// The latest completed noise run of unit `serial`: its id, result JSON and end time.
pub async fn latest_noise_run(
    pool: &SqlitePool,
    serial: &str,
) -> Result<Option<(i64, String, Option<String>)>, storage::StorageError> {
    Ok(sqlx::query_as(
        "SELECT runs.id, results.result_json, runs.finished_at FROM runs \
         JOIN results ON results.run_id = runs.id \
         WHERE runs.kind = 'noise' AND runs.state = 'completed' AND runs.unit_serial = ? \
         ORDER BY runs.id DESC LIMIT 1",
    )
    .bind(serial)
    .fetch_optional(pool)
    .await?)
}
