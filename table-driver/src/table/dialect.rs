//! The dialect seam: the table client drives one interface — the typed [`Command`]s of
//! the station's own protocol (identify, enable = close the interlocks, disable = open
//! them, mode, position and rate commands, stop, abort, axis state, error queue, clear)
//! — and each dialect carries it out on the wire:
//!
//! - [`Dialect::Station`]: `table-protocol.md`, one command line per [`Command`].
//! - [`Dialect::Acutrol3000`]: ACL (`table-dialect-acutrol3000.md`), one or more
//!   messages per [`Command`] ([`ClientTask::acl_exchange`]):
//!   - connect (on the first `*IDN?` of every connection): `*IDN?`, `:QUERY:SYSTEM?`
//!     (axes 1–3), `:UTIL:FORM?` (`FLOAT`), `:UTIL:LOCK ON`, the error queue read and
//!     logged, `*CLS`, `:INT:RES`, then `:MODE:OFF ALL;:INT:OPEN ALL` (a link regained
//!     never leaves a servoed axis behind), `:LIM:ABS? n` of each axis and `:INT? n`.
//!   - `ENABLE` closes the interlocks and waits (up to [`CLOSE_TIMEOUT`]) for `Close`;
//!     a motion command on an axis not known closed closes it first. `DISABLE` is
//!     `:MODE:OFF n;:INT:OPEN n`.
//!   - `MOVEABS` is `[:LIM:RATE P,n,v;]:DEM:POS n,p;:MODE:POS n`, `RATE` is
//!     `:LIM:RATE R,n,max;ACC R,n,a;:DEM:RATE n,r;:MODE:RATE n` (demand first), `HOME`
//!     a position move to 0°, `STOP` `:MODE:OFF n`, `ABORT` `:MODE:OFF ALL`.
//!     A command beyond `:LIM:ABS?` (position outside the travel of a limited axis,
//!     velocity, rate or acceleration above the ceiling) is refused before anything is
//!     sent: `!3,OUT OF RANGE: …` naming the limit.
//!   - `STAT?` is one message (`:STAT:CSR? AnDYN;:STAT:CSR? AnSTATIC;:STAT:CSR? SI;
//!     :READ:POS? n;RATE? n;:DEM:POS? n;RATE? n;:MODE? n;:INT? n`) mapped to the
//!     station's bits (§4 "Derived states"). A fault (SI bit 2n/2n+1, STATIC.6/.7,
//!     `:INT?` = `Fault`) drains `:STAT:MSG? QERROR,ALL`, keeps its text as the fault
//!     (`ERR?` then answers it) and opens every interlock.
//!   - Refusals: in `header` framing a non-zero code; in `line` framing every message
//!     gets `;:STAT:STB?` appended, and a reply with fewer fields than queries means a
//!     unit failed; either way `:STAT:MSG? QERROR,ALL` is drained and quoted. STB bit 7
//!     on a `line` reply drains the queue too.
//!   - Positions: the continuous axis (no travel limits) reads ±180° on the controller
//!     and is reported in [0, 360) as the station's protocol does.

use std::collections::VecDeque;
use std::fmt;
use std::str::FromStr;
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite};
use tokio::time::Instant;
use tokio_util::codec::{Decoder, Encoder};

use super::acl::{
    self, AclMode, AxisLimits, Frame, FrameError, Framing, Interlock, Message, dyn_bits, si_bits,
    static_bits, stb_bits,
};
use super::client::{ClientTask, TableError};
use super::codec::{
    Axis, AxisSel, ClientCodec, Command, ErrorCode, Mode, Reply, ReplyError, Status,
};

/// How long `ENABLE` waits for the interlocks to report `Close`.
pub const CLOSE_TIMEOUT: Duration = Duration::from_secs(10);
/// Interlock poll period while closing.
const CLOSE_POLL: Duration = Duration::from_millis(100);
/// In position: |position − demand| below this, deg.
pub const POSITION_TOL_DEG: f64 = 0.001;
/// At rest: |rate| below this, deg/s.
pub const REST_DPS: f64 = 0.01;
/// At rate: |rate − demand| below this, deg/s.
pub const RATE_TOL_DPS: f64 = 0.001;

