//! A run's one write path to the storage writer (`storage::Writer`, in order): its
//! samples in batches of [`BATCH`] (a batch never spans two steps), its steps, events,
//! states and result. A failure the writer published since the run started ends the
//! run at the next sample (service-contract.md "storage faults end cleanly").

use table_driver::imu::Sample;

use super::Stop;
use crate::model::{EventKind, RunState};
use crate::storage::{StepDone, StorageError, Write, Writer};

/// Longest wait for a run's end to reach the disk before it is published anyway (a
/// storage fault: the writer retries it).
const END_WRITE_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// Samples per message to the writer.
pub(super) const BATCH: usize = 1000;

pub(super) struct Recorder {
    writer: Writer,
    run_id: i64,
    /// Samples waiting to go to the writer, all of step `batch_step`.
    batch: Vec<Sample>,
    batch_step: Option<i64>,
    /// Step the incoming samples belong to.
    step: Option<i64>,
    logged: u64,
    /// The writer's failure count when the run started: any later failure ends it.
    faults: u64,
}

impl Recorder {
    pub fn new(writer: Writer, run_id: i64) -> Recorder {
        Recorder {
            faults: writer.fault_count(),
            writer,
            run_id,
            batch: Vec::with_capacity(BATCH),
            batch_step: None,
            step: None,
            logged: 0,
        }
    }

    /// Samples logged by this run (this attempt).
    pub fn logged(&self) -> u64 {
        self.logged
    }

    /// The step the next samples belong to (`None`: outside any step).
    pub fn set_step(&mut self, step: Option<i64>) {
        self.step = step;
    }

    pub fn step(&self) -> Option<i64> {
        self.step
    }

    /// Logs one sample to the current step.
    pub async fn log(&mut self, s: Sample) -> Result<(), Stop> {
        if let Some(reason) = self.writer.fault_since(self.faults) {
            return Err(Stop::Storage(StorageError::Fault(reason)));
        }
        if self.batch_step != self.step && !self.batch.is_empty() {
            self.flush_batch().await?;
        }
        self.batch_step = self.step;
        self.batch.push(s);
        self.logged += 1;
        if self.batch.len() >= BATCH {
            self.flush_batch().await?;
        }
        Ok(())
    }

    /// Hands the buffered samples to the writer.
    pub async fn flush_batch(&mut self) -> Result<(), StorageError> {
        if self.batch.is_empty() {
            return Ok(());
        }
        let samples = std::mem::replace(&mut self.batch, Vec::with_capacity(BATCH));
        self.send(Write::Samples {
            run_id: self.run_id,
            step: self.batch_step,
            samples,
        })
        .await
    }

    /// Everything so far on disk (an error if a write since the last flush failed).
    pub async fn flush(&mut self) -> Result<(), StorageError> {
        self.flush_batch().await?;
        self.writer.flush().await
    }

    /// The writer's flush alone, for a caller that bounds it in time.
    pub fn writer(&self) -> &Writer {
        &self.writer
    }

    async fn send(&self, w: Write) -> Result<(), StorageError> {
        self.writer.send(w).await
    }

    /// A state change short of the end; `started` sets `started_at`.
    pub async fn state(&self, state: RunState, started: bool) -> Result<(), StorageError> {
        self.send(Write::State {
            run_id: self.run_id,
            state,
            error: None,
            started,
            finished: false,
        })
        .await
    }

    /// The run's end: its last samples, then its final state, on disk before the end is
    /// published (a failure is logged: the writer keeps retrying the state).
    pub async fn end(&mut self, state: RunState, error: Option<String>) {
        self.end_write(state, error).await;
        self.persist_end().await;
    }

    /// The run's last samples and its final state to the writer (not waited for): the
    /// state's write also puts a step left `running` back to `pending`, in the same
    /// transaction.
    pub async fn end_write(&mut self, state: RunState, error: Option<String>) {
        let _ = self.flush_batch().await;
        let _ = self
            .send(Write::State {
                run_id: self.run_id,
                state,
                error,
                started: false,
                finished: true,
            })
            .await;
    }

    /// Waits until what [`Recorder::end_write`] sent is on disk, at most
    /// [`END_WRITE_WAIT`] (a failure is logged: the writer keeps retrying the state).
    pub async fn persist_end(&self) {
        match tokio::time::timeout(END_WRITE_WAIT, self.writer.flush()).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => tracing::error!(
                run = self.run_id,
                error = %e,
                "could not persist the run's end yet: the writer retries it until the \
                 database accepts writes"
            ),
            Err(_) => tracing::error!(
                run = self.run_id,
                "the run's end not on disk within {END_WRITE_WAIT:?}: published anyway; \
                 the writer goes on with it"
            ),
        }
    }

    /// An event in the run's log (and the station's); best effort.
    pub async fn event(&self, kind: EventKind, message: String) {
        tracing::info!(run = self.run_id, kind = kind.as_str(), "{message}");
        let _ = self
            .send(Write::Event {
                run_id: self.run_id,
                kind,
                message,
            })
            .await;
    }

    pub async fn step_running(&self, index: i64) -> Result<(), StorageError> {
        self.send(Write::StepRunning {
            run_id: self.run_id,
            index,
        })
        .await
    }

    /// A finished step's record, after its samples; on disk before this returns (a
    /// crash loses at most the step in progress; a resume reuses this one).
    pub async fn step_done(&mut self, step: StepDone) -> Result<(), StorageError> {
        self.flush_batch().await?;
        self.send(Write::StepDone {
            run_id: self.run_id,
            step,
        })
        .await?;
        self.writer.flush().await
    }

    pub async fn result(&self, result: &impl serde::Serialize) -> Result<(), StorageError> {
        let result_json = serde_json::to_string(result)
            .map_err(|e| StorageError::Fault(format!("the result does not serialise: {e}")))?;
        self.send(Write::Result {
            run_id: self.run_id,
            result_json,
        })
        .await
    }
}
