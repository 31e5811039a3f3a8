//! The simulated Acutrol3000: ACL (`table-dialect-acutrol3000.md` §7) in front of the
//! same table physics ([`TableModel`]) the station's own protocol drives.
//!
//! - Transport: LF or CR LF terminated messages, never echoed, one at a time; replies
//!   in `header` or `line` framing ([`AclSimConfig::framing`]), the no-data
//!   acknowledgement CR LF or `OK`; messages over 32 768 characters are refused.
//! - Parser: [`crate::table::acl::parse_message`] (long/short/prefix mnemonics, `;`/`;:`
//!   traversal, optional `?` on READ, `ALL` in commands only). Every error pushes
//!   `code:text` onto QERROR (STB.7) and, in `header` framing, sets the reply's code;
//!   the units before it keep their effect and their answers.
//! - Axes (§7 state machine): Open → `INT:CLOS` → Enabling for
//!   [`AclSimConfig::drive_enable_delay_s`] of simulated time → servoed in OFF
//!   (STATIC.4). `INT:OPEN` brakes at the abort deceleration and unservos (STATIC.5).
//!   A fault latches (SI bit, STATIC.6 or .7, `:INT?` = `Fault`), unservos the axis and
//!   refuses `INT:CLOS` until `INT:RES`. Demands persist across mode changes; motion
//!   commands to an unservoed axis are stored and produce no motion. The controller has
//!   no host watchdog: a lost link changes nothing.
//! - Status (§4): DYN.2/.3 accelerating ±, DYN.4/.5 at the rate limit, DYN.8 position
//!   profile complete, DYN.9 rate profile complete (also in OFF); STATIC bits 0–3 the
//!   mode (invented codes: 0 OFF, 1 POSition, 2 RATE, 3 ARATe).
//! - Limits: `:LIM:ABS? n` from the table's configuration (rate = `max_rate_dps`,
//!   acceleration = `max_accel_dps2`, travel ±`tilt_limit_deg` on the limited axes,
//!   none on the continuous one); limit writes above them and position demands outside
//!   the travel are refused (105).
//! - Faults ([`AclFault`]): rate trip (rate above VTRip, or injected), tracking-error
//!   trip, an interlock string, the master interlock (every axis).
//! - Every interlock transition is recorded ([`InterlockEvent`]) for tests.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::table_model::TableModel;
use crate::table::Axis;
use crate::table::acl::{
    self, AclErrorCode, Answer, AxisLimits, Framing, Interlock, UnitError, dyn_bits, nr2, si_bits,
    static_bits, stb_bits,
};

/// The simulated Acutrol3000's settings (`[table.acutrol]`; every field optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AclSimConfig {
    /// `"header"` or `"line"`.
    pub framing: String,
    /// The no-data acknowledgement: `"crlf"` or `"ok"`.
    pub ack: String,
    /// `:MODE?` answers: `"letter"` (`P`) or `"word"` (`Position`).
    pub mode_style: String,
    /// `*IDN?` answer.
    pub identity: String,
    /// Drive-enable delay of `INT:CLOS`, s of simulated time.
    pub drive_enable_delay_s: f64,
    /// Decimals of the numbers it prints (NR2).
    pub decimals: usize,
    /// Reply latency, ms of wall time.
    pub reply_latency_ms: f64,
}

impl Default for AclSimConfig {
    fn default() -> Self {
        Self {
            framing: "header".into(),
            ack: "crlf".into(),
            mode_style: "word".into(),
            identity: "Acutronic R&D USA,Acutrol3000,0,A8800-001-01.000-a".into(),
            drive_enable_delay_s: 0.5,
            decimals: 5,
            reply_latency_ms: 0.0,
        }
    }
}