/// Which command language the table controller speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Dialect {
    /// `table-protocol.md`.
    #[default]
    Station,
    /// Acutronic's Acutrol3000 ACL, replies in `framing`.
    Acutrol3000 { framing: Framing },
}

impl Dialect {
    /// `station` or `acutrol3000`.
    pub fn name(self) -> &'static str {
        match self {
            Dialect::Station => "station",
            Dialect::Acutrol3000 { .. } => "acutrol3000",
        }
    }

    pub fn is_acutrol(self) -> bool {
        matches!(self, Dialect::Acutrol3000 { .. })
    }
}

impl fmt::Display for Dialect {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Dialect {
    type Err = String;
    /// `station` or `acutrol3000` (header framing; the device spec's `?framing=`
    /// chooses the framing).
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "station" => Ok(Dialect::Station),
            "acutrol3000" => Ok(Dialect::Acutrol3000 {
                framing: Framing::Header,
            }),
            other => Err(format!(
                "table dialect {other:?} is not \"station\" or \"acutrol3000\""
            )),
        }
    }
}

impl serde::Serialize for Dialect {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

/// The client's codec: the station's line codec or the ACL reply decoder.
#[derive(Debug)]
pub enum WireCodec {
    Station(ClientCodec),
    Acl(acl::ClientCodec),
}

impl WireCodec {
    /// Forgets a reply in progress.
    pub fn reset(&mut self) {
        if let WireCodec::Station(c) = self {
            c.reset();
        }
    }
}

/// What the client sends.
#[derive(Debug, Clone)]
pub enum WireOut {
    Station(Command),
    Acl(String),
}

/// What the client reads.
#[derive(Debug, Clone)]
pub enum WireItem {
    Station(Result<Reply, ReplyError>),
    Acl(Result<Frame, FrameError>),
}

impl Decoder for WireCodec {
    type Item = WireItem;
    type Error = std::io::Error;
    fn decode(&mut self, src: &mut bytes::BytesMut) -> std::io::Result<Option<WireItem>> {
        Ok(match self {
            WireCodec::Station(c) => c.decode(src)?.map(WireItem::Station),
            WireCodec::Acl(c) => c.decode(src)?.map(WireItem::Acl),
        })
    }
}

impl Encoder<WireOut> for WireCodec {
    type Error = std::io::Error;
    fn encode(&mut self, item: WireOut, dst: &mut bytes::BytesMut) -> std::io::Result<()> {
        match (self, item) {
            (WireCodec::Station(c), WireOut::Station(cmd)) => c.encode(cmd, dst),
            (WireCodec::Acl(c), WireOut::Acl(msg)) => c.encode(msg, dst),
            (_, item) => Err(std::io::Error::other(format!(
                "{item:?} does not belong to this line's dialect"
            ))),
        }
    }
}

/// What the ACL link remembers between commands.
#[derive(Debug)]
pub struct AclLink {
    framing: Framing,
    /// Set up on this connection (the connect sequence ran).
    ready: bool,
    limits: [Option<AxisLimits>; 3],
    interlocks: [Option<Interlock>; 3],
    /// Fault entries for `ERR?` (`code,text`), oldest first.
    faults: VecDeque<String>,
    /// Queue entries drained (line framing's STB.7) but not yet reported.
    unreported: Vec<String>,
    /// A fault is being reported (cleared when no axis shows one).
    fault_active: bool,
}

impl AclLink {
    pub fn new(framing: Framing) -> Self {
        Self {
            framing,
            ready: false,
            limits: [None; 3],
            interlocks: [None; 3],
            faults: VecDeque::new(),
            unreported: Vec::new(),
            fault_active: false,
        }
    }
}

/// A message the controller refused: its code and the drained error queue.
#[derive(Debug, Clone)]
struct Refusal {
    code: u32,
    text: String,
}

fn wrap_180(d: f64) -> f64 {
    let w = (d + 180.0).rem_euclid(360.0) - 180.0;
    if w == -180.0 { 180.0 } else { w }
}

fn to_360(d: f64) -> f64 {
    let r = d.rem_euclid(360.0);
    if r >= 360.0 { 0.0 } else { r }
}

/// `code` of a `code:text` entry.
fn entry_code(entry: &str) -> Option<u32> {
    entry.split_once(':')?.0.trim().parse().ok()
}

fn sel_arg(sel: AxisSel) -> String {
    match sel {
        AxisSel::One(a) => a.number().to_string(),
        AxisSel::All => "ALL".into(),
    }
}

fn out_of_range(text: String) -> Reply {
    Reply::Rejected {
        code: ErrorCode::OutOfRange.code(),
        text: format!("{}: {text}", ErrorCode::OutOfRange.text()),
    }
}

impl<T> ClientTask<T>
where
    T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    fn acl_link(&mut self) -> &mut AclLink {
        self.acl.as_mut().expect("an ACL line")
    }

