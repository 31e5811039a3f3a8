//! Noise runs (`"kind": "noise"`, service-contract.md "Planning for the IMU at hand"):
//! the IMU at rest, the table stopped where it is, for `duration_s` of the sample clock,
//! every sample logged like a calibration run; then the overlapping Allan deviation of
//! each accelerometer and gyro and the fit of white noise, bias instability and bias
//! random walk with their uncertainties (`calib_solver::allan`), stored as the result.
//!
//! The procedure: running → STOP ALL and wait at rest (no other motion command) →
//! optional warm-up → settle 1 s → record `duration_s` (one `static` step) → solving
//! (the fit) → completed. Abort, shutdown, IMU silence and table errors end it as a
//! calibration run ends (`aborted`, `interrupted`, `failed`), the samples kept. A noise
//! run is not resumable (a restarted clock would splice two recordings): start a new one.

use std::time::Duration;

use calib_solver::allan::{AllanAccumulator, AllanAnalysis, block_samples_for};
use calib_solver::geometry::G;
use table_driver::table::{AxisSel, TableHandle};

use super::progress::Publisher;
use super::recorder::Recorder;
use super::source::SampleSource;
use super::{RunContext, RunError, Stop, Timing};
use crate::model::result::{
    AllanPointDegH, AllanPointUg, NoiseAccelerometer, NoiseGyro, NoiseResult,
};
use crate::model::{EventKind, RunState, StepStats, StoredNoise};
use crate::storage::StepDone;

/// The noise model a lever-arm run of unit `serial` is solved with, and planning's for
/// `serial`: its latest completed noise run's figures (the worst accelerometer's white
/// noise and bias walk, `NoiseResult::planning_figures`). `None` without a serial or
/// without such a run.
pub async fn unit_noise(
    store: &crate::storage::Store,
    serial: Option<&str>,
) -> Result<Option<StoredNoise>, RunError> {
    let Some(serial) = serial.map(str::trim).filter(|s| !s.is_empty()) else {
        return Ok(None);
    };
    let Some(crate::storage::NoiseRun { id, result, .. }) = store.latest_noise_run(serial).await?
    else {
        return Ok(None);
    };
    let (white, walk) = result
        .planning_figures()
        .ok_or_else(|| RunError::Internal(anyhow::anyhow!("noise run {id} has no figures")))?;
    Ok(Some(StoredNoise {
        white_ug_rthz: white,
        bias_walk_ug_rts: walk,
        source: "noise_run".into(),
        run: Some(id.to_string()),
    }))
}

/// Settling after the stop before the recording starts, s.
const SETTLE_S: f64 = 1.0;

/// What a noise run records.
pub(super) struct Spec {
    pub duration_s: f64,
    pub warmup_s: f64,
}

/// Carries out the noise run to its end (the end written and published).
pub(super) async fn run(ctx: RunContext, spec: Spec) {
    let id = ctx.id;
    let (env, src, rec, progress) = ctx.into_parts();
    let mut run = NoiseRun {
        id,
        spec,
        timing: env.timing,
        table: env.devices.table.clone(),
        src,
        rec,
        progress,
    };
    run.execute().await;
}

struct NoiseRun {
    id: i64,
    spec: Spec,
    timing: Timing,
    table: TableHandle,
    src: SampleSource,
    rec: Recorder,
    progress: Publisher,
}

impl NoiseRun {
    async fn execute(&mut self) {
        let outcome = self.procedure().await.map_err(|e| self.src.explain(e));
        let (state, error) = match &outcome {
            Ok(()) => (RunState::Completed, None),
            Err(e) => e.outcome(),
        };
        if outcome.is_err() {
            let words = error
                .as_deref()
                .map(|e| format!(": {e}"))
                .unwrap_or_default();
            let msg = format!("{state}{words}");
            tracing::warn!(run = self.id, "noise run ends {msg}");
            self.rec.event(EventKind::Stop, msg).await;
            // The table was only stopped; stop it again in case anything moved it.
            let stop = tokio::time::timeout(Duration::from_secs(5), self.table.stop(AxisSel::All));
            let _ = self.src.drain_while(stop).await;
        }
        if self.table.dialect().is_acutrol() {
            let t = self.table.clone();
            let _ = self
                .src
                .drain_while(async move { crate::devices::release(&t).await })
                .await;
        }
        self.rec.end(state, error.clone()).await;
        self.progress.ended(state, error, self.rec.logged());
    }

