//! The simulated table + IMU: the same bytes as the hardware, with known truth.
//!
//! - [`kinematics`]: the gimbal's rigid-body model (independent of `calib-solver`).
//! - [`table_model`]: the simulated controller and its three axes.
//! - [`imu_model`]: the simulated IMU (sensor errors) and its frame encoder.
//! - [`pty`]: pseudo-terminals so that a station can reach the simulator over serial.
//!
//! The simulator's clock is its IMU sample index n (t = n / rate_hz). One task loops over
//! samples: it steps the table physics to t, computes the platter motion, asks the IMU
//! model for the sample and writes its frame to the IMU stream. In [`Speed::Max`] the
//! write's back-pressure paces it (the clock stands still while nobody reads the IMU
//! stream); in [`Speed::Factor`] it sleeps in ~5 ms batches to run at `factor` × real
//! time. Table commands are answered concurrently against the shared controller state at
//! the current simulated time. A run is deterministic for a seed given the same command
//! timing on the simulated clock.

use std::fmt;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use bytes::BytesMut;
use futures::{SinkExt, StreamExt};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, DuplexStream};
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio_util::codec::Framed;

use crate::imu::{FrameEncoder, GyroWords, ImuConfig, ImuFormat};
use crate::table::Axis;
use crate::table::codec::{Command, ControllerCodec, ErrorCode};

pub mod acl;
pub mod imu_model;
pub mod kinematics;
pub mod pty;
pub mod table_model;

use imu_model::{ImuModel, ImuSimConfig, ImuTruth};
use kinematics::{GimbalState, platter_motion};
use table_model::{TableConfig, TableModel};

/// How fast the simulated clock runs.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Speed {
    /// As fast as the IMU reader consumes (back-pressure).
    #[default]
    Max,
    /// `factor` × real time (1.0 = real time).
    Factor(f64),
}

/// A [`Speed`] spelling that is not understood.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("speed {0:?}: expected \"max\", \"realtime\" or a positive factor such as \"10\"")]
pub struct SpeedError(pub String);

impl FromStr for Speed {
    type Err = SpeedError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim();
        match t.to_ascii_lowercase().as_str() {
            "max" => Ok(Speed::Max),
            "realtime" | "real-time" => Ok(Speed::Factor(1.0)),
            other => {
                let f = other.strip_suffix('x').unwrap_or(other);
                match f.parse::<f64>() {
                    Ok(v) if v.is_finite() && v > 0.0 => Ok(Speed::Factor(v)),
                    _ => Err(SpeedError(s.to_string())),
                }
            }
        }
    }
}

impl fmt::Display for Speed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Speed::Max => f.write_str("max"),
            Speed::Factor(v) => write!(f, "{v}"),
        }
    }
}

impl Serialize for Speed {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Speed::Max => s.serialize_str("max"),
            Speed::Factor(v) => s.serialize_f64(*v),
        }
    }
}

impl<'de> Deserialize<'de> for Speed {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Num(f64),
            Text(String),
        }
        match Raw::deserialize(d)? {
            Raw::Num(v) if v.is_finite() && v > 0.0 => Ok(Speed::Factor(v)),
            Raw::Num(v) => Err(serde::de::Error::custom(SpeedError(v.to_string()))),
            Raw::Text(t) => t.parse().map_err(serde::de::Error::custom),
        }
    }
}

/// The whole simulator's configuration (TOML/serde; every field optional).
///
/// ```toml
/// seed = 7
/// speed = "max"          # or a factor: 1.0 = real time
/// format = "kvh1750a"    # or "vnimu"
/// rate_hz = 1000.0
/// gyro = "delta"         # KVH gyro words: "delta" or "rate"
/// [table]
/// tilt_arcsec = 20.0
/// [imu.accelerometers.0]  # see imu_model::ImuSimConfig
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    pub seed: u64,
    pub speed: Speed,
    /// IMU output format.
    pub format: ImuFormat,
    /// IMU output rate, Hz (the simulator's clock).
    pub rate_hz: f64,
    /// KVH gyro words.
    pub gyro: GyroWords,
    pub table: TableConfig,
    pub imu: ImuSimConfig,
}

impl Default for SimConfig {
    /// A tactical-grade IMU at 1000 Hz, KVH Format A with delta-angle words, on a table
    /// tilted by 20″ with small axis offsets and a 20 ppm rate error.
    fn default() -> Self {
        Self {
            seed: 1,
            speed: Speed::Max,
            format: ImuFormat::Kvh1750a,
            rate_hz: 1000.0,
            gyro: GyroWords::Delta,
            table: TableConfig::default(),
            imu: ImuSimConfig::default(),
        }
    }
}