    /// One round trip: `wire` out, one frame back.
    async fn acl_frame(&mut self, wire: String) -> Result<Frame, TableError> {
        match self.transact(WireOut::Acl(wire.clone()), &wire).await? {
            WireItem::Acl(Ok(frame)) => {
                tracing::trace!(msg = %wire, code = frame.code, payload = %frame.payload, "table");
                Ok(frame)
            }
            WireItem::Acl(Err(e)) => Err(TableError::Protocol(format!("reply to {wire}: {e}"))),
            WireItem::Station(r) => Err(TableError::Protocol(format!(
                "reply to {wire}: {r:?} is not ACL"
            ))),
        }
    }

    /// `:STAT:MSG? QERROR,ALL`: the queue's entries (drained), each logged.
    async fn acl_drain(&mut self) -> Result<Vec<String>, TableError> {
        let frame = self.acl_frame(":STAT:MSG? QERROR,ALL".into()).await?;
        let entries: Vec<String> = frame
            .payload
            .split(';')
            .map(|e| e.trim().to_string())
            .filter(|e| !e.is_empty())
            .collect();
        for e in &entries {
            tracing::warn!(entry = %e, "table controller error queue");
        }
        Ok(entries)
    }

    /// Sends `msg`; its query answers, or the refusal with the drained queue quoted.
    async fn acl_send(
        &mut self,
        msg: &Message,
    ) -> Result<Result<Vec<String>, Refusal>, TableError> {
        let line = self.acl_link().framing == Framing::Line;
        let wire = if line {
            format!("{msg};:STAT:STB?")
        } else {
            msg.to_string()
        };
        let expected = msg.queries() + usize::from(line);
        let frame = self.acl_frame(wire).await?;
        let mut fields = acl::split_reply(&frame.payload);
        if fields.is_empty() && expected == 1 && frame.code == 0 && !line {
            fields.push(String::new());
        }
        let refused = frame.code != 0 || fields.len() < expected;
        if refused {
            let entries = self.acl_drain().await?;
            let code = if frame.code != 0 {
                frame.code
            } else {
                entries.first().and_then(|e| entry_code(e)).unwrap_or(0)
            };
            let text = if entries.is_empty() {
                format!("{msg}: refused (error code {code}, the error queue is empty)")
            } else {
                format!("{msg}: {}", entries.join("; "))
            };
            return Ok(Err(Refusal { code, text }));
        }
        if line {
            let stb = fields
                .get(expected - 1)
                .and_then(|s| acl::parse_nr(s))
                .unwrap_or(0.0) as u32;
            if stb & stb_bits::EQ != 0 {
                let entries = self.acl_drain().await?;
                self.acl_link().unreported.extend(entries);
            }
        }
        fields.truncate(msg.queries());
        Ok(Ok(fields))
    }

    /// [`Self::acl_send`] where a refusal is a protocol error (set-up messages).
    async fn acl_must(&mut self, msg: Message) -> Result<Vec<String>, TableError> {
        match self.acl_send(&msg).await? {
            Ok(f) => Ok(f),
            Err(r) => Err(TableError::Protocol(format!(
                "the controller refused {msg} (code {}): {}",
                r.code, r.text
            ))),
        }
    }

