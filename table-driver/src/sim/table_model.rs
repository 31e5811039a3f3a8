//! The simulated table controller: three axes with the geometry of
//! `calibration-method.md`, answering the commands of `table-protocol.md` against its own
//! (simulated) clock.
//!
//! Behaviour, where the spec leaves a choice:
//! - Start-up: every axis enabled, homed, in position mode at 0 (so the spec's example
//!   session runs as written).
//! - Axis 1 is continuous; `MOVEABS 1` takes −360…360° and goes the short way round.
//!   Axes 2 and 3 are limited to ±[`TableConfig::tilt_limit_deg`] (170° by default):
//!   a target outside is `!3`; an axis in rate mode that crosses the limit latches `#22`.
//! - Moves: velocity- and acceleration-limited, braking along √(2·a·d) and ending on a
//!   linear approach (gain [`POSITION_GAIN`]); rate mode ramps at the commanded (else
//!   default) acceleration. `STOP` brakes at the axis's maximum acceleration, `ABORT`,
//!   `DISABLE`, a latched fault and a lost link brake at `abort_decel_dps2`.
//! - `MODE` is accepted at any time; the axis brakes to rest and holds in the new mode.
//! - `STAT?` "moving": a move or ramp is in progress (not set at a steady rate).
//! - A fault latches (first one wins), is pushed onto `ERR?`, stops every axis and blocks
//!   `ENABLE`, `HOME`, `MOVEABS`, `RATE` with its `#` reply until `CLR`; `CLR` with the
//!   interlock still open re-latches `#20`. The 10-deep `ERR?` FIFO drops its oldest
//!   entry when full.
//! - Imperfections: the outer axis is tilted ([`BaseAttitude`]); true β, γ = reported +
//!   offset; the true outer-axis rate (and angle increment) = reported × (1 + ε).
//! - Wiring ([`TableConfig::wiring`], the contract's "table's wiring"): which controller
//!   axis drives which gimbal, with sign and zero offset (gimbal = sign·(controller −
//!   zero)). The axis wired as outer is the continuous one (what "axis 1" says above);
//!   the other two are the limited ones. Per-axis limits stay per controller axis.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::kinematics::{BaseAttitude, GimbalState, STANDARD_GRAVITY};
use crate::table::codec::{Axis, AxisSel, Command, ErrorCode, Mode, Reply, Status};
use crate::table::wiring::Wiring;

/// In position: |position − target| below this, deg (`table-protocol.md`).
pub const IN_POSITION_DEG: f64 = 0.001;
/// At rate: |rate − commanded| below this, deg/s.
pub const AT_RATE_DPS: f64 = 0.001;
/// Both conditions must hold this long, s.
pub const SETTLE_S: f64 = 0.5;
/// Final linear approach of a move, 1/s (velocity = gain × remaining distance).
pub const POSITION_GAIN: f64 = 20.0;
/// Depth of the `ERR?` FIFO.
pub const ERROR_FIFO_DEPTH: usize = 10;

/// The simulated table's configuration (TOML/serde; every field optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TableConfig {
    /// `*IDN?` answer (without `%`).
    pub identity: String,
    /// Outer axis tilt from the vertical, arcsec.
    pub tilt_arcsec: f64,
    /// Direction of the tilt, deg, in the X_B–Z_B plane from X_B towards Z_B.
    pub tilt_azimuth_deg: f64,
    /// Gravity magnitude, m/s².
    pub gravity_mps2: f64,
    /// True β = reported + this, deg.
    pub middle_offset_deg: f64,
    /// True γ = reported + this, deg.
    pub inner_offset_deg: f64,
    /// ε: true outer-axis rate = reported (commanded) rate × (1 + ε).
    pub rate_scale_error: f64,
    /// Travel of axes 2 and 3: ±this, deg.
    pub tilt_limit_deg: f64,
    /// Largest commandable rate / move velocity per axis, deg/s.
    pub max_rate_dps: [f64; 3],
    /// Largest commandable acceleration per axis (also the `STOP` deceleration), deg/s².
    pub max_accel_dps2: [f64; 3],
    /// Move velocity when `MOVEABS` gives none, deg/s.
    pub default_vel_dps: [f64; 3],
    /// Acceleration of moves, and of `RATE` when it gives none, deg/s².
    pub default_accel_dps2: [f64; 3],
    /// Deceleration of `ABORT`, `DISABLE`, faults and link loss, deg/s².
    pub abort_decel_dps2: f64,
    /// Longest physics sub-step, s.
    pub max_substep_s: f64,
    /// How the controller axes drive the gimbals (`[table.wiring.outer]` etc., the
    /// contract's `--table-geometry` format); none: axes 1, 2, 3 as the method's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wiring: Option<Wiring>,
    /// The command language the controller speaks: `"station"` (`table-protocol.md`)
    /// or `"acutrol3000"` (ACL, `sim::acl`).
    pub dialect: SimDialect,
    /// The Acutrol3000's settings (`[table.acutrol]`), used with that dialect.
    pub acutrol: super::acl::AclSimConfig,
}

