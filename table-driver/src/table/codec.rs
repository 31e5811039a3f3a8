//! The table controller's line protocol (`shared/spec/table-protocol.md`), both ways.
//!
//! - [`Command`]: typed command lines; [`Command::parse`] is case-insensitive (the
//!   controller side), `Display` writes the canonical upper-case line (the client side).
//! - [`Reply`]: `%data`, `!code,text`, `#code,text`; [`Reply::parse`] (client side) and
//!   `Display` (controller side).
//! - [`ControllerCodec`] decodes command lines (ending CR, LF or CR LF) and encodes
//!   replies (ending LF); [`ClientCodec`] is the mirror image. A line longer than
//!   [`MAX_LINE`] characters is discarded up to its end and reported as an item
//!   ([`CommandError::TooLong`], [`ReplyError::TooLong`]), so framing stays in step.
//! - [`Status`]: the `STAT?` bit field.

use std::fmt;

use bytes::{BufMut, BytesMut};
use tokio_util::codec::{Decoder, Encoder};

/// Longest line (excluding its terminator) either side accepts.
pub const MAX_LINE: usize = 128;

/// A controller axis: 1 outer (α, the rate axis), 2 middle (β), 3 inner (γ).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
pub enum Axis {
    #[serde(rename = "1")]
    Outer,
    #[serde(rename = "2")]
    Middle,
    #[serde(rename = "3")]
    Inner,
}

impl Axis {
    pub const ALL: [Axis; 3] = [Axis::Outer, Axis::Middle, Axis::Inner];

    /// The axis with controller number `n` (1, 2 or 3).
    pub fn from_number(n: u8) -> Option<Axis> {
        match n {
            1 => Some(Axis::Outer),
            2 => Some(Axis::Middle),
            3 => Some(Axis::Inner),
            _ => None,
        }
    }

    /// Controller number, 1..=3.
    pub fn number(self) -> u8 {
        self.index() as u8 + 1
    }

    /// Zero-based index (0 outer, 1 middle, 2 inner).
    pub fn index(self) -> usize {
        match self {
            Axis::Outer => 0,
            Axis::Middle => 1,
            Axis::Inner => 2,
        }
    }
}

impl fmt::Display for Axis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.number())
    }
}

/// One axis or `ALL`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AxisSel {
    One(Axis),
    All,
}

impl AxisSel {
    /// The axes selected, in order.
    pub fn axes(self) -> Vec<Axis> {
        match self {
            AxisSel::One(a) => vec![a],
            AxisSel::All => Axis::ALL.to_vec(),
        }
    }
}

impl From<Axis> for AxisSel {
    fn from(a: Axis) -> Self {
        AxisSel::One(a)
    }
}

impl fmt::Display for AxisSel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            AxisSel::One(a) => a.fmt(f),
            AxisSel::All => f.write_str("ALL"),
        }
    }
}

/// Axis control mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema), schema(as = AxisMode))]
pub enum Mode {
    #[serde(rename = "POS")]
    Pos,
    #[serde(rename = "RATE")]
    Rate,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Pos => "POS",
            Mode::Rate => "RATE",
        }
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Every command of the protocol.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// `*IDN?`
    Identify,
    /// `ENABLE <ax>|ALL`
    Enable(AxisSel),
    /// `DISABLE <ax>|ALL`
    Disable(AxisSel),
    /// `HOME <ax>|ALL`
    Home(AxisSel),
    /// `MODE <ax> POS|RATE`
    SetMode(Axis, Mode),
    /// `MODE? <ax>`
    QueryMode(Axis),
    /// `MOVEABS <ax> <deg> [<vel>]`
    MoveAbs {
        axis: Axis,
        deg: f64,
        vel_dps: Option<f64>,
    },
    /// `RATE <ax> <deg/s> [<acc>]`
    Rate {
        axis: Axis,
        dps: f64,
        acc_dps2: Option<f64>,
    },
    /// `STOP <ax>|ALL`
    Stop(AxisSel),
    /// `ABORT`
    Abort,
    /// `POS? <ax>`
    QueryPosition(Axis),
    /// `VEL? <ax>`
    QueryVelocity(Axis),
    /// `STAT? <ax>`
    QueryStatus(Axis),
    /// `ERR?`
    QueryError,
    /// `CLR`
    Clear,
}