/// An unusable [`SimConfig`]; the message names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimConfigError {
    #[error("rate_hz: {0} must be a positive number of Hz")]
    RateHz(f64),
    #[error("speed: factor {0} must be positive")]
    Speed(f64),
    #[error(transparent)]
    Table(#[from] table_model::TableConfigError),
    #[error("imu.{0}")]
    Imu(#[from] imu_model::ImuSimConfigError),
    #[error("config file {path}: {problem}")]
    File { path: String, problem: String },
}

impl SimConfig {
    pub fn validate(&self) -> Result<(), SimConfigError> {
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(SimConfigError::RateHz(self.rate_hz));
        }
        if let Speed::Factor(f) = self.speed
            && !(f.is_finite() && f > 0.0)
        {
            return Err(SimConfigError::Speed(f));
        }
        self.table.validate()?;
        self.imu.validate()?;
        Ok(())
    }

    /// Parses TOML text (unknown fields are errors) and validates it.
    pub fn from_toml(text: &str) -> Result<Self, SimConfigError> {
        let cfg: SimConfig = toml::from_str(text).map_err(|e| SimConfigError::File {
            path: "<toml>".into(),
            problem: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads and validates a TOML file.
    pub fn load(path: &std::path::Path) -> Result<Self, SimConfigError> {
        let file_err = |problem: String| SimConfigError::File {
            path: path.display().to_string(),
            problem,
        };
        let text = std::fs::read_to_string(path).map_err(|e| file_err(e.to_string()))?;
        let cfg: SimConfig = toml::from_str(&text).map_err(|e| file_err(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Wires the simulated table as `wiring` says. Per-axis limits still at their
    /// defaults follow the roles (the fast, continuous outer axis's limits go to the
    /// controller axis wired as outer); limits set explicitly stay as they are.
    pub fn set_wiring(&mut self, wiring: crate::table::Wiring) {
        let d = TableConfig::default();
        let roles = wiring.roles();
        let follow = |arr: [f64; 3], def: [f64; 3]| {
            if arr != def {
                return arr;
            }
            let mut out = def;
            for (role, m) in roles.iter().enumerate() {
                out[usize::from(m.controller_axis.clamp(1, 3) - 1)] = def[role];
            }
            out
        };
        let t = &mut self.table;
        t.max_rate_dps = follow(t.max_rate_dps, d.max_rate_dps);
        t.max_accel_dps2 = follow(t.max_accel_dps2, d.max_accel_dps2);
        t.default_vel_dps = follow(t.default_vel_dps, d.default_vel_dps);
        t.default_accel_dps2 = follow(t.default_accel_dps2, d.default_accel_dps2);
        t.wiring = Some(wiring);
    }

    /// What a station must be told to read this simulator's IMU stream.
    pub fn imu_config(&self) -> ImuConfig {
        ImuConfig {
            format: self.format,
            rate_hz: self.rate_hz,
            gyro: self.gyro,
        }
    }
}

/// The table's true imperfections.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableTruth {
    pub tilt_arcsec: f64,
    pub tilt_azimuth_deg: f64,
    pub middle_offset_deg: f64,
    pub inner_offset_deg: f64,
    pub rate_scale_error: f64,
    pub gravity_mps2: f64,
    /// Which controller axis drives which gimbal (the default when not configured).
    #[serde(default)]
    pub wiring: crate::table::Wiring,
}

/// What the simulator really is: what a test compares the station's result against.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimTruth {
    pub seed: u64,
    pub format: ImuFormat,
    pub rate_hz: f64,
    pub gyro: GyroWords,
    /// Lever arms ρ0 from O (mm), true sensitive axes, scale factors, biases.
    pub imu: ImuTruth,
    pub table: TableTruth,
}

impl SimTruth {
    fn new(cfg: &SimConfig, imu: &ImuModel) -> Self {
        let t = &cfg.table;
        SimTruth {
            seed: cfg.seed,
            format: cfg.format,
            rate_hz: cfg.rate_hz,
            gyro: cfg.gyro,
            imu: imu.truth().clone(),
            table: TableTruth {
                tilt_arcsec: t.tilt_arcsec,
                tilt_azimuth_deg: t.tilt_azimuth_deg,
                middle_offset_deg: t.middle_offset_deg,
                inner_offset_deg: t.inner_offset_deg,
                rate_scale_error: t.rate_scale_error,
                gravity_mps2: t.gravity_mps2,
                wiring: t.wiring.unwrap_or_default(),
            },
        }
    }

    /// Lever arms ρ0 of accelerometers 1–3, mm.
    pub fn rho0_mm(&self) -> [[f64; 3]; 3] {
        self.imu.accelerometers.clone().map(|a| a.rho0_mm)
    }
}

/// State shared by the simulator's tasks and its handles.
#[derive(Debug)]
struct Shared {
    table: Mutex<TableModel>,
    /// The Acutrol3000 front end (`[table] dialect = "acutrol3000"`), else `None`.
    acl: Mutex<Option<acl::AclController>>,
    /// Index of the next IMU sample to generate.
    next_index: AtomicU64,
    stall_replies: AtomicBool,
    stalled: Mutex<Vec<String>>,
    reply_delay_us: AtomicU64,
    imu_stopped: AtomicBool,
    /// Fraction of IMU frames to corrupt / drop, as f64 bits.
    corrupt_fraction: AtomicU64,
    drop_fraction: AtomicU64,
    drop_next: AtomicU64,
    frames_sent: AtomicU64,
    frames_dropped: AtomicU64,
    frames_corrupted: AtomicU64,
    commands: AtomicU64,
    /// Bumped to drop the table link.
    link_epoch: watch::Sender<u64>,
    /// The armed [`FaultHandle::fault_on_move`] trigger, if any.
    move_trigger: Mutex<Option<MoveTrigger>>,
}

impl Shared {
    fn table(&self) -> MutexGuard<'_, TableModel> {
        // A panic while holding the lock leaves a consistent-enough model for a simulator.
        self.table.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn acl(&self) -> MutexGuard<'_, Option<acl::AclController>> {
        self.acl.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Runs `f` on the Acutrol3000 front end and the model (locked in that order);
    /// `None` when the simulator speaks the station's protocol.
    fn with_acl<R>(
        &self,
        f: impl FnOnce(&mut acl::AclController, &mut TableModel) -> R,
    ) -> Option<R> {
        let mut a = self.acl();
        let c = a.as_mut()?;
        Some(f(c, &mut self.table()))
    }

    fn move_trigger(&self) -> MutexGuard<'_, Option<MoveTrigger>> {
        self.move_trigger.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Counts a received command against the armed move trigger; the fault to apply
    /// when this command fires it (the trigger is then disarmed).
    fn fire_on(&self, cmd: &Command) -> Option<MoveFault> {
        let mut slot = self.move_trigger();
        let fired = slot.as_mut()?.count(cmd);
        if fired {
            slot.take().map(|t| t.fault)
        } else {
            None
        }
    }
}

/// What a [`FaultHandle::fault_on_move`] trigger does when it fires.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MoveFault {
    /// Latches this controller fault (`#20`–`#23`) just before the move, which the
    /// controller then refuses with it (as any motion command while a fault is latched).
    Latch(ErrorCode),
    /// Drops the table link instead of answering the move (it is not executed).
    DropLink,
}

/// An armed one-shot trigger: fires on the `remaining`-th next move of `axis`.
#[derive(Debug, Clone, Copy)]
struct MoveTrigger {
    axis: Axis,
    remaining: u64,
    fault: MoveFault,
}

impl MoveTrigger {
    /// Counts `cmd` if it is a move of the trigger's axis; true when this one fires.
    fn count(&mut self, cmd: &Command) -> bool {
        let axis = match cmd {
            Command::MoveAbs { axis, .. } | Command::Rate { axis, .. } => *axis,
            _ => return false,
        };
        if axis != self.axis {
            return false;
        }
        self.remaining = self.remaining.saturating_sub(1);
        self.remaining == 0
    }
}

/// Injects faults into a running simulator (cheap to clone).
#[derive(Debug, Clone)]
pub struct FaultHandle {
    shared: Arc<Shared>,
}

impl FaultHandle {
    /// Closes the table link (the station reads EOF); the controller stops every axis.
    pub fn drop_table_link(&self) {
        self.shared.link_epoch.send_modify(|e| *e += 1);
    }

    /// While on, the controller swallows commands: no reply and no action (a hung
    /// controller). The swallowed lines are kept, see [`FaultHandle::stalled_commands`].
    pub fn stall_replies(&self, on: bool) {
        self.shared.stall_replies.store(on, Ordering::SeqCst);
    }

    /// Answers every command only after `delay` (a slow controller); zero to end.
    pub fn delay_replies(&self, delay: Duration) {
        let us = u64::try_from(delay.as_micros()).unwrap_or(u64::MAX);
        self.shared.reply_delay_us.store(us, Ordering::SeqCst);
    }

    /// The command lines swallowed while stalled, oldest first.
    pub fn stalled_commands(&self) -> Vec<String> {
        self.shared
            .stalled
            .lock()
            .map(|v| v.clone())
            .unwrap_or_default()
    }

    /// Latches a controller fault (`#20`–`#23`).
    ///
    /// # Panics
    /// If `code` is a rejection code (< 20).
    pub fn latch_fault(&self, code: ErrorCode) {
        if self
            .shared
            .with_acl(|c, m| c.latch(m, Axis::Outer, acl_fault_for(code)))
            .is_none()
        {
            self.shared.table().latch_fault(code);
        }
    }

    /// Latches an Acutrol3000 fault on `axis` (the master interlock: every axis). For a
    /// simulator speaking the station's protocol this is the matching `#` fault.
    pub fn acl_fault(&self, axis: Axis, fault: acl::AclFault) {
        if self
            .shared
            .with_acl(|c, m| c.latch(m, axis, fault))
            .is_none()
        {
            self.shared.table().latch_fault(match fault {
                acl::AclFault::RateTrip | acl::AclFault::TrackingTrip => ErrorCode::FollowingError,
                acl::AclFault::InterlockString => ErrorCode::Limit,
                acl::AclFault::MasterInterlock => ErrorCode::EStop,
            });
        }
    }

    /// Arms a one-shot trigger on the simulated controller's command count (not on any
    /// clock): the `n`-th move (`MOVEABS` or `RATE`, 1-based, counted from now) that the
    /// controller receives for controller axis `axis` gets `fault` instead of being
    /// executed normally (lines swallowed by [`FaultHandle::stall_replies`] do not
    /// count). Replaces any trigger still armed; `n = 0` disarms.
    pub fn fault_on_move(&self, axis: Axis, n: u64, fault: MoveFault) {
        let trigger = (n > 0).then_some(MoveTrigger {
            axis,
            remaining: n,
            fault,
        });
        *self.shared.move_trigger() = trigger;
    }

    /// [`FaultHandle::fault_on_move`] latching `code` (`#20`–`#23`).
    ///
    /// # Panics
    /// If `code` is a rejection code (< 20).
    pub fn latch_fault_on_move(&self, axis: Axis, n: u64, code: ErrorCode) {
        assert!(
            code.is_fault(),
            "latch_fault_on_move: {code:?} is not a fault code"
        );
        self.fault_on_move(axis, n, MoveFault::Latch(code));
    }

    /// [`FaultHandle::fault_on_move`] dropping the table link.
    pub fn drop_table_link_on_move(&self, axis: Axis, n: u64) {
        self.fault_on_move(axis, n, MoveFault::DropLink);
    }

    /// Moves still to come before the armed trigger fires (`None`: none armed, or it
    /// has fired).
    pub fn moves_until_fault(&self) -> Option<u64> {
        self.shared.move_trigger().map(|t| t.remaining)
    }

    /// Opens (latches `#20`) or closes the interlock.
    pub fn set_interlock(&self, open: bool) {
        let acl = self.shared.with_acl(|c, m| {
            if open {
                c.latch(m, Axis::Outer, acl::AclFault::MasterInterlock);
            }
        });
        if acl.is_none() {
            self.shared.table().set_interlock(open);
        }
    }

    /// Corrupts this fraction (0–1) of IMU frames (one flipped bit: CRC/checksum fails).
    pub fn corrupt_imu_frames(&self, fraction: f64) {
        let f = fraction.clamp(0.0, 1.0);
        self.shared
            .corrupt_fraction
            .store(f.to_bits(), Ordering::SeqCst);
    }

    /// Drops this fraction (0–1) of IMU frames (KVH sequence gaps).
    pub fn drop_imu_frames(&self, fraction: f64) {
        let f = fraction.clamp(0.0, 1.0);
        self.shared
            .drop_fraction
            .store(f.to_bits(), Ordering::SeqCst);
    }

    /// Drops the next `n` IMU frames (one gap of `n` samples).
    pub fn drop_next_imu_frames(&self, n: u64) {
        self.shared.drop_next.store(n, Ordering::SeqCst);
    }

    /// Stops (or resumes) the IMU stream. While stopped the simulated world runs on in
    /// real time (× the speed factor) without sending frames.
    pub fn stop_imu(&self, stopped: bool) {
        self.shared.imu_stopped.store(stopped, Ordering::SeqCst);
    }
}

/// Read access to the running simulator's state (cheap to clone).
#[derive(Debug, Clone)]
pub struct SimMonitor {
    shared: Arc<Shared>,
}

/// Counters of a running simulator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct SimCounters {
    /// Next sample index to generate (the simulated clock).
    pub next_index: u64,
    pub frames_sent: u64,
    pub frames_dropped: u64,
    pub frames_corrupted: u64,
    /// Table command lines answered.
    pub commands: u64,
}

impl SimMonitor {
    /// Runs `f` on the controller model (locked; keep it short).
    pub fn with_table<R>(&self, f: impl FnOnce(&TableModel) -> R) -> R {
        f(&self.shared.table())
    }

    /// The Acutrol3000's interlock transitions so far (empty for the station's
    /// protocol).
    pub fn interlock_log(&self) -> Vec<acl::InterlockEvent> {
        self.shared
            .with_acl(|c, _| c.interlock_log().to_vec())
            .unwrap_or_default()
    }

    /// The Acutrol3000's interlocks now (`None` for the station's protocol).
    pub fn interlocks(&self) -> Option<[crate::table::acl::Interlock; 3]> {
        self.shared.with_acl(|c, _| c.interlocks())
    }

    /// The last ACL messages the simulated Acutrol3000 received, oldest first.
    pub fn acl_messages(&self) -> Vec<String> {
        self.shared
            .with_acl(|c, _| c.messages())
            .unwrap_or_default()
    }

    /// True gimbal state now.
    pub fn gimbal_state(&self) -> GimbalState {
        self.shared.table().gimbal_state()
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.shared.table().time_s()
    }

    pub fn counters(&self) -> SimCounters {
        let s = &self.shared;
        SimCounters {
            next_index: s.next_index.load(Ordering::Relaxed),
            frames_sent: s.frames_sent.load(Ordering::Relaxed),
            frames_dropped: s.frames_dropped.load(Ordering::Relaxed),
            frames_corrupted: s.frames_corrupted.load(Ordering::Relaxed),
            commands: s.commands.load(Ordering::Relaxed),
        }
    }
}

/// An in-process simulator: the station's ends of the two links and the simulator's
/// truth and handles. The simulator's tasks end when the station drops its ends (or on
/// [`SimHandles::abort`]).
#[derive(Debug)]
pub struct SimHandles {
    /// The station's end of the table controller line.
    pub table_io: DuplexStream,
    /// The station's end of the IMU line (read only).
    pub imu_io: DuplexStream,
    pub truth: SimTruth,
    pub faults: FaultHandle,
    pub monitor: SimMonitor,
    /// How to read `imu_io`.
    pub imu_config: ImuConfig,
    pub tasks: SimTasks,
}

/// The simulator's tasks.
#[derive(Debug)]
pub struct SimTasks {
    pub imu: JoinHandle<()>,
    pub table: JoinHandle<()>,
}

impl SimTasks {
    pub fn abort(&self) {
        self.imu.abort();
        self.table.abort();
    }
}

impl SimHandles {
    pub fn abort(&self) {
        self.tasks.abort();
    }
}

/// A simulator whose links are not yet attached (used by [`spawn_in_process`] and the
/// pty server).
#[derive(Debug)]
pub struct Simulator {
    cfg: SimConfig,
    shared: Arc<Shared>,
    imu: ImuModel,
    truth: SimTruth,
}

impl Simulator {
    pub fn new(cfg: SimConfig) -> Result<Self, SimConfigError> {
        cfg.validate()?;
        let imu = ImuModel::new(&cfg.imu, cfg.seed);
        let truth = SimTruth::new(&cfg, &imu);
        let mut model = TableModel::new(cfg.table.clone());
        let acl = (cfg.table.dialect == table_model::SimDialect::Acutrol3000)
            .then(|| acl::AclController::new(cfg.table.acutrol.clone(), &mut model));
        let shared = Arc::new(Shared {
            table: Mutex::new(model),
            acl: Mutex::new(acl),
            next_index: AtomicU64::new(0),
            stall_replies: AtomicBool::new(false),
            stalled: Mutex::new(Vec::new()),
            reply_delay_us: AtomicU64::new(0),
            imu_stopped: AtomicBool::new(false),
            corrupt_fraction: AtomicU64::new(0f64.to_bits()),
            drop_fraction: AtomicU64::new(0f64.to_bits()),
            drop_next: AtomicU64::new(0),
            frames_sent: AtomicU64::new(0),
            frames_dropped: AtomicU64::new(0),
            frames_corrupted: AtomicU64::new(0),
            commands: AtomicU64::new(0),
            link_epoch: watch::Sender::new(0),
            move_trigger: Mutex::new(None),
        });
        Ok(Self {
            cfg,
            shared,
            imu,
            truth,
        })
    }

    pub fn truth(&self) -> &SimTruth {
        &self.truth
    }

    pub fn faults(&self) -> FaultHandle {
        FaultHandle {
            shared: self.shared.clone(),
        }
    }

    pub fn monitor(&self) -> SimMonitor {
        SimMonitor {
            shared: self.shared.clone(),
        }
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Answers one command line directly (no link), as if the station had sent it.
    pub fn command(&self, line: &str) -> crate::table::codec::Reply {
        self.shared.table().handle_text(line)
    }

    /// Splits into the IMU loop (owns the clock) and the controller server.
    pub fn into_parts(self) -> (ImuLoop, TableServer) {
        let rng = StdRng::seed_from_u64(self.cfg.seed ^ 0x5EED_FA17_0000_0001);
        (
            ImuLoop {
                shared: self.shared.clone(),
                encoder: FrameEncoder::new(self.cfg.format, self.cfg.gyro, self.cfg.rate_hz),
                rate_hz: self.cfg.rate_hz,
                speed: self.cfg.speed,
                format: self.cfg.format,
                imu: self.imu,
                rng,
            },
            TableServer {
                shared: self.shared,
            },
        )
    }
}

/// Builds a simulator and connects it to in-process duplex streams.
pub fn spawn_in_process(cfg: SimConfig) -> Result<SimHandles, SimConfigError> {
    let sim = Simulator::new(cfg)?;
    let truth = sim.truth.clone();
    let faults = sim.faults();
    let monitor = sim.monitor();
    let imu_config = sim.cfg.imu_config();
    let (table_station, table_sim) = tokio::io::duplex(4096);
    let (imu_station, imu_sim) = tokio::io::duplex(64 * 1024);
    let (imu_loop, server) = sim.into_parts();
    let imu = tokio::spawn(async move {
        let (_read, write) = tokio::io::split(imu_sim);
        if let Err(e) = imu_loop.run(write).await {
            tracing::debug!(error = %e, "sim IMU stream ended");
        }
    });
    let table = tokio::spawn(async move {
        let end = server.serve(table_sim).await;
        tracing::debug!(?end, "sim table link ended");
    });
    Ok(SimHandles {
        table_io: table_station,
        imu_io: imu_station,
        truth,
        faults,
        monitor,
        imu_config,
        tasks: SimTasks { imu, table },
    })
}

/// The loop that owns the simulated clock and writes the IMU stream.
#[derive(Debug)]
pub struct ImuLoop {
    shared: Arc<Shared>,
    encoder: FrameEncoder,
    rate_hz: f64,
    speed: Speed,
    format: ImuFormat,
    imu: ImuModel,
    rng: StdRng,
}

impl ImuLoop {
    /// Generates the frames of samples `next_index ..` into `out`; returns how many
    /// samples it advanced.
    pub fn generate(&mut self, n: usize, out: &mut BytesMut) -> usize {
        let s = &self.shared;
        let stopped = s.imu_stopped.load(Ordering::Relaxed);
        let corrupt = f64::from_bits(s.corrupt_fraction.load(Ordering::Relaxed));
        let drop = f64::from_bits(s.drop_fraction.load(Ordering::Relaxed));
        for _ in 0..n {
            let index = s.next_index.load(Ordering::Relaxed);
            let t = index as f64 / self.rate_hz;
            let (state, base) = {
                let mut table = s.table();
                table.advance_to(t);
                (table.gimbal_state(), table.base_attitude())
            };
            let motion = platter_motion(&state, &base);
            // The model is stepped every sample, sent or not, so that its random
            // sequence (and the truth) does not depend on which frames are lost.
            let sample = self.imu.sample(&motion, index, self.rate_hz);
            s.next_index.store(index + 1, Ordering::Relaxed);
            if stopped {
                continue;
            }
            let forced_drop = s
                .drop_next
                .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |d| d.checked_sub(1))
                .is_ok();
            if forced_drop || (drop > 0.0 && self.rng.random::<f64>() < drop) {
                s.frames_dropped.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            let start = out.len();
            self.encoder.encode(&sample, out);
            if corrupt > 0.0 && self.rng.random::<f64>() < corrupt {
                let frame = &mut out[start..];
                // A payload bit: after the KVH header / the "$VNIMU," prefix, before the
                // checksum.
                let (lo, hi) = match self.format {
                    ImuFormat::Kvh1750a => (4, 28),
                    ImuFormat::Vnimu => (7, frame.len().saturating_sub(6).max(8)),
                };
                let i = self.rng.random_range(lo..hi);
                frame[i] ^= 0x01;
                s.frames_corrupted.fetch_add(1, Ordering::Relaxed);
            }
            s.frames_sent.fetch_add(1, Ordering::Relaxed);
        }
        n
    }

    /// Runs until `out` fails (the reader went away).
    pub async fn run<W: AsyncWrite + Unpin>(mut self, mut out: W) -> std::io::Result<()> {
        let rate = self.rate_hz;
        let mut buf = BytesMut::with_capacity(8192);
        // Wall-clock reference of the pace: (instant, sample index, factor).
        let mut pace: Option<(tokio::time::Instant, u64, f64)> = None;
        loop {
            let stopped = self.shared.imu_stopped.load(Ordering::Relaxed);
            let factor = match (self.speed, stopped) {
                (Speed::Factor(f), _) => Some(f),
                (Speed::Max, true) => Some(1.0),
                (Speed::Max, false) => None,
            };
            let batch = match factor {
                // ~5 ms of wall time per batch.
                Some(f) => ((rate * f * 0.005).ceil() as usize).clamp(1, 4096),
                // ~50 ms of simulated time per batch, at most 256 frames.
                None => ((rate / 20.0).ceil() as usize).clamp(1, 256),
            };
            buf.clear();
            self.generate(batch, &mut buf);
            if !buf.is_empty() {
                out.write_all(&buf).await?;
                out.flush().await?;
            }
            let Some(f) = factor else {
                pace = None;
                tokio::task::yield_now().await;
                continue;
            };
            let index = self.shared.next_index.load(Ordering::Relaxed);
            let now = tokio::time::Instant::now();
            let (t0, n0, _) = match pace {
                Some(p) if p.2 == f => p,
                _ => (now, index - batch as u64, f),
            };
            pace = Some((t0, n0, f));
            let due = t0 + Duration::from_secs_f64((index - n0) as f64 / (rate * f));
            if due > now {
                tokio::time::sleep_until(due).await;
            } else if now - due > Duration::from_secs(1) {
                // A slow reader: do not sprint to catch up more than a second.
                pace = Some((now, index, f));
            }
        }
    }
}

/// Answers table command lines against the shared controller.
#[derive(Debug, Clone)]
pub struct TableServer {
    shared: Arc<Shared>,
}

/// Why a table link ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkEnd {
    /// The station closed its end (EOF).
    Closed,
    /// A read or write error (EIO of a pty whose slave closed, etc.).
    Error(std::io::ErrorKind),
    /// [`FaultHandle::drop_table_link`].
    Dropped,
}

impl TableServer {
    /// Serves one connection until it ends; the controller then stops every axis.
    pub async fn serve<T: AsyncRead + AsyncWrite + Unpin>(&self, io: T) -> LinkEnd {
        let acl = self.shared.acl().as_ref().map(|c| c.config().clone());
        if let Some(cfg) = acl {
            return self.serve_acl(io, cfg).await;
        }
        let mut epoch = self.shared.link_epoch.subscribe();
        epoch.mark_unchanged();
        let mut framed = Framed::new(io, ControllerCodec::new());
        let end = loop {
            tokio::select! {
                _ = epoch.changed() => break LinkEnd::Dropped,
                item = framed.next() => match item {
                    None => break LinkEnd::Closed,
                    Some(Err(e)) => break LinkEnd::Error(e.kind()),
                    Some(Ok(line)) => {
                        if self.shared.stall_replies.load(Ordering::SeqCst) {
                            let text = match &line {
                                Ok(c) => c.to_string(),
                                Err(e) => format!("<{e}>"),
                            };
                            tracing::debug!(line = %text, "sim table stalled: swallowing");
                            if let Ok(mut v) = self.shared.stalled.lock() {
                                v.push(text);
                            }
                            continue;
                        }
                        match line.as_ref().ok().and_then(|c| self.shared.fire_on(c)) {
                            Some(MoveFault::DropLink) => {
                                tracing::info!("sim table: move trigger fired, dropping the link");
                                break LinkEnd::Dropped;
                            }
                            Some(MoveFault::Latch(code)) => {
                                tracing::info!("sim table: move trigger fired");
                                self.shared.table().latch_fault(code);
                            }
                            None => {}
                        }
                        let reply = self.shared.table().handle_line(line);
                        self.shared.commands.fetch_add(1, Ordering::Relaxed);
                        let delay = self.shared.reply_delay_us.load(Ordering::SeqCst);
                        if delay > 0 {
                            tokio::time::sleep(Duration::from_micros(delay)).await;
                        }
                        if let Err(e) = framed.send(reply).await {
                            break LinkEnd::Error(e.kind());
                        }
                    }
                },
            }
        };
        self.shared.table().link_lost();
        end
    }
}

impl TableServer {
    /// Serves one ACL connection (the simulated Acutrol3000) until it ends. The
    /// controller has no host watchdog: the axes carry on as they were.
    async fn serve_acl<T: AsyncRead + AsyncWrite + Unpin>(
        &self,
        io: T,
        cfg: acl::AclSimConfig,
    ) -> LinkEnd {
        let mut epoch = self.shared.link_epoch.subscribe();
        epoch.mark_unchanged();
        let codec = crate::table::acl::ServerCodec::new(cfg.framing(), cfg.ack_payload());
        let mut framed = Framed::new(io, codec);
        let latency = Duration::from_secs_f64(cfg.reply_latency_ms / 1000.0);
        loop {
            tokio::select! {
                _ = epoch.changed() => return LinkEnd::Dropped,
                item = framed.next() => match item {
                    None => return LinkEnd::Closed,
                    Some(Err(e)) => return LinkEnd::Error(e.kind()),
                    Some(Ok(msg)) => {
                        if self.shared.stall_replies.load(Ordering::SeqCst) {
                            if let Ok(mut v) = self.shared.stalled.lock() {
                                v.push(format!("{msg:?}"));
                            }
                            continue;
                        }
                        let answer = match msg {
                            Err(_) => self.shared.with_acl(|c, _| c.too_long()),
                            Ok(msg) => {
                                if let Some(fault) = self.moves_fire(&msg) {
                                    match fault {
                                        (_, MoveFault::DropLink) => {
                                            tracing::info!("sim acutrol: move trigger fired, dropping the link");
                                            return LinkEnd::Dropped;
                                        }
                                        (axis, MoveFault::Latch(code)) => {
                                            tracing::info!("sim acutrol: move trigger fired");
                                            self.shared.with_acl(|c, m| c.latch(m, axis, acl_fault_for(code)));
                                        }
                                    }
                                }
                                self.shared.with_acl(|c, m| c.handle(m, &msg))
                            }
                        };
                        let Some(answer) = answer else { return LinkEnd::Closed };
                        self.shared.commands.fetch_add(1, Ordering::Relaxed);
                        let delay = Duration::from_micros(self.shared.reply_delay_us.load(Ordering::SeqCst)) + latency;
                        if !delay.is_zero() {
                            tokio::time::sleep(delay).await;
                        }
                        if let Err(e) = framed.send(answer).await {
                            return LinkEnd::Error(e.kind());
                        }
                    }
                },
            }
        }
    }

    /// Counts the position and rate demands of `msg` against the move trigger (each
    /// `:DEM:POS n,p` / `:DEM:RATE n,r` is one move of axis n); the fault if it fires.
    fn moves_fire(&self, msg: &str) -> Option<(Axis, MoveFault)> {
        let (units, _) = crate::table::acl::parse_message(msg);
        for u in units {
            let axis = u
                .args
                .first()
                .and_then(|a| a.parse::<u8>().ok())
                .and_then(Axis::from_number);
            let cmd = match (u.header().as_str(), u.query, axis) {
                ("DEM:POS", false, Some(axis)) => Command::MoveAbs {
                    axis,
                    deg: 0.0,
                    vel_dps: None,
                },
                ("DEM:RATE", false, Some(axis)) => Command::Rate {
                    axis,
                    dps: 0.0,
                    acc_dps2: None,
                },
                _ => continue,
            };
            if let Some(f) = self.shared.fire_on(&cmd) {
                return Some((axis?, f));
            }
        }
        None
    }
}

/// Serves table connections accepted on `listener`, one at a time, until the task is
/// aborted (the Acutrol3000's TCP link; the station's protocol works the same way).
pub async fn serve_tcp(server: TableServer, listener: tokio::net::TcpListener) {
    loop {
        match listener.accept().await {
            Ok((stream, peer)) => {
                let _ = stream.set_nodelay(true);
                tracing::info!(%peer, "sim table: TCP connection");
                let end = server.serve(stream).await;
                tracing::info!(%peer, ?end, "sim table: TCP connection ended");
            }
            Err(e) => {
                tracing::warn!(error = %e, "sim table: accept failed");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

/// The Acutrol3000 fault standing for one of the station protocol's fault codes.
fn acl_fault_for(code: ErrorCode) -> acl::AclFault {
    match code {
        ErrorCode::FollowingError => acl::AclFault::TrackingTrip,
        ErrorCode::Limit => acl::AclFault::InterlockString,
        _ => acl::AclFault::MasterInterlock,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speed_spellings() {
        assert_eq!("max".parse(), Ok(Speed::Max));
        assert_eq!("realtime".parse(), Ok(Speed::Factor(1.0)));
        assert_eq!("10".parse(), Ok(Speed::Factor(10.0)));
        assert_eq!("2.5x".parse(), Ok(Speed::Factor(2.5)));
        for bad in ["0", "-1", "fast", "nan", "inf"] {
            assert!(bad.parse::<Speed>().is_err(), "{bad}");
        }
        #[derive(Deserialize)]
        struct S {
            speed: Speed,
        }
        assert_eq!(
            toml::from_str::<S>("speed = 20.0").unwrap().speed,
            Speed::Factor(20.0)
        );
        assert_eq!(
            toml::from_str::<S>("speed = \"max\"").unwrap().speed,
            Speed::Max
        );
        assert!(toml::from_str::<S>("speed = -3.0").is_err());
    }

    #[test]
    fn config_from_toml_partial_defaults_and_named_errors() {
        let c = SimConfig::from_toml(
            "seed = 4\nspeed = 50\nformat = \"vnimu\"\nrate_hz = 200\n[table]\ntilt_arcsec = 5.0\n",
        )
        .unwrap();
        assert_eq!(c.seed, 4);
        assert_eq!(c.speed, Speed::Factor(50.0));
        assert_eq!(c.format, ImuFormat::Vnimu);
        assert_eq!(c.rate_hz, 200.0);
        assert_eq!(c.table.tilt_arcsec, 5.0);
        assert_eq!(
            c.table.inner_offset_deg,
            TableConfig::default().inner_offset_deg
        );
        assert_eq!(c.imu, ImuSimConfig::default());

        let e = SimConfig::from_toml("[table]\ntilt_arcsecs = 5.0\n").unwrap_err();
        assert!(e.to_string().contains("tilt_arcsecs"), "{e}");
        let e = SimConfig::from_toml("rate_hz = 0\n").unwrap_err();
        assert!(e.to_string().starts_with("rate_hz"), "{e}");
        let e = SimConfig::from_toml("[table]\nmax_rate_dps = [500, -1, 100]\n").unwrap_err();
        assert!(e.to_string().starts_with("table.max_rate_dps"), "{e}");
        let e = SimConfig::load(std::path::Path::new("/nonexistent/sim.toml")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/sim.toml"), "{e}");
        // The default round-trips through TOML.
        let text = toml::to_string(&SimConfig::default()).unwrap();
        assert_eq!(SimConfig::from_toml(&text).unwrap(), SimConfig::default());
    }

    /// The move trigger counts the moves of its axis only (not the clock, not other
    /// commands), fires once on the n-th, and then the controller answers normally again.
    #[tokio::test]
    async fn a_move_trigger_fires_on_the_nth_move_of_its_axis_only() {
        use tokio::io::{AsyncBufReadExt, BufReader};
        let sim = Simulator::new(SimConfig::default()).unwrap();
        let faults = sim.faults();
        let monitor = sim.monitor();
        let (_imu, server) = sim.into_parts();
        let (station, sim_end) = tokio::io::duplex(4096);
        let served = tokio::spawn(async move { server.serve(sim_end).await });
        let (read, mut write) = tokio::io::split(station);
        let mut replies = BufReader::new(read).lines();
        let mut ask = async |line: &str| -> Option<String> {
            write
                .write_all(format!("{line}\n").as_bytes())
                .await
                .unwrap();
            replies.next_line().await.unwrap()
        };

        faults.latch_fault_on_move(Axis::Outer, 3, ErrorCode::FollowingError);
        assert_eq!(faults.moves_until_fault(), Some(3));
        assert_eq!(ask("ENABLE ALL").await.as_deref(), Some("%"));
        assert_eq!(
            ask("HOME 1").await.as_deref(),
            Some("%"),
            "a home is no move"
        );
        assert_eq!(
            ask("MOVEABS 2 10").await.as_deref(),
            Some("%"),
            "another axis"
        );
        assert_eq!(ask("MOVEABS 1 10").await.as_deref(), Some("%"));
        assert_eq!(
            ask("STAT? 1").await.map(|r| r.starts_with("%0x")),
            Some(true)
        );
        assert_eq!(faults.moves_until_fault(), Some(2));
        assert_eq!(ask("MODE 1 RATE").await.as_deref(), Some("%"));
        assert_eq!(
            ask("RATE 1 20").await.as_deref(),
            Some("%"),
            "a RATE counts"
        );
        assert_eq!(faults.moves_until_fault(), Some(1));
        assert_eq!(ask("MODE 1 POS").await.as_deref(), Some("%"));
        assert_eq!(
            ask("MOVEABS 1 30").await.as_deref(),
            Some("#21,FOLLOWING ERROR"),
            "the third move of axis 1 gets the fault"
        );
        assert_eq!(faults.moves_until_fault(), None, "fired once");
        assert_eq!(ask("ERR?").await.as_deref(), Some("%21,FOLLOWING ERROR"));
        assert_eq!(ask("CLR").await.as_deref(), Some("%"));
        assert_eq!(ask("MOVEABS 1 30").await.as_deref(), Some("%"), "one-shot");

        // Disarmed by n = 0; replaced by a new trigger.
        faults.latch_fault_on_move(Axis::Outer, 1, ErrorCode::Limit);
        faults.fault_on_move(Axis::Outer, 0, MoveFault::DropLink);
        assert_eq!(faults.moves_until_fault(), None);
        assert_eq!(ask("MOVEABS 1 40").await.as_deref(), Some("%"));

        // Dropping the link: the move gets no reply and is not executed.
        faults.drop_table_link_on_move(Axis::Middle, 1);
        let answered = monitor.counters().commands;
        assert_eq!(ask("MOVEABS 2 -20").await, None, "the link is closed");
        assert_eq!(served.await.unwrap(), LinkEnd::Dropped);
        assert_eq!(
            monitor.counters().commands,
            answered,
            "the move that dropped the link was not executed"
        );
    }

    #[test]
    fn truth_reports_the_configured_imperfections() {
        let sim = Simulator::new(SimConfig::default()).unwrap();
        let t = sim.truth();
        let cfg = SimConfig::default();
        assert_eq!(t.table.tilt_arcsec, cfg.table.tilt_arcsec);
        assert_eq!(t.table.rate_scale_error, cfg.table.rate_scale_error);
        assert_eq!(t.rho0_mm()[0], cfg.imu.accelerometers[0].rho0_mm);
        let json = serde_json::to_value(t).unwrap();
        assert!(json["imu"]["accelerometers"][2]["rho0_mm"].is_array());
        assert_eq!(
            sim.command("*IDN?").to_string(),
            "%SIMTABLE,3AX-SIM,0001,1.0"
        );
    }
}