    async fn procedure(&mut self) -> Result<(), Stop> {
        let (duration_s, warmup_s, rate_hz) = (
            self.spec.duration_s,
            self.spec.warmup_s,
            self.timing.rate_hz,
        );
        self.rec.state(RunState::Running, true).await?;
        self.progress.state(RunState::Running);
        self.rec
            .event(
                EventKind::Start,
                format!("noise run {}: {duration_s} s at rest", self.id),
            )
            .await;
        // A controlled stop where the table is; no other motion command.
        let table = self.table.clone();
        let timeout = Duration::from_secs_f64(self.timing.motion_timeout_s);
        self.src
            .table_op(
                &mut self.rec,
                "STOP ALL",
                table.stop_and_wait(AxisSel::All, timeout),
            )
            .await?;
        self.rec
            .event(
                EventKind::Table,
                "table stopped where it is (STOP ALL); the IMU records at rest".into(),
            )
            .await;
        self.rec.set_step(Some(0));
        let total_s = warmup_s + SETTLE_S + duration_s;
        if warmup_s > 0.0 {
            let n = calib_solver::plan::window_samples(warmup_s, rate_hz);
            let until = self.src.now().map_or(0, |i| i + 1) + n;
            while self.src.last_index().is_none_or(|i| i + 1 < until) {
                self.src.next(&mut self.rec).await?;
                if self.progress.due(false) {
                    self.publish("warm-up".into(), 0.0, total_s);
                }
            }
        }
        self.rec.step_running(0).await?;
        let first = self.src.now().map_or(0, |i| i + 1)
            + calib_solver::plan::window_samples(SETTLE_S, rate_hz);
        let n = calib_solver::plan::window_samples(duration_s, rate_hz);
        let last = first + n - 1;
        let block = block_samples_for(duration_s, rate_hz);
        let mut acc: Vec<AllanAccumulator> = (0..6)
            .map(|_| AllanAccumulator::new(rate_hz, block))
            .collect();
        while self.src.last_index().is_none_or(|i| i < last) {
            let s = self.src.next(&mut self.rec).await?;
            if s.index >= first && s.index <= last {
                for c in 0..3 {
                    acc[c].push(s.index, s.accel_mps2[c]);
                    acc[3 + c].push(s.index, s.gyro_radps[c]);
                }
            }
            if self.progress.due(false) {
                let done = (s.index.saturating_sub(first) as f64 / rate_hz).min(duration_s);
                self.publish(
                    format!("recording at rest, {done:.0}/{duration_s:.0} s"),
                    warmup_s + SETTLE_S + done,
                    total_s,
                );
            }
        }
        let recorded = acc[0].samples();
        let lost = acc[0].lost();
        self.rec
            .step_done(StepDone {
                index: 0,
                first_index: first as i64,
                last_index: last as i64,
                samples: recorded as i64,
                lost: lost as i64,
                stats: StepStats::Noise {
                    block_samples: block,
                },
            })
            .await?;
        self.rec.state(RunState::Solving, false).await?;
        self.progress.state(RunState::Solving);
        self.progress.words("fitting the noise model");
        let result = tokio::task::spawn_blocking(move || {
            noise_result(&acc, rate_hz, duration_s, first, last, recorded, lost)
        })
        .await
        .map_err(|e| Stop::Analysis(e.to_string()))?
        .map_err(Stop::Analysis)?;
        self.rec.result(&result).await?;
        self.rec.event(EventKind::Solved, summary(&result)).await;
        Ok(())
    }

    fn publish(&self, label: String, done_s: f64, total_s: f64) {
        self.progress
            .update(done_s, total_s, Some(label), Some(0), self.rec.logged());
    }
}

/// µg per m/s².
const UG_PER_MPS2: f64 = 1.0 / (1e-6 * G);
/// °/h per rad/s.
const DPH_PER_RADPS: f64 = 180.0 / std::f64::consts::PI * 3600.0;

/// A figure the fit could state; `None` (null) where it is not finite.
fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