    /// Sends a command message; `%` or the refusal as `!code,text` (`#` for faults).
    async fn acl_command(&mut self, msg: Message, fault: bool) -> Result<Reply, TableError> {
        Ok(match self.acl_send(&msg).await? {
            Ok(_) => Reply::ok(),
            Err(r) if fault => Reply::Fault {
                code: r.code.min(u32::from(u16::MAX)) as u16,
                text: r.text,
            },
            Err(r) => Reply::Rejected {
                code: r.code.min(u32::from(u16::MAX)) as u16,
                text: r.text,
            },
        })
    }

    fn publish_acl(&mut self) {
        let (limits, interlocks) = {
            let l = self.acl_link();
            (l.limits, l.interlocks)
        };
        self.snapshot.send_modify(|s| {
            s.limits = limits;
            s.interlocks = interlocks;
        });
    }

    /// `:INT? 1;:INT? 2;:INT? 3`.
    async fn acl_read_interlocks(&mut self) -> Result<[Option<Interlock>; 3], TableError> {
        let msg = Message::new()
            .query(":INT? 1")
            .query(":INT? 2")
            .query(":INT? 3");
        let f = self.acl_must(msg).await?;
        let mut out = [None; 3];
        for (i, v) in f.iter().enumerate().take(3) {
            out[i] = Interlock::parse(v);
        }
        self.acl_link().interlocks = out;
        self.publish_acl();
        Ok(out)
    }

    /// The connect sequence (see the module doc); answers the `*IDN?` string.
    async fn acl_connect(&mut self) -> Result<Reply, TableError> {
        let idn = self
            .acl_must(Message::new().query("*IDN?"))
            .await?
            .pop()
            .unwrap_or_default();
        let sys = self
            .acl_must(Message::new().query(":QUERY:SYSTEM?"))
            .await?
            .pop()
            .unwrap_or_default();
        let axes: Vec<&str> = acl::split_values(&sys).into_iter().skip(1).collect();
        if !["1", "2", "3"].iter().all(|a| axes.contains(a)) {
            return Err(TableError::Protocol(format!(
                ":QUERY:SYSTEM? answered {sys:?}: the station needs axes 1, 2 and 3"
            )));
        }
        let form = self
            .acl_must(Message::new().query(":UTIL:FORM?"))
            .await?
            .pop()
            .unwrap_or_default();
        if !form.to_ascii_uppercase().starts_with("FLO") {
            return Err(TableError::Protocol(format!(
                ":UTIL:FORM? answered {form:?}, not FLOAT: set the output format to FLOAT \
                 (from GPIB) before connecting the station"
            )));
        }
        self.acl_must(Message::new().cmd(":UTIL:LOCK ON")).await?;
        let old = self.acl_drain().await?;
        if !old.is_empty() {
            tracing::warn!(entries = ?old, "table controller: errors queued before the station connected");
        }
        self.acl_must(Message::new().cmd("*CLS")).await?;
        self.acl_must(Message::new().cmd(":INT:RES")).await?;
        self.acl_must(Message::new().cmd(":MODE:OFF ALL").cmd(":INT:OPEN ALL"))
            .await?;
        let lim = self
            .acl_must(
                Message::new()
                    .query(":LIM:ABS? 1")
                    .query("ABS? 2")
                    .query("ABS? 3"),
            )
            .await?;
        let mut limits = [None; 3];
        for (i, field) in lim.iter().enumerate().take(3) {
            limits[i] = Some(AxisLimits::parse(i as u8 + 1, field).map_err(TableError::Protocol)?);
        }
        {
            let l = self.acl_link();
            l.limits = limits;
            l.faults.clear();
            l.unreported.clear();
            l.fault_active = false;
            l.ready = true;
        }
        self.acl_read_interlocks().await?;
        tracing::info!(idn = %idn, ?limits, "Acutrol3000 set up: interlocks open, limits read");
        Ok(Reply::Ok(idn))
    }