/// Why a command line was not accepted by [`Command::parse`] (or the codec).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// The first word is not a command of the protocol (`!1`).
    #[error("unknown command {0:?}")]
    Unknown(String),
    /// The command is known but its arguments are not (`!2`).
    #[error("bad argument: {0}")]
    BadArgument(String),
    /// The line is longer than [`MAX_LINE`] characters (`!2`).
    #[error("line longer than {MAX_LINE} characters")]
    TooLong,
}

impl CommandError {
    /// The reply code the controller answers with.
    pub fn code(&self) -> ErrorCode {
        match self {
            CommandError::Unknown(_) => ErrorCode::UnknownCommand,
            CommandError::BadArgument(_) | CommandError::TooLong => ErrorCode::BadArgument,
        }
    }
}

fn parse_axis(word: Option<&str>) -> Result<Axis, CommandError> {
    let w = word.ok_or_else(|| CommandError::BadArgument("missing axis".into()))?;
    match w {
        "1" => Ok(Axis::Outer),
        "2" => Ok(Axis::Middle),
        "3" => Ok(Axis::Inner),
        _ => Err(CommandError::BadArgument(format!(
            "axis {w:?} is not 1, 2 or 3"
        ))),
    }
}

fn parse_axis_sel(word: Option<&str>) -> Result<AxisSel, CommandError> {
    match word {
        Some(w) if w.eq_ignore_ascii_case("ALL") => Ok(AxisSel::All),
        other => parse_axis(other).map(AxisSel::One),
    }
}

fn parse_number(word: Option<&str>, what: &str) -> Result<f64, CommandError> {
    let w = word.ok_or_else(|| CommandError::BadArgument(format!("missing {what}")))?;
    // Plain decimal numbers only: Rust's parser would also take "inf" and "NaN".
    let plain = w
        .bytes()
        .all(|b| b.is_ascii_digit() || matches!(b, b'+' | b'-' | b'.' | b'e' | b'E'));
    match w.parse::<f64>() {
        Ok(v) if plain && v.is_finite() => Ok(v),
        _ => Err(CommandError::BadArgument(format!(
            "{what} {w:?} is not a number"
        ))),
    }
}

fn parse_optional_number(word: Option<&str>, what: &str) -> Result<Option<f64>, CommandError> {
    match word {
        None => Ok(None),
        w => parse_number(w, what).map(Some),
    }
}

impl Command {
    /// Parses one command line (without its terminator), case-insensitively.
    pub fn parse(line: &str) -> Result<Command, CommandError> {
        if line.len() > MAX_LINE {
            return Err(CommandError::TooLong);
        }
        let mut words = line.split_ascii_whitespace();
        let name = words
            .next()
            .ok_or_else(|| CommandError::Unknown(String::new()))?
            .to_ascii_uppercase();
        let cmd = match name.as_str() {
            "*IDN?" => Command::Identify,
            "ENABLE" => Command::Enable(parse_axis_sel(words.next())?),
            "DISABLE" => Command::Disable(parse_axis_sel(words.next())?),
            "HOME" => Command::Home(parse_axis_sel(words.next())?),
            "MODE" => {
                let axis = parse_axis(words.next())?;
                let mode = match words.next().map(str::to_ascii_uppercase).as_deref() {
                    Some("POS") => Mode::Pos,
                    Some("RATE") => Mode::Rate,
                    Some(m) => {
                        return Err(CommandError::BadArgument(format!(
                            "mode {m:?} is not POS or RATE"
                        )));
                    }
                    None => return Err(CommandError::BadArgument("missing mode".into())),
                };
                Command::SetMode(axis, mode)
            }
            "MODE?" => Command::QueryMode(parse_axis(words.next())?),
            "MOVEABS" => Command::MoveAbs {
                axis: parse_axis(words.next())?,
                deg: parse_number(words.next(), "position")?,
                vel_dps: parse_optional_number(words.next(), "velocity")?,
            },
            "RATE" => Command::Rate {
                axis: parse_axis(words.next())?,
                dps: parse_number(words.next(), "rate")?,
                acc_dps2: parse_optional_number(words.next(), "acceleration")?,
            },
            "STOP" => Command::Stop(parse_axis_sel(words.next())?),
            "ABORT" => Command::Abort,
            "POS?" => Command::QueryPosition(parse_axis(words.next())?),
            "VEL?" => Command::QueryVelocity(parse_axis(words.next())?),
            "STAT?" => Command::QueryStatus(parse_axis(words.next())?),
            "ERR?" => Command::QueryError,
            "CLR" => Command::Clear,
            _ => return Err(CommandError::Unknown(name)),
        };
        if let Some(extra) = words.next() {
            return Err(CommandError::BadArgument(format!(
                "unexpected argument {extra:?}"
            )));
        }
        Ok(cmd)
    }

