//! The `steps` table: a run's steps in order, and a resume's reopening of a position
//! (the other step writes are the writer's, `writer.rs`).

use sqlx::{FromRow, SqlitePool};

use crate::model::{StepKind, StepRow, StepState};
use crate::storage::Result;

/// A step as stored: [`StepRow`] with its statistics still JSON.
#[derive(FromRow)]
struct StoredStep {
    idx: i64,
    position: i64,
    gamma_deg: f64,
    beta_deg: f64,
    #[sqlx(try_from = "String")]
    kind: StepKind,
    azimuth_deg: Option<f64>,
    #[sqlx(try_from = "String")]
    state: StepState,
    first_index: Option<i64>,
    last_index: Option<i64>,
    samples: i64,
    lost: i64,
    stats_json: Option<String>,
}

impl StoredStep {
    fn decode(self, run_id: i64) -> StepRow {
        // A statistics record this version cannot read counts as absent (the step is
        // shown; a solve names it as lacking statistics).
        let stats = self.stats_json.as_deref().and_then(|j| {
            serde_json::from_str(j)
                .inspect_err(|e| {
                    tracing::warn!(run = run_id, step = self.idx, error = %e, "unreadable step statistics")
                })
                .ok()
        });
        StepRow {
            index: self.idx,
            position: self.position,
            gamma_deg: self.gamma_deg,
            beta_deg: self.beta_deg,
            kind: self.kind,
            azimuth_deg: self.azimuth_deg,
            state: self.state,
            first_index: self.first_index,
            last_index: self.last_index,
            samples: self.samples,
            lost: self.lost,
            stats,
        }
    }
}

pub async fn steps(pool: &SqlitePool, run_id: i64) -> Result<Vec<StepRow>> {
    let rows = sqlx::query_as::<_, StoredStep>(
        "SELECT idx, position, gamma_deg, beta_deg, kind, azimuth_deg, state, first_index, \
         last_index, samples, lost, stats_json FROM steps WHERE run_id = ? ORDER BY idx",
    )
    .bind(run_id)
    .fetch_all(pool)
    .await?;
    Ok(rows.into_iter().map(|r| r.decode(run_id)).collect())
}

/// Sets every step of `position` back to `pending` (window and statistics cleared) so a
/// resumed run measures the whole position again; its logged samples stay. Returns the
/// number of steps that had been done.
pub async fn reopen_position<'e>(
    ex: impl sqlx::SqliteExecutor<'e>,
    run_id: i64,
    position: i64,
) -> Result<u64> {
    let r = sqlx::query(
        "UPDATE steps SET state = 'pending', first_index = NULL, last_index = NULL, \
         samples = 0, lost = 0, stats_json = NULL, finished_at = NULL, attempt = NULL \
         WHERE run_id = ? AND position = ? AND state = 'done'",
    )
    .bind(run_id)
    .bind(position)
    .execute(ex)
    .await?;
    Ok(r.rows_affected())
}
