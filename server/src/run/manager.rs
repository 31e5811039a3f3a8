//! The station's one active run: starting (lever-arm or noise), resuming and aborting
//! runs, and the run slot other work holds so that no run starts meanwhile (manual
//! table commands, deleting a run). The slot's lock is this module's alone.

use std::collections::BTreeSet;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use calib_solver::{ImuLayout, Plan};
use tokio::sync::{Mutex, MutexGuard, mpsc, watch};
use tokio_util::sync::CancellationToken;

use super::progress::RunProgress;
use super::request::CreateRun;
use super::{RunContext, RunDeps, RunEnv, RunError, geometry, noise, procedure, request};
use crate::model::{
    EventKind, NoisePlan, RunKind, RunPlan, RunState, StationRecord, StepRow, StepState,
};
use crate::storage::{NewRun, Write};

/// Longest wait of a new run for the previous one to finish stopping the table.
const ENDING_GRACE: Duration = Duration::from_secs(10);

struct Active {
    id: i64,
    abort: CancellationToken,
    progress: watch::Receiver<RunProgress>,
    task: tokio::task::JoinHandle<()>,
}

impl Active {
    /// Not ended: a run whose end is published while it still stops the table is not
    /// active.
    fn is_active(&self) -> bool {
        !self.task.is_finished() && !self.progress.borrow().state.is_terminal()
    }
}

type Slot = Option<Active>;

/// What a run task is to do.
enum Task {
    LeverArm(Box<procedure::Spec>),
    Noise(noise::Spec),
}

/// The station's one active run, if any.
#[derive(Clone, Default)]
pub struct RunManager {
    slot: Arc<Mutex<Slot>>,
}

impl RunManager {
    /// The active run (see [`Active::is_active`]).
    pub async fn active_id(&self) -> Option<i64> {
        let g = self.slot.lock().await;
        g.as_ref().filter(|a| a.is_active()).map(|a| a.id)
    }

    /// Live progress of run `id` while it is the active one.
    pub async fn progress(&self, id: i64) -> Option<RunProgress> {
        let g = self.slot.lock().await;
        g.as_ref()
            .filter(|a| a.id == id)
            .map(|a| a.progress.borrow().clone())
    }

    pub async fn subscribe(&self, id: i64) -> Option<watch::Receiver<RunProgress>> {
        let g = self.slot.lock().await;
        g.as_ref()
            .filter(|a| a.id == id)
            .map(|a| a.progress.clone())
    }

    /// Asks run `id` to stop and returns at once; the run ends `aborted` as soon as the
    /// procedure sees the request (the table is then stopped under control).
    pub async fn abort(&self, id: i64) -> Result<(), RunError> {
        let g = self.slot.lock().await;
        match g.as_ref() {
            Some(a) if a.id == id && !a.progress.borrow().state.is_terminal() => {
                a.abort.cancel();
                Ok(())
            }
            _ => Err(RunError::Conflict(format!("run {id} is not active"))),
        }
    }

    /// Runs `f` while no run is active, holding the run slot so that none starts
    /// meanwhile (manual table commands); `Err` with the active run's id otherwise.
    pub async fn when_idle<T>(&self, f: impl Future<Output = T>) -> Result<T, i64> {
        let g = self.slot.lock().await;
        if let Some(a) = g.as_ref()
            && !a.task.is_finished()
        {
            return Err(a.id);
        }
        Ok(f.await)
    }

    /// Runs `f` unless run `id` is active, holding the run slot so that the run cannot
    /// be started (resumed) meanwhile (deleting it); `Err(id)` while it is active. A run
    /// that has ended but still stops the table is waited for first (its last writes).
    pub async fn when_not_active<T>(&self, id: i64, f: impl Future<Output = T>) -> Result<T, i64> {
        self.wait_ended_task(ENDING_GRACE).await;
        let g = self.slot.lock().await;
        if g.as_ref().is_some_and(|a| a.id == id && a.is_active()) {
            return Err(id);
        }
        Ok(f.await)
    }