    /// True for the commands that start motion (blocked while a fault is latched).
    pub fn is_motion(&self) -> bool {
        matches!(
            self,
            Command::Enable(_) | Command::Home(_) | Command::MoveAbs { .. } | Command::Rate { .. }
        )
    }
}

impl fmt::Display for Command {
    /// The canonical line, without terminator. Numbers use Rust's shortest round-trip
    /// decimal form, so the controller reads back exactly the `f64` sent.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Command::Identify => f.write_str("*IDN?"),
            Command::Enable(s) => write!(f, "ENABLE {s}"),
            Command::Disable(s) => write!(f, "DISABLE {s}"),
            Command::Home(s) => write!(f, "HOME {s}"),
            Command::SetMode(a, m) => write!(f, "MODE {a} {m}"),
            Command::QueryMode(a) => write!(f, "MODE? {a}"),
            Command::MoveAbs { axis, deg, vel_dps } => {
                write!(f, "MOVEABS {axis} {deg}")?;
                if let Some(v) = vel_dps {
                    write!(f, " {v}")?;
                }
                Ok(())
            }
            Command::Rate {
                axis,
                dps,
                acc_dps2,
            } => {
                write!(f, "RATE {axis} {dps}")?;
                if let Some(a) = acc_dps2 {
                    write!(f, " {a}")?;
                }
                Ok(())
            }
            Command::Stop(s) => write!(f, "STOP {s}"),
            Command::Abort => f.write_str("ABORT"),
            Command::QueryPosition(a) => write!(f, "POS? {a}"),
            Command::QueryVelocity(a) => write!(f, "VEL? {a}"),
            Command::QueryStatus(a) => write!(f, "STAT? {a}"),
            Command::QueryError => f.write_str("ERR?"),
            Command::Clear => f.write_str("CLR"),
        }
    }
}

/// The reply codes of the protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorCode {
    UnknownCommand = 1,
    BadArgument = 2,
    OutOfRange = 3,
    WrongMode = 4,
    AxisDisabled = 5,
    InterlockOpen = 20,
    FollowingError = 21,
    Limit = 22,
    EStop = 23,
}

impl ErrorCode {
    pub const ALL: [ErrorCode; 9] = [
        ErrorCode::UnknownCommand,
        ErrorCode::BadArgument,
        ErrorCode::OutOfRange,
        ErrorCode::WrongMode,
        ErrorCode::AxisDisabled,
        ErrorCode::InterlockOpen,
        ErrorCode::FollowingError,
        ErrorCode::Limit,
        ErrorCode::EStop,
    ];

    pub fn from_code(code: u16) -> Option<ErrorCode> {
        Self::ALL.into_iter().find(|c| c.code() == code)
    }

    pub fn code(self) -> u16 {
        self as u16
    }