impl AclSimConfig {
    /// Checks every field; the error names it.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        self.framing
            .parse::<Framing>()
            .map_err(|e| ("acutrol.framing", e))?;
        if !matches!(self.ack.as_str(), "crlf" | "ok") {
            return Err((
                "acutrol.ack",
                format!("{:?} is not \"crlf\" or \"ok\"", self.ack),
            ));
        }
        if !matches!(self.mode_style.as_str(), "letter" | "word") {
            return Err((
                "acutrol.mode_style",
                format!("{:?} is not \"letter\" or \"word\"", self.mode_style),
            ));
        }
        if !(self.drive_enable_delay_s.is_finite() && self.drive_enable_delay_s >= 0.0) {
            return Err((
                "acutrol.drive_enable_delay_s",
                format!("{} must be a number ≥ 0", self.drive_enable_delay_s),
            ));
        }
        if !(self.reply_latency_ms.is_finite() && self.reply_latency_ms >= 0.0) {
            return Err((
                "acutrol.reply_latency_ms",
                format!("{} must be a number ≥ 0", self.reply_latency_ms),
            ));
        }
        if self.decimals > 12 {
            return Err(("acutrol.decimals", format!("{} is above 12", self.decimals)));
        }
        if self.identity.len() > 72 || !self.identity.is_ascii() || self.identity.contains(';') {
            return Err((
                "acutrol.identity",
                "must be ASCII, at most 72 characters, without ';'".into(),
            ));
        }
        Ok(())
    }

    pub fn framing(&self) -> Framing {
        self.framing.parse().unwrap_or_default()
    }

    /// The acknowledgement payload without CR LF.
    pub fn ack_payload(&self) -> &'static str {
        if self.ack == "ok" { "OK" } else { "" }
    }
}

/// A fault the simulated controller can latch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AclFault {
    /// SWFAULT.1: rate above VTRip (software abort).
    RateTrip,
    /// SWFAULT.2: tracking error (software abort).
    TrackingTrip,
    /// AnINTLK.7: an interlock string opened (hardware abort).
    InterlockString,
    /// AnINTLK.9 on every axis: the master interlock opened.
    MasterInterlock,
}

impl AclFault {
    fn code(self) -> AclErrorCode {
        match self {
            AclFault::RateTrip => AclErrorCode::RateTrip,
            AclFault::TrackingTrip => AclErrorCode::TrackingTrip,
            AclFault::InterlockString => AclErrorCode::InterlockString,
            AclFault::MasterInterlock => AclErrorCode::MasterInterlock,
        }
    }
}

/// One change of an axis's interlock state (`:INT?`), on the simulated clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct InterlockEvent {
    pub t_s: f64,
    pub axis: u8,
    pub state: Interlock,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Ilk {
    Open,
    Enabling { until: f64 },
    Servoed,
    Fault,
}

