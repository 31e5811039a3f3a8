//! The lever-arm procedure (calibration-method.md "The procedure"), one task per run,
//! every window on the IMU sample clock (index ÷ rate):
//!
//! prepare the table → optional warm-up → for each position: γ on the inner axis and β
//! on the middle axis → for each azimuth α_n: a static step (outer axis to α_n, settle,
//! record `static_dwell_s` into a `StaticAccumulator`) → the rotation step (outer axis
//! at ω, settle, gate whole revolutions with `RotationGate`, stop) → park → solve.
//!
//! A resumed run skips the steps already done. Any device error, timeout, fault or IMU
//! silence ends the run `failed` after a controlled stop (ABORT if the stop fails); an
//! abort request ends it `aborted`; a station shutdown `interrupted`.

use std::future::Future;
use std::time::Duration;

use calib_solver::geometry::TableGeometry;
use calib_solver::{
    ImuLayout, NoiseModel, Plan, RotationGate, RotationStats, StaticAccumulator, StaticStats,
    TypeBInputs,
};
use table_driver::table::{Axis, AxisSel, Mode, TableError, TableHandle};

use super::motion::MotionDetector;
use super::progress::Publisher;
use super::recorder::Recorder;
use super::source::SampleSource;
use super::{RunContext, Stop, Timing};
use crate::model::{EventKind, RunState, StepKind, StepRow, StepState, StepStats};
use crate::storage::StepDone;

/// What a lever-arm run measures.
pub(super) struct Spec {
    pub plan: Plan,
    pub imu: ImuLayout,
    pub warmup_s: f64,
    /// Every step of the plan (those done by an earlier attempt are skipped).
    pub steps: Vec<StepRow>,
    pub geometry: TableGeometry,
    /// The noise model and Type B inputs the run is solved with.
    pub noise: NoiseModel,
    pub type_b: TypeBInputs,
    /// Site latitude for the gyro biases (none: null biases).
    pub site_latitude_deg: Option<f64>,
}

/// Carries out the run to its end (the end written and published).
pub(super) async fn run(ctx: RunContext, spec: Spec) {
    let mut p = Procedure::new(ctx, spec);
    p.execute().await;
}

struct Procedure {
    id: i64,
    spec: Spec,
    timing: Timing,
    table: TableHandle,
    src: SampleSource,
    rec: Recorder,
    progress: Publisher,
    /// Sample-clock seconds of the whole plan and of the steps done, for `fraction`.
    plan_s: f64,
    done_s: f64,
}

impl Procedure {
    fn new(ctx: RunContext, spec: Spec) -> Self {
        let id = ctx.id;
        let (env, src, rec, progress) = ctx.into_parts();
        let mut p = Procedure {
            id,
            timing: env.timing,
            // Pinned: a table unplugged and replugged under the run fails it.
            table: env.devices.table.pinned(),
            src,
            rec,
            progress,
            plan_s: 0.0,
            done_s: 0.0,
            spec,
        };
        p.plan_s = p.spec.warmup_s + p.spec.steps.iter().map(|s| p.step_s(s)).sum::<f64>();
        p.done_s = p
            .spec
            .steps
            .iter()
            .filter(|s| s.state == StepState::Done)
            .map(|s| p.step_s(s))
            .sum();
        p
    }