    /// `:INT:CLOS`, then waits until every selected axis reports `Close`.
    async fn acl_close(&mut self, sel: AxisSel) -> Result<Reply, TableError> {
        let r = self
            .acl_command(
                Message::new().cmd(format!(":INT:CLOS {}", sel_arg(sel))),
                true,
            )
            .await?;
        if !matches!(r, Reply::Ok(_)) {
            // A refused close may have closed some of the selection: open them again.
            self.acl_open(sel).await?;
            return Ok(r);
        }
        let started = Instant::now();
        loop {
            let states = self.acl_read_interlocks().await?;
            let axes = sel.axes();
            if axes
                .iter()
                .any(|a| states[a.index()] == Some(Interlock::Fault))
            {
                let entries = self.acl_drain().await?;
                self.acl_open(sel).await?;
                return Ok(Reply::Fault {
                    code: ErrorCode::InterlockOpen.code(),
                    text: format!(
                        "interlock fault while closing: {}",
                        if entries.is_empty() {
                            ":INT? answered Fault".to_string()
                        } else {
                            entries.join("; ")
                        }
                    ),
                });
            }
            if axes
                .iter()
                .all(|a| states[a.index()] == Some(Interlock::Closed))
            {
                return Ok(Reply::ok());
            }
            if started.elapsed() >= CLOSE_TIMEOUT {
                self.acl_open(sel).await?;
                return Err(TableError::Timeout {
                    what: format!("interlocks of axis {sel} to close"),
                    after: started.elapsed(),
                });
            }
            tokio::time::sleep(CLOSE_POLL).await;
        }
    }

    /// Closes `axis`'s interlock unless it is known closed (motion needs it).
    async fn acl_need_closed(&mut self, axis: Axis) -> Result<Option<Reply>, TableError> {
        if self.acl_link().interlocks[axis.index()] == Some(Interlock::Closed) {
            return Ok(None);
        }
        match self.acl_close(AxisSel::One(axis)).await? {
            Reply::Ok(_) => Ok(None),
            other => Ok(Some(other)),
        }
    }

    fn acl_limits(&mut self, axis: Axis) -> Option<AxisLimits> {
        self.acl_link().limits[axis.index()]
    }

    /// `:MODE:OFF sel;:INT:OPEN sel`, then reads the interlocks back.
    async fn acl_open(&mut self, sel: AxisSel) -> Result<Reply, TableError> {
        let s = sel_arg(sel);
        let r = self
            .acl_command(
                Message::new()
                    .cmd(format!(":MODE:OFF {s}"))
                    .cmd(format!(":INT:OPEN {s}")),
                false,
            )
            .await?;
        self.acl_read_interlocks().await?;
        Ok(r)
    }

    /// Opens every interlock (`:MODE:OFF ALL;:INT:OPEN ALL`), then reads them back.
    async fn acl_open_all(&mut self) -> Result<Reply, TableError> {
        let r = self
            .acl_command(
                Message::new().cmd(":MODE:OFF ALL").cmd(":INT:OPEN ALL"),
                false,
            )
            .await?;
        self.acl_read_interlocks().await?;
        Ok(r)
    }