    /// The spec's text for the code.
    pub fn text(self) -> &'static str {
        match self {
            ErrorCode::UnknownCommand => "UNKNOWN COMMAND",
            ErrorCode::BadArgument => "BAD ARGUMENT",
            ErrorCode::OutOfRange => "OUT OF RANGE",
            ErrorCode::WrongMode => "WRONG MODE",
            ErrorCode::AxisDisabled => "AXIS DISABLED",
            ErrorCode::InterlockOpen => "INTERLOCK OPEN",
            ErrorCode::FollowingError => "FOLLOWING ERROR",
            ErrorCode::Limit => "LIMIT",
            ErrorCode::EStop => "E-STOP",
        }
    }

    /// Faults (`#`, latched) as opposed to rejections (`!`).
    pub fn is_fault(self) -> bool {
        self.code() >= 20
    }

    /// The reply carrying this code: `!n,TEXT` or `#n,TEXT`.
    pub fn reply(self) -> Reply {
        let (code, text) = (self.code(), self.text().to_string());
        if self.is_fault() {
            Reply::Fault { code, text }
        } else {
            Reply::Rejected { code, text }
        }
    }
}

/// One reply line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Reply {
    /// `%` then optional data.
    Ok(String),
    /// `!<code>,<text>`: rejected, nothing changed.
    Rejected { code: u16, text: String },
    /// `#<code>,<text>`: fault or interlock.
    Fault { code: u16, text: String },
}

/// Why a reply line could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReplyError {
    #[error("reply line longer than {MAX_LINE} characters")]
    TooLong,
    #[error("reply {0:?} does not start with %, ! or #")]
    BadPrefix(String),
    #[error("reply {0:?} has no valid <code>,<text>")]
    BadCode(String),
    #[error("reply is not ASCII text")]
    NotAscii,
}

fn parse_code_text(rest: &str, whole: &str) -> Result<(u16, String), ReplyError> {
    let (code, text) = rest
        .split_once(',')
        .ok_or_else(|| ReplyError::BadCode(whole.to_string()))?;
    let code = code
        .parse::<u16>()
        .map_err(|_| ReplyError::BadCode(whole.to_string()))?;
    Ok((code, text.to_string()))
}

impl Reply {
    /// `%` with no data.
    pub fn ok() -> Reply {
        Reply::Ok(String::new())
    }

    /// Parses one reply line (without its LF; a trailing CR is tolerated).
    pub fn parse(line: &str) -> Result<Reply, ReplyError> {
        let line = line.strip_suffix('\r').unwrap_or(line);
        if line.len() > MAX_LINE {
            return Err(ReplyError::TooLong);
        }
        if let Some(data) = line.strip_prefix('%') {
            Ok(Reply::Ok(data.to_string()))
        } else if let Some(rest) = line.strip_prefix('!') {
            let (code, text) = parse_code_text(rest, line)?;
            Ok(Reply::Rejected { code, text })
        } else if let Some(rest) = line.strip_prefix('#') {
            let (code, text) = parse_code_text(rest, line)?;
            Ok(Reply::Fault { code, text })
        } else {
            Err(ReplyError::BadPrefix(line.to_string()))
        }
    }

    /// `%+123.456789` form of `POS?` and `VEL?`.
    pub fn number(v: f64) -> Reply {
        Reply::Ok(format!("{v:+.6}"))
    }
}

impl fmt::Display for Reply {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Reply::Ok(d) => write!(f, "%{d}"),
            Reply::Rejected { code, text } => write!(f, "!{code},{text}"),
            Reply::Fault { code, text } => write!(f, "#{code},{text}"),
        }
    }
}

/// The `STAT?` bit field.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[serde(transparent)]
pub struct Status(pub u8);

impl Status {
    pub const ENABLED: Status = Status(1 << 0);
    pub const HOMED: Status = Status(1 << 1);
    pub const IN_POSITION: Status = Status(1 << 2);
    pub const MOVING: Status = Status(1 << 3);
    pub const AT_RATE: Status = Status(1 << 4);
    pub const FAULT: Status = Status(1 << 5);
    pub const INTERLOCK_OPEN: Status = Status(1 << 6);
    pub const LIMIT: Status = Status(1 << 7);

    pub fn bits(self) -> u8 {
        self.0
    }

    pub fn contains(self, other: Status) -> bool {
        self.0 & other.0 == other.0
    }

    pub fn set(&mut self, other: Status, on: bool) {
        if on {
            self.0 |= other.0;
        } else {
            self.0 &= !other.0;
        }
    }

