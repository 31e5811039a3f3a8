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

use std::time::{Duration, Instant};

use calib_solver::allan::{AllanAccumulator, AllanAnalysis, block_samples_for};
use calib_solver::geometry::G;
use serde_json::{Value, json};
use table_driver::imu::Sample;
use table_driver::table::{AxisSel, TableError};
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

use crate::AppState;
use crate::api::CreateRun;
use crate::error::ApiError;
use crate::run::{Active, Progress, RunState};
use crate::run_meta::{self, RunMeta};
use crate::storage::{self, NewRun, StepDone, StepRow, Write};

/// Default and limits of `duration_s`, s of the sample clock.
pub const DEFAULT_DURATION_S: f64 = 3600.0;
pub const MIN_DURATION_S: f64 = 10.0;
pub const MAX_DURATION_S: f64 = 86_400.0;
/// Settling after the stop before the recording starts, s.
const SETTLE_S: f64 = 1.0;
const BATCH: usize = 1000;

/// Whether the request is a noise run (`kind`), refusing an unknown kind and a
/// `duration_s` on a lever-arm run.
pub fn is_noise(req: &CreateRun) -> Result<bool, ApiError> {
    match req.kind.as_deref() {
        None | Some("lever_arm") => {
            if req.duration_s.is_some() {
                return Err(ApiError::invalid(
                    "duration_s",
                    "duration_s is for noise runs (\"kind\": \"noise\"); a lever-arm run's \
                     length follows from its plan",
                ));
            }
            Ok(false)
        }
        Some("noise") => Ok(true),
        Some(other) => Err(ApiError::invalid(
            "kind",
            format!("kind must be \"lever_arm\" or \"noise\", not {other:?}"),
        )),
    }
}

/// `POST /api/runs` with `"kind": "noise"`: validates, records the run, starts its task.
pub async fn start(state: &AppState, req: CreateRun) -> Result<i64, ApiError> {
    if req.plan.is_some() {
        return Err(ApiError::invalid(
            "plan",
            "a noise run records the IMU at rest with the table stopped: it takes no plan \
             (give duration_s)",
        ));
    }
    if req.allow_unobservable.is_some() {
        return Err(ApiError::invalid(
            "allow_unobservable",
            "allow_unobservable is for lever-arm runs; a noise run has no plan",
        ));
    }
    let duration_s = req.duration_s.unwrap_or(DEFAULT_DURATION_S);
    if !(duration_s.is_finite() && (MIN_DURATION_S..=MAX_DURATION_S).contains(&duration_s)) {
        return Err(ApiError::invalid(
            "duration_s",
            format!(
                "duration_s must be ≥ {MIN_DURATION_S} and ≤ {MAX_DURATION_S} s (24 h) of the \
                 sample clock; {DEFAULT_DURATION_S} s is the default"
            ),
        ));
    }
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
    let meta = RunMeta {
        kind: "noise",
        ..RunMeta::from_request(&req)?
    };
    let imu = req.imu.clone().unwrap_or_default();
    imu.validate()
        .map_err(|e| ApiError::invalid(e.field.clone(), e.to_string()))?;
    crate::run::admit(state).await?;
    let mut slot = state.runs.inner.lock().await;
    if let Some(a) = slot.as_ref()
        && !a.task.is_finished()
    {
        return Err(ApiError::Conflict(format!(
            "run {} is active on this station; abort it or wait for it to end",
            a.id
        )));
    }
    let station = json!({
        "table": state.config.table,
        "imu": state.config.imu,
        "imu_format": state.config.imu_format,
        "imu_rate_hz": state.config.imu_rate,
        "imu_gyro": state.config.imu_gyro,
    });
    let step = StepRow {
        index: 0,
        position: 1,
        gamma_deg: 0.0,
        beta_deg: 0.0,
        kind: "static".into(),
        azimuth_deg: None,
        state: "pending".into(),
        first_index: None,
        last_index: None,
        samples: 0,
        lost: 0,
        stats_json: None,
    };
    let id = storage::insert_run(
        &state.pool,
        &NewRun {
            label: req.label.clone(),
            plan_json: json!({"kind": "noise", "duration_s": duration_s}).to_string(),
            imu_json: serde_json::to_string(&imu).map_err(anyhow::Error::from)?,
            station_json: station.to_string(),
            warmup_s,
            steps: vec![step],
        },
    )
    .await?;
    run_meta::store(&state.pool, id, &meta).await?;
    *slot = Some(spawn(state, id, duration_s, warmup_s));
    Ok(id)
}