    /// Waits until no run task is left (used at shutdown).
    pub async fn wait_idle(&self, timeout: Duration) {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            {
                let g = self.slot.lock().await;
                if g.as_ref().is_none_or(|a| a.task.is_finished()) {
                    return;
                }
            }
            if tokio::time::Instant::now() >= deadline {
                return;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// A run that has ended (its state published) may still be stopping the table and
    /// writing its end: waits for that (at most `timeout`) so the next run is not
    /// refused for it.
    async fn wait_ended_task(&self, timeout: Duration) {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            {
                let g = self.slot.lock().await;
                match g.as_ref() {
                    Some(a) if !a.task.is_finished() && a.progress.borrow().state.is_terminal() => {
                    }
                    _ => return,
                }
            }
            if tokio::time::Instant::now() >= deadline {
                return;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// The slot, when no run task is left in it; `busy` words the refusal otherwise.
    async fn claim(
        &self,
        busy: impl FnOnce(i64) -> String,
    ) -> Result<MutexGuard<'_, Slot>, RunError> {
        let slot = self.slot.lock().await;
        if let Some(a) = slot.as_ref()
            && !a.task.is_finished()
        {
            return Err(RunError::Conflict(busy(a.id)));
        }
        Ok(slot)
    }

    /// What every new run (lever-arm or noise) needs of the station: a database file still
    /// the one opened, the previous run done stopping the table, both devices connected
    /// (503 naming the one that is not).
    async fn admit(&self, state: &RunDeps) -> Result<(), RunError> {
        check_storage(state)?;
        self.wait_ended_task(ENDING_GRACE).await;
        state
            .devices
            .check_connected()
            .map_err(RunError::Unavailable)
    }

    // -----------------------------------------------------------------------------
    // Starting

    /// `POST /api/runs`: validates, records the run and starts its task.
    pub async fn start(&self, state: &RunDeps, req: CreateRun) -> Result<i64, RunError> {
        match request::kind(req.kind, req.duration_s)? {
            RunKind::LeverArm => self.start_lever_arm(state, req).await,
            RunKind::Noise => self.start_noise(state, req).await,
        }
    }

    async fn start_lever_arm(&self, state: &RunDeps, req: CreateRun) -> Result<i64, RunError> {
        let plan = req.plan.unwrap_or_default();
        let imu = req.imu.unwrap_or_default();
        let warmup_s = req.warmup_s.unwrap_or(state.config.warmup_s);
        request::check_warmup(warmup_s)?;
        request::check_label(req.label.as_deref())?;
        request::check_controller_limits(
            &plan,
            &super::geometry(&state.config),
            &state.devices.table.snapshot().limits,
        )?;
        let allow_unobservable = req.allow_unobservable.unwrap_or(false);
        let blind = super::validate(&state.config, &plan, &imu, allow_unobservable)?;
        request::check_duration(&plan, warmup_s)?;
        self.admit(state).await?;
        let handover = crate::handover::RunMetadata::from_request(
            req.unit.as_ref(),
            req.operator.as_ref(),
            req.acceptance.as_ref(),
            imu.accelerometers.len(),
        )?;
        let (ambient_c, approver) =
            request::record_fields(req.certificate, req.ambient_c, &req.approver, &handover)?;
        let mut slot = self.claim(busy_words).await?;
        let noise = noise::unit_noise(&state.store, handover.serial()).await?;
        let station = StationRecord {
            geometry: Some(geometry(&state.config)),
            allow_unobservable: Some(allow_unobservable),
            // The table's *IDN? answer and the budget's Type B inputs, for the certificate.
            table_identity: state.devices.table_identity(),
            type_b: Some(state.config.type_b()),
            noise,
            site_latitude_deg: state.config.site_latitude_deg,
            ..station_basics(state)
        };
        let steps = request::plan_steps(&plan);
        let id = state
            .store
            .create_run(&NewRun {
                label: req.label.clone(),
                kind: RunKind::LeverArm,
                plan: RunPlan::LeverArm(plan.clone()),
                imu: imu.clone(),
                station: station.clone(),
                station_id: state.config.station_id(),
                warmup_s,
                steps: steps.clone(),
                metadata: handover,
                ambient_c,
                approver,
            })
            .await?;
        if !blind.is_empty() {
            // Accepted by the operator's opt-in: the result reports these unobservable.
            let message = format!(
                "allow_unobservable: the plan cannot observe {}",
                request::describe_blind(&blind)
            );
            tracing::warn!(run = id, "{message}");
            state
                .writer
                .send(Write::Event {
                    run_id: id,
                    kind: EventKind::Unobservable,
                    message,
                })
                .await?;
        }
        let spec = lever_arm_spec(state, plan, imu, warmup_s, steps, &station);
        *slot = Some(spawn(
            state,
            id,
            RunState::Pending,
            Task::LeverArm(Box::new(spec)),
        ));
        Ok(id)
    }

    /// `POST /api/runs` with `"kind": "noise"`.
    async fn start_noise(&self, state: &RunDeps, req: CreateRun) -> Result<i64, RunError> {
        if req.plan.is_some() {
            return Err(RunError::invalid(
                "plan",
                "a noise run records the IMU at rest with the table stopped: it takes no plan \
                 (give duration_s)",
            ));
        }
        if req.allow_unobservable.is_some() {
            return Err(RunError::invalid(
                "allow_unobservable",
                "allow_unobservable is for lever-arm runs; a noise run has no plan",
            ));
        }
        let duration_s = request::noise_duration(req.duration_s)?;
        let warmup_s = req.warmup_s.unwrap_or(state.config.warmup_s);
        request::check_warmup(warmup_s)?;
        request::check_label(req.label.as_deref())?;
        // Unit and operator as a lever-arm run's; a noise run has no acceptance test.
        let imu = req.imu.clone().unwrap_or_default();
        let handover = crate::handover::RunMetadata::from_request(
            req.unit.as_ref(),
            req.operator.as_ref(),
            None,
            imu.accelerometers.len(),
        )?;
        imu.validate()
            .map_err(|e| RunError::invalid(e.field.clone(), e.to_string()))?;
        let (ambient_c, approver) =
            request::record_fields(req.certificate, req.ambient_c, &req.approver, &handover)?;
        self.admit(state).await?;
        let mut slot = self.claim(busy_words).await?;
        let id = state
            .store
            .create_run(&NewRun {
                label: req.label.clone(),
                kind: RunKind::Noise,
                plan: RunPlan::Noise(NoisePlan::new(duration_s)),
                imu,
                station: StationRecord {
                    // The table's *IDN? answer, for the noise report (SIMULATED on table-sim).
                    table_identity: state.devices.table_identity(),
                    ..station_basics(state)
                },
                station_id: state.config.station_id(),
                warmup_s,
                steps: request::noise_steps(),
                metadata: handover,
                ambient_c,
                approver,
            })
            .await?;
        let spec = noise::Spec {
            duration_s,
            warmup_s,
        };
        *slot = Some(spawn(state, id, RunState::Pending, Task::Noise(spec)));
        Ok(id)
    }

    // -----------------------------------------------------------------------------
    // Resuming

    /// `POST /api/runs/{id}/resume`: continues an interrupted (or failed) run from its
    /// first incomplete step, reusing the completed positions (a partly measured position is
    /// measured again whole).
    pub async fn resume(&self, state: &RunDeps, id: i64) -> Result<(), RunError> {
        check_storage(state)?;
        self.wait_ended_task(ENDING_GRACE).await;
        let mut slot = self
            .claim(|a| format!("run {a} is active on this station"))
            .await?;
        let row = state
            .store
            .run(id)
            .await?
            .ok_or_else(|| RunError::NotFound(format!("run \"{id}\"")))?;
        state
            .devices
            .check_connected()
            .map_err(RunError::Unavailable)?;
        if row.kind == RunKind::Noise {
            return Err(RunError::Conflict(format!(
                "run {id} is a noise run: a recording cannot be resumed (a restarted sample clock \
                 would splice two); start a new noise run"
            )));
        }
        if !matches!(row.state, RunState::Interrupted | RunState::Failed) {
            return Err(RunError::Conflict(format!(
                "run {id} is {}; only an interrupted or failed run can be resumed",
                row.state
            )));
        }
        let unreadable = |what: &str| {
            RunError::Internal(anyhow::anyhow!("run {id}: its stored {what} is unreadable"))
        };
        let plan: Plan = row
            .plan
            .as_ref()
            .and_then(RunPlan::lever_arm)
            .cloned()
            .ok_or_else(|| unreadable("plan"))?;
        let imu: ImuLayout = row.imu.clone().ok_or_else(|| unreadable("IMU layout"))?;
        let station = row.station.clone();
        // The completed steps' windows were counted on the sample clock of that time.
        if let Some(rate) = station.imu_rate_hz
            && rate != state.config.imu_rate
        {
            return Err(RunError::Conflict(format!(
                "run {id} was measured at an IMU rate of {rate} Hz; the station now runs at {} Hz",
                state.config.imu_rate
            )));
        }
        let mut steps = state.store.steps(id).await?;
        // Â − Â0 of a position needs its static and rotation windows in one bias epoch and
        // on one sample clock; a restarted station (or IMU) starts both anew. So a resume
        // reuses only whole positions and measures a partly done one again from its first
        // azimuth (the earlier samples stay logged).
        let partial: BTreeSet<i64> = steps
            .iter()
            .filter(|s| s.state != StepState::Done)
            .map(|s| s.position)
            .collect();
        // The sample clock may restart with the station or the IMU: the samples of this
        // attempt are told apart from the earlier ones by their attempt number. Through
        // the writer, in order, before anything of the new attempt.
        let reopened = state
            .writer
            .reopen(id, partial.into_iter().collect())
            .await?;
        for &(position, n) in &reopened.positions {
            if n == 0 {
                continue;
            }
            for s in steps.iter_mut().filter(|s| s.position == position) {
                reset(s);
            }
            state
                .writer
                .send(Write::Event {
                    run_id: id,
                    kind: EventKind::Resume,
                    message: format!(
                        "position {position}: {n} completed step(s) measured again, so that \
                         its static and rotation windows share one bias epoch"
                    ),
                })
                .await?;
        }
        state
            .writer
            .send(Write::Event {
                run_id: id,
                kind: EventKind::Resume,
                message: format!("attempt {}: resumed", reopened.attempt),
            })
            .await?;
        let spec = lever_arm_spec(state, plan, imu, 0.0, steps, &station);
        *slot = Some(spawn(
            state,
            id,
            RunState::Running,
            Task::LeverArm(Box::new(spec)),
        ));
        Ok(())
    }
}

fn busy_words(id: i64) -> String {
    format!("run {id} is active on this station; abort it or wait for it to end")
}

fn check_storage(state: &RunDeps) -> Result<(), RunError> {
    state
        .writer
        .check_file()
        .map_err(|e| RunError::Conflict(format!("storage: {e}; restart the station")))
}

/// The devices and IMU stream every run records.
fn station_basics(state: &RunDeps) -> StationRecord {
    let c = &state.config;
    StationRecord {
        table: Some(c.table.clone()),
        imu: Some(c.imu.clone()),
        imu_format: Some(c.imu_format),
        imu_rate_hz: Some(c.imu_rate),
        imu_gyro: Some(c.imu_gyro),
        ..StationRecord::default()
    }
}

/// Step back to pending, its window and statistics cleared.
fn reset(s: &mut StepRow) {
    s.state = StepState::Pending;
    s.first_index = None;
    s.last_index = None;
    s.samples = 0;
    s.lost = 0;
    s.stats = None;
}

fn lever_arm_spec(
    state: &RunDeps,
    plan: Plan,
    imu: ImuLayout,
    warmup_s: f64,
    steps: Vec<StepRow>,
    station: &StationRecord,
) -> procedure::Spec {
    procedure::Spec {
        plan,
        imu,
        warmup_s,
        steps,
        geometry: geometry(&state.config),
        noise: station.noise_model(state.config.noise()),
        type_b: state.config.type_b(),
        site_latitude_deg: station.site_latitude_deg,
    }
}

fn spawn(state: &RunDeps, id: i64, initial: RunState, task: Task) -> Active {
    let steps_total = match &task {
        Task::LeverArm(spec) => spec.steps.len() as i64,
        Task::Noise(_) => 1,
    };
    let abort = CancellationToken::new();
    let (progress_tx, progress_rx) = watch::channel(RunProgress::starting(initial, steps_total));
    let (sample_tx, sample_rx) = mpsc::channel(8192);
    state.devices.attach(sample_tx);
    let ctx = RunContext {
        id,
        env: RunEnv::of(state),
        abort: abort.clone(),
        progress: progress_tx,
        samples: sample_rx,
    };
    let devices = state.devices.clone();
    let task = tokio::spawn(async move {
        match task {
            Task::LeverArm(spec) => procedure::run(ctx, *spec).await,
            Task::Noise(spec) => noise::run(ctx, spec).await,
        }
        devices.detach();
    });
    Active {
        id,
        abort,
        progress: progress_rx,
        task,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A manager whose slot holds run `id` in `state`, its task running until `done`.
    async fn holding(
        id: i64,
        state: RunState,
    ) -> (RunManager, watch::Sender<RunProgress>, CancellationToken) {
        let m = RunManager::default();
        let (tx, rx) = watch::channel(RunProgress::starting(state, 1));
        let done = CancellationToken::new();
        let d = done.clone();
        let task = tokio::spawn(async move { d.cancelled().await });
        *m.slot.lock().await = Some(Active {
            id,
            abort: CancellationToken::new(),
            progress: rx,
            task,
        });
        (m, tx, done)
    }

    #[tokio::test]
    async fn work_on_a_run_waits_for_it_to_end_and_holds_the_slot() {
        let (m, tx, done) = holding(7, RunState::Running).await;
        assert_eq!(m.active_id().await, Some(7));
        assert_eq!(m.when_not_active(7, async { 1 }).await, Err(7));
        assert_eq!(m.when_not_active(8, async { 1 }).await, Ok(1));
        assert_eq!(m.when_idle(async { 1 }).await, Err(7));
        assert!(m.abort(8).await.is_err());

        // Ended but still stopping the table: the work waits for the task to finish.
        tx.send_modify(|p| p.state = RunState::Aborted);
        assert_eq!(m.active_id().await, None);
        let m2 = m.clone();
        let work = tokio::spawn(async move { m2.when_not_active(7, async { 2 }).await });
        tokio::task::yield_now().await;
        assert!(!work.is_finished());
        done.cancel();
        assert_eq!(work.await.unwrap(), Ok(2));

        // While the work runs, the slot is held: no run can be claimed (started or
        // resumed) before it returns.
        let (release, wait) = tokio::sync::oneshot::channel::<()>();
        let m2 = m.clone();
        let work = tokio::spawn(async move {
            m2.when_not_active(7, async {
                let _ = wait.await;
            })
            .await
        });
        let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
        while m.slot.try_lock().is_ok() {
            assert!(
                tokio::time::Instant::now() < deadline,
                "the work never took the slot"
            );
            tokio::task::yield_now().await;
        }
        let claim = tokio::time::timeout(Duration::from_millis(50), m.claim(busy_words)).await;
        assert!(
            claim.is_err(),
            "a run was claimed while the work held the slot"
        );
        release.send(()).unwrap();
        assert_eq!(work.await.unwrap(), Ok(()));
        assert!(m.claim(busy_words).await.is_ok());
    }
}