/// The simulated controller's command language.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SimDialect {
    #[default]
    Station,
    Acutrol3000,
}

impl std::str::FromStr for SimDialect {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "station" => Ok(SimDialect::Station),
            "acutrol3000" => Ok(SimDialect::Acutrol3000),
            other => Err(format!(
                "dialect {other:?} is not \"station\" or \"acutrol3000\""
            )),
        }
    }
}

impl Default for TableConfig {
    fn default() -> Self {
        Self {
            identity: "SIMTABLE,3AX-SIM,0001,1.0".into(),
            tilt_arcsec: 20.0,
            tilt_azimuth_deg: 30.0,
            gravity_mps2: STANDARD_GRAVITY,
            middle_offset_deg: 0.004,
            inner_offset_deg: -0.003,
            rate_scale_error: 20e-6,
            tilt_limit_deg: 170.0,
            max_rate_dps: [500.0, 100.0, 100.0],
            max_accel_dps2: [500.0, 200.0, 200.0],
            default_vel_dps: [45.0, 30.0, 30.0],
            default_accel_dps2: [90.0, 60.0, 60.0],
            abort_decel_dps2: 1000.0,
            max_substep_s: 1e-3,
            wiring: None,
            dialect: SimDialect::Station,
            acutrol: Default::default(),
        }
    }
}

/// Why a [`TableConfig`] is unusable; names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("table.{field}: {problem}")]
pub struct TableConfigError {
    pub field: &'static str,
    pub problem: String,
}

