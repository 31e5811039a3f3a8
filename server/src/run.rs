//! Runs: the manager (one active run per station) and the procedure task.
//!
//! The procedure (calibration-method.md "The procedure"), one task per run, every
//! window on the IMU sample clock (index ÷ rate): optional warm-up → per position: γ on
//! the inner axis and β on the middle axis, in position → per azimuth α_n: move the
//! outer axis, in position, discard `settle_s`, record `static_dwell_s` into a
//! `StaticAccumulator` → outer axis to RATE, at rate, discard `settle_s`, gate exact
//! whole revolutions (`RotationGate`) → stop, back to POS → … → solve → completed.
//!
//! While it waits for the table the task keeps consuming (and logging) samples: the
//! simulator at "max" speed is paced by that consumption. Any device error, timeout,
//! fault or IMU silence ends the run `failed` after a controlled stop (ABORT if the stop
//! fails); an abort request ends it `aborted`; a station shutdown `interrupted`.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use calib_solver::geometry::TableGeometry;
use calib_solver::observability::BlindSpot;
use calib_solver::{ImuLayout, Plan, RotationGate, RotationStats, StaticAccumulator, StaticStats};
use serde::{Deserialize, Serialize};
use table_driver::imu::Sample;
use table_driver::table::{Axis, AxisSel, Mode, TableError, TableHandle};
use tokio::sync::{Mutex, mpsc, watch};
use tokio_util::sync::CancellationToken;

use crate::AppState;
use crate::api::CreateRun;
use crate::error::ApiError;
use crate::storage::{self, NewRun, StepDone, StepRow, Write};

/// The run states of `service-contract.md`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    Pending,
    Running,
    Solving,
    Completed,
    Failed,
    Aborted,
    Interrupted,
}

impl RunState {
    pub fn as_str(self) -> &'static str {
        match self {
            RunState::Pending => "pending",
            RunState::Running => "running",
            RunState::Solving => "solving",
            RunState::Completed => "completed",
            RunState::Failed => "failed",
            RunState::Aborted => "aborted",
            RunState::Interrupted => "interrupted",
        }
    }

    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            RunState::Completed | RunState::Failed | RunState::Aborted | RunState::Interrupted
        )
    }
}

/// Live progress of the active run.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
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

/// A finished step's statistics as persisted (so a resume reuses them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum StepStats {
    Static(StaticStats),
    Rotation(RotationStats),
}

// ---------------------------------------------------------------------------------
// The manager

pub(crate) struct Active {
    pub(crate) id: i64,
    pub(crate) abort: CancellationToken,
    pub(crate) progress: watch::Receiver<Progress>,
    pub(crate) task: tokio::task::JoinHandle<()>,
}

/// The station's one active run, if any.
#[derive(Clone, Default)]
pub struct RunManager {
    pub(crate) inner: Arc<Mutex<Option<Active>>>,
}

impl RunManager {
    /// The active run: not ended (a run whose end is published while it still stops
    /// the table is not active).
    pub async fn active_id(&self) -> Option<i64> {
        let g = self.inner.lock().await;
        g.as_ref()
            .filter(|a| !a.task.is_finished() && !a.progress.borrow().state.is_terminal())
            .map(|a| a.id)
    }

    /// Live progress of run `id` while it is the active one.
    pub async fn progress(&self, id: i64) -> Option<Progress> {
        let g = self.inner.lock().await;
        g.as_ref()
            .filter(|a| a.id == id)
            .map(|a| a.progress.borrow().clone())
    }

    pub async fn subscribe(&self, id: i64) -> Option<watch::Receiver<Progress>> {
        let g = self.inner.lock().await;
        g.as_ref()
            .filter(|a| a.id == id)
            .map(|a| a.progress.clone())
    }

    /// Asks run `id` to stop and returns at once; the run ends `aborted` as soon as the
    /// procedure sees the request (the table is then stopped under control).
    pub async fn abort(&self, id: i64) -> Result<(), ApiError> {
        let g = self.inner.lock().await;
        match g.as_ref() {
            Some(a) if a.id == id && !a.progress.borrow().state.is_terminal() => {
                a.abort.cancel();
                Ok(())
            }
            _ => Err(ApiError::Conflict(format!("run {id} is not active"))),
        }
    }

    /// Runs `f` while no run is active, holding the run slot so that none starts
    /// meanwhile (manual table commands); `Err` with the active run's id otherwise.
    pub async fn when_idle<T>(&self, f: impl Future<Output = T>) -> Result<T, i64> {
        let g = self.inner.lock().await;
        if let Some(a) = g.as_ref()
            && !a.task.is_finished()
        {
            return Err(a.id);
        }
        Ok(f.await)
    }