    /// One status poll of `axis`, mapped to the station's bits.
    async fn acl_status(&mut self, axis: Axis) -> Result<Reply, TableError> {
        let n = axis.number();
        let msg = Message::new()
            .query(format!(":STAT:CSR? A{n}DYN"))
            .query(format!(":STAT:CSR? A{n}STATIC"))
            .query(":STAT:CSR? SI")
            .query(format!(":READ:POS? {n}"))
            .query(format!("RATE? {n}"))
            .query(format!(":DEM:POS? {n}"))
            .query(format!("RATE? {n}"))
            .query(format!(":MODE? {n}"))
            .query(format!(":INT? {n}"));
        let f = match self.acl_send(&msg).await? {
            Ok(f) => f,
            Err(r) => {
                return Ok(Reply::Rejected {
                    code: r.code.min(u32::from(u16::MAX)) as u16,
                    text: r.text,
                });
            }
        };
        let num = |i: usize| -> Result<f64, TableError> {
            f.get(i).and_then(|s| acl::parse_nr(s)).ok_or_else(|| {
                TableError::Protocol(format!("answer {:?} to {msg} is not a number", f.get(i)))
            })
        };
        let (dynw, staticw, si) = (num(0)? as u32, num(1)? as u32, num(2)? as u32);
        let (pos, rate, dem_pos, dem_rate) = (num(3)?, num(4)?, num(5)?, num(6)?);
        let mode = f.get(7).and_then(|s| AclMode::parse(s));
        let ilk = f.get(8).and_then(|s| Interlock::parse(s));
        let limits = self.acl_limits(axis);
        let continuous = limits.is_none_or(|l| l.is_continuous());

        let servoed = staticw & static_bits::SERVOED != 0;
        let hw = si & si_bits::hardware(n) != 0 || staticw & static_bits::HW_ABORT != 0;
        let fault = hw
            || si & si_bits::software(n) != 0
            || staticw & static_bits::SW_ABORT != 0
            || ilk == Some(Interlock::Fault);
        let pos_done = dynw & dyn_bits::POS_COMPLETE != 0;
        let rate_done = dynw & dyn_bits::RATE_COMPLETE != 0;
        let mut st = Status::default();
        st.set(Status::ENABLED, servoed);
        st.set(Status::HOMED, true);
        st.set(
            Status::IN_POSITION,
            servoed
                && mode == Some(AclMode::Position)
                && pos_done
                && wrap_180(pos - dem_pos).abs() < POSITION_TOL_DEG
                && rate.abs() < REST_DPS,
        );
        st.set(
            Status::AT_RATE,
            servoed
                && mode == Some(AclMode::Rate)
                && rate_done
                && (rate - dem_rate).abs() < RATE_TOL_DPS,
        );
        // The station's "moving": a move or ramp in progress, not a steady rate.
        let moving = match mode {
            Some(AclMode::Rate | AclMode::Arate) => servoed && !rate_done,
            Some(AclMode::Position) => (servoed && !pos_done) || rate.abs() >= REST_DPS,
            _ => (servoed && !rate_done) || rate.abs() >= REST_DPS,
        };
        st.set(Status::MOVING, moving);
        st.set(Status::FAULT, fault);
        st.set(Status::INTERLOCK_OPEN, hw);
        st.set(
            Status::LIMIT,
            dynw & (dyn_bits::HIGH_POS | dyn_bits::LOW_POS) != 0,
        );
        let shown = if continuous { to_360(pos) } else { pos };
        self.acl_link().interlocks[axis.index()] = ilk;
        self.snapshot.send_modify(|s| {
            let a = &mut s.axes[axis.index()];
            a.angle_deg = Some(shown);
            a.rate_dps = Some(rate);
            a.mode = match mode {
                Some(AclMode::Position) => Some(Mode::Pos),
                Some(AclMode::Rate) => Some(Mode::Rate),
                _ => None,
            };
        });
        self.publish_acl();
        if fault && !self.acl_link().fault_active {
            self.acl_link().fault_active = true;
            let mut entries = std::mem::take(&mut self.acl_link().unreported);
            entries.extend(self.acl_drain().await?);
            let text = if entries.is_empty() {
                format!(
                    "axis {n} fault: SI 0x{si:X}, A{n}STATIC 0x{staticw:X}, :INT? {}",
                    f.get(8).map_or("?", String::as_str)
                )
            } else {
                entries.join("; ")
            };
            let code = entries
                .first()
                .and_then(|e| entry_code(e))
                .filter(|c| *c >= 20)
                .unwrap_or(ErrorCode::InterlockOpen.code().into())
                .min(u32::from(u16::MAX)) as u16;
            tracing::warn!(axis = n, %text, "table controller fault: opening every interlock");
            self.snapshot
                .send_modify(|s| s.last_fault = Some((code, text.clone())));
            self.acl_link().faults.push_back(format!("{code},{text}"));
            self.acl_open_all().await?;
        } else if !fault
            && self
                .acl_link()
                .interlocks
                .iter()
                .all(|i| *i != Some(Interlock::Fault))
        {
            let l = self.acl_link();
            if l.faults.is_empty() {
                l.fault_active = false;
            }
        }
        Ok(Reply::Ok(st.to_string()))
    }