    pub fn enabled(self) -> bool {
        self.contains(Self::ENABLED)
    }
    pub fn homed(self) -> bool {
        self.contains(Self::HOMED)
    }
    pub fn in_position(self) -> bool {
        self.contains(Self::IN_POSITION)
    }
    pub fn moving(self) -> bool {
        self.contains(Self::MOVING)
    }
    pub fn at_rate(self) -> bool {
        self.contains(Self::AT_RATE)
    }
    pub fn fault(self) -> bool {
        self.contains(Self::FAULT)
    }
    pub fn interlock_open(self) -> bool {
        self.contains(Self::INTERLOCK_OPEN)
    }
    pub fn limit(self) -> bool {
        self.contains(Self::LIMIT)
    }

    /// Parses the data of a `STAT?` reply, `0x1D` (hex, case-insensitive prefix).
    pub fn parse(data: &str) -> Option<Status> {
        let hex = data
            .strip_prefix("0x")
            .or_else(|| data.strip_prefix("0X"))?;
        if hex.is_empty() || hex.len() > 2 {
            return None;
        }
        u8::from_str_radix(hex, 16).ok().map(Status)
    }
}

impl std::ops::BitOr for Status {
    type Output = Status;
    fn bitor(self, rhs: Status) -> Status {
        Status(self.0 | rhs.0)
    }
}

impl fmt::Display for Status {
    /// `0x1D`: upper-case hex digits, no padding, as in the spec's example.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "0x{:X}", self.0)
    }
}

/// Splits lines at CR, LF or CR LF, discarding over-long lines up to their end.
#[derive(Debug, Default, Clone)]
struct LineSplitter {
    /// The previous line ended with CR: an LF right after it belongs to that CR.
    after_cr: bool,
    /// Inside an over-long line, discarding until its terminator.
    discarding: bool,
    /// Bytes of `src` already scanned without finding a terminator.
    scanned: usize,
}

enum Line {
    Text(BytesMut),
    TooLong,
}

impl LineSplitter {
    /// `cr_ends`: CR alone ends a line (command side); otherwise only LF does (a CR
    /// before the LF stays in the line and is stripped by the parser).
    fn next_line(&mut self, src: &mut BytesMut, cr_ends: bool) -> Option<Line> {
        loop {
            if self.after_cr && !src.is_empty() {
                if src[0] == b'\n' {
                    let _ = src.split_to(1);
                }
                self.after_cr = false;
            }
            let is_end = |b: &u8| *b == b'\n' || (cr_ends && *b == b'\r');
            let found = src[self.scanned..].iter().position(is_end);
            match found {
                Some(i) => {
                    let end = self.scanned + i;
                    self.scanned = 0;
                    let line = src.split_to(end);
                    let term = src.split_to(1)[0];
                    self.after_cr = term == b'\r';
                    if self.discarding {
                        self.discarding = false;
                        return Some(Line::TooLong);
                    }
                    let trimmed_len = if !cr_ends && line.last() == Some(&b'\r') {
                        line.len() - 1
                    } else {
                        line.len()
                    };
                    if trimmed_len > MAX_LINE {
                        return Some(Line::TooLong);
                    }
                    if cr_ends && line.iter().all(u8::is_ascii_whitespace) {
                        // Empty command lines (e.g. a stray terminator) are ignored.
                        continue;
                    }
                    return Some(Line::Text(line));
                }
                None => {
                    // Allow one extra byte for a CR that may precede LF.
                    if src.len() > MAX_LINE + 1 {
                        self.discarding = true;
                        src.clear();
                        self.scanned = 0;
                    } else {
                        self.scanned = src.len();
                    }
                    return None;
                }
            }
        }
    }
}

/// Controller side: decodes command lines, encodes replies.
#[derive(Debug, Default, Clone)]
pub struct ControllerCodec {
    lines: LineSplitter,
}

impl ControllerCodec {
    pub fn new() -> Self {
        Self::default()
    }
}

impl Decoder for ControllerCodec {
    /// A bad line is an item (answered with `!1`/`!2`), not a stream error.
    type Item = Result<Command, CommandError>;
    type Error = std::io::Error;