    /// Runs the procedure and ends the run: written, the table stopped, published.
    async fn execute(&mut self) {
        let mut outcome = self.procedure().await.map_err(|e| self.src.explain(e));
        if outcome.is_ok() {
            // Everything of a completed run (its result too) is on disk, or it failed.
            if let Err(e) = self.rec.flush().await {
                outcome = Err(Stop::Storage(e));
            }
        }
        let (state, error) = match &outcome {
            Ok(()) => (RunState::Completed, None),
            Err(e) => e.outcome(),
        };
        if outcome.is_err() {
            if let Some(e) = &error {
                tracing::warn!(run = self.id, "run ends {state}: {e}");
            }
            let words = error
                .as_deref()
                .map(|e| format!(": {e}"))
                .unwrap_or_default();
            self.rec
                .event(EventKind::Stop, format!("{state}{words}"))
                .await;
            // The run's last samples and its end go to the writer together: one
            // transaction writes the final state and puts the step in progress back to
            // pending, so `samples_logged` is final and no step is `running` once the
            // end is visible. The end is published as soon as that is on disk, while
            // the table is being stopped (which may take seconds, or not answer).
            self.rec.end_write(state, error.clone()).await;
            let (rec, progress, src) = (&self.rec, &self.progress, &mut self.src);
            let persisted = async {
                rec.persist_end().await;
                progress.ended(state, error.clone(), rec.logged());
            };
            let ((), stopped) =
                tokio::join!(persisted, stop_table(self.table.clone(), src, self.id));
            self.rec.event(EventKind::Table, stopped).await;
            // Stopped, the table need not stay servoed either (Acutrol3000: every
            // interlock opened; logged as an event).
            self.release_table().await;
            let _ = tokio::time::timeout(Duration::from_secs(5), self.rec.writer().flush()).await;
            tracing::info!(run = self.id, samples = self.rec.logged(), "run {state}");
            return;
        }
        // However the run ended, the table need not stay servoed (Acutrol3000: every
        // interlock opened; logged as an event).
        self.release_table().await;
        // Samples first, then the final state, then tell the watchers.
        self.rec.end(state, error.clone()).await;
        tracing::info!(run = self.id, samples = self.rec.logged(), "run {state}");
        self.progress.ended(state, error, self.rec.logged());
    }

    /// The method: prepare the table, warm up, measure every position, park, solve.
    async fn procedure(&mut self) -> Result<(), Stop> {
        self.set_state(RunState::Running, true).await?;
        self.rec
            .event(EventKind::Start, format!("run {} started", self.id))
            .await;
        self.prepare_table().await?;
        if self.spec.warmup_s > 0.0 {
            self.warm_up().await?;
        }
        let mut position: Option<i64> = None;
        let pending: Vec<StepRow> = self
            .spec
            .steps
            .iter()
            .filter(|s| s.state != StepState::Done)
            .cloned()
            .collect();
        for step in pending {
            if position != Some(step.position) {
                self.go_to_position(&step).await?;
                position = Some(step.position);
            }
            self.rec.set_step(Some(step.index));
            self.rec.step_running(step.index).await?;
            self.publish(true, 0.0);
            let stats = match step.kind {
                StepKind::Static => StepStats::Static(self.static_step(&step).await?),
                StepKind::Rotation => StepStats::Rotation(self.rotation_step().await?),
            };
            self.finish_step(&step, stats).await?;
        }
        self.rec.set_step(None);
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
        self.src.table_op(&mut self.rec, what, fut).await
    }

    fn motion_timeout(&self, distance_deg: f64) -> Duration {
        Duration::from_secs_f64(
            self.timing.motion_timeout_s + distance_deg.abs() / self.timing.move_dps,
        )
    }

    fn controller_axis(n: u8) -> Axis {
        Axis::from_number(n).unwrap_or(Axis::Outer)
    }