    /// Checks a position move against `:LIM:ABS?` (nothing is sent when it fails).
    fn acl_check_move(&mut self, axis: Axis, deg: f64, vel: Option<f64>) -> Option<Reply> {
        let l = self.acl_limits(axis)?;
        let n = axis.number();
        if let (Some(lo), Some(hi)) = (l.low_deg, l.high_deg) {
            if deg > hi {
                return Some(out_of_range(format!(
                    "position {deg}° on axis {n} is beyond the controller's high position limit \
                     {hi}° (:LIM:ABS? {n})"
                )));
            }
            if deg < lo {
                return Some(out_of_range(format!(
                    "position {deg}° on axis {n} is beyond the controller's low position limit \
                     {lo}° (:LIM:ABS? {n})"
                )));
            }
        }
        if let Some(v) = vel
            && !(v > 0.0 && v <= l.rate_dps)
        {
            return Some(out_of_range(format!(
                "velocity {v}°/s on axis {n} is beyond the controller's rate limit {}°/s \
                 (:LIM:ABS? {n})",
                l.rate_dps
            )));
        }
        None
    }

    fn acl_check_rate(&mut self, axis: Axis, dps: f64, acc: Option<f64>) -> Option<Reply> {
        let l = self.acl_limits(axis)?;
        let n = axis.number();
        if dps.abs() > l.rate_dps {
            return Some(out_of_range(format!(
                "rate {dps}°/s on axis {n} is beyond the controller's rate limit {}°/s \
                 (:LIM:ABS? {n})",
                l.rate_dps
            )));
        }
        if let Some(a) = acc
            && !(a > 0.0 && a <= l.accel_dps2)
        {
            return Some(out_of_range(format!(
                "acceleration {a}°/s² on axis {n} is beyond the controller's acceleration \
                 limit {}°/s² (:LIM:ABS? {n})",
                l.accel_dps2
            )));
        }
        None
    }