    fn decode(&mut self, src: &mut BytesMut) -> std::io::Result<Option<Self::Item>> {
        Ok(self.lines.next_line(src, true).map(|l| match l {
            Line::TooLong => Err(CommandError::TooLong),
            Line::Text(b) => match std::str::from_utf8(&b) {
                Ok(s) => Command::parse(s),
                Err(_) => Err(CommandError::BadArgument("line is not ASCII text".into())),
            },
        }))
    }
}

impl Encoder<Reply> for ControllerCodec {
    type Error = std::io::Error;

    fn encode(&mut self, item: Reply, dst: &mut BytesMut) -> std::io::Result<()> {
        let s = item.to_string();
        dst.reserve(s.len() + 1);
        dst.put_slice(s.as_bytes());
        dst.put_u8(b'\n');
        Ok(())
    }
}

/// Client side: encodes commands (terminated by LF), decodes replies.
#[derive(Debug, Default, Clone)]
pub struct ClientCodec {
    lines: LineSplitter,
}

impl ClientCodec {
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets a line in progress (its bytes are dropped by the caller too).
    pub fn reset(&mut self) {
        self.lines = LineSplitter::default();
    }
}

impl Decoder for ClientCodec {
    /// A malformed reply is an item, so that the client can fail that one request.
    type Item = Result<Reply, ReplyError>;
    type Error = std::io::Error;

    fn decode(&mut self, src: &mut BytesMut) -> std::io::Result<Option<Self::Item>> {
        Ok(self.lines.next_line(src, false).map(|l| match l {
            Line::TooLong => Err(ReplyError::TooLong),
            Line::Text(b) => match std::str::from_utf8(&b) {
                Ok(s) if s.is_ascii() => Reply::parse(s),
                _ => Err(ReplyError::NotAscii),
            },
        }))
    }
}

impl Encoder<Command> for ClientCodec {
    type Error = std::io::Error;