impl TableConfig {
    pub fn validate(&self) -> Result<(), TableConfigError> {
        let err = |field, problem: String| Err(TableConfigError { field, problem });
        let finite = [
            ("tilt_arcsec", self.tilt_arcsec),
            ("tilt_azimuth_deg", self.tilt_azimuth_deg),
            ("middle_offset_deg", self.middle_offset_deg),
            ("inner_offset_deg", self.inner_offset_deg),
            ("rate_scale_error", self.rate_scale_error),
        ];
        for (field, v) in finite {
            if !v.is_finite() {
                return err(field, format!("{v} is not a finite number"));
            }
        }
        let positive = [
            ("gravity_mps2", self.gravity_mps2),
            ("tilt_limit_deg", self.tilt_limit_deg),
            ("abort_decel_dps2", self.abort_decel_dps2),
            ("max_substep_s", self.max_substep_s),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return err(field, format!("{v} must be a positive number"));
            }
        }
        if self.tilt_limit_deg >= 180.0 {
            return err(
                "tilt_limit_deg",
                format!("{} must be below 180", self.tilt_limit_deg),
            );
        }
        let per_axis = [
            ("max_rate_dps", self.max_rate_dps),
            ("max_accel_dps2", self.max_accel_dps2),
            ("default_vel_dps", self.default_vel_dps),
            ("default_accel_dps2", self.default_accel_dps2),
        ];
        for (field, v) in per_axis {
            if let Some(x) = v.iter().find(|x| !(x.is_finite() && **x > 0.0)) {
                return err(field, format!("{x} must be a positive number"));
            }
        }
        for i in 0..3 {
            if self.default_vel_dps[i] > self.max_rate_dps[i] {
                return err(
                    "default_vel_dps",
                    format!("axis {} exceeds max_rate_dps", i + 1),
                );
            }
            if self.default_accel_dps2[i] > self.max_accel_dps2[i] {
                return err(
                    "default_accel_dps2",
                    format!("axis {} exceeds max_accel_dps2", i + 1),
                );
            }
        }
        if let Some(w) = &self.wiring
            && let Err(e) = w.validate()
        {
            return err("wiring", e.to_string());
        }
        if let Err((field, problem)) = self.acutrol.validate() {
            return err(field, problem);
        }
        if self.identity.split(',').count() != 4
            || self.identity.len() > 100
            || !self.identity.is_ascii()
        {
            return err(
                "identity",
                "must be <maker>,<model>,<serial>,<firmware> in ASCII".into(),
            );
        }
        Ok(())
    }

    /// The tilted base as the kinematics model takes it.
    pub fn base_attitude(&self) -> BaseAttitude {
        BaseAttitude {
            tilt_rad: (self.tilt_arcsec / 3600.0).to_radians(),
            tilt_azimuth_rad: self.tilt_azimuth_deg.to_radians(),
            gravity_mps2: self.gravity_mps2,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    /// Position mode: go to (or hold) `target` (unwrapped deg).
    Move { target: f64, vel: f64, acc: f64 },
    /// Rate mode: ramp to `cmd` deg/s at `acc`.
    Rate { cmd: f64, acc: f64 },
    /// Decelerate to rest at `acc`, then hold in the axis's mode.
    Brake { acc: f64 },
}

#[derive(Debug, Clone)]
struct AxisState {
    enabled: bool,
    homed: bool,
    homing: bool,
    limit: bool,
    mode: Mode,
    /// Reported angle, deg (unwrapped for axis 1).
    pos: f64,
    vel: f64,
    acc: f64,
    /// The outer (continuous) axis: true angle, deg, integrated with the rate error
    /// (the others: the reported angle).
    true_pos: f64,
    motion: Motion,
    /// Sim time since which the in-position / at-rate condition holds.
    settled_since: Option<f64>,
}

/// The simulated controller and its axes.
#[derive(Debug, Clone)]
pub struct TableModel {
    cfg: TableConfig,
    base: BaseAttitude,
    axes: [AxisState; 3],
    fault: Option<ErrorCode>,
    interlock_open: bool,
    errors: VecDeque<Reply>,
    t: f64,
}

fn wrap_180(d: f64) -> f64 {
    // (−180, 180]
    let w = (d + 180.0).rem_euclid(360.0) - 180.0;
    if w == -180.0 { 180.0 } else { w }
}

impl TableModel {
    /// # Panics
    /// If `cfg` fails [`TableConfig::validate`].
    pub fn new(cfg: TableConfig) -> Self {
        if let Err(e) = cfg.validate() {
            panic!("TableModel: {e}");
        }
        let axis = |i: usize| AxisState {
            enabled: true,
            homed: true,
            homing: false,
            limit: false,
            mode: Mode::Pos,
            pos: 0.0,
            vel: 0.0,
            acc: 0.0,
            true_pos: 0.0,
            motion: Motion::Move {
                target: 0.0,
                vel: cfg.default_vel_dps[i],
                acc: cfg.default_accel_dps2[i],
            },
            settled_since: Some(-SETTLE_S),
        };
        Self {
            base: cfg.base_attitude(),
            axes: [axis(0), axis(1), axis(2)],
            cfg,
            fault: None,
            interlock_open: false,
            errors: VecDeque::new(),
            t: 0.0,
        }
    }

    pub fn config(&self) -> &TableConfig {
        &self.cfg
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.t
    }

    pub fn base_attitude(&self) -> BaseAttitude {
        self.base
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<ErrorCode> {
        self.fault
    }

    /// The controller's own (reported) angle of an axis, deg: axis 1 in [0, 360),
    /// axes 2, 3 in (−180, 180].
    pub fn reported_angle_deg(&self, axis: Axis) -> f64 {
        let p = self.axes[axis.index()].pos;
        if self.is_continuous(axis.index()) {
            let r = p.rem_euclid(360.0);
            if r >= 360.0 { 0.0 } else { r }
        } else {
            wrap_180(p)
        }
    }

    /// The controller's own rate of an axis, deg/s.
    pub fn reported_rate_dps(&self, axis: Axis) -> f64 {
        self.axes[axis.index()].vel
    }

    pub fn mode(&self, axis: Axis) -> Mode {
        self.axes[axis.index()].mode
    }

    /// The wiring in force (the method's default when none is configured).
    pub fn wiring(&self) -> Wiring {
        self.cfg.wiring.unwrap_or_default()
    }

    /// Whether controller axis index `i` (0-based) is the continuous (outer) one.
    fn is_continuous(&self, i: usize) -> bool {
        i == self.wiring().outer_index()
    }

    /// True mechanical state (rad, rad/s, rad/s²) of the gimbals α, β, γ, with the
    /// wiring and the imperfections applied.
    pub fn gimbal_state(&self) -> GimbalState {
        let k = 1.0 + self.cfg.rate_scale_error;
        let w = self.wiring();
        let axis =
            |m: crate::table::wiring::AxisWiring| &self.axes[usize::from(m.controller_axis - 1)];
        let (o, m, i) = (axis(w.outer), axis(w.middle), axis(w.inner));
        let (so, sm, si) = (w.outer.sign, w.middle.sign, w.inner.sign);
        GimbalState {
            angle_rad: [
                (so * (o.true_pos - w.outer.zero_offset_deg)).to_radians(),
                (sm * (m.pos - w.middle.zero_offset_deg) + self.cfg.middle_offset_deg).to_radians(),
                (si * (i.pos - w.inner.zero_offset_deg) + self.cfg.inner_offset_deg).to_radians(),
            ],
            rate_rads: [
                (so * k * o.vel).to_radians(),
                (sm * m.vel).to_radians(),
                (si * i.vel).to_radians(),
            ],
            accel_rads2: [
                (so * k * o.acc).to_radians(),
                (sm * m.acc).to_radians(),
                (si * i.acc).to_radians(),
            ],
        }
    }

    /// The `STAT?` bits of an axis now.
    pub fn status(&self, axis: Axis) -> Status {
        let a = &self.axes[axis.index()];
        let settled = a
            .settled_since
            .is_some_and(|s| self.t - s >= SETTLE_S - 1e-9);
        let mut st = Status::default();
        st.set(Status::ENABLED, a.enabled);
        st.set(Status::HOMED, a.homed);
        st.set(
            Status::IN_POSITION,
            a.enabled && a.mode == Mode::Pos && settled,
        );
        st.set(Status::MOVING, self.is_moving(a));
        st.set(
            Status::AT_RATE,
            a.enabled && a.mode == Mode::Rate && settled,
        );
        st.set(Status::FAULT, self.fault.is_some());
        st.set(Status::INTERLOCK_OPEN, self.interlock_open);
        st.set(Status::LIMIT, a.limit);
        st
    }

    fn is_moving(&self, a: &AxisState) -> bool {
        match a.motion {
            Motion::Brake { .. } => true,
            Motion::Rate { cmd, .. } => a.vel != cmd,
            Motion::Move { .. } => a.vel.abs() > 1e-6,
        }
    }

    /// Advances the physics to simulated time `t_s` in sub-steps of at most
    /// `max_substep_s`. The last sub-step's acceleration is the state's acceleration.
    pub fn advance_to(&mut self, t_s: f64) {
        let total = t_s - self.t;
        if total <= 0.0 {
            return;
        }
        let n = (total / self.cfg.max_substep_s).ceil().max(1.0) as usize;
        let h = total / n as f64;
        for i in 0..n {
            let t_end = if i + 1 == n { t_s } else { self.t + h };
            self.step(h, t_end);
        }
    }

    fn step(&mut self, dt: f64, t_end: f64) {
        let k = 1.0 + self.cfg.rate_scale_error;
        let limit = self.cfg.tilt_limit_deg;
        let abort = self.cfg.abort_decel_dps2;
        let outer = self.wiring().outer_index();
        let mut limit_hit = false;
        for (i, a) in self.axes.iter_mut().enumerate() {
            if !a.enabled {
                // Servo off: nothing drives the axis; a moving one is braked to rest.
                if a.vel == 0.0 {
                    a.acc = 0.0;
                    a.settled_since = None;
                    continue;
                }
                if !matches!(a.motion, Motion::Brake { .. }) {
                    a.motion = Motion::Brake { acc: abort };
                }
            }
            let acc = match a.motion {
                Motion::Move { target, vel, acc } => {
                    let d = target - a.pos;
                    let v_des = d.signum()
                        * vel
                            .min((2.0 * acc * d.abs()).sqrt())
                            .min(POSITION_GAIN * d.abs());
                    ((v_des - a.vel) / dt).clamp(-acc, acc)
                }
                Motion::Rate { cmd, acc } => ((cmd - a.vel) / dt).clamp(-acc, acc),
                Motion::Brake { acc } => (-a.vel / dt).clamp(-acc, acc),
            };
            let v0 = a.vel;
            let mut v1 = v0 + acc * dt;
            // Exact arrival of a ramp (avoid a float residue keeping "moving" set).
            match a.motion {
                Motion::Rate { cmd, .. } if (v1 - cmd).abs() < 1e-12 => v1 = cmd,
                Motion::Brake { .. } if v1.abs() < 1e-12 => v1 = 0.0,
                _ => {}
            }
            let dp = 0.5 * (v0 + v1) * dt;
            a.pos += dp;
            if i == outer {
                a.true_pos += k * dp;
            } else {
                a.true_pos = a.pos;
            }
            a.vel = v1;
            a.acc = (v1 - v0) / dt;
            match a.motion {
                Motion::Move { target, .. }
                    if (target - a.pos).abs() < 1e-9 && a.vel.abs() < 1e-7 =>
                {
                    if i == outer {
                        a.true_pos += k * (target - a.pos);
                    } else {
                        a.true_pos = target;
                    }
                    a.pos = target;
                    a.vel = 0.0;
                    if a.homing {
                        a.homing = false;
                        a.homed = true;
                    }
                }
                Motion::Brake { .. } if a.vel == 0.0 => {
                    a.motion = match a.mode {
                        Mode::Pos => Motion::Move {
                            target: a.pos,
                            vel: self.cfg.default_vel_dps[i],
                            acc: self.cfg.default_accel_dps2[i],
                        },
                        Mode::Rate => Motion::Rate {
                            cmd: 0.0,
                            acc: self.cfg.default_accel_dps2[i],
                        },
                    };
                }
                _ => {}
            }
            if i != outer && a.pos.abs() > limit && a.pos * a.vel > 0.0 && !a.limit {
                a.limit = true;
                limit_hit = true;
            }
            let cond = match a.motion {
                Motion::Move { target, .. } => (a.pos - target).abs() < IN_POSITION_DEG,
                Motion::Rate { cmd, .. } => (a.vel - cmd).abs() < AT_RATE_DPS,
                Motion::Brake { .. } => false,
            } && a.enabled;
            if !cond {
                a.settled_since = None;
            } else if a.settled_since.is_none() {
                a.settled_since = Some(t_end);
            }
        }
        self.t = t_end;
        if limit_hit {
            self.latch_fault(ErrorCode::Limit);
        }
    }

    fn push_error(&mut self, r: Reply) {
        if self.errors.len() == ERROR_FIFO_DEPTH {
            self.errors.pop_front();
        }
        self.errors.push_back(r);
    }

    fn brake_all(&mut self, acc: f64) {
        for a in &mut self.axes {
            a.motion = Motion::Brake { acc };
            a.homing = false;
        }
    }

    /// Latches a fault (`#20`–`#23`): pushed onto `ERR?`, every axis stops at the abort
    /// deceleration, motion is blocked until `CLR`. The first latched fault is kept.
    pub fn latch_fault(&mut self, code: ErrorCode) {
        assert!(code.is_fault(), "latch_fault: {code:?} is not a fault code");
        if self.fault.is_none() {
            self.fault = Some(code);
        }
        tracing::info!(
            code = code.code(),
            text = code.text(),
            "sim table: fault latched"
        );
        self.push_error(code.reply());
        self.brake_all(self.cfg.abort_decel_dps2);
    }

    /// Opens or closes the interlock. Opening latches `#20`.
    pub fn set_interlock(&mut self, open: bool) {
        self.interlock_open = open;
        if open {
            self.latch_fault(ErrorCode::InterlockOpen);
        }
    }

    /// The link to the station is gone: the controller's watchdog brakes every axis.
    pub fn link_lost(&mut self) {
        tracing::info!("sim table: link lost, stopping every axis");
        self.brake_all(self.cfg.abort_decel_dps2);
    }

    /// Answers one command line (or its parse error) at the current simulated time.
    /// Every `!`/`#` reply is also pushed onto the `ERR?` FIFO.
    pub fn handle_line(
        &mut self,
        line: Result<Command, crate::table::codec::CommandError>,
    ) -> Reply {
        let reply = match line {
            Ok(cmd) => self.execute(cmd),
            Err(e) => e.code().reply(),
        };
        if !matches!(reply, Reply::Ok(_)) {
            self.push_error(reply.clone());
        }
        reply
    }

    fn execute(&mut self, cmd: Command) -> Reply {
        if cmd.is_motion()
            && let Some(f) = self.fault
        {
            return f.reply();
        }
        match cmd {
            Command::Identify => Reply::Ok(self.cfg.identity.clone()),
            Command::Enable(sel) => {
                for ax in sel.axes() {
                    let i = ax.index();
                    let a = &mut self.axes[i];
                    if !a.enabled {
                        a.enabled = true;
                        a.motion = Motion::Brake {
                            acc: self.cfg.abort_decel_dps2,
                        };
                    }
                }
                Reply::ok()
            }
            Command::Disable(sel) => {
                for ax in sel.axes() {
                    let a = &mut self.axes[ax.index()];
                    a.enabled = false;
                    a.homing = false;
                    a.motion = Motion::Brake {
                        acc: self.cfg.abort_decel_dps2,
                    };
                }
                Reply::ok()
            }
            Command::Home(sel) => {
                let outer = self.wiring().outer_index();
                let axes = sel.axes();
                if axes.iter().any(|ax| !self.axes[ax.index()].enabled) {
                    return ErrorCode::AxisDisabled.reply();
                }
                for ax in axes {
                    let i = ax.index();
                    let a = &mut self.axes[i];
                    a.mode = Mode::Pos;
                    a.homed = false;
                    a.homing = true;
                    let target = if i == outer {
                        a.pos + wrap_180(-a.pos)
                    } else {
                        0.0
                    };
                    a.motion = Motion::Move {
                        target,
                        vel: self.cfg.default_vel_dps[i],
                        acc: self.cfg.default_accel_dps2[i],
                    };
                    a.settled_since = None;
                }
                Reply::ok()
            }
            Command::SetMode(ax, mode) => {
                let i = ax.index();
                let acc = self.cfg.default_accel_dps2[i];
                let a = &mut self.axes[i];
                if a.mode != mode {
                    a.mode = mode;
                    a.homing = false;
                    a.motion = Motion::Brake { acc };
                    a.settled_since = None;
                }
                Reply::ok()
            }
            Command::QueryMode(ax) => Reply::Ok(self.axes[ax.index()].mode.as_str().into()),
            Command::MoveAbs { axis, deg, vel_dps } => {
                let i = axis.index();
                let continuous = self.is_continuous(i);
                let a = &self.axes[i];
                if a.mode != Mode::Pos {
                    return ErrorCode::WrongMode.reply();
                }
                if !a.enabled {
                    return ErrorCode::AxisDisabled.reply();
                }
                let in_range = if continuous {
                    deg.abs() <= 360.0
                } else {
                    deg.abs() <= self.cfg.tilt_limit_deg
                };
                let vel = vel_dps.unwrap_or(self.cfg.default_vel_dps[i]);
                if !(in_range && vel > 0.0 && vel <= self.cfg.max_rate_dps[i]) {
                    return ErrorCode::OutOfRange.reply();
                }
                let target = if continuous {
                    a.pos + wrap_180(deg - a.pos)
                } else {
                    deg
                };
                let acc = self.cfg.default_accel_dps2[i];
                let a = &mut self.axes[i];
                a.homing = false;
                a.motion = Motion::Move { target, vel, acc };
                if (a.pos - target).abs() >= IN_POSITION_DEG {
                    a.settled_since = None;
                }
                Reply::ok()
            }
            Command::Rate {
                axis,
                dps,
                acc_dps2,
            } => {
                let i = axis.index();
                let a = &self.axes[i];
                if a.mode != Mode::Rate {
                    return ErrorCode::WrongMode.reply();
                }
                if !a.enabled {
                    return ErrorCode::AxisDisabled.reply();
                }
                let acc = acc_dps2.unwrap_or(self.cfg.default_accel_dps2[i]);
                if dps.abs() > self.cfg.max_rate_dps[i]
                    || !(acc > 0.0 && acc <= self.cfg.max_accel_dps2[i])
                {
                    return ErrorCode::OutOfRange.reply();
                }
                let a = &mut self.axes[i];
                a.motion = Motion::Rate { cmd: dps, acc };
                if (a.vel - dps).abs() >= AT_RATE_DPS {
                    a.settled_since = None;
                }
                Reply::ok()
            }
            Command::Stop(sel) => {
                for ax in sel.axes() {
                    let i = ax.index();
                    let acc = self.cfg.max_accel_dps2[i];
                    let a = &mut self.axes[i];
                    a.homing = false;
                    a.motion = Motion::Brake { acc };
                }
                Reply::ok()
            }
            Command::Abort => {
                self.brake_all(self.cfg.abort_decel_dps2);
                Reply::ok()
            }
            Command::QueryPosition(ax) => Reply::number(self.reported_angle_deg(ax)),
            Command::QueryVelocity(ax) => Reply::number(self.reported_rate_dps(ax)),
            Command::QueryStatus(ax) => Reply::Ok(self.status(ax).to_string()),
            Command::QueryError => match self.errors.pop_front() {
                Some(Reply::Rejected { code, text } | Reply::Fault { code, text }) => {
                    Reply::Ok(format!("{code},{text}"))
                }
                _ => Reply::Ok("0,NO ERROR".into()),
            },
            Command::Clear => {
                self.fault = None;
                self.errors.clear();
                for a in &mut self.axes {
                    a.limit = false;
                }
                if self.interlock_open {
                    self.latch_fault(ErrorCode::InterlockOpen);
                }
                Reply::ok()
            }
        }
    }

    /// Servo on (`on`) or off for one axis (the Acutrol3000's interlocks): either way the
    /// axis first brakes to rest at the abort deceleration.
    pub fn set_servo(&mut self, axis: Axis, on: bool) {
        let abort = self.cfg.abort_decel_dps2;
        let a = &mut self.axes[axis.index()];
        a.enabled = on;
        a.homing = false;
        a.motion = Motion::Brake { acc: abort };
        a.settled_since = None;
    }

    /// Whether an axis is servoed.
    pub fn servoed(&self, axis: Axis) -> bool {
        self.axes[axis.index()].enabled
    }

    /// Position profile to `deg` (the continuous axis the short way round) at `vel`
    /// and `acc` (the Acutrol3000's POSition mode).
    pub fn drive_position(&mut self, axis: Axis, deg: f64, vel: f64, acc: f64) {
        let i = axis.index();
        let continuous = self.is_continuous(i);
        let a = &mut self.axes[i];
        let target = if continuous {
            a.pos + wrap_180(deg - a.pos)
        } else {
            deg
        };
        a.mode = Mode::Pos;
        a.homing = false;
        a.motion = Motion::Move { target, vel, acc };
        if (a.pos - target).abs() >= IN_POSITION_DEG {
            a.settled_since = None;
        }
    }

    /// Rate profile to `dps` at `acc` (the Acutrol3000's RATE and OFF modes).
    pub fn drive_rate(&mut self, axis: Axis, dps: f64, acc: f64) {
        let a = &mut self.axes[axis.index()];
        a.mode = Mode::Rate;
        a.homing = false;
        a.motion = Motion::Rate { cmd: dps, acc };
        if (a.vel - dps).abs() >= AT_RATE_DPS {
            a.settled_since = None;
        }
    }

    /// The profile of an axis is complete: at its position target, at its rate, or
    /// (braking) at rest.
    pub fn profile_complete(&self, axis: Axis) -> bool {
        let a = &self.axes[axis.index()];
        match a.motion {
            Motion::Move { target, .. } => (a.pos - target).abs() < 1e-9 && a.vel == 0.0,
            Motion::Rate { cmd, .. } => a.vel == cmd,
            Motion::Brake { .. } => a.vel == 0.0,
        }
    }

    /// The controller's acceleration of an axis (the last sub-step's), deg/s².
    pub fn reported_accel_dps2(&self, axis: Axis) -> f64 {
        self.axes[axis.index()].acc
    }

    /// The controller's angle of an axis in (−180, 180], deg (the Acutrol3000's
    /// reading, every axis).
    pub fn reading_180_deg(&self, axis: Axis) -> f64 {
        wrap_180(self.axes[axis.index()].pos)
    }

    /// Whether controller axis `axis` is the continuous one.
    pub fn continuous(&self, axis: Axis) -> bool {
        self.is_continuous(axis.index())
    }

    /// Convenience for tests and tools: parse and answer one text line.
    pub fn handle_text(&mut self, line: &str) -> Reply {
        self.handle_line(Command::parse(line))
    }

    /// True if every axis is at rest (rate exactly zero).
    pub fn at_rest(&self) -> bool {
        self.axes.iter().all(|a| a.vel == 0.0)
    }

    /// Axes selection helper for callers that hold an [`AxisSel`].
    pub fn statuses(&self, sel: AxisSel) -> Vec<Status> {
        sel.axes().into_iter().map(|a| self.status(a)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(t: &mut TableModel, seconds: f64) {
        let t_end = t.time_s() + seconds;
        // 1 kHz sample clock, as the simulator steps it.
        let n0 = (t.time_s() * 1000.0).round() as u64;
        let n1 = (t_end * 1000.0).round() as u64;
        for n in n0 + 1..=n1 {
            t.advance_to(n as f64 / 1000.0);
        }
    }

    fn ok(r: Reply) {
        assert_eq!(r, Reply::ok());
    }

    #[test]
    fn spec_example_session() {
        let mut t = TableModel::new(TableConfig::default());
        assert_eq!(
            t.handle_text("*IDN?"),
            Reply::Ok("SIMTABLE,3AX-SIM,0001,1.0".into())
        );
        ok(t.handle_text("MODE 2 POS"));
        ok(t.handle_text("MOVEABS 2 45.0 10"));
        run(&mut t, 0.1);
        assert_eq!(t.handle_text("STAT? 2"), Reply::Ok("0xB".into()));
        run(&mut t, 7.0);
        assert_eq!(t.handle_text("STAT? 2"), Reply::Ok("0x7".into()));
        assert_eq!(t.handle_text("POS? 2"), Reply::Ok("+45.000000".into()));
        ok(t.handle_text("MODE 1 RATE"));
        ok(t.handle_text("RATE 1 20.0 5"));
        run(&mut t, 3.0);
        assert_eq!(t.handle_text("STAT? 1"), Reply::Ok("0xB".into()));
        run(&mut t, 1.6);
        assert_eq!(t.handle_text("STAT? 1"), Reply::Ok("0x13".into()));
        assert_eq!(t.handle_text("VEL? 1"), Reply::Ok("+20.000000".into()));
        assert_eq!(t.handle_text("MOVEABS 1 10"), ErrorCode::WrongMode.reply());
        assert_eq!(t.handle_text("ERR?"), Reply::Ok("4,WRONG MODE".into()));
        assert_eq!(t.handle_text("ERR?"), Reply::Ok("0,NO ERROR".into()));
    }

    #[test]
    fn moves_respect_velocity_and_acceleration_limits() {
        let mut t = TableModel::new(TableConfig::default());
        ok(t.handle_text("MOVEABS 3 -90 20"));
        let mut max_v: f64 = 0.0;
        let mut max_a: f64 = 0.0;
        for _ in 0..10_000 {
            run(&mut t, 0.001);
            let s = t.gimbal_state();
            max_v = max_v.max(s.rate_rads[2].to_degrees().abs());
            max_a = max_a.max(s.accel_rads2[2].to_degrees().abs());
        }
        assert!(max_v <= 20.0 + 1e-9 && max_v > 19.9, "{max_v}");
        assert!(max_a <= 60.0 + 1e-9, "{max_a}");
        assert!(t.status(Axis::Inner).in_position());
        assert_eq!(t.reported_angle_deg(Axis::Inner), -90.0);
        let true_gamma = t.gimbal_state().angle_rad[2].to_degrees();
        assert!((true_gamma - (-90.0 - 0.003)).abs() < 1e-9);
    }

    #[test]
    fn outer_axis_is_continuous_and_takes_the_short_way() {
        let mut t = TableModel::new(TableConfig::default());
        ok(t.handle_text("MOVEABS 1 315"));
        run(&mut t, 4.0);
        assert!(t.status(Axis::Outer).in_position());
        assert_eq!(t.handle_text("POS? 1"), Reply::Ok("+315.000000".into()));
        assert!((t.gimbal_state().angle_rad[0].to_degrees() + 45.0 * (1.0 + 20e-6)).abs() < 1e-9);
        assert_eq!(
            t.handle_text("MOVEABS 1 400"),
            ErrorCode::OutOfRange.reply()
        );
        assert_eq!(
            t.handle_text("MOVEABS 2 171"),
            ErrorCode::OutOfRange.reply()
        );
        assert_eq!(
            t.handle_text("MOVEABS 2 10 0"),
            ErrorCode::OutOfRange.reply()
        );
    }

    #[test]
    fn rate_error_scales_the_true_rate() {
        let mut t = TableModel::new(TableConfig::default());
        ok(t.handle_text("MODE 1 RATE"));
        ok(t.handle_text("RATE 1 90 90"));
        run(&mut t, 2.0);
        let s = t.gimbal_state();
        assert!((s.rate_rads[0] - 90f64.to_radians() * (1.0 + 20e-6)).abs() < 1e-15);
        assert_eq!(s.accel_rads2[0], 0.0);
        assert!(t.status(Axis::Outer).at_rate());
        assert!(!t.status(Axis::Outer).moving());
    }

    #[test]
    fn faults_latch_stop_and_block_motion_until_clear() {
        let mut t = TableModel::new(TableConfig::default());
        ok(t.handle_text("MODE 1 RATE"));
        ok(t.handle_text("RATE 1 50"));
        run(&mut t, 2.0);
        t.latch_fault(ErrorCode::FollowingError);
        assert!(t.status(Axis::Outer).fault());
        assert_eq!(
            t.handle_text("RATE 1 10"),
            ErrorCode::FollowingError.reply()
        );
        run(&mut t, 0.2);
        assert!(t.at_rest(), "fault must stop the axes");
        ok(t.handle_text("STOP ALL"));
        assert_eq!(
            t.handle_text("ERR?"),
            Reply::Ok("21,FOLLOWING ERROR".into())
        );
        assert_eq!(
            t.handle_text("ERR?"),
            Reply::Ok("21,FOLLOWING ERROR".into())
        );
        assert_eq!(t.handle_text("ERR?"), Reply::Ok("0,NO ERROR".into()));
        ok(t.handle_text("CLR"));
        ok(t.handle_text("RATE 1 10"));

        t.set_interlock(true);
        assert!(t.status(Axis::Middle).interlock_open());
        ok(t.handle_text("CLR"));
        assert_eq!(
            t.fault(),
            Some(ErrorCode::InterlockOpen),
            "interlock still open"
        );
        t.set_interlock(false);
        ok(t.handle_text("CLR"));
        run(&mut t, 0.6);
        assert_eq!(
            t.status(Axis::Middle),
            Status::ENABLED | Status::HOMED | Status::IN_POSITION
        );
    }

    #[test]
    fn limit_in_rate_mode_latches_22() {
        let mut t = TableModel::new(TableConfig::default());
        ok(t.handle_text("MODE 2 RATE"));
        ok(t.handle_text("RATE 2 100 200"));
        run(&mut t, 3.0);
        let st = t.status(Axis::Middle);
        assert!(st.fault() && st.limit(), "{st}");
        assert_eq!(t.fault(), Some(ErrorCode::Limit));
        assert!(t.at_rest());
    }

    #[test]
    fn disabled_axis_refuses_motion_and_fifo_keeps_ten() {
        let mut t = TableModel::new(TableConfig::default());
        ok(t.handle_text("DISABLE 3"));
        assert_eq!(
            t.handle_text("MOVEABS 3 10"),
            ErrorCode::AxisDisabled.reply()
        );
        assert_eq!(t.handle_text("HOME ALL"), ErrorCode::AxisDisabled.reply());
        for _ in 0..12 {
            t.handle_text("BOGUS");
        }
        let mut n = 0;
        while t.handle_text("ERR?") != Reply::Ok("0,NO ERROR".into()) {
            n += 1;
        }
        assert_eq!(n, ERROR_FIFO_DEPTH);
        ok(t.handle_text("ENABLE ALL"));
        ok(t.handle_text("MOVEABS 3 10"));
        run(&mut t, 3.0);
        ok(t.handle_text("HOME ALL"));
        assert!(!t.status(Axis::Inner).homed());
        run(&mut t, 3.0);
        assert_eq!(
            t.status(Axis::Inner),
            Status::ENABLED | Status::HOMED | Status::IN_POSITION
        );
    }

    #[test]
    fn stop_brakes_a_spin_to_rest_and_holds() {
        let mut t = TableModel::new(TableConfig::default());
        ok(t.handle_text("MODE 1 RATE"));
        ok(t.handle_text("RATE 1 90"));
        run(&mut t, 3.0);
        ok(t.handle_text("STOP 1"));
        assert!(t.status(Axis::Outer).moving());
        run(&mut t, 0.3);
        assert_eq!(t.reported_rate_dps(Axis::Outer), 0.0);
        run(&mut t, 0.6);
        assert_eq!(
            t.status(Axis::Outer),
            Status::ENABLED | Status::HOMED | Status::AT_RATE
        );
    }
}