/// One accelerometer's figures (µg units) from its Allan analysis.
fn accelerometer(index: usize, a: &AllanAnalysis) -> NoiseAccelerometer {
    let k = UG_PER_MPS2;
    let f = &a.fit;
    NoiseAccelerometer {
        index,
        white_ug_rthz: finite(f.white.value * k),
        white_ug_rthz_u: finite(f.white.u * k),
        bias_walk_ug_rts: finite(f.bias_walk.value * k),
        bias_walk_ug_rts_u: finite(f.bias_walk.u * k),
        bias_instability_ug: finite(f.bias_instability.value * k),
        bias_instability_ug_u: finite(f.bias_instability.u * k),
        bias_instability_ieee952_ug: finite(f.bias_instability_ieee952() * k),
        reduced_chi2: finite(f.reduced_chi2),
        allan: a
            .points
            .iter()
            .map(|p| AllanPointUg {
                tau_s: p.tau_s,
                adev_ug: finite(p.adev * k),
                adev_low_ug: finite(p.adev_low * k),
                adev_high_ug: finite(p.adev_high * k),
                edf: finite(p.edf),
            })
            .collect(),
    }
}

/// One gyro's figures: angle random walk °/√h (= N in °/h·√h / 60), bias instability
/// °/h, rate random walk °/h/√h; the ADEV in °/h.
fn gyro(index: usize, a: &AllanAnalysis) -> NoiseGyro {
    let d = DPH_PER_RADPS;
    let f = &a.fit;
    // N (rad/s·√s) → °/√h: ×(180/π)·60; K (rad/s/√s) → °/h/√h: ×(180/π)·3600·60.
    let arw = d / 60.0;
    let rrw = d * 60.0;
    NoiseGyro {
        index,
        arw_deg_rth: finite(f.white.value * arw),
        arw_deg_rth_u: finite(f.white.u * arw),
        bias_instability_deg_h: finite(f.bias_instability.value * d),
        bias_instability_deg_h_u: finite(f.bias_instability.u * d),
        rate_random_walk_deg_h_rth: finite(f.bias_walk.value * rrw),
        rate_random_walk_deg_h_rth_u: finite(f.bias_walk.u * rrw),
        reduced_chi2: finite(f.reduced_chi2),
        allan: a
            .points
            .iter()
            .map(|p| AllanPointDegH {
                tau_s: p.tau_s,
                adev_deg_h: finite(p.adev * d),
                adev_low_deg_h: finite(p.adev_low * d),
                adev_high_deg_h: finite(p.adev_high * d),
                edf: finite(p.edf),
            })
            .collect(),
    }
}

fn noise_result(
    acc: &[AllanAccumulator],
    rate_hz: f64,
    duration_s: f64,
    first: u64,
    last: u64,
    samples: u64,
    lost: u64,
) -> Result<NoiseResult, String> {
    let mut accels = Vec::new();
    let mut gyros = Vec::new();
    for (c, a) in acc.iter().enumerate() {
        let an = a.finish().map_err(|e| e.to_string())?;
        if c < 3 {
            accels.push(accelerometer(c + 1, &an));
        } else {
            gyros.push(gyro(c - 2, &an));
        }
    }
    Ok(NoiseResult {
        kind: "noise".into(),
        duration_s,
        rate_hz,
        first_index: first,
        last_index: last,
        samples,
        lost,
        tau0_s: acc[0].tau0_s(),
        convention: "IEEE Std 952 overlapping Allan deviation: ADEV² = N²/τ + B² + K²·τ/3; \
                     B is the ADEV floor (IEEE 952's coefficient is B/0.664); every *_u is a \
                     standard uncertainty (k = 1); the allan band is 68.3 %"
            .into(),
        accelerometers: accels,
        gyros,
    })
}

fn summary(result: &NoiseResult) -> String {
    let f = |x: Option<f64>| x.unwrap_or(f64::NAN);
    let parts: Vec<String> = result
        .accelerometers
        .iter()
        .map(|a| {
            format!(
                "accelerometer {}: N = {:.1} ± {:.1} µg/√Hz, K = {:.3} ± {:.3} µg/√s",
                a.index,
                f(a.white_ug_rthz),
                f(a.white_ug_rthz_u),
                f(a.bias_walk_ug_rts),
                f(a.bias_walk_ug_rts_u),
            )
        })
        .collect();
    format!("noise figures: {}", parts.join("; "))
}