    fn outer(&self) -> Axis {
        Self::controller_axis(self.spec.geometry.outer.controller_axis)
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
            self.rec
                .event(
                    EventKind::Table,
                    "cleared a latched fault (CLR)".to_string(),
                )
                .await;
        }
        let t = self.table.clone();
        self.table_op("enable all axes", t.enable(AxisSel::All))
            .await?;
        let outer = self.outer();
        self.wait_stopped(outer).await?;
        self.all_axes_pos().await?;
        let mut homed = true;
        for axis in Axis::ALL {
            let t = self.table.clone();
            let st = self
                .table_op(format!("STAT? {}", axis.number()), t.status(axis))
                .await?;
            homed &= st.homed();
        }
        if !homed {
            self.rec
                .event(EventKind::Table, "homing every axis (HOME ALL)".to_string())
                .await;
            let t = self.table.clone();
            let timeout = self.motion_timeout(360.0);
            self.table_op("HOME ALL", t.home(AxisSel::All, timeout))
                .await?;
        }
        Ok(())
    }

    /// Every axis in position mode.
    async fn all_axes_pos(&mut self) -> Result<(), Stop> {
        for axis in Axis::ALL {
            let t = self.table.clone();
            self.table_op(
                format!("MODE {} POS", axis.number()),
                t.set_mode(axis, Mode::Pos),
            )
            .await?;
        }
        Ok(())
    }

    /// Moves a controller axis in position mode and waits until it is in position.
    async fn move_axis(&mut self, axis: Axis, deg: f64) -> Result<(), Stop> {
        let t = self.table.clone();
        let vel = self.timing.move_dps;
        let timeout = self.motion_timeout(360.0);
        self.table_op(
            format!("move axis {} to {deg:.3}°", axis.number()),
            t.move_to(axis, deg, Some(vel), timeout),
        )
        .await?;
        Ok(())
    }

    /// γ on the inner axis and β on the middle axis, in position.
    async fn go_to_position(&mut self, step: &StepRow) -> Result<(), Stop> {
        self.rec
            .event(
                EventKind::Position,
                format!(
                    "position {}: γ = {}°, β = {}°",
                    step.position, step.gamma_deg, step.beta_deg
                ),
            )
            .await;
        self.rec.set_step(Some(step.index));
        self.progress.label(
            format!(
                "position {}/{}, moving",
                step.position,
                self.spec.plan.positions.len()
            ),
            Some(step.index),
        );
        let az = step.azimuth_deg.unwrap_or(0.0);
        let g = &self.spec.geometry;
        let c = g.controller_deg(az, step.beta_deg, step.gamma_deg);
        let inner = Self::controller_axis(g.inner.controller_axis);
        let middle = Self::controller_axis(g.middle.controller_axis);
        self.move_axis(inner, wrap_180(c[inner.index()])).await?;
        self.move_axis(middle, wrap_180(c[middle.index()])).await?;
        Ok(())
    }

    /// Leaves the table parked once every step is done: every axis to `--park-deg`
    /// (controller angles), in position.
    async fn park(&mut self) -> Result<(), Stop> {
        let park = self.timing.park_deg;
        self.progress.label("parking the table".into(), None);
        self.all_axes_pos().await?;
        let t = self.table.clone();
        let vel = self.timing.move_dps;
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
        self.rec
            .event(
                EventKind::Table,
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

    /// Opens the Acutrol3000's interlocks (the station's protocol: nothing), samples
    /// still consumed meanwhile.
    async fn release_table(&mut self) {
        if !self.table.dialect().is_acutrol() {
            return;
        }
        let t = self.table.clone();
        let _ = self
            .src
            .drain_while(async move { crate::devices::release(&t).await })
            .await;
        self.rec
            .event(
                EventKind::Table,
                "interlocks opened (:MODE:OFF ALL;:INT:OPEN ALL)".to_string(),
            )
            .await;
    }

    // ---- windows ----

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
        let rate_hz = self.timing.rate_hz;
        let settle = calib_solver::plan::window_samples(self.spec.plan.settle_s, rate_hz);
        let mut start = self.src.now().map_or(0, |i| i + 1) + settle;
        let give_up = start + calib_solver::plan::window_samples(60.0, rate_hz);
        let mut det = MotionDetector::new(expected_radps, rate_hz);
        while self.src.last_index().is_none_or(|i| i + 1 < start) {
            let s = self.src.next(&mut self.rec).await?;
            if let Some(moving) = det.push(&s) {
                start = start.max(moving + 1 + settle);
            }
            if s.index > give_up {
                return Err(Stop::NotSettled {
                    expected_dps: expected_radps.to_degrees(),
                    seen_dps: det.last_mean_radps.to_degrees(),
                });
            }
            self.publish(false, 0.0);
        }
        Ok(start)
    }

    async fn warm_up(&mut self) -> Result<(), Stop> {
        let warmup_s = self.spec.warmup_s;
        self.rec.set_step(None);
        self.progress.label("warm-up".into(), None);
        self.rec
            .event(EventKind::WarmUp, format!("warm-up {warmup_s} s"))
            .await;
        let n = calib_solver::plan::window_samples(warmup_s, self.timing.rate_hz);
        let until = self.src.last_index().map_or(0, |i| i + 1) + n;
        let last = until.saturating_sub(1);
        while self.src.last_index().is_none_or(|i| i < last) {
            self.src.next(&mut self.rec).await?;
            self.publish(false, 0.0);
        }
        self.done_s += warmup_s;
        Ok(())
    }

    /// The outer axis to α_n, settled, then `static_dwell_s` of samples.
    async fn static_step(&mut self, step: &StepRow) -> Result<StaticStats, Stop> {
        let az = step.azimuth_deg.unwrap_or(0.0);
        let c = self
            .spec
            .geometry
            .controller_deg(az, step.beta_deg, step.gamma_deg);
        let outer = self.outer();
        self.move_axis(outer, command_deg(outer, c[outer.index()]))
            .await?;
        let first = self.settle(0.0).await?;
        let rate_hz = self.timing.rate_hz;
        let n = calib_solver::plan::window_samples(self.spec.plan.static_dwell_s, rate_hz);
        let mut acc = StaticAccumulator::new(first, n, rate_hz)?;
        while !acc.is_done() {
            let s = self.src.next(&mut self.rec).await?;
            if s.index >= first {
                acc.push_imu(s.index, &s.accel_mps2, &s.gyro_radps)?;
            }
            self.publish(false, s.index.saturating_sub(first) as f64 / n as f64);
        }
        Ok(acc.finish()?)
    }

    /// The outer axis at ω, settled, whole revolutions gated, then stopped and back in
    /// position mode.
    async fn rotation_step(&mut self) -> Result<RotationStats, Stop> {
        let plan = &self.spec.plan;
        let (rate_dps, revolutions) = (plan.rate_dps, plan.revolutions);
        let (axis_n, rate) = self.spec.geometry.outer_rate_command(rate_dps);
        let outer = Self::controller_axis(axis_n);
        let t = self.table.clone();
        self.table_op("MODE outer RATE", t.set_mode(outer, Mode::Rate))
            .await?;
        let t = self.table.clone();
        let acc = self.timing.rate_accel_dps2;
        let timeout = Duration::from_secs_f64(self.timing.motion_timeout_s + rate.abs() / acc);
        self.table_op(
            format!("spin axis {} at {rate} °/s", outer.number()),
            t.spin(outer, rate, Some(acc), timeout),
        )
        .await?;
        let first = self.settle(rate_dps.to_radians()).await?;
        let mut gate = RotationGate::new(first, self.timing.rate_hz, rate_dps, revolutions)?;
        let span = (gate.last_index() - first + 1) as f64;
        while !gate.is_done() {
            let s = self.src.next(&mut self.rec).await?;
            if s.index >= first {
                gate.push_imu(s.index, &s.accel_mps2, &s.gyro_radps)?;
            }
            self.publish(false, s.index.saturating_sub(first) as f64 / span);
        }
        let stats = gate.finish()?;
        self.wait_stopped(outer).await?;
        let t = self.table.clone();
        self.table_op("MODE outer POS", t.set_mode(outer, Mode::Pos))
            .await?;
        Ok(stats)
    }

    /// The step's record on disk before the next step starts.
    async fn finish_step(&mut self, step: &StepRow, stats: StepStats) -> Result<(), Stop> {
        let (first, last, count, lost) = match &stats {
            StepStats::Static(s) => (s.first_index, s.last_index, s.count, s.lost),
            StepStats::Rotation(r) => (r.start_index, r.last_index, r.count, r.lost),
            StepStats::Noise { .. } => unreachable!("a lever-arm run records no noise step"),
        };
        self.rec
            .step_done(StepDone {
                index: step.index,
                first_index: first as i64,
                last_index: last as i64,
                samples: count as i64,
                lost: lost as i64,
                stats: stats.clone(),
            })
            .await?;
        if let Some(s) = self.spec.steps.iter_mut().find(|s| s.index == step.index) {
            s.state = StepState::Done;
            s.stats = Some(stats);
            s.first_index = Some(first as i64);
            s.last_index = Some(last as i64);
            s.samples = count as i64;
            s.lost = lost as i64;
        }
        self.done_s += self.step_s(step);
        self.publish(true, 0.0);
        Ok(())
    }

    // ---- solve ----

    async fn solve(&mut self) -> Result<(), Stop> {
        self.rec.flush_batch().await?;
        self.set_state(RunState::Solving, false).await?;
        self.progress.label("solving".into(), None);
        let spec = &self.spec;
        let result = crate::solve::solve_steps(
            &spec.plan,
            &spec.imu,
            &spec.geometry,
            &spec.steps,
            &spec.noise,
            &spec.type_b,
            spec.site_latitude_deg,
        )
        .map_err(Stop::Solve)?;
        self.rec.result(&result).await?;
        self.rec
            .event(EventKind::Solved, "lever arms solved".to_string())
            .await;
        Ok(())
    }

    // ---- bookkeeping ----

    async fn set_state(&mut self, state: RunState, started: bool) -> Result<(), Stop> {
        self.rec.state(state, started).await?;
        self.progress.state(state);
        Ok(())
    }

    /// Nominal sample-clock duration of a step (recording windows only).
    fn step_s(&self, s: &StepRow) -> f64 {
        let plan = &self.spec.plan;
        match s.kind {
            StepKind::Static => plan.settle_s + plan.static_dwell_s,
            StepKind::Rotation => plan.settle_s + plan.revolution_s() * f64::from(plan.revolutions),
        }
    }

    fn label(&self, step: &StepRow) -> String {
        let plan = &self.spec.plan;
        let positions = plan.positions.len();
        match (step.kind, step.azimuth_deg) {
            (StepKind::Static, Some(az)) => {
                let n = (az / 360.0 * f64::from(plan.azimuths)).round() as u32 + 1;
                format!(
                    "position {}/{positions}, azimuth {n}/{}",
                    step.position, plan.azimuths
                )
            }
            _ => format!(
                "position {}/{positions}, rotation, {} revolutions",
                step.position, plan.revolutions
            ),
        }
    }

    /// Publishes progress now (`force`) or at most every 100 ms; `within` is the part
    /// of the current step done.
    fn publish(&mut self, force: bool, within: f64) {
        if !self.progress.due(force) {
            return;
        }
        let current = self
            .rec
            .step()
            .and_then(|i| self.spec.steps.iter().find(|s| s.index == i));
        let mut done_s = self.done_s;
        let label = current.map(|s| {
            if s.state != StepState::Done {
                done_s += within.clamp(0.0, 1.0) * self.step_s(s);
            }
            self.label(s)
        });
        self.progress.update(
            done_s,
            self.plan_s,
            label,
            self.rec.step(),
            self.rec.logged(),
        );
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

/// Controlled stop of every axis after a failure (ABORT if that fails), consuming the
/// samples that still arrive; the words for the run's log.
async fn stop_table(table: TableHandle, src: &mut SampleSource, run: i64) -> String {
    let stop = tokio::time::timeout(Duration::from_secs(5), table.stop(AxisSel::All));
    let why = match src.drain_while(stop).await {
        Ok(Ok(())) => return "table stopped (STOP ALL)".to_string(),
        Ok(Err(e)) => e.to_string(),
        Err(_) => "no reply within 5 s".into(),
    };
    tracing::warn!(run, "STOP ALL failed ({why}); sending ABORT");
    let abort = tokio::time::timeout(Duration::from_secs(5), table.abort());
    match src.drain_while(abort).await {
        Ok(Ok(())) => format!("STOP ALL failed ({why}); ABORT sent"),
        Ok(Err(e)) => format!("STOP ALL failed ({why}); ABORT failed too: {e}"),
        Err(_) => format!("STOP ALL failed ({why}); ABORT got no reply"),
    }
}