fn spawn(state: &AppState, id: i64, duration_s: f64, warmup_s: f64) -> Active {
    let abort = CancellationToken::new();
    let (progress_tx, progress_rx) = watch::channel(Progress {
        state: RunState::Pending,
        fraction: 0.0,
        step: "starting".into(),
        step_index: None,
        steps_total: 1,
        eta_s: None,
        error: None,
        samples: 0,
    });
    let (sample_tx, sample_rx) = mpsc::channel(8192);
    state.devices.attach(sample_tx);
    let task = {
        let state = state.clone();
        let abort = abort.clone();
        tokio::spawn(async move {
            let mut run = NoiseRun {
                rate_hz: state.config.imu_rate,
                state: state.clone(),
                id,
                duration_s,
                warmup_s,
                abort,
                progress: progress_tx,
                samples: sample_rx,
                batch: Vec::with_capacity(BATCH),
                step: None,
                last_index: None,
                logged: 0,
                started: Instant::now(),
                last_publish: Instant::now(),
            };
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
    #[error("IMU: the link closed (device disconnected)")]
    ImuClosed,
    #[error("storage: {0}")]
    Storage(#[from] storage::StorageError),
    #[error("noise analysis: {0}")]
    Analysis(String),
}

struct NoiseRun {
    state: AppState,
    id: i64,
    duration_s: f64,
    warmup_s: f64,
    rate_hz: f64,
    abort: CancellationToken,
    progress: watch::Sender<Progress>,
    samples: mpsc::Receiver<Sample>,
    batch: Vec<Sample>,
    step: Option<i64>,
    last_index: Option<u64>,
    logged: u64,
    started: Instant,
    last_publish: Instant,
}

impl NoiseRun {
    async fn execute(&mut self) {
        let outcome = self.procedure().await;
        let (state, error) = match &outcome {
            Ok(()) => (RunState::Completed, None),
            Err(Stop::Aborted) => (RunState::Aborted, None),
            Err(Stop::Shutdown) => (RunState::Interrupted, Some(Stop::Shutdown.to_string())),
            Err(e) => (RunState::Failed, Some(e.to_string())),
        };
        if outcome.is_err() {
            let msg = format!(
                "{}{}",
                state.as_str(),
                error
                    .as_deref()
                    .map(|e| format!(": {e}"))
                    .unwrap_or_default()
            );
            tracing::warn!(run = self.id, "noise run ends {msg}");
            self.event("stop", msg).await;
            // The table was only stopped; stop it again in case anything moved it.
            let _ = tokio::time::timeout(
                Duration::from_secs(5),
                self.state.devices.table.stop(AxisSel::All),
            )
            .await;
        }
        let _ = self.flush().await;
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
            tracing::error!(run = self.id, error = %e, "could not persist the run's end");
        }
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
        self.event(
            "start",
            format!("noise run {}: {} s at rest", self.id, self.duration_s),
        )
        .await;
        // A controlled stop where the table is; no other motion command.
        let table = self.state.devices.table.clone();
        let timeout = Duration::from_secs_f64(self.state.config.motion_timeout_s);
        self.table_op("STOP ALL", table.stop_and_wait(AxisSel::All, timeout))
            .await?;
        self.event(
            "table",
            "table stopped where it is (STOP ALL); the IMU records at rest".into(),
        )
        .await;
        self.step = Some(0);
        let total_s = self.warmup_s + SETTLE_S + self.duration_s;
        if self.warmup_s > 0.0 {
            let n = calib_solver::plan::window_samples(self.warmup_s, self.rate_hz);
            let until = self.now().map_or(0, |i| i + 1) + n;
            while self.last_index.is_none_or(|i| i + 1 < until) {
                self.sample().await?;
                self.publish("warm-up", 0.0, total_s);
            }
        }
        self.state
            .writer
            .send(Write::StepRunning {
                run_id: self.id,
                index: 0,
            })
            .await?;
        let first = self.now().map_or(0, |i| i + 1)
            + calib_solver::plan::window_samples(SETTLE_S, self.rate_hz);
        let n = calib_solver::plan::window_samples(self.duration_s, self.rate_hz);
        let last = first + n - 1;
        let block = block_samples_for(self.duration_s, self.rate_hz);
        let mut acc: Vec<AllanAccumulator> = (0..6)
            .map(|_| AllanAccumulator::new(self.rate_hz, block))
            .collect();
        while self.last_index.is_none_or(|i| i < last) {
            let s = self.sample().await?;
            if s.index >= first && s.index <= last {
                for c in 0..3 {
                    acc[c].push(s.index, s.accel_mps2[c]);
                    acc[3 + c].push(s.index, s.gyro_radps[c]);
                }
            }
            let done = s.index.saturating_sub(first) as f64 / self.rate_hz;
            self.publish(
                &format!(
                    "recording at rest, {:.0}/{:.0} s",
                    done.min(self.duration_s),
                    self.duration_s
                ),
                self.warmup_s + SETTLE_S + done.min(self.duration_s),
                total_s,
            );
        }
        self.flush().await?;
        let recorded = acc[0].samples();
        let lost = acc[0].lost();
        self.state
            .writer
            .send(Write::StepDone {
                run_id: self.id,
                step: StepDone {
                    index: 0,
                    first_index: first as i64,
                    last_index: last as i64,
                    samples: recorded as i64,
                    lost: lost as i64,
                    stats_json: json!({"kind": "noise", "block_samples": block}).to_string(),
                },
            })
            .await?;
        self.state.writer.flush().await?;
        self.set_state(RunState::Solving, false).await?;
        self.progress
            .send_modify(|p| p.step = "fitting the noise model".into());
        let rate_hz = self.rate_hz;
        let duration_s = self.duration_s;
        let result = tokio::task::spawn_blocking(move || {
            result_json(&acc, rate_hz, duration_s, first, last, recorded, lost)
        })
        .await
        .map_err(|e| Stop::Analysis(e.to_string()))?
        .map_err(Stop::Analysis)?;
        let summary = summary(&result);
        self.state
            .writer
            .send(Write::Result {
                run_id: self.id,
                result_json: result.to_string(),
            })
            .await?;
        self.event("solved", summary).await;
        Ok(())
    }

    fn now(&self) -> Option<u64> {
        self.last_index.max(self.state.devices.last_decoded_index())
    }

    async fn table_op<T>(
        &mut self,
        what: &str,
        fut: impl std::future::Future<Output = Result<T, TableError>>,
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

    async fn log(&mut self, s: Sample) -> Result<(), Stop> {
        self.batch.push(s);
        self.last_index = Some(s.index);
        self.logged += 1;
        if self.batch.len() >= BATCH {
            self.flush().await?;
        }
        Ok(())
    }

    async fn flush(&mut self) -> Result<(), Stop> {
        if self.batch.is_empty() {
            return Ok(());
        }
        let samples = std::mem::replace(&mut self.batch, Vec::with_capacity(BATCH));
        self.state
            .writer
            .send(Write::Samples {
                run_id: self.id,
                step: self.step,
                samples,
            })
            .await?;
        Ok(())
    }

    fn publish(&mut self, label: &str, done_s: f64, total_s: f64) {
        if self.last_publish.elapsed() < Duration::from_millis(100) {
            return;
        }
        self.last_publish = Instant::now();
        let fraction = (done_s / total_s).clamp(0.0, 1.0);
        let elapsed = self.started.elapsed().as_secs_f64();
        let eta_s = (fraction > 0.01).then(|| elapsed * (1.0 - fraction) / fraction);
        let logged = self.logged;
        self.progress.send_modify(|p| {
            p.samples = logged;
            p.fraction = fraction;
            p.step = label.to_string();
            p.step_index = Some(0);
            p.eta_s = eta_s;
        });
    }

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
}

async fn next_sample(rx: &mut mpsc::Receiver<Sample>, timeout_s: f64) -> Result<Sample, Stop> {
    match tokio::time::timeout(Duration::from_secs_f64(timeout_s), rx.recv()).await {
        Ok(Some(s)) => Ok(s),
        Ok(None) => Err(Stop::ImuClosed),
        Err(_) => Err(Stop::ImuSilent(timeout_s)),
    }
}

/// µg per m/s².
const UG_PER_MPS2: f64 = 1.0 / (1e-6 * G);
/// °/h per rad/s.
const DPH_PER_RADPS: f64 = 180.0 / std::f64::consts::PI * 3600.0;

/// One accelerometer's figures (µg units) from its Allan analysis.
fn accel_json(index: usize, a: &AllanAnalysis) -> Value {
    let k = UG_PER_MPS2;
    let f = &a.fit;
    json!({
        "index": index,
        "white_ug_rthz": f.white.value * k,
        "white_ug_rthz_u": f.white.u * k,
        "bias_walk_ug_rts": f.bias_walk.value * k,
        "bias_walk_ug_rts_u": f.bias_walk.u * k,
        "bias_instability_ug": f.bias_instability.value * k,
        "bias_instability_ug_u": f.bias_instability.u * k,
        "bias_instability_ieee952_ug": f.bias_instability_ieee952() * k,
        "reduced_chi2": f.reduced_chi2,
        "allan": a.points.iter().map(|p| json!({
            "tau_s": p.tau_s,
            "adev_ug": p.adev * k,
            "adev_low_ug": p.adev_low * k,
            "adev_high_ug": p.adev_high * k,
            "edf": p.edf,
        })).collect::<Vec<_>>(),
    })
}

/// One gyro's figures: angle random walk °/√h (= N in °/h·√h / 60), bias instability
/// °/h, rate random walk °/h/√h; the ADEV in °/h.
fn gyro_json(index: usize, a: &AllanAnalysis) -> Value {
    let d = DPH_PER_RADPS;
    let f = &a.fit;
    // N (rad/s·√s) → °/√h: ×(180/π)·60; K (rad/s/√s) → °/h/√h: ×(180/π)·3600·60.
    let arw = d / 60.0;
    let rrw = d * 60.0;
    json!({
        "index": index,
        "arw_deg_rth": f.white.value * arw,
        "arw_deg_rth_u": f.white.u * arw,
        "bias_instability_deg_h": f.bias_instability.value * d,
        "bias_instability_deg_h_u": f.bias_instability.u * d,
        "rate_random_walk_deg_h_rth": f.bias_walk.value * rrw,
        "rate_random_walk_deg_h_rth_u": f.bias_walk.u * rrw,
        "reduced_chi2": f.reduced_chi2,
        "allan": a.points.iter().map(|p| json!({
            "tau_s": p.tau_s,
            "adev_deg_h": p.adev * d,
            "adev_low_deg_h": p.adev_low * d,
            "adev_high_deg_h": p.adev_high * d,
            "edf": p.edf,
        })).collect::<Vec<_>>(),
    })
}

fn result_json(
    acc: &[AllanAccumulator],
    rate_hz: f64,
    duration_s: f64,
    first: u64,
    last: u64,
    samples: u64,
    lost: u64,
) -> Result<Value, String> {
    let mut accels = Vec::new();
    let mut gyros = Vec::new();
    for (c, a) in acc.iter().enumerate() {
        let an = a.finish().map_err(|e| e.to_string())?;
        if c < 3 {
            accels.push(accel_json(c + 1, &an));
        } else {
            gyros.push(gyro_json(c - 2, &an));
        }
    }
    Ok(json!({
        "kind": "noise",
        "duration_s": duration_s,
        "rate_hz": rate_hz,
        "first_index": first,
        "last_index": last,
        "samples": samples,
        "lost": lost,
        "tau0_s": acc[0].tau0_s(),
        "convention": "IEEE Std 952 overlapping Allan deviation: ADEV² = N²/τ + B² + K²·τ/3; \
                       B is the ADEV floor (IEEE 952's coefficient is B/0.664); every *_u is a \
                       standard uncertainty (k = 1); the allan band is 68.3 %",
        "accelerometers": accels,
        "gyros": gyros,
    }))
}

fn summary(result: &Value) -> String {
    let accs = result["accelerometers"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let parts: Vec<String> = accs
        .iter()
        .map(|a| {
            format!(
                "accelerometer {}: N = {:.1} ± {:.1} µg/√Hz, K = {:.3} ± {:.3} µg/√s",
                a["index"],
                a["white_ug_rthz"].as_f64().unwrap_or(f64::NAN),
                a["white_ug_rthz_u"].as_f64().unwrap_or(f64::NAN),
                a["bias_walk_ug_rts"].as_f64().unwrap_or(f64::NAN),
                a["bias_walk_ug_rts_u"].as_f64().unwrap_or(f64::NAN),
            )
        })
        .collect();
    format!("noise figures: {}", parts.join("; "))
}