    /// Fails with `InvalidInput` if the line would exceed [`MAX_LINE`].
    fn encode(&mut self, item: Command, dst: &mut BytesMut) -> std::io::Result<()> {
        let s = item.to_string();
        if s.len() > MAX_LINE {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("command line {} characters long, limit {MAX_LINE}", s.len()),
            ));
        }
        dst.reserve(s.len() + 1);
        dst.put_slice(s.as_bytes());
        dst.put_u8(b'\n');
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode_all<D: Decoder>(d: &mut D, bytes: &[u8]) -> Vec<D::Item>
    where
        D::Error: fmt::Debug,
    {
        let mut buf = BytesMut::from(bytes);
        let mut out = Vec::new();
        while let Some(item) = d.decode(&mut buf).unwrap() {
            out.push(item);
        }
        out
    }

    fn every_command() -> Vec<Command> {
        let mut v = vec![
            Command::Identify,
            Command::Abort,
            Command::QueryError,
            Command::Clear,
        ];
        for sel in [
            AxisSel::All,
            AxisSel::One(Axis::Outer),
            AxisSel::One(Axis::Middle),
            AxisSel::One(Axis::Inner),
        ] {
            v.extend([
                Command::Enable(sel),
                Command::Disable(sel),
                Command::Home(sel),
                Command::Stop(sel),
            ]);
        }
        for a in Axis::ALL {
            v.extend([
                Command::SetMode(a, Mode::Pos),
                Command::SetMode(a, Mode::Rate),
                Command::QueryMode(a),
                Command::QueryPosition(a),
                Command::QueryVelocity(a),
                Command::QueryStatus(a),
                Command::MoveAbs {
                    axis: a,
                    deg: -45.125,
                    vel_dps: None,
                },
                Command::MoveAbs {
                    axis: a,
                    deg: 0.1 + 0.2,
                    vel_dps: Some(10.0),
                },
                Command::Rate {
                    axis: a,
                    dps: 90.0,
                    acc_dps2: None,
                },
                Command::Rate {
                    axis: a,
                    dps: -1e-7,
                    acc_dps2: Some(5.5),
                },
            ]);
        }
        v
    }

    #[test]
    fn every_command_round_trips_through_both_codecs() {
        let mut client = ClientCodec::new();
        let mut controller = ControllerCodec::new();
        for cmd in every_command() {
            let mut buf = BytesMut::new();
            client.encode(cmd, &mut buf).unwrap();
            assert_eq!(buf.last(), Some(&b'\n'));
            let got = decode_all(&mut controller, &buf);
            assert_eq!(
                got,
                vec![Ok(cmd)],
                "line {:?}",
                String::from_utf8_lossy(&buf)
            );
        }
    }

    #[test]
    fn every_reply_code_round_trips() {
        let mut client = ClientCodec::new();
        let mut controller = ControllerCodec::new();
        let mut replies: Vec<Reply> = ErrorCode::ALL.iter().map(|c| c.reply()).collect();
        replies.extend([
            Reply::ok(),
            Reply::Ok("SIMTABLE,3AX-SIM,0001,1.0".into()),
            Reply::number(123.456789),
            Reply::Ok("0,NO ERROR".into()),
        ]);
        for r in replies {
            let mut buf = BytesMut::new();
            controller.encode(r.clone(), &mut buf).unwrap();
            assert_eq!(decode_all(&mut client, &buf), vec![Ok(r)]);
        }
        let texts: Vec<String> = ErrorCode::ALL
            .iter()
            .map(|c| c.reply().to_string())
            .collect();
        assert_eq!(
            texts,
            [
                "!1,UNKNOWN COMMAND",
                "!2,BAD ARGUMENT",
                "!3,OUT OF RANGE",
                "!4,WRONG MODE",
                "!5,AXIS DISABLED",
                "#20,INTERLOCK OPEN",
                "#21,FOLLOWING ERROR",
                "#22,LIMIT",
                "#23,E-STOP"
            ]
        );
    }

    #[test]
    fn commands_are_case_insensitive_and_accept_every_terminator() {
        let mut c = ControllerCodec::new();
        let got = decode_all(
            &mut c,
            b"*idn?\rmode 2 pos\nMoveAbs 2 45.0 10\r\nstop all\r\n",
        );
        assert_eq!(
            got,
            vec![
                Ok(Command::Identify),
                Ok(Command::SetMode(Axis::Middle, Mode::Pos)),
                Ok(Command::MoveAbs {
                    axis: Axis::Middle,
                    deg: 45.0,
                    vel_dps: Some(10.0)
                }),
                Ok(Command::Stop(AxisSel::All)),
            ]
        );
    }

    #[test]
    fn crlf_split_across_reads_is_one_terminator() {
        let mut c = ControllerCodec::new();
        let mut buf = BytesMut::from(&b"ABORT\r"[..]);
        assert_eq!(c.decode(&mut buf).unwrap(), Some(Ok(Command::Abort)));
        assert_eq!(c.decode(&mut buf).unwrap(), None);
        buf.extend_from_slice(b"\nCLR\n");
        assert_eq!(c.decode(&mut buf).unwrap(), Some(Ok(Command::Clear)));
        assert_eq!(c.decode(&mut buf).unwrap(), None);
    }

    #[test]
    fn partial_lines_wait_for_their_terminator() {
        let mut c = ControllerCodec::new();
        let mut buf = BytesMut::from(&b"POS"[..]);
        assert_eq!(c.decode(&mut buf).unwrap(), None);
        buf.extend_from_slice(b"? 1");
        assert_eq!(c.decode(&mut buf).unwrap(), None);
        buf.extend_from_slice(b"\n");
        assert_eq!(
            c.decode(&mut buf).unwrap(),
            Some(Ok(Command::QueryPosition(Axis::Outer)))
        );
    }

    #[test]
    fn unknown_and_bad_commands_get_their_codes() {
        let cases: &[(&str, ErrorCode)] = &[
            ("JOG 1 20", ErrorCode::UnknownCommand),
            ("MOVEABS 4 10", ErrorCode::BadArgument),
            ("MOVEABS 2", ErrorCode::BadArgument),
            ("MOVEABS 2 abc", ErrorCode::BadArgument),
            ("MOVEABS 2 nan", ErrorCode::BadArgument),
            ("MOVEABS 2 inf", ErrorCode::BadArgument),
            ("MOVEABS 2 1 2 3", ErrorCode::BadArgument),
            ("MODE 1 SPIN", ErrorCode::BadArgument),
            ("MODE 1", ErrorCode::BadArgument),
            ("RATE ALL 20", ErrorCode::BadArgument),
            ("POS? ALL", ErrorCode::BadArgument),
            ("ENABLE", ErrorCode::BadArgument),
            ("ABORT 1", ErrorCode::BadArgument),
        ];
        for (line, code) in cases {
            let err = Command::parse(line).unwrap_err();
            assert_eq!(err.code(), *code, "{line}: {err}");
        }
    }

    #[test]
    fn over_long_command_line_is_bad_argument_and_framing_recovers() {
        let mut c = ControllerCodec::new();
        let long = format!("MOVEABS 1 {}\n*IDN?\n", "1".repeat(200));
        // Fed in small pieces, as a serial line delivers it.
        let mut buf = BytesMut::new();
        let mut got = Vec::new();
        for chunk in long.as_bytes().chunks(7) {
            buf.extend_from_slice(chunk);
            while let Some(item) = c.decode(&mut buf).unwrap() {
                got.push(item);
            }
        }
        assert_eq!(got, vec![Err(CommandError::TooLong), Ok(Command::Identify)]);
        // Exactly 128 characters is still a line.
        let ok = format!("MOVEABS 1 {}\n", "0".repeat(MAX_LINE - 10));
        assert_eq!(ok.len(), MAX_LINE + 1);
        assert!(matches!(
            decode_all(&mut c, ok.as_bytes())[..],
            [Ok(Command::MoveAbs { .. })]
        ));
    }

    #[test]
    fn over_long_reply_is_a_protocol_item_and_framing_recovers() {
        let mut c = ClientCodec::new();
        let bytes = format!("%{}\n%\n", "x".repeat(300));
        assert_eq!(
            decode_all(&mut c, bytes.as_bytes()),
            vec![Err(ReplyError::TooLong), Ok(Reply::ok())]
        );
    }

    #[test]
    fn malformed_replies_are_errors() {
        assert!(matches!(Reply::parse("OK"), Err(ReplyError::BadPrefix(_))));
        assert!(matches!(
            Reply::parse("!x,BAD"),
            Err(ReplyError::BadCode(_))
        ));
        assert!(matches!(Reply::parse("#20"), Err(ReplyError::BadCode(_))));
        assert_eq!(Reply::parse("%0xB\r"), Ok(Reply::Ok("0xB".into())));
    }

    #[test]
    fn over_long_command_is_refused_by_the_client_encoder() {
        let mut c = ClientCodec::new();
        let mut buf = BytesMut::new();
        let cmd = Command::MoveAbs {
            axis: Axis::Outer,
            deg: 1e200,
            vel_dps: None,
        };
        let err = c.encode(cmd, &mut buf).unwrap_err();
        assert_eq!(err.kind(), std::io::ErrorKind::InvalidInput);
        assert!(buf.is_empty());
    }

    #[test]
    fn status_bits_match_the_spec_example() {
        let moving = Status::ENABLED | Status::HOMED | Status::MOVING;
        assert_eq!(moving.to_string(), "0xB");
        let in_pos = Status::ENABLED | Status::HOMED | Status::IN_POSITION;
        assert_eq!(in_pos.to_string(), "0x7");
        let at_rate = Status::ENABLED | Status::HOMED | Status::AT_RATE;
        assert_eq!(at_rate.to_string(), "0x13");
        assert_eq!(Status::parse("0x1D"), Some(Status(0x1D)));
        assert_eq!(Status::parse("0x1d"), Some(Status(0x1D)));
        assert_eq!(Status::parse("1D"), None);
        assert_eq!(Status::parse("0x"), None);
        assert_eq!(Status::parse("0x100"), None);
        let s = Status(0xFF);
        assert!(s.enabled() && s.homed() && s.in_position() && s.moving());
        assert!(s.at_rate() && s.fault() && s.interlock_open() && s.limit());
        assert_eq!(Reply::number(-0.5).to_string(), "%-0.500000");
        assert_eq!(Reply::number(20.000012).to_string(), "%+20.000012");
    }
}