    /// Waits until no run task is left (used at shutdown).
    pub async fn wait_idle(&self, timeout: Duration) {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            {
                let g = self.inner.lock().await;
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
                let g = self.inner.lock().await;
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
}

// ---------------------------------------------------------------------------------
// Starting and resuming

/// The table geometry the station uses: `--table-geometry`'s, else the spec's default.
pub fn geometry(state: &AppState) -> TableGeometry {
    crate::table_geometry::configured(&state.config)
}

/// Checks a plan and layout as `POST /api/runs` does: ranges (naming the field), the
/// sample clock, and observability (naming the accelerometer and direction). With
/// `allow_unobservable` (the operator's opt-in) a rank-deficient plan passes; the blind
/// spots are returned (empty when the plan sees everything).
pub fn validate(
    state: &AppState,
    plan: &Plan,
    imu: &ImuLayout,
    allow_unobservable: bool,
) -> Result<Vec<BlindSpot>, ApiError> {
    plan.validate()
        .map_err(|e| ApiError::invalid(e.field.clone(), e.to_string()))?;
    crate::planning::check_max_rate(state, plan)?;
    imu.validate()
        .map_err(|e| ApiError::invalid(e.field.clone(), e.to_string()))?;
    let rate_hz = state.config.imu_rate;
    if calib_solver::plan::window_samples(plan.static_dwell_s, rate_hz) == 0 {
        return Err(ApiError::invalid(
            "plan.static_dwell_s",
            format!("plan.static_dwell_s is shorter than one sample at {rate_hz} Hz"),
        ));
    }
    if rate_hz * 360.0 / plan.rate_dps < 4.0 {
        return Err(ApiError::invalid(
            "plan.rate_dps",
            format!("plan.rate_dps gives fewer than 4 samples per revolution at {rate_hz} Hz"),
        ));
    }
    match calib_solver::observability::check(plan, imu, &geometry(state)) {
        Ok(_) => Ok(Vec::new()),
        Err(e) if allow_unobservable => Ok(e.blind),
        Err(e) => Err(ApiError::Invalid {
            field: Some("plan.positions".into()),
            message: format!(
                "the plan is rank-deficient: {e} (set allow_unobservable to run it anyway)"
            ),
        }),
    }
}

/// One line naming every blind accelerometer and direction.
fn describe_blind(blind: &[BlindSpot]) -> String {
    blind
        .iter()
        .map(|b| {
            format!(
                "accelerometer {} along ({:.3}, {:.3}, {:.3}) (rank {})",
                b.accelerometer, b.direction[0], b.direction[1], b.direction[2], b.rank
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

fn plan_steps(plan: &Plan) -> Vec<StepRow> {
    let mut steps = Vec::new();
    for (k, p) in plan.positions.iter().enumerate() {
        let mut push = |kind: &str, az: Option<f64>| {
            steps.push(StepRow {
                index: steps.len() as i64,
                position: k as i64 + 1,
                gamma_deg: p.gamma_deg,
                beta_deg: p.beta_deg,
                kind: kind.into(),
                azimuth_deg: az,
                state: "pending".into(),
                first_index: None,
                last_index: None,
                samples: 0,
                lost: 0,
                stats_json: None,
            })
        };
        for n in 0..plan.azimuths {
            push("static", Some(plan.azimuth_deg(n)));
        }
        push("rotation", None);
    }
    steps
}

/// What every new run (lever-arm or noise) needs of the station: a database file still
/// the one opened, the previous run done stopping the table, both devices connected
/// (503 naming the one that is not).
pub(crate) async fn admit(state: &AppState) -> Result<(), ApiError> {
    state
        .writer
        .check_file()
        .map_err(|e| ApiError::Conflict(format!("storage: {e}; restart the station")))?;
    state.runs.wait_ended_task(ENDING_GRACE).await;
    state
        .devices
        .check_connected()
        .map_err(ApiError::Unavailable)
}

/// `POST /api/runs`: validates, records the run and starts its task.
pub async fn start(state: &AppState, req: CreateRun) -> Result<i64, ApiError> {
    // Noise recordings have their own procedure (noise_run.rs).
    if crate::noise_run::is_noise(&req)? {
        return crate::noise_run::start(state, req).await;
    }
    let plan = req.plan.unwrap_or_default();
    let imu = req.imu.unwrap_or_default();
    let warmup_s = req.warmup_s.unwrap_or(state.config.warmup_s);
    if !(warmup_s.is_finite() && (0.0..=7200.0).contains(&warmup_s)) {
        return Err(ApiError::invalid(
            "warmup_s",
            "warmup_s must be ≥ 0 and ≤ 7200",
        ));
    }
    if let Some(l) = &req.label
        && l.chars().count() > 200
    {
        return Err(ApiError::invalid(
            "label",
            "label must be at most 200 characters",
        ));
    }
    let allow_unobservable = req.allow_unobservable.unwrap_or(false);
    let blind = validate(state, &plan, &imu, allow_unobservable)?;
    check_duration(&plan, warmup_s)?;
    admit(state).await?;
    let handover = crate::handover::RunMetadata::from_request(
        req.unit.as_ref(),
        req.operator.as_ref(),
        req.acceptance.as_ref(),
        imu.accelerometers.len(),
    )?;
    // The table's *IDN? answer, for the certificate.
    let table_identity = state.devices.view().await["table"]["identity"].clone();
    let mut slot = state.runs.inner.lock().await;
    if let Some(a) = slot.as_ref()
        && !a.task.is_finished()
    {
        return Err(ApiError::Conflict(format!(
            "run {} is active on this station; abort it or wait for it to end",
            a.id
        )));
    }
    let station = serde_json::json!({
        "table": state.config.table,
        "imu": state.config.imu,
        "imu_format": state.config.imu_format,
        "imu_rate_hz": state.config.imu_rate,
        "imu_gyro": state.config.imu_gyro,
        "geometry": geometry(state),
        "allow_unobservable": allow_unobservable,
        "table_identity": table_identity,
        // The Type B inputs of the budget, for the certificate.
        "type_b": state.config.type_b(),
        "noise": crate::planning::noise_for_unit(state, handover.serial()).await?,
    });
    let steps = plan_steps(&plan);
    let id = storage::insert_run(
        &state.pool,
        &NewRun {
            label: req.label.clone(),
            plan_json: serde_json::to_string(&plan).map_err(anyhow::Error::from)?,
            imu_json: serde_json::to_string(&imu).map_err(anyhow::Error::from)?,
            station_json: station.to_string(),
            warmup_s,
            steps: steps.clone(),
        },
    )
    .await?;
    crate::handover::store::set_metadata(&state.pool, id, &handover).await?;
    if !blind.is_empty() {
        // Accepted by the operator's opt-in: the result reports these unobservable.
        let message = format!(
            "allow_unobservable: the plan cannot observe {}",
            describe_blind(&blind)
        );
        tracing::warn!(run = id, "{message}");
        state
            .writer
            .send(Write::Event {
                run_id: id,
                kind: "unobservable".into(),
                message,
            })
            .await?;
    }
    let spec = RunSpec {
        id,
        plan,
        imu,
        warmup_s,
        steps,
    };
    *slot = Some(spawn(state, spec, RunState::Pending));
    Ok(id)
}

/// `POST /api/runs/{id}/resume`: continues an interrupted (or failed) run from its
/// first incomplete step, reusing the completed positions (a partly measured position is
/// measured again whole).
pub async fn resume(state: &AppState, id: i64) -> Result<(), ApiError> {
    state
        .writer
        .check_file()
        .map_err(|e| ApiError::Conflict(format!("storage: {e}; restart the station")))?;
    state.runs.wait_ended_task(ENDING_GRACE).await;
    let mut slot = state.runs.inner.lock().await;
    if let Some(a) = slot.as_ref()
        && !a.task.is_finished()
    {
        return Err(ApiError::Conflict(format!(
            "run {} is active on this station",
            a.id
        )));
    }
    let row = storage::run(&state.pool, id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("run \"{id}\"")))?;
    state
        .devices
        .check_connected()
        .map_err(ApiError::Unavailable)?;
    if crate::run_meta::kind(&state.pool, id).await? == "noise" {
        return Err(ApiError::Conflict(format!(
            "run {id} is a noise run: a recording cannot be resumed (a restarted sample clock \
             would splice two); start a new noise run"
        )));
    }
    if row.state != "interrupted" && row.state != "failed" {
        return Err(ApiError::Conflict(format!(
            "run {id} is {}; only an interrupted or failed run can be resumed",
            row.state
        )));
    }
    let plan: Plan = serde_json::from_str(&row.plan_json).map_err(anyhow::Error::from)?;
    let imu: ImuLayout = serde_json::from_str(&row.imu_json).map_err(anyhow::Error::from)?;
    // The completed steps' windows were counted on the sample clock of that time.
    let station: serde_json::Value =
        serde_json::from_str(&row.station_json).map_err(anyhow::Error::from)?;
    if let Some(rate) = station["imu_rate_hz"].as_f64()
        && rate != state.config.imu_rate
    {
        return Err(ApiError::Conflict(format!(
            "run {id} was measured at an IMU rate of {rate} Hz; the station now runs at {} Hz",
            state.config.imu_rate
        )));
    }
    let mut steps = storage::steps(&state.pool, id).await?;
    // Â − Â0 of a position needs its static and rotation windows in one bias epoch and
    // on one sample clock; a restarted station (or IMU) starts both anew. So a resume
    // reuses only whole positions and measures a partly done one again from its first
    // azimuth (the earlier samples stay logged).
    let partial: std::collections::BTreeSet<i64> = steps
        .iter()
        .filter(|s| s.state != "done")
        .map(|s| s.position)
        .collect();
    for &position in &partial {
        let reopened = storage::reopen_position(&state.pool, id, position).await?;
        if reopened > 0 {
            for s in steps.iter_mut().filter(|s| s.position == position) {
                s.state = "pending".into();
                s.first_index = None;
                s.last_index = None;
                s.samples = 0;
                s.lost = 0;
                s.stats_json = None;
            }
            storage::insert_event(
                &state.pool,
                id,
                "resume",
                &format!(
                    "position {position}: {reopened} completed step(s) measured again, so that \
                     its static and rotation windows share one bias epoch"
                ),
            )
            .await?;
        }
    }
    // The sample clock may restart with the station or the IMU: the samples of this
    // attempt are told apart from the earlier ones by their attempt number.
    let attempt = storage::begin_attempt(&state.pool, id).await?;
    storage::insert_event(
        &state.pool,
        id,
        "resume",
        &format!("attempt {attempt}: resumed"),
    )
    .await?;
    let spec = RunSpec {
        id,
        plan,
        imu,
        warmup_s: 0.0,
        steps,
    };
    *slot = Some(spawn(state, spec, RunState::Running));
    Ok(())
}

/// Longest wait of a new run for the previous one to finish stopping the table.
const ENDING_GRACE: Duration = Duration::from_secs(10);

/// A plan with its warm-up over calib-solver's 24 h of sample clock is refused naming
/// `warmup_s` (the plan alone is checked by `Plan::validate`).
fn check_duration(plan: &Plan, warmup_s: f64) -> Result<(), ApiError> {
    let max = calib_solver::plan::MAX_DURATION_S;
    let total = plan.duration_s() + warmup_s;
    if total > max {
        return Err(ApiError::invalid(
            "warmup_s",
            format!(
                "warmup_s: with its {warmup_s} s warm-up the plan takes {:.1} h of sample \
                 clock; at most {:.0} h",
                total / 3600.0,
                max / 3600.0
            ),
        ));
    }
    Ok(())
}

struct RunSpec {
    id: i64,
    plan: Plan,
    imu: ImuLayout,
    warmup_s: f64,
    steps: Vec<StepRow>,
}

fn spawn(state: &AppState, spec: RunSpec, initial: RunState) -> Active {
    let abort = CancellationToken::new();
    let steps_total = spec.steps.len() as i64;
    let (progress_tx, progress_rx) = watch::channel(Progress {
        state: initial,
        fraction: 0.0,
        step: "starting".into(),
        step_index: None,
        steps_total,
        eta_s: None,
        error: None,
        samples: 0,
    });
    let (sample_tx, sample_rx) = mpsc::channel(8192);
    state.devices.attach(sample_tx);
    let id = spec.id;
    let task = {
        let state = state.clone();
        let abort = abort.clone();
        tokio::spawn(async move {
            let mut run = Procedure::new(state.clone(), spec, abort, progress_tx, sample_rx);
            run.execute().await;
            state.devices.detach();
        })
    };
    Active {
        id,
        abort,
        progress: progress_rx,
        task,
    }
}

// ---------------------------------------------------------------------------------
// The procedure task

/// Why the procedure stopped before the end.
#[derive(Debug, thiserror::Error)]
enum Stop {
    #[error("aborted by request")]
    Aborted,
    #[error("the station is shutting down")]
    Shutdown,
    #[error("table: {what}: {source}")]
    Table {
        what: String,
        #[source]
        source: TableError,
    },
    #[error("IMU: no sample for {0:.1} s")]
    ImuSilent(f64),
    /// Frames kept arriving but none was valid.
    #[error("IMU: no valid sample for {secs:.1} s: {rejected} frames rejected ({reasons})")]
    ImuRejecting {
        secs: f64,
        rejected: u64,
        reasons: String,
    },
    #[error("IMU: the link closed (device disconnected)")]
    ImuClosed,
    #[error("window: {0}")]
    Gating(#[from] calib_solver::GatingError),
    #[error("storage: {0}")]
    Storage(#[from] storage::StorageError),
    #[error("solve: {0}")]
    Solve(String),
    #[error(
        "the gyro never showed the table settled at {expected_dps:.3} °/s (last 10 ms mean \
         {seen_dps:.3} °/s) within 60 s of samples: check --imu-gyro and --imu-rate"
    )]
    NotSettled { expected_dps: f64, seen_dps: f64 },
}

/// Watches 10 ms block means of the gyro magnitude for motion other than expected.
struct MotionDetector {
    expected_radps: f64,
    tolerance_radps: f64,
    block: u64,
    n: u64,
    sum: [f64; 3],
    last_mean_radps: f64,
    /// Whether any gyro word of the current block was non-zero.
    any_gyro: bool,
}

impl MotionDetector {
    fn new(expected_radps: f64, rate_hz: f64) -> Self {
        MotionDetector {
            expected_radps: expected_radps.abs(),
            // Earth rate, gyro bias and scale errors stay well inside this; a move at
            // the positioning speed or a rate still ramping does not.
            tolerance_radps: 0.02 + 0.005 * expected_radps.abs(),
            block: ((rate_hz / 100.0).round() as u64).max(1),
            n: 0,
            sum: [0.0; 3],
            last_mean_radps: 0.0,
            any_gyro: false,
        }
    }

    /// Adds a sample; at the end of a block that shows unexpected motion, returns the
    /// block's last index.
    fn push(&mut self, s: &Sample) -> Option<u64> {
        for c in 0..3 {
            self.sum[c] += s.gyro_radps[c];
            self.any_gyro |= s.gyro_radps[c] != 0.0;
        }
        self.n += 1;
        if self.n < self.block {
            return None;
        }
        let n = self.n as f64;
        let mean = self.sum.map(|v| v / n);
        self.n = 0;
        self.sum = [0.0; 3];
        self.last_mean_radps = mean.iter().map(|v| v * v).sum::<f64>().sqrt();
        // A unit whose gyro words are all exactly zero has no gyro output (a real gyro
        // is never exactly 0 on three axes): then the settle time alone applies.
        let blind = !std::mem::take(&mut self.any_gyro);
        (!blind && (self.last_mean_radps - self.expected_radps).abs() > self.tolerance_radps)
            .then_some(s.index)
    }
}

struct Procedure {
    state: AppState,
    id: i64,
    plan: Plan,
    imu: ImuLayout,
    geometry: TableGeometry,
    warmup_s: f64,
    steps: Vec<StepRow>,
    rate_hz: f64,
    table: TableHandle,
    abort: CancellationToken,
    progress: watch::Sender<Progress>,
    samples: mpsc::Receiver<Sample>,
    /// Samples waiting to go to the writer, all of step `batch_step`.
    batch: Vec<Sample>,
    batch_step: Option<i64>,
    /// Step the incoming samples belong to.
    current_step: Option<i64>,
    last_index: Option<u64>,
    logged: u64,
    started: Instant,
    last_progress: Instant,
    /// Sample-clock seconds of the whole plan and of the steps done, for `fraction`.
    plan_s: f64,
    done_s: f64,
    /// The writer's failure count when the run started: any later failure ends it.
    storage_faults: u64,
    /// IMU counters when the last sample arrived (at most every 100 ms), so that a
    /// silence can say how many frames were rejected meanwhile.
    imu_counters: table_driver::imu::ImuCountersSnapshot,
}

const BATCH: usize = 1000;

impl Procedure {
    fn new(
        state: AppState,
        spec: RunSpec,
        abort: CancellationToken,
        progress: watch::Sender<Progress>,
        samples: mpsc::Receiver<Sample>,
    ) -> Self {
        let rate_hz = state.config.imu_rate;
        // Pinned: a table unplugged and replugged under the run fails it.
        let table = state.devices.table.pinned();
        let mut p = Procedure {
            id: spec.id,
            geometry: geometry(&state),
            warmup_s: spec.warmup_s,
            rate_hz,
            table,
            abort,
            progress,
            samples,
            batch: Vec::with_capacity(BATCH),
            batch_step: None,
            current_step: None,
            last_index: None,
            logged: 0,
            started: Instant::now(),
            last_progress: Instant::now(),
            plan_s: 0.0,
            done_s: 0.0,
            storage_faults: state.writer.fault_count(),
            imu_counters: state.devices.imu_counters(),
            plan: spec.plan,
            imu: spec.imu,
            steps: spec.steps,
            state,
        };
        p.plan_s = p.warmup_s + p.steps.iter().map(|s| p.step_s(s)).sum::<f64>();
        p.done_s = p
            .steps
            .iter()
            .filter(|s| s.state == "done")
            .map(|s| p.step_s(s))
            .sum();
        p
    }

    /// Nominal sample-clock duration of a step (recording windows only).
    fn step_s(&self, s: &StepRow) -> f64 {
        match s.kind.as_str() {
            "static" => self.plan.settle_s + self.plan.static_dwell_s,
            _ => self.plan.settle_s + self.plan.revolution_s() * f64::from(self.plan.revolutions),
        }
    }

    async fn execute(&mut self) {
        let mut outcome = self.procedure().await.map_err(|e| self.explain(e));
        if outcome.is_ok() {
            // Everything of a completed run (its result too) is on disk, or it failed.
            self.flush_batch().await.ok();
            if let Err(e) = self.state.writer.flush().await {
                outcome = Err(Stop::Storage(e));
            }
        }
        let (state, error) = match &outcome {
            Ok(()) => (RunState::Completed, None),
            Err(Stop::Aborted) => (RunState::Aborted, None),
            Err(Stop::Shutdown) => (RunState::Interrupted, Some(Stop::Shutdown.to_string())),
            Err(e) => (RunState::Failed, Some(e.to_string())),
        };
        if !matches!(outcome, Ok(())) {
            if let Some(e) = &error {
                tracing::warn!(run = self.id, "run ends {}: {e}", state.as_str());
            }
            // The run's samples go to disk first (quick: the writer is not waiting for
            // the table), so `samples_logged` is final once the end is visible.
            let _ = self.flush_batch().await;
            let _ = tokio::time::timeout(Duration::from_secs(2), self.state.writer.flush()).await;
            // Published at once: the table may take seconds to stop (or not answer).
            let published = error.clone();
            let logged = self.logged;
            self.progress.send_modify(|p| {
                p.samples = logged;
                p.state = state;
                p.error = published;
                p.eta_s = Some(0.0);
            });
            self.event(
                "stop",
                format!(
                    "{}{}",
                    state.as_str(),
                    error
                        .as_deref()
                        .map(|e| format!(": {e}"))
                        .unwrap_or_default()
                ),
            )
            .await;
            self.safe_stop().await;
        }
        // Samples first, then the final state, then tell the watchers.
        let _ = self.flush_batch().await;
        let _ = self
            .state
            .writer
            .send(Write::State {
                run_id: self.id,
                state: state.as_str().into(),
                error: error.clone(),
                started: false,
                finished: true,
            })
            .await;
        if let Err(e) = self.state.writer.flush().await {
            tracing::error!(
                run = self.id,
                error = %e,
                "could not persist the run's end yet: the writer retries it until the \
                 database accepts writes"
            );
        }
        tracing::info!(
            run = self.id,
            samples = self.logged,
            "run {}",
            state.as_str()
        );
        let logged = self.logged;
        self.progress.send_modify(|p| {
            p.samples = logged;
            p.state = state;
            p.error = error;
            p.eta_s = Some(0.0);
            if state == RunState::Completed {
                p.fraction = 1.0;
                p.step = "completed".into();
            }
        });
    }

    async fn procedure(&mut self) -> Result<(), Stop> {
        self.set_state(RunState::Running, true).await?;
        self.event("start", format!("run {} started", self.id))
            .await;
        self.prepare_table().await?;
        if self.warmup_s > 0.0 {
            self.warm_up().await?;
        }
        let mut position: Option<i64> = None;
        let pending: Vec<StepRow> = self
            .steps
            .iter()
            .filter(|s| s.state != "done")
            .cloned()
            .collect();
        for step in pending {
            if position != Some(step.position) {
                self.go_to_position(&step).await?;
                position = Some(step.position);
            }
            self.current_step = Some(step.index);
            self.state
                .writer
                .send(Write::StepRunning {
                    run_id: self.id,
                    index: step.index,
                })
                .await?;
            self.publish(true);
            let stats = match step.kind.as_str() {
                "static" => StepStats::Static(self.static_step(&step).await?),
                _ => StepStats::Rotation(self.rotation_step(&step).await?),
            };
            self.finish_step(&step, stats).await?;
        }
        self.current_step = None;
        self.park().await?;
        self.solve().await
    }

    // ---- table ----

    /// Awaits a table command while consuming (and logging) IMU samples.
    async fn table_op<T>(
        &mut self,
        what: impl Into<String>,
        fut: impl Future<Output = Result<T, TableError>>,
    ) -> Result<T, Stop> {
        tokio::pin!(fut);
        loop {
            tokio::select! {
                biased;
                _ = self.abort.cancelled() => return Err(Stop::Aborted),
                _ = self.state.shutdown.cancelled() => return Err(Stop::Shutdown),
                r = &mut fut => {
                    return r.map_err(|source| Stop::Table { what: what.into(), source });
                }
                s = next_sample(&mut self.samples, self.state.config.imu_timeout_s) => {
                    let s = s?;
                    self.log(s).await?;
                }
            }
        }
    }

    fn motion_timeout(&self, distance_deg: f64) -> Duration {
        Duration::from_secs_f64(
            self.state.config.motion_timeout_s + distance_deg.abs() / self.state.config.move_dps,
        )
    }

    fn controller_axis(n: u8) -> Axis {
        Axis::from_number(n).unwrap_or(Axis::Outer)
    }

    fn outer(&self) -> Axis {
        Self::controller_axis(self.geometry.outer.controller_axis)
    }

    /// Clears a fault latched by an earlier run (an interlock still open fails the
    /// next motion command again), enables the axes, stops the outer axis, puts every
    /// axis in position mode and homes the table if the controller reports it unhomed.
    async fn prepare_table(&mut self) -> Result<(), Stop> {
        let t = self.table.clone();
        let st = self.table_op("STAT? 1", t.status(Axis::Outer)).await?;
        if st.fault() {
            let t = self.table.clone();
            self.table_op("CLR", t.clear()).await?;
            self.event("table", "cleared a latched fault (CLR)".to_string())
                .await;
        }
        let t = self.table.clone();
        self.table_op("enable all axes", t.enable(AxisSel::All))
            .await?;
        let outer = self.outer();
        self.wait_stopped(outer).await?;
        for axis in Axis::ALL {
            let t = self.table.clone();
            self.table_op(
                format!("MODE {} POS", axis.number()),
                t.set_mode(axis, Mode::Pos),
            )
            .await?;
        }
        let mut homed = true;
        for axis in Axis::ALL {
            let t = self.table.clone();
            let st = self
                .table_op(format!("STAT? {}", axis.number()), t.status(axis))
                .await?;
            homed &= st.homed();
        }
        if !homed {
            self.event("table", "homing every axis (HOME ALL)".to_string())
                .await;
            let t = self.table.clone();
            let timeout = self.motion_timeout(360.0);
            self.table_op("HOME ALL", t.home(AxisSel::All, timeout))
                .await?;
        }
        Ok(())
    }

    /// Moves a controller axis in position mode and waits until it is in position.
    async fn move_axis(&mut self, axis: Axis, deg: f64) -> Result<(), Stop> {
        let t = self.table.clone();
        let vel = self.state.config.move_dps;
        let timeout = self.motion_timeout(360.0);
        self.table_op(
            format!("move axis {} to {deg:.3}°", axis.number()),
            t.move_to(axis, deg, Some(vel), timeout),
        )
        .await?;
        Ok(())
    }

    async fn go_to_position(&mut self, step: &StepRow) -> Result<(), Stop> {
        self.event(
            "position",
            format!(
                "position {}: γ = {}°, β = {}°",
                step.position, step.gamma_deg, step.beta_deg
            ),
        )
        .await;
        self.current_step = Some(step.index);
        self.publish_label(format!(
            "position {}/{}, moving",
            step.position,
            self.plan.positions.len()
        ));
        let az = step.azimuth_deg.unwrap_or(0.0);
        let c = self
            .geometry
            .controller_deg(az, step.beta_deg, step.gamma_deg);
        let inner = Self::controller_axis(self.geometry.inner.controller_axis);
        let middle = Self::controller_axis(self.geometry.middle.controller_axis);
        self.move_axis(inner, wrap_180(c[inner.index()])).await?;
        self.move_axis(middle, wrap_180(c[middle.index()])).await?;
        Ok(())
    }

    /// Leaves the table parked once every step is done: every axis to `--park-deg`
    /// (controller angles), in position.
    async fn park(&mut self) -> Result<(), Stop> {
        let park = self.state.config.park_deg.0;
        self.publish_label("parking the table".into());
        for axis in Axis::ALL {
            let t = self.table.clone();
            self.table_op(
                format!("MODE {} POS", axis.number()),
                t.set_mode(axis, Mode::Pos),
            )
            .await?;
        }
        let t = self.table.clone();
        let vel = self.state.config.move_dps;
        let timeout = self.motion_timeout(360.0);
        let moves = async move {
            futures::future::try_join_all(
                Axis::ALL.map(|a| t.move_to(a, park[a.index()], Some(vel), timeout)),
            )
            .await
            .map(|_| ())
        };
        let [a1, a2, a3] = park;
        self.table_op(format!("park at {a1}°, {a2}°, {a3}°"), moves)
            .await?;
        self.event(
            "table",
            format!("table parked at {a1}°, {a2}°, {a3}° (controller angles)"),
        )
        .await;
        Ok(())
    }

    /// STOP on one axis, then waits until it is at rest, consuming samples.
    async fn wait_stopped(&mut self, axis: Axis) -> Result<(), Stop> {
        let t = self.table.clone();
        let timeout = self.motion_timeout(0.0);
        self.table_op(
            format!("stop axis {}", axis.number()),
            t.stop_and_wait(axis, timeout),
        )
        .await
    }

    /// Controlled stop of every axis after a failure; ABORT if that fails.
    async fn safe_stop(&mut self) {
        let t = self.table.clone();
        let stop = tokio::time::timeout(Duration::from_secs(5), t.stop(AxisSel::All));
        let r = self.drain_while(stop).await;
        match r {
            Ok(Ok(())) => {
                self.event("table", "table stopped (STOP ALL)".to_string())
                    .await
            }
            other => {
                let why = match other {
                    Ok(Err(e)) => e.to_string(),
                    _ => "no reply within 5 s".into(),
                };
                tracing::warn!(run = self.id, "STOP ALL failed ({why}); sending ABORT");
                let t = self.table.clone();
                let abort = tokio::time::timeout(Duration::from_secs(5), t.abort());
                let r = self.drain_while(abort).await;
                let msg = match r {
                    Ok(Ok(())) => format!("STOP ALL failed ({why}); ABORT sent"),
                    Ok(Err(e)) => format!("STOP ALL failed ({why}); ABORT failed too: {e}"),
                    Err(_) => format!("STOP ALL failed ({why}); ABORT got no reply"),
                };
                self.event("table", msg).await;
            }
        }
    }

    /// Awaits `fut` while consuming whatever samples still arrive. The run has ended
    /// (its end is published with its sample count): they are not logged to it.
    async fn drain_while<F: Future>(&mut self, fut: F) -> F::Output {
        tokio::pin!(fut);
        let mut imu_ok = true;
        loop {
            tokio::select! {
                biased;
                r = &mut fut => return r,
                s = self.samples.recv(), if imu_ok => match s {
                    Some(_) => {}
                    None => imu_ok = false,
                },
            }
        }
    }

    // ---- samples ----

    async fn log(&mut self, s: Sample) -> Result<(), Stop> {
        if let Some(reason) = self.state.writer.fault_since(self.storage_faults) {
            return Err(Stop::Storage(storage::StorageError::Fault(reason)));
        }
        if self.batch_step != self.current_step && !self.batch.is_empty() {
            self.flush_batch().await?;
        }
        self.batch_step = self.current_step;
        self.batch.push(s);
        self.last_index = Some(s.index);
        self.logged += 1;
        if self.logged.is_multiple_of(128) {
            self.imu_counters = self.state.devices.imu_counters();
        }
        if self.batch.len() >= BATCH {
            self.flush_batch().await?;
        }
        Ok(())
    }

    async fn flush_batch(&mut self) -> Result<(), Stop> {
        if self.batch.is_empty() {
            return Ok(());
        }
        let samples = std::mem::replace(&mut self.batch, Vec::with_capacity(BATCH));
        self.state
            .writer
            .send(Write::Samples {
                run_id: self.id,
                step: self.batch_step,
                samples,
            })
            .await?;
        Ok(())
    }

    /// The next sample, logged; fails on IMU silence, a closed link, abort or shutdown.
    async fn sample(&mut self) -> Result<Sample, Stop> {
        let s = tokio::select! {
            biased;
            _ = self.abort.cancelled() => return Err(Stop::Aborted),
            _ = self.state.shutdown.cancelled() => return Err(Stop::Shutdown),
            s = next_sample(&mut self.samples, self.state.config.imu_timeout_s) => s?,
        };
        self.log(s).await?;
        Ok(s)
    }

    /// Consumes samples up to and including sample index `last`.
    async fn discard_until(&mut self, last: u64) -> Result<(), Stop> {
        while self.last_index.is_none_or(|i| i < last) {
            self.sample().await?;
            self.tick();
        }
        Ok(())
    }

    /// Settles before a window and returns its first sample index: `settle_s` after
    /// "now" and `settle_s` after the last motion the gyro shows.
    ///
    /// "Now" is the newest sample decoded when the table reported in position / at rate,
    /// not the last one this task consumed (samples still queued towards the run were
    /// taken earlier). A device buffer upstream of the decoder can still hold samples
    /// from before the table got there, so the gyro has the last word: every 10 ms block
    /// whose mean rate differs from `expected_radps` (0 at rest, ω in rotation) by more
    /// than the tolerance restarts the settling. A table the gyro never sees settle
    /// (e.g. wrong `--imu-gyro`) fails the run after a minute of samples.
    async fn settle(&mut self, expected_radps: f64) -> Result<u64, Stop> {
        let settle = calib_solver::plan::window_samples(self.plan.settle_s, self.rate_hz);
        let now = self.last_index.max(self.state.devices.last_decoded_index());
        let mut start = now.map_or(0, |i| i + 1) + settle;
        let give_up = start + calib_solver::plan::window_samples(60.0, self.rate_hz);
        let mut det = MotionDetector::new(expected_radps, self.rate_hz);
        while self.last_index.is_none_or(|i| i + 1 < start) {
            let s = self.sample().await?;
            if let Some(moving) = det.push(&s) {
                start = start.max(moving + 1 + settle);
            }
            if s.index > give_up {
                return Err(Stop::NotSettled {
                    expected_dps: expected_radps.to_degrees(),
                    seen_dps: det.last_mean_radps.to_degrees(),
                });
            }
            self.tick();
        }
        Ok(start)
    }

    async fn warm_up(&mut self) -> Result<(), Stop> {
        self.current_step = None;
        self.publish_label("warm-up".into());
        self.event("warm-up", format!("warm-up {} s", self.warmup_s))
            .await;
        let n = calib_solver::plan::window_samples(self.warmup_s, self.rate_hz);
        let until = self.last_index.map_or(0, |i| i + 1) + n;
        self.discard_until(until.saturating_sub(1)).await?;
        self.done_s += self.warmup_s;
        Ok(())
    }

    async fn static_step(&mut self, step: &StepRow) -> Result<StaticStats, Stop> {
        let az = step.azimuth_deg.unwrap_or(0.0);
        let c = self
            .geometry
            .controller_deg(az, step.beta_deg, step.gamma_deg);
        let outer = self.outer();
        self.move_axis(outer, command_deg(outer, c[outer.index()]))
            .await?;
        let first = self.settle(0.0).await?;
        let n = calib_solver::plan::window_samples(self.plan.static_dwell_s, self.rate_hz);
        let mut acc = StaticAccumulator::new(first, n, self.rate_hz)?;
        while !acc.is_done() {
            let s = self.sample().await?;
            if s.index >= first {
                acc.push(s.index, &s.accel_mps2)?;
            }
            self.tick_within(step, (s.index.saturating_sub(first)) as f64 / n as f64);
        }
        Ok(acc.finish()?)
    }

    async fn rotation_step(&mut self, step: &StepRow) -> Result<RotationStats, Stop> {
        let (axis_n, rate) = self.geometry.outer_rate_command(self.plan.rate_dps);
        let outer = Self::controller_axis(axis_n);
        let t = self.table.clone();
        self.table_op("MODE outer RATE", t.set_mode(outer, Mode::Rate))
            .await?;
        let t = self.table.clone();
        let acc = self.state.config.rate_accel_dps2;
        let timeout =
            Duration::from_secs_f64(self.state.config.motion_timeout_s + rate.abs() / acc);
        self.table_op(
            format!("spin axis {} at {rate} °/s", outer.number()),
            t.spin(outer, rate, Some(acc), timeout),
        )
        .await?;
        let first = self.settle(self.plan.rate_dps.to_radians()).await?;
        let mut gate = RotationGate::new(
            first,
            self.rate_hz,
            self.plan.rate_dps,
            self.plan.revolutions,
        )?;
        let span = (gate.last_index() - first + 1) as f64;
        while !gate.is_done() {
            let s = self.sample().await?;
            if s.index >= first {
                gate.push(s.index, &s.accel_mps2)?;
            }
            self.tick_within(step, (s.index.saturating_sub(first)) as f64 / span);
        }
        let stats = gate.finish()?;
        self.wait_stopped(outer).await?;
        let t = self.table.clone();
        self.table_op("MODE outer POS", t.set_mode(outer, Mode::Pos))
            .await?;
        Ok(stats)
    }

    async fn finish_step(&mut self, step: &StepRow, stats: StepStats) -> Result<(), Stop> {
        self.flush_batch().await?;
        let (first, last, count, lost) = match &stats {
            StepStats::Static(s) => (s.first_index, s.last_index, s.count, s.lost),
            StepStats::Rotation(r) => (r.start_index, r.last_index, r.count, r.lost),
        };
        let json = serde_json::to_string(&stats).map_err(|e| Stop::Solve(e.to_string()))?;
        self.state
            .writer
            .send(Write::StepDone {
                run_id: self.id,
                step: StepDone {
                    index: step.index,
                    first_index: first as i64,
                    last_index: last as i64,
                    samples: count as i64,
                    lost: lost as i64,
                    stats_json: json.clone(),
                },
            })
            .await?;
        // A finished step is on disk before the next one starts (a crash loses at most
        // the step in progress; resume reuses this one).
        self.state.writer.flush().await?;
        if let Some(s) = self.steps.iter_mut().find(|s| s.index == step.index) {
            s.state = "done".into();
            s.stats_json = Some(json);
            s.first_index = Some(first as i64);
            s.last_index = Some(last as i64);
            s.samples = count as i64;
            s.lost = lost as i64;
        }
        self.done_s += self.step_s(step);
        self.publish(true);
        Ok(())
    }

    // ---- solve ----

    async fn solve(&mut self) -> Result<(), Stop> {
        self.flush_batch().await?;
        self.set_state(RunState::Solving, false).await?;
        self.publish_label("solving".into());
        let mut stats = Vec::with_capacity(self.steps.len());
        for s in &self.steps {
            let json = s
                .stats_json
                .as_deref()
                .ok_or_else(|| Stop::Solve(format!("step {} has no statistics", s.index)))?;
            let st: StepStats = serde_json::from_str(json)
                .map_err(|e| Stop::Solve(format!("step {}: {e}", s.index)))?;
            stats.push((s.clone(), st));
        }
        let noise = crate::planning::noise_of_run(&self.state, self.id).await;
        let result = crate::solve::solve_with_noise(
            &self.state,
            &self.plan,
            &self.imu,
            &self.geometry,
            &stats,
            &noise,
        )
        .map_err(Stop::Solve)?;
        self.state
            .writer
            .send(Write::Result {
                run_id: self.id,
                result_json: result.to_string(),
            })
            .await?;
        self.event("solved", "lever arms solved".to_string()).await;
        Ok(())
    }

    // ---- bookkeeping ----

    async fn set_state(&mut self, state: RunState, started: bool) -> Result<(), Stop> {
        self.state
            .writer
            .send(Write::State {
                run_id: self.id,
                state: state.as_str().into(),
                error: None,
                started,
                finished: false,
            })
            .await?;
        self.progress.send_modify(|p| p.state = state);
        Ok(())
    }

    async fn event(&mut self, kind: &str, message: String) {
        tracing::info!(run = self.id, kind, "{message}");
        let _ = self
            .state
            .writer
            .send(Write::Event {
                run_id: self.id,
                kind: kind.into(),
                message,
            })
            .await;
    }

    fn label(&self, step: &StepRow) -> String {
        let positions = self.plan.positions.len();
        match (step.kind.as_str(), step.azimuth_deg) {
            ("static", Some(az)) => {
                let n = (az / 360.0 * f64::from(self.plan.azimuths)).round() as u32 + 1;
                format!(
                    "position {}/{positions}, azimuth {n}/{}",
                    step.position, self.plan.azimuths
                )
            }
            _ => format!(
                "position {}/{positions}, rotation, {} revolutions",
                step.position, self.plan.revolutions
            ),
        }
    }

    fn publish_label(&mut self, label: String) {
        let step_index = self.current_step;
        self.progress.send_modify(|p| {
            p.step = label;
            p.step_index = step_index;
        });
    }

    /// Publishes progress now (`force`) or at most every 100 ms.
    fn publish(&mut self, force: bool) {
        self.publish_with(force, 0.0);
    }

    fn tick(&mut self) {
        self.publish_with(false, 0.0);
    }

    fn tick_within(&mut self, _step: &StepRow, within: f64) {
        self.publish_with(false, within.clamp(0.0, 1.0));
    }

    fn publish_with(&mut self, force: bool, within: f64) {
        if !force && self.last_progress.elapsed() < Duration::from_millis(100) {
            return;
        }
        self.last_progress = Instant::now();
        let current = self
            .current_step
            .and_then(|i| self.steps.iter().find(|s| s.index == i).cloned());
        let mut done_s = self.done_s;
        let label = match &current {
            Some(s) => {
                if s.state != "done" {
                    done_s += within * self.step_s(s);
                }
                self.label(s)
            }
            None => self.progress.borrow().step.clone(),
        };
        let fraction = if self.plan_s > 0.0 {
            (done_s / self.plan_s).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let elapsed = self.started.elapsed().as_secs_f64();
        let eta_s = (fraction > 0.01).then(|| elapsed * (1.0 - fraction) / fraction);
        let step_index = self.current_step;
        let logged = self.logged;
        self.progress.send_modify(|p| {
            p.samples = logged;
            p.fraction = fraction;
            p.step = label;
            p.step_index = step_index;
            p.eta_s = eta_s;
        });
    }
}

impl Procedure {
    /// An IMU silence during which frames were rejected says how many and why.
    fn explain(&self, e: Stop) -> Stop {
        let Stop::ImuSilent(secs) = e else {
            return e;
        };
        let now = self.state.devices.imu_counters();
        let rejected = now.rejected.saturating_sub(self.imu_counters.rejected);
        if rejected == 0 {
            return Stop::ImuSilent(secs);
        }
        let (a, b) = (
            &now.rejected_by_reason,
            &self.imu_counters.rejected_by_reason,
        );
        let reasons = [
            ("crc", a.crc.saturating_sub(b.crc)),
            ("checksum", a.checksum.saturating_sub(b.checksum)),
            ("parse", a.parse.saturating_sub(b.parse)),
            ("invalid", a.invalid.saturating_sub(b.invalid)),
        ]
        .iter()
        .filter(|(_, n)| *n > 0)
        .map(|(k, n)| format!("{k} {n}"))
        .collect::<Vec<_>>()
        .join(", ");
        Stop::ImuRejecting {
            secs,
            rejected,
            reasons,
        }
    }
}

/// The outer (spun) axis's target as the protocol reports that axis: [0, 360) on
/// controller axis 1, else (−180, 180] (a wiring's sign and zero offset can leave
/// either range).
fn command_deg(axis: Axis, deg: f64) -> f64 {
    if axis == Axis::Outer {
        deg.rem_euclid(360.0)
    } else {
        wrap_180(deg)
    }
}

/// An angle in (−180, 180]: the middle and inner axes' range, whichever controller
/// axes they are.
fn wrap_180(deg: f64) -> f64 {
    let w = (deg + 180.0).rem_euclid(360.0) - 180.0;
    if w == -180.0 { 180.0 } else { w }
}

async fn next_sample(rx: &mut mpsc::Receiver<Sample>, timeout_s: f64) -> Result<Sample, Stop> {
    match tokio::time::timeout(Duration::from_secs_f64(timeout_s), rx.recv()).await {
        Ok(Some(s)) => Ok(s),
        Ok(None) => Err(Stop::ImuClosed),
        Err(_) => Err(Stop::ImuSilent(timeout_s)),
    }
}

/// `POST /api/plan/predict`: observability and predicted uncertainty of a plan.
pub fn predict(
    state: &AppState,
    plan: &Plan,
    imu: &ImuLayout,
    allow_unobservable: bool,
) -> Result<serde_json::Value, ApiError> {
    validate(state, plan, imu, allow_unobservable)?;
    crate::solve::predict(state, plan, imu, &geometry(state))
        .map_err(|e| ApiError::invalid("plan", e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(index: u64, gyro_radps: [f64; 3]) -> Sample {
        Sample {
            index,
            accel_mps2: [0.0, 9.8, 0.0],
            gyro_radps,
            temperature_c: 25.0,
        }
    }

    fn blocks(det: &mut MotionDetector, gyro: [f64; 3], n: u64) -> Vec<u64> {
        (0..n).filter_map(|i| det.push(&sample(i, gyro))).collect()
    }

    #[test]
    fn motion_detector_sees_unexpected_motion_only() {
        // At rest: Earth rate and bias are not motion; a move at 5 °/s is.
        let mut det = MotionDetector::new(0.0, 1000.0);
        assert!(blocks(&mut det, [7e-5, 2e-5, -1e-5], 100).is_empty());
        assert_eq!(blocks(&mut det, [0.0, 0.09, 0.0], 20), vec![9, 19]);
        // Spinning at 90 °/s: the rate itself is expected; a rate still ramping is not.
        let w = 90f64.to_radians();
        let mut det = MotionDetector::new(w, 1000.0);
        assert!(blocks(&mut det, [0.0, w * (1.0 + 5e-4), 0.0], 100).is_empty());
        assert_eq!(blocks(&mut det, [0.0, 0.8 * w, 0.0], 10), vec![9]);
    }

    #[test]
    fn motion_detector_ignores_a_unit_without_gyro_output() {
        let mut det = MotionDetector::new(90f64.to_radians(), 1000.0);
        assert!(blocks(&mut det, [0.0; 3], 100).is_empty());
    }
}
