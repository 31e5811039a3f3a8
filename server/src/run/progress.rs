//! The active run's live progress (`GET /api/runs/{id}` `progress`, the SSE stream) and
//! the procedures' publisher of it: at most every 100 ms unless forced, the fraction
//! from sample-clock seconds done over planned, the ETA from the wall time so far.

use std::time::{Duration, Instant};

use tokio::sync::watch;

use super::RunState;

/// Live progress of the active run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunProgress {
    pub state: RunState,
    pub fraction: f64,
    /// `position 3/5, azimuth 4/8`, `position 3/5, rotation, 64 revolutions`, `warm-up`,
    /// `solving`…
    pub step: String,
    pub step_index: Option<i64>,
    pub steps_total: i64,
    pub eta_s: Option<f64>,
    pub error: Option<String>,
    /// Samples logged by this run so far (this attempt, for a resumed run).
    pub samples: u64,
}

impl RunProgress {
    /// A run task about to start.
    pub fn starting(state: RunState, steps_total: i64) -> RunProgress {
        RunProgress {
            state,
            fraction: 0.0,
            step: "starting".into(),
            step_index: None,
            steps_total,
            eta_s: None,
            error: None,
            samples: 0,
        }
    }
}

/// Least time between two unforced updates.
const EVERY: Duration = Duration::from_millis(100);

/// A run task's side of its progress.
pub(super) struct Publisher {
    tx: watch::Sender<RunProgress>,
    started: Instant,
    last: Instant,
}

impl Publisher {
    pub fn new(tx: watch::Sender<RunProgress>) -> Publisher {
        Publisher {
            tx,
            started: Instant::now(),
            last: Instant::now(),
        }
    }

    /// Whether an update is due (always when `force`); if so the next one is 100 ms
    /// away.
    pub fn due(&mut self, force: bool) -> bool {
        if !force && self.last.elapsed() < EVERY {
            return false;
        }
        self.last = Instant::now();
        true
    }

    /// Publishes `done_s` of `total_s` sample-clock seconds done, the step's words
    /// (`None`: unchanged) and index, and the samples logged.
    pub fn update(
        &self,
        done_s: f64,
        total_s: f64,
        label: Option<String>,
        step_index: Option<i64>,
        samples: u64,
    ) {
        let fraction = if total_s > 0.0 {
            (done_s / total_s).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let elapsed = self.started.elapsed().as_secs_f64();
        let eta_s = (fraction > 0.01).then(|| elapsed * (1.0 - fraction) / fraction);
        self.tx.send_modify(|p| {
            p.samples = samples;
            p.fraction = fraction;
            if let Some(l) = label {
                p.step = l;
            }
            p.step_index = step_index;
            p.eta_s = eta_s;
        });
    }

    /// The step's words and index, now.
    pub fn label(&self, label: String, step_index: Option<i64>) {
        self.tx.send_modify(|p| {
            p.step = label;
            p.step_index = step_index;
        });
    }

    /// The step's words only, now.
    pub fn words(&self, label: &str) {
        self.tx.send_modify(|p| p.step = label.to_string());
    }

    pub fn state(&self, state: RunState) {
        self.tx.send_modify(|p| p.state = state);
    }

    /// The run's end (`completed` also shows as the whole done).
    pub fn ended(&self, state: RunState, error: Option<String>, samples: u64) {
        self.tx.send_modify(|p| {
            p.samples = samples;
            p.state = state;
            p.error = error;
            p.eta_s = Some(0.0);
            if state == RunState::Completed {
                p.fraction = 1.0;
                p.step = "completed".into();
            }
        });
    }
}