    /// Carries out one station command in ACL (see the module doc).
    pub(super) async fn acl_exchange(&mut self, cmd: Command) -> Result<Reply, TableError> {
        if !self.acl_link().ready && !matches!(cmd, Command::Identify) {
            self.acl_connect().await?;
        }
        match cmd {
            Command::Identify => {
                if self.acl_link().ready {
                    let idn = self.acl_must(Message::new().query("*IDN?")).await?;
                    Ok(Reply::Ok(idn.into_iter().next().unwrap_or_default()))
                } else {
                    self.acl_connect().await
                }
            }
            Command::Enable(sel) => self.acl_close(sel).await,
            Command::Disable(sel) => self.acl_open(sel).await,
            Command::Home(sel) => {
                for axis in sel.axes() {
                    if let Some(r) = self.acl_need_closed(axis).await? {
                        return Ok(r);
                    }
                }
                let mut msg = Message::new();
                for axis in sel.axes() {
                    let n = axis.number();
                    msg = msg
                        .cmd(format!(":DEM:POS {n},0"))
                        .cmd(format!(":MODE:POS {n}"));
                }
                self.acl_command(msg, false).await
            }
            Command::SetMode(axis, mode) => {
                let n = axis.number();
                let msg = match mode {
                    Mode::Pos => {
                        let p = self
                            .acl_must(Message::new().query(format!(":READ:POS? {n}")))
                            .await?;
                        let p = p.first().and_then(|s| acl::parse_nr(s)).ok_or_else(|| {
                            TableError::Protocol(format!(":READ:POS? {n} answered {p:?}"))
                        })?;
                        Message::new()
                            .cmd(format!(":DEM:POS {n},{p}"))
                            .cmd(format!(":MODE:POS {n}"))
                    }
                    Mode::Rate => Message::new()
                        .cmd(format!(":DEM:RATE {n},0"))
                        .cmd(format!(":MODE:RATE {n}")),
                };
                self.acl_command(msg, false).await
            }
            Command::QueryMode(axis) => {
                let f = self
                    .acl_must(Message::new().query(format!(":MODE? {}", axis.number())))
                    .await?;
                let m = f.first().and_then(|s| AclMode::parse(s));
                Ok(Reply::Ok(
                    match m {
                        Some(AclMode::Position) => "POS",
                        Some(AclMode::Rate) => "RATE",
                        Some(AclMode::Off) => "OFF",
                        _ => "OTHER",
                    }
                    .into(),
                ))
            }
            Command::MoveAbs { axis, deg, vel_dps } => {
                let continuous = self.acl_limits(axis).is_none_or(|l| l.is_continuous());
                let target = if continuous { wrap_180(deg) } else { deg };
                if let Some(r) = self.acl_check_move(axis, target, vel_dps) {
                    return Ok(r);
                }
                if let Some(r) = self.acl_need_closed(axis).await? {
                    return Ok(r);
                }
                let n = axis.number();
                let mut msg = Message::new();
                if let Some(v) = vel_dps {
                    msg = msg.cmd(format!(":LIM:RATE P,{n},{v}"));
                }
                msg = msg
                    .cmd(format!(":DEM:POS {n},{target}"))
                    .cmd(format!(":MODE:POS {n}"));
                self.acl_command(msg, false).await
            }
            Command::Rate {
                axis,
                dps,
                acc_dps2,
            } => {
                if let Some(r) = self.acl_check_rate(axis, dps, acc_dps2) {
                    return Ok(r);
                }
                if let Some(r) = self.acl_need_closed(axis).await? {
                    return Ok(r);
                }
                let n = axis.number();
                let ceiling = self.acl_limits(axis).map_or(dps.abs(), |l| l.rate_dps);
                let mut msg = Message::new().cmd(format!(":LIM:RATE R,{n},{ceiling}"));
                if let Some(a) = acc_dps2 {
                    msg = msg.cmd(format!("ACC R,{n},{a}"));
                }
                msg = msg
                    .cmd(format!(":DEM:RATE {n},{dps}"))
                    .cmd(format!(":MODE:RATE {n}"));
                self.acl_command(msg, false).await
            }
            Command::Stop(sel) => {
                self.acl_command(
                    Message::new().cmd(format!(":MODE:OFF {}", sel_arg(sel))),
                    false,
                )
                .await
            }
            Command::Abort => {
                self.acl_command(Message::new().cmd(":MODE:OFF ALL"), false)
                    .await
            }
            Command::QueryPosition(axis) => {
                let n = axis.number();
                let f = self
                    .acl_must(Message::new().query(format!(":READ:POS? {n}")))
                    .await?;
                let p = f.first().and_then(|s| acl::parse_nr(s)).ok_or_else(|| {
                    TableError::Protocol(format!(":READ:POS? {n} answered {f:?}"))
                })?;
                let continuous = self.acl_limits(axis).is_none_or(|l| l.is_continuous());
                Ok(Reply::number(if continuous { to_360(p) } else { p }))
            }
            Command::QueryVelocity(axis) => {
                let n = axis.number();
                let f = self
                    .acl_must(Message::new().query(format!(":READ:RATE? {n}")))
                    .await?;
                let r = f.first().and_then(|s| acl::parse_nr(s)).ok_or_else(|| {
                    TableError::Protocol(format!(":READ:RATE? {n} answered {f:?}"))
                })?;
                Ok(Reply::number(r))
            }
            Command::QueryStatus(axis) => self.acl_status(axis).await,
            Command::QueryError => {
                if let Some(e) = self.acl_link().faults.pop_front() {
                    return Ok(Reply::Ok(e));
                }
                let f = self
                    .acl_must(Message::new().query(":STAT:MSG? QERROR"))
                    .await?;
                let entry = f.into_iter().next().unwrap_or_default();
                Ok(Reply::Ok(if entry.is_empty() {
                    "0,NO ERROR".into()
                } else {
                    format!("{},{entry}", entry_code(&entry).unwrap_or(1))
                }))
            }
            Command::Clear => {
                {
                    let l = self.acl_link();
                    l.faults.clear();
                    l.unreported.clear();
                    l.fault_active = false;
                }
                let r = self
                    .acl_command(
                        Message::new()
                            .cmd(":STAT:MSGCLR ALL")
                            .cmd("*CLS")
                            .cmd(":INT:RES"),
                        false,
                    )
                    .await?;
                self.acl_read_interlocks().await?;
                Ok(r)
            }
        }
    }
}