impl Ilk {
    fn shown(self) -> Interlock {
        match self {
            Ilk::Open | Ilk::Enabling { .. } => Interlock::Open,
            Ilk::Servoed => Interlock::Closed,
            Ilk::Fault => Interlock::Fault,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum AMode {
    Off,
    Position,
    Rate,
    Arate,
}

/// Limit modes (§4.6), in the order of [`AclAxis::lim`].
const LIM_MODES: [&str; 7] = [
    "POSITION",
    "RATE",
    "ARATE",
    "SYNTHESIS",
    "TRACK",
    "ABORT",
    "OFF",
];
const LIM_P: usize = 0;
const LIM_R: usize = 1;
const LIM_OFF: usize = 6;

#[derive(Debug, Clone)]
struct AclAxis {
    ilk: Ilk,
    mode: AMode,
    dem_pos: f64,
    dem_rate: f64,
    /// (rate, acc) per limit mode.
    lim: [(f64, f64); 7],
    abs: AxisLimits,
    sw_fault: u32,
    hw_fault: u32,
    normal_unservo: bool,
}

/// The simulated Acutrol3000's controller state (the physics live in [`TableModel`]).
#[derive(Debug)]
pub struct AclController {
    cfg: AclSimConfig,
    axes: [AclAxis; 3],
    queue: VecDeque<String>,
    lockout: bool,
    log: Vec<InterlockEvent>,
    messages: VecDeque<String>,
}

/// Messages kept for [`AclController::messages`].
const KEEP_MESSAGES: usize = 10_000;
/// Depth of the error queue.
const QUEUE_DEPTH: usize = 100;

fn axis_arg(s: Option<&String>) -> Result<Axis, UnitError> {
    let s = s.ok_or_else(|| UnitError::new(AclErrorCode::ArgumentSyntax, "missing axis"))?;
    s.trim()
        .parse::<u8>()
        .ok()
        .and_then(Axis::from_number)
        .ok_or_else(|| UnitError::new(AclErrorCode::AxisOutOfRange, format!("axis {s:?}")))
}

fn axes_arg(s: Option<&String>) -> Result<Vec<Axis>, UnitError> {
    match s {
        Some(a) if a.eq_ignore_ascii_case("ALL") => Ok(Axis::ALL.to_vec()),
        other => axis_arg(other).map(|a| vec![a]),
    }
}

fn query_axis(s: Option<&String>) -> Result<Axis, UnitError> {
    if s.is_some_and(|a| a.eq_ignore_ascii_case("ALL")) {
        return Err(UnitError::new(AclErrorCode::AllInQuery, ""));
    }
    axis_arg(s)
}

fn num_arg(s: Option<&String>, what: &str) -> Result<f64, UnitError> {
    let s =
        s.ok_or_else(|| UnitError::new(AclErrorCode::ArgumentSyntax, format!("missing {what}")))?;
    if s.len() >= 28 {
        return Err(UnitError::new(
            AclErrorCode::ArgumentSyntax,
            format!("{what} too long"),
        ));
    }
    acl::parse_nr(s)
        .ok_or_else(|| UnitError::new(AclErrorCode::ArgumentSyntax, format!("{what} {s:?}")))
}

fn lim_mode(s: Option<&String>) -> Result<usize, UnitError> {
    let s = s.ok_or_else(|| UnitError::new(AclErrorCode::ArgumentSyntax, "missing mode"))?;
    let u = s.trim().to_ascii_uppercase();
    let hits: Vec<usize> = (0..LIM_MODES.len())
        .filter(|i| !u.is_empty() && LIM_MODES[*i].starts_with(&u))
        .collect();
    match hits[..] {
        [i] => Ok(i),
        _ => Err(UnitError::new(
            AclErrorCode::ParameterOutOfRange,
            format!("mode {s:?}"),
        )),
    }
}

impl AclController {
    /// A controller in front of `model`: every axis's interlock open (the model's axes
    /// unservoed), limits from the table's configuration.
    pub fn new(cfg: AclSimConfig, model: &mut TableModel) -> Self {
        let tc = model.config().clone();
        let axes = Axis::ALL.map(|axis| {
            let i = axis.index();
            model.set_servo(axis, false);
            let continuous = model.continuous(axis);
            let (rate, acc) = (tc.max_rate_dps[i], tc.max_accel_dps2[i]);
            let abs = AxisLimits {
                axis: axis.number(),
                rate_dps: rate,
                accel_dps2: acc,
                jerk_dps3: 5000.0,
                low_deg: (!continuous).then_some(-tc.tilt_limit_deg),
                high_deg: (!continuous).then_some(tc.tilt_limit_deg),
                vtrip_dps: Some(rate * 1.25),
            };
            let mut lim = [(rate, acc); 7];
            lim[LIM_P] = (tc.default_vel_dps[i], tc.default_accel_dps2[i]);
            lim[LIM_R] = (rate, tc.default_accel_dps2[i]);
            AclAxis {
                ilk: Ilk::Open,
                mode: AMode::Off,
                dem_pos: 0.0,
                dem_rate: 0.0,
                lim,
                abs,
                sw_fault: 0,
                hw_fault: 0,
                normal_unservo: false,
            }
        });
        Self {
            cfg,
            axes,
            queue: VecDeque::new(),
            lockout: false,
            log: Vec::new(),
            messages: VecDeque::new(),
        }
    }

    pub fn config(&self) -> &AclSimConfig {
        &self.cfg
    }

    /// Every interlock transition so far.
    pub fn interlock_log(&self) -> &[InterlockEvent] {
        &self.log
    }

    /// Each axis's interlock now.
    pub fn interlocks(&self) -> [Interlock; 3] {
        self.axes.clone().map(|a| a.ilk.shown())
    }

    /// The last messages received (at most 10 000), oldest first.
    pub fn messages(&self) -> Vec<String> {
        self.messages.iter().cloned().collect()
    }

    fn set_ilk(&mut self, t: f64, axis: Axis, ilk: Ilk) {
        let a = &mut self.axes[axis.index()];
        let before = a.ilk.shown();
        a.ilk = ilk;
        if ilk.shown() != before {
            tracing::info!(axis = axis.number(), state = ?ilk.shown(), t, "sim acutrol: interlock");
            self.log.push(InterlockEvent {
                t_s: t,
                axis: axis.number(),
                state: ilk.shown(),
            });
        }
    }

    fn push_error(&mut self, e: &UnitError) {
        if self.queue.len() == QUEUE_DEPTH {
            self.queue.pop_front();
        }
        self.queue.push_back(e.entry());
    }

    /// Latches `fault` (on every axis for the master interlock).
    pub fn latch(&mut self, model: &mut TableModel, axis: Axis, fault: AclFault) {
        let t = model.time_s();
        let axes = if fault == AclFault::MasterInterlock {
            Axis::ALL.to_vec()
        } else {
            vec![axis]
        };
        for ax in axes {
            let a = &mut self.axes[ax.index()];
            match fault {
                AclFault::RateTrip => a.sw_fault |= 1 << 1,
                AclFault::TrackingTrip => a.sw_fault |= 1 << 2,
                AclFault::InterlockString => a.hw_fault |= 1 << 7,
                AclFault::MasterInterlock => a.hw_fault |= 1 << 9,
            }
            if model.servoed(ax) {
                model.set_servo(ax, false);
            }
            self.set_ilk(t, ax, Ilk::Fault);
            let e = UnitError::new(fault.code(), format!("axis {}", ax.number()));
            tracing::info!(entry = %e.entry(), "sim acutrol: fault latched");
            self.push_error(&e);
        }
    }

    /// Brings the controller up to the model's clock: finished drive-enable delays,
    /// rate trips.
    fn tick(&mut self, model: &mut TableModel) {
        let t = model.time_s();
        for axis in Axis::ALL {
            let i = axis.index();
            if let Ilk::Enabling { until } = self.axes[i].ilk
                && t >= until
            {
                model.set_servo(axis, true);
                self.axes[i].mode = AMode::Off;
                self.axes[i].normal_unservo = false;
                self.set_ilk(t, axis, Ilk::Servoed);
                self.drive(model, axis);
            }
            let vtrip = self.axes[i].abs.vtrip_dps.unwrap_or(f64::INFINITY);
            if self.axes[i].ilk == Ilk::Servoed && model.reported_rate_dps(axis).abs() > vtrip {
                self.latch(model, axis, AclFault::RateTrip);
            }
        }
    }

    /// Applies the axis's mode, demand and limits to the physics (servoed axes only).
    fn drive(&mut self, model: &mut TableModel, axis: Axis) {
        let a = &self.axes[axis.index()];
        if a.ilk != Ilk::Servoed {
            return;
        }
        match a.mode {
            AMode::Position => {
                let (v, acc) = a.lim[LIM_P];
                model.drive_position(axis, a.dem_pos, v, acc);
            }
            AMode::Rate | AMode::Arate => {
                let (v, acc) = a.lim[LIM_R];
                let r = a.dem_rate.clamp(-v, v);
                model.drive_rate(axis, r, acc);
            }
            AMode::Off => {
                let (_, acc) = a.lim[LIM_OFF];
                model.drive_rate(axis, 0.0, acc);
            }
        }
    }

    fn stb(&self) -> u32 {
        let mut b = 0;
        if self.si() != 0 {
            b |= stb_bits::SI;
        }
        if !self.queue.is_empty() {
            b |= stb_bits::EQ;
        }
        b
    }

    fn si(&self) -> u32 {
        let mut si = 0;
        for axis in Axis::ALL {
            let a = &self.axes[axis.index()];
            if a.hw_fault != 0 {
                si |= si_bits::hardware(axis.number());
            }
            if a.sw_fault != 0 {
                si |= si_bits::software(axis.number());
            }
        }
        si
    }

    fn dyn_word(&self, model: &TableModel, axis: Axis) -> u32 {
        let a = &self.axes[axis.index()];
        let mut w = 0;
        if a.ilk != Ilk::Servoed {
            return dyn_bits::POS_COMPLETE | dyn_bits::RATE_COMPLETE;
        }
        let acc = model.reported_accel_dps2(axis);
        let vel = model.reported_rate_dps(axis);
        if acc > 1e-6 {
            w |= dyn_bits::ACC_POS;
        } else if acc < -1e-6 {
            w |= dyn_bits::ACC_NEG;
        }
        let lim_rate = match a.mode {
            AMode::Position => a.lim[LIM_P].0,
            AMode::Rate | AMode::Arate => a.lim[LIM_R].0,
            AMode::Off => a.lim[LIM_OFF].0,
        };
        if vel >= lim_rate - 1e-9 && vel > 0.0 {
            w |= dyn_bits::RATE_POS;
        } else if vel <= -lim_rate + 1e-9 && vel < 0.0 {
            w |= dyn_bits::RATE_NEG;
        }
        let complete = model.profile_complete(axis);
        match a.mode {
            AMode::Position if complete => w |= dyn_bits::POS_COMPLETE,
            AMode::Rate | AMode::Arate | AMode::Off if complete => w |= dyn_bits::RATE_COMPLETE,
            _ => {}
        }
        w
    }

    fn static_word(&self, axis: Axis) -> u32 {
        let a = &self.axes[axis.index()];
        let mut w = match a.mode {
            AMode::Off => 0,
            AMode::Position => 1,
            AMode::Rate => 2,
            AMode::Arate => 3,
        };
        if a.ilk == Ilk::Servoed {
            w |= static_bits::SERVOED;
        }
        if a.normal_unservo {
            w |= static_bits::NORMAL_UNSERVO;
        }
        if a.sw_fault != 0 {
            w |= static_bits::SW_ABORT;
        }
        if a.hw_fault != 0 {
            w |= static_bits::HW_ABORT;
        }
        if a.ilk == Ilk::Fault {
            w |= static_bits::LATCHED;
        }
        w
    }

    fn register(&self, model: &TableModel, reg: &str) -> Result<u32, UnitError> {
        let u = reg.trim().to_ascii_uppercase();
        if u == "SI" {
            return Ok(self.si());
        }
        if u == "STB" {
            return Ok(self.stb());
        }
        let bad = || {
            UnitError::new(
                AclErrorCode::ParameterOutOfRange,
                format!("register {reg:?}"),
            )
        };
        let rest = u.strip_prefix('A').ok_or_else(bad)?;
        let n: u8 = rest.get(..1).and_then(|d| d.parse().ok()).ok_or_else(bad)?;
        let axis = Axis::from_number(n).ok_or_else(bad)?;
        let a = &self.axes[axis.index()];
        match &rest[1..] {
            "DYN" => Ok(self.dyn_word(model, axis)),
            "STATIC" | "STATE" => Ok(self.static_word(axis)),
            "SWFLT" | "SWFAULT" => Ok(a.sw_fault),
            "INTLK" => Ok(a.hw_fault),
            _ => Err(bad()),
        }
    }

    fn mode_word(&self, m: AMode) -> &'static str {
        let word = self.cfg.mode_style == "word";
        match (m, word) {
            (AMode::Off, true) => "Off",
            (AMode::Off, false) => "O",
            (AMode::Position, true) => "Position",
            (AMode::Position, false) => "P",
            (AMode::Rate, true) => "Rate",
            (AMode::Rate, false) => "R",
            (AMode::Arate, true) => "Arate",
            (AMode::Arate, false) => "A",
        }
    }

    fn set_mode(&mut self, model: &mut TableModel, axes: &[Axis], m: AMode) {
        for &axis in axes {
            let a = &mut self.axes[axis.index()];
            if a.ilk == Ilk::Servoed && a.mode != m {
                a.mode = m;
                self.drive(model, axis);
            } else if a.ilk == Ilk::Servoed {
                // Same mode: nothing changes (the profile goes on).
            } else {
                a.mode = m;
            }
        }
    }

    fn check_travel(&self, axis: Axis, p: f64) -> Result<(), UnitError> {
        let l = &self.axes[axis.index()].abs;
        if let (Some(lo), Some(hi)) = (l.low_deg, l.high_deg)
            && !(lo..=hi).contains(&p)
        {
            return Err(UnitError::new(
                AclErrorCode::ParameterOutOfRange,
                format!("axis {} position {p} outside {lo}..{hi}", axis.number()),
            ));
        }
        Ok(())
    }

    fn set_limit(
        &mut self,
        model: &mut TableModel,
        axis: Axis,
        mode: usize,
        rate: Option<f64>,
        acc: Option<f64>,
    ) -> Result<(), UnitError> {
        let abs = self.axes[axis.index()].abs;
        if let Some(r) = rate
            && !(r >= 0.0 && r <= abs.rate_dps)
        {
            return Err(UnitError::new(
                AclErrorCode::ParameterOutOfRange,
                format!(
                    "axis {} rate limit {r} above {}",
                    axis.number(),
                    abs.rate_dps
                ),
            ));
        }
        if let Some(a) = acc
            && !(a >= 0.0 && a <= abs.accel_dps2)
        {
            return Err(UnitError::new(
                AclErrorCode::ParameterOutOfRange,
                format!(
                    "axis {} acceleration limit {a} above {}",
                    axis.number(),
                    abs.accel_dps2
                ),
            ));
        }
        let l = &mut self.axes[axis.index()].lim[mode];
        if let Some(r) = rate {
            l.0 = r;
        }
        if let Some(a) = acc {
            l.1 = a;
        }
        self.drive(model, axis);
        Ok(())
    }

    /// Runs one unit; its answer for a query.
    fn unit(&mut self, model: &mut TableModel, u: &acl::Unit) -> Result<Option<String>, UnitError> {
        let d = self.cfg.decimals;
        let t = model.time_s();
        let args = &u.args;
        let a0 = args.first();
        let a1 = args.get(1);
        let h = u.header();
        let answer = |s: String| Ok(Some(s));
        match (h.as_str(), u.query) {
            ("*IDN", true) => answer(self.cfg.identity.clone()),
            ("*CLS", false) => {
                self.queue.clear();
                Ok(None)
            }
            ("*STB" | "STAT:STB", true) => answer(self.stb().to_string()),
            ("*ESR", true) => answer("0".into()),
            ("QUER:SYST", true) => answer("3,1,2,3".into()),
            ("QUER:ERR", true) => {
                let c = num_arg(a0, "code")? as u32;
                answer(match c {
                    215 => AclErrorCode::XmlPathNotFound.text().into(),
                    _ => format!("error {c}"),
                })
            }
            ("STAT:CSR" | "STAT:ESR", true) => {
                let reg = a0.ok_or_else(|| {
                    UnitError::new(AclErrorCode::ArgumentSyntax, "missing register")
                })?;
                let w = self.register(model, reg)?;
                match a1 {
                    Some(b) => {
                        let bit = num_arg(Some(b), "bit")? as u32;
                        answer(((w >> bit.min(31)) & 1).to_string())
                    }
                    None => answer(w.to_string()),
                }
            }
            ("STAT:MSG", true) => {
                let q = a0.map(|s| s.to_ascii_uppercase()).unwrap_or_default();
                if !matches!(q.as_str(), "QERROR" | "QALL" | "QFAULT") {
                    return Err(UnitError::new(
                        AclErrorCode::ParameterOutOfRange,
                        format!("queue {q:?}"),
                    ));
                }
                if a1.is_some_and(|s| s.eq_ignore_ascii_case("ALL")) {
                    let all: Vec<String> = self.queue.drain(..).collect();
                    answer(all.join("; "))
                } else {
                    answer(self.queue.pop_front().unwrap_or_default())
                }
            }
            ("STAT:MSGCLR", false) => {
                self.queue.clear();
                Ok(None)
            }
            ("INT", true) => {
                let axis = query_axis(a0)?;
                let s = match self.axes[axis.index()].ilk.shown() {
                    Interlock::Open => "Open",
                    Interlock::Closed => "Close",
                    Interlock::Fault => "Fault",
                };
                answer(s.into())
            }
            ("INT:RES", false) => {
                for axis in Axis::ALL {
                    let a = &mut self.axes[axis.index()];
                    if a.ilk == Ilk::Fault {
                        a.sw_fault = 0;
                        a.hw_fault = 0;
                        a.normal_unservo = true;
                        self.set_ilk(t, axis, Ilk::Open);
                    }
                }
                Ok(None)
            }
            ("INT:CLOS", false) => {
                let mut faulted = None;
                for axis in axes_arg(a0)? {
                    match self.axes[axis.index()].ilk {
                        Ilk::Fault => faulted = Some(axis),
                        Ilk::Open => {
                            let until = t + self.cfg.drive_enable_delay_s;
                            self.set_ilk(t, axis, Ilk::Enabling { until });
                        }
                        _ => {}
                    }
                }
                if let Some(axis) = faulted {
                    return Err(UnitError::new(
                        AclErrorCode::InterlockFaultLatched,
                        format!("axis {}", axis.number()),
                    ));
                }
                self.tick(model);
                Ok(None)
            }
            ("INT:OPEN", false) => {
                for axis in axes_arg(a0)? {
                    let a = &mut self.axes[axis.index()];
                    if matches!(a.ilk, Ilk::Servoed | Ilk::Enabling { .. }) {
                        a.normal_unservo = true;
                        model.set_servo(axis, false);
                        self.set_ilk(t, axis, Ilk::Open);
                    }
                }
                Ok(None)
            }
            ("MODE", true) => {
                let axis = query_axis(a0)?;
                answer(self.mode_word(self.axes[axis.index()].mode).into())
            }
            ("MODE", false) => {
                let axes = axes_arg(a0)?;
                let m = match lim_mode(a1)? {
                    0 => AMode::Position,
                    1 => AMode::Rate,
                    2 => AMode::Arate,
                    6 => AMode::Off,
                    _ => {
                        return Err(UnitError::new(
                            AclErrorCode::ParameterOutOfRange,
                            "mode not simulated",
                        ));
                    }
                };
                self.set_mode(model, &axes, m);
                Ok(None)
            }
            ("MODE:POS" | "MODE:RATE" | "MODE:ARAT" | "MODE:OFF", false) => {
                let axes = axes_arg(a0)?;
                let m = match h.as_str() {
                    "MODE:POS" => AMode::Position,
                    "MODE:RATE" => AMode::Rate,
                    "MODE:ARAT" => AMode::Arate,
                    _ => AMode::Off,
                };
                self.set_mode(model, &axes, m);
                Ok(None)
            }
            ("DEM:POS", false) | ("DEM:DELT", false) => {
                let axis = axis_arg(a0)?;
                let v = num_arg(a1, "position")?;
                let p = if h == "DEM:DELT" {
                    self.axes[axis.index()].dem_pos + v
                } else {
                    v
                };
                self.check_travel(axis, p)?;
                self.axes[axis.index()].dem_pos = p;
                if self.axes[axis.index()].mode == AMode::Position {
                    self.drive(model, axis);
                }
                Ok(None)
            }
            ("DEM:RATE", false) => {
                let axis = axis_arg(a0)?;
                let v = num_arg(a1, "rate")?;
                self.axes[axis.index()].dem_rate = v;
                if matches!(self.axes[axis.index()].mode, AMode::Rate | AMode::Arate) {
                    self.drive(model, axis);
                }
                Ok(None)
            }
            ("DEM:POS" | "DEM:DELT", true) => {
                let axis = query_axis(a0)?;
                answer(nr2(self.axes[axis.index()].dem_pos, d))
            }
            ("DEM:RATE", true) => {
                let axis = query_axis(a0)?;
                answer(nr2(self.axes[axis.index()].dem_rate, d))
            }
            ("LIM", false) => {
                let axes = axes_arg(a0)?;
                let m = lim_mode(a1)?;
                let r = num_arg(args.get(2), "rate")?;
                let acc = num_arg(args.get(3), "acceleration")?;
                for axis in axes {
                    self.set_limit(model, axis, m, Some(r), Some(acc))?;
                }
                Ok(None)
            }
            ("LIM:RATE" | "LIM:ACC", false) => {
                let m = lim_mode(a0)?;
                let axis = axis_arg(a1)?;
                let v = num_arg(args.get(2), "value")?;
                if h == "LIM:RATE" {
                    self.set_limit(model, axis, m, Some(v), None)?;
                } else {
                    self.set_limit(model, axis, m, None, Some(v))?;
                }
                Ok(None)
            }
            ("LIM:RATE" | "LIM:ACC", true) => {
                let m = lim_mode(a0)?;
                let axis = query_axis(a1)?;
                let l = self.axes[axis.index()].lim[m];
                answer(nr2(if h == "LIM:RATE" { l.0 } else { l.1 }, 4))
            }
            ("LIM:ABS", true) => {
                let axis = query_axis(a0)?;
                let l = self.axes[axis.index()].abs;
                let mut s = format!(
                    "{},{},{}",
                    nr2(l.rate_dps, 4),
                    nr2(l.accel_dps2, 4),
                    nr2(l.jerk_dps3, 4)
                );
                if let (Some(lo), Some(hi)) = (l.low_deg, l.high_deg) {
                    s += &format!(
                        ",{},{},{}",
                        nr2(lo, 4),
                        nr2(hi, 4),
                        nr2(l.vtrip_dps.unwrap_or(0.0), 4)
                    );
                }
                answer(s)
            }
            ("LIM:HPOS" | "LIM:LPOS" | "LIM:VTR" | "LIM:GLOB", false) => Ok(None),
            ("READ:POS", true) => {
                let axis = query_axis(a0)?;
                answer(nr2(model.reading_180_deg(axis), d))
            }
            ("READ:RATE", true) => {
                let axis = query_axis(a0)?;
                answer(nr2(model.reported_rate_dps(axis), d))
            }
            ("READ:ACC", true) => {
                let axis = query_axis(a0)?;
                answer(nr2(model.reported_accel_dps2(axis), d))
            }
            ("READ:VAR", true) => {
                let mut out = Vec::new();
                for v in args {
                    let v = num_arg(Some(v), "variable")? as u32;
                    let axis = Axis::from_number((v / 1000) as u8).ok_or_else(|| {
                        UnitError::new(AclErrorCode::AxisOutOfRange, format!("variable {v}"))
                    })?;
                    out.push(match v % 1000 {
                        82 => nr2(model.reading_180_deg(axis), d),
                        83 => nr2(model.reported_rate_dps(axis), d),
                        176 => nr2(model.reported_accel_dps2(axis), d),
                        _ => {
                            return Err(UnitError::new(
                                AclErrorCode::ParameterOutOfRange,
                                format!("variable {v} not simulated"),
                            ));
                        }
                    });
                }
                answer(out.join(","))
            }
            ("UTIL:FORM", true) => answer("FLOAT".into()),
            ("UTIL:LOCK", false) => {
                self.lockout = a0.is_some_and(|s| s.eq_ignore_ascii_case("ON"));
                Ok(None)
            }
            ("UTIL:LOCK", true) => answer(if self.lockout { "ON" } else { "OFF" }.into()),
            ("CONF:SCAL", true) => {
                query_axis(a0)?;
                answer("deg,360.0000,360.0000,0.0000".into())
            }
            _ => Err(UnitError::new(
                AclErrorCode::NotRecognized,
                format!("{}{}", h, if u.query { "?" } else { "" }),
            )),
        }
    }

    /// Answers one whole message at the model's current time.
    pub fn handle(&mut self, model: &mut TableModel, msg: &str) -> Answer {
        if self.messages.len() == KEEP_MESSAGES {
            self.messages.pop_front();
        }
        self.messages.push_back(msg.to_string());
        self.tick(model);
        let (units, parse_err) = acl::parse_message(msg);
        let mut answers: Vec<String> = Vec::new();
        let mut err = None;
        for u in &units {
            match self.unit(model, u) {
                Ok(Some(a)) => answers.push(a),
                Ok(None) => {}
                Err(e) => {
                    err = Some(e);
                    break;
                }
            }
        }
        let err = err.or(parse_err);
        let code = match &err {
            Some(e) => {
                tracing::debug!(msg, entry = %e.entry(), "sim acutrol: refused");
                self.push_error(e);
                e.code.code()
            }
            None => 0,
        };
        // A message of queries only answers them; an empty data field is still a field.
        let data = if answers.is_empty() {
            None
        } else {
            Some(answers.join(";"))
        };
        Answer { code, data }
    }

    /// A message longer than the controller takes.
    pub fn too_long(&mut self) -> Answer {
        let e = UnitError::new(AclErrorCode::MessageTooLong, "");
        self.push_error(&e);
        Answer {
            code: e.code.code(),
            data: None,
        }
    }
}
