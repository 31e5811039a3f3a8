//! Runs: one active run per station ([`RunManager`]) and the task that carries it out.
//!
//! - [`manager`]: the one-active-run rule; start, resume, abort, the run slot.
//! - [`request`]: what a run request must satisfy, and the steps of a plan.
//! - [`procedure`]: the lever-arm procedure (calibration-method.md "The procedure").
//! - [`noise`]: the noise run (service-contract.md "Planning for the IMU at hand").
//! - [`source`], [`recorder`], [`progress`]: what both procedures share: the IMU
//!   samples (timeouts, abort, table commands awaited while samples keep flowing), the
//!   one write path of a run to the storage writer, the live progress.
//! - [`motion`]: the gyro's word on whether the table has settled.
//!
//! Neither the manager nor a run task sees the HTTP state: the manager gets the
//! [`RunDeps`] it uses (settings, database, writer, devices, shutdown), a run task a
//! [`RunEnv`] (writer, devices, shutdown, timings) and what it is to measure. Refusals
//! are [`RunError`]s, mapped to statuses at the HTTP edge.

pub mod error;
pub mod manager;
mod motion;
pub mod noise;
mod procedure;
pub mod progress;
mod recorder;
pub mod request;
mod source;

use calib_solver::geometry::TableGeometry;
use calib_solver::observability::BlindSpot;
use calib_solver::{ImuLayout, Plan};
use table_driver::imu::Sample;
use table_driver::table::TableError;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

pub use error::RunError;
pub use manager::RunManager;
pub use progress::RunProgress;

use std::sync::Arc;

use crate::config::Config;
use crate::devices::Devices;
use crate::model::RunState;
use crate::storage::{self, Writer};

/// The table geometry the station uses: `--table-geometry`'s, else the spec's default.
pub fn geometry(config: &Config) -> TableGeometry {
    config.geometry()
}

/// The station's limits on a plan ([`request::Limits`]).
pub fn limits(config: &Config) -> request::Limits {
    request::Limits {
        rate_hz: config.imu_rate,
        max_rate_dps: config.max_rate_dps,
        geometry: geometry(config),
    }
}

/// [`request::validate`] with the station's limits (`POST /api/runs`, predict, design).
pub fn validate(
    config: &Config,
    plan: &Plan,
    imu: &ImuLayout,
    allow_unobservable: bool,
) -> Result<Vec<BlindSpot>, RunError> {
    request::validate(plan, imu, allow_unobservable, &limits(config))
}

/// What starting and resuming runs use of the station: its settings, the database,
/// the storage writer, the devices and the shutdown signal (never the HTTP state).
#[derive(Clone)]
pub struct RunDeps {
    pub config: Arc<Config>,
    pub store: crate::storage::Store,
    pub writer: Writer,
    pub devices: Devices,
    pub shutdown: CancellationToken,
}

/// What a run task needs of the station (never the HTTP state).
#[derive(Clone)]
pub(crate) struct RunEnv {
    pub writer: Writer,
    pub devices: Devices,
    pub shutdown: CancellationToken,
    pub timing: Timing,
}

/// The station's motion and IMU settings a procedure works with.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Timing {
    pub rate_hz: f64,
    pub imu_timeout_s: f64,
    pub motion_timeout_s: f64,
    pub move_dps: f64,
    pub rate_accel_dps2: f64,
    pub park_deg: [f64; 3],
}

impl RunEnv {
    pub fn of(state: &RunDeps) -> RunEnv {
        let c = &state.config;
        RunEnv {
            writer: state.writer.clone(),
            devices: state.devices.clone(),
            shutdown: state.shutdown.clone(),
            timing: Timing {
                rate_hz: c.imu_rate,
                imu_timeout_s: c.imu_timeout_s,
                motion_timeout_s: c.motion_timeout_s,
                move_dps: c.move_dps,
                rate_accel_dps2: c.rate_accel_dps2,
                park_deg: c.park_deg.0,
            },
        }
    }
}

/// What the manager hands a new run task: its id, the station, the abort request, the
/// progress it publishes and the samples the devices forward to it.
pub(crate) struct RunContext {
    pub id: i64,
    pub env: RunEnv,
    pub abort: CancellationToken,
    pub progress: watch::Sender<RunProgress>,
    pub samples: mpsc::Receiver<Sample>,
}

impl RunContext {
    /// The pieces every run task works with: the station it runs on, its sample source
    /// (abort, shutdown, IMU timeout), its one write path and its progress publisher.
    fn into_parts(
        self,
    ) -> (
        RunEnv,
        source::SampleSource,
        recorder::Recorder,
        progress::Publisher,
    ) {
        let src = source::SampleSource::new(
            self.samples,
            self.abort,
            self.env.shutdown.clone(),
            self.env.timing.imu_timeout_s,
            self.env.devices.clone(),
        );
        let rec = recorder::Recorder::new(self.env.writer.clone(), self.id);
        (self.env, src, rec, progress::Publisher::new(self.progress))
    }
}

/// Why a procedure stopped before its end (internal: it ends the run `aborted`,
/// `interrupted` or `failed` with these words as its `error`).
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
    #[error("noise analysis: {0}")]
    Analysis(String),
    #[error(
        "the gyro never showed the table settled at {expected_dps:.3} °/s (last 10 ms mean \
         {seen_dps:.3} °/s) within 60 s of samples: check --imu-gyro and --imu-rate"
    )]
    NotSettled { expected_dps: f64, seen_dps: f64 },
}

impl Stop {
    /// The state a run stopped by `self` ends in, and its `error`.
    fn outcome(&self) -> (RunState, Option<String>) {
        match self {
            Stop::Aborted => (RunState::Aborted, None),
            Stop::Shutdown => (RunState::Interrupted, Some(self.to_string())),
            e => (RunState::Failed, Some(e.to_string())),
        }
    }
}
