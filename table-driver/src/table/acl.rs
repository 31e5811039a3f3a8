//! Acutronic's Acutrol3000 command language (ACL), the subset of
//! `shared/spec/table-dialect-acutrol3000.md`, both ways.
//!
//! - Reply framing ([`Framing`]): `header` (u32 LE error code, u32 LE payload length in
//!   bytes, the payload) or `line` (the payload ending CR LF). [`ClientCodec`] decodes
//!   either, detecting per reply as the spec decides: a reply whose first byte is
//!   printable ASCII and whose first 8 bytes cannot be a plausible header (code
//!   < 65 536, length ≤ 32 768) is a line; a reply starting with a byte that is not
//!   printable is a header. Otherwise the configured framing decides. A payload's
//!   trailing CR LF is stripped; an empty payload or `OK` is an acknowledgement.
//! - Message syntax, controller side ([`parse_message`]): `;`-separated units, a unit
//!   without a leading `:` resolving under the previous unit's node, `;:` back to the
//!   root; mnemonics case-insensitive, as the full word, the short (upper-case) form or
//!   any leading prefix, ambiguous prefixes resolved by the legacy table (`:R:V` is
//!   `READ:VECtor`); `?` optional for `READ`; arguments after one space, `,`-separated,
//!   double-quoted strings with `\"`. A message stops at its first failing unit.
//! - Replies of several queries: one payload, fields `;`-separated in request order
//!   ([`split_reply`]).
//! - Status words ([`dyn_bits`], [`static_bits`], [`si_bits`]) and the factory ceilings
//!   `:LIM:ABS? n` ([`AxisLimits`]).
//!
//! Error codes: the manuals give no table (spec §8.4). Only 215 is real; every other
//! code in [`AclErrorCode`] is this project's invention, used by the simulator.

use std::fmt;
use std::str::FromStr;

use bytes::{Buf, BufMut, BytesMut};
use tokio_util::codec::{Decoder, Encoder};

/// Longest message either side accepts (spec §2: longer ones are lost).
pub const MAX_MESSAGE: usize = 32_768;
/// Default TCP port of the controller (TM-9384C §1).
pub const DEFAULT_PORT: u16 = 9878;

/// How replies are framed on the byte stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Framing {
    /// u32 LE code, u32 LE length, payload (the spec's default).
    #[default]
    Header,
    /// The payload alone, ending CR LF (no error code).
    Line,
}

impl Framing {
    pub fn as_str(self) -> &'static str {
        match self {
            Framing::Header => "header",
            Framing::Line => "line",
        }
    }
}

impl fmt::Display for Framing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Framing {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "header" => Ok(Framing::Header),
            "line" => Ok(Framing::Line),
            other => Err(format!("framing {other:?} is not \"header\" or \"line\"")),
        }
    }
}

/// One reply as read off the line: the header's code (0 in `line` framing) and the
/// payload without its trailing CR LF.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub code: u32,
    pub payload: String,
    /// How this reply was framed (detected).
    pub framing: Framing,
}

impl Frame {
    /// An empty payload or `OK`: an acknowledgement without data.
    pub fn is_ack(&self) -> bool {
        self.payload.is_empty() || self.payload.eq_ignore_ascii_case("OK")
    }
}

/// A reply that cannot be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("reply header announces {0} bytes, more than {MAX_MESSAGE}")]
    TooLong(u32),
    #[error("reply is not ASCII text")]
    NotAscii,
}

fn printable(b: u8) -> bool {
    (0x20..0x7f).contains(&b)
}

/// Whether the bytes present could start a plausible header (code < 65 536, length
/// ≤ 32 768); decided on as few bytes as possible.
fn plausible_header(buf: &[u8]) -> Option<bool> {
    let implausible = buf.get(2).is_some_and(|b| *b != 0)
        || buf.get(3).is_some_and(|b| *b != 0)
        || buf.get(7).is_some_and(|b| *b != 0)
        || buf.get(6).is_some_and(|b| *b > 0x80);
    if implausible {
        return Some(false);
    }
    if buf.len() < 8 {
        return None;
    }
    let len = u32::from_le_bytes([buf[4], buf[5], buf[6], buf[7]]);
    Some(len as usize <= MAX_MESSAGE)
}

fn strip_crlf(mut s: &[u8]) -> &[u8] {
    while let Some((last, rest)) = s.split_last() {
        if *last == b'\n' || *last == b'\r' {
            s = rest;
        } else {
            break;
        }
    }
    s
}

fn text(bytes: &[u8]) -> Result<String, FrameError> {
    match std::str::from_utf8(bytes) {
        Ok(s) if s.is_ascii() => Ok(s.to_string()),
        _ => Err(FrameError::NotAscii),
    }
}

/// Client side: encodes messages (LF appended), decodes replies of either framing.
#[derive(Debug, Clone, Default)]
pub struct ClientCodec {
    pub framing: Framing,
}

impl ClientCodec {
    pub fn new(framing: Framing) -> Self {
        Self { framing }
    }

    /// Which framing the bytes at the head of `buf` are in; `None` until enough are
    /// there to tell.
    fn detect(&self, buf: &[u8]) -> Option<Framing> {
        let first = *buf.first()?;
        if printable(first) {
            match plausible_header(buf) {
                Some(false) => Some(Framing::Line),
                Some(true) => Some(self.framing),
                None if self.framing == Framing::Line => Some(Framing::Line),
                // A line reply shorter than 8 bytes ends in LF: decide on it.
                None if buf.contains(&b'\n') => Some(Framing::Line),
                None => None,
            }
        } else if (first == b'\r' || first == b'\n') && self.framing == Framing::Line {
            Some(Framing::Line)
        } else {
            Some(Framing::Header)
        }
    }
}

impl Decoder for ClientCodec {
    type Item = Result<Frame, FrameError>;
    type Error = std::io::Error;

    fn decode(&mut self, src: &mut BytesMut) -> std::io::Result<Option<Self::Item>> {
        let Some(framing) = self.detect(src) else {
            return Ok(None);
        };
        match framing {
            Framing::Header => {
                if src.len() < 8 {
                    return Ok(None);
                }
                let code = u32::from_le_bytes([src[0], src[1], src[2], src[3]]);
                let len = u32::from_le_bytes([src[4], src[5], src[6], src[7]]);
                if len as usize > MAX_MESSAGE {
                    src.clear();
                    return Ok(Some(Err(FrameError::TooLong(len))));
                }
                if src.len() < 8 + len as usize {
                    src.reserve(8 + len as usize - src.len());
                    return Ok(None);
                }
                src.advance(8);
                let payload = src.split_to(len as usize);
                Ok(Some(text(strip_crlf(&payload)).map(|payload| Frame {
                    code,
                    payload,
                    framing,
                })))
            }
            Framing::Line => {
                let Some(end) = src.iter().position(|b| *b == b'\n') else {
                    if src.len() > MAX_MESSAGE {
                        src.clear();
                        return Ok(Some(Err(FrameError::TooLong(MAX_MESSAGE as u32 + 1))));
                    }
                    return Ok(None);
                };
                let line = src.split_to(end + 1);
                Ok(Some(text(strip_crlf(&line)).map(|payload| Frame {
                    code: 0,
                    payload,
                    framing,
                })))
            }
        }
    }
}

impl Encoder<String> for ClientCodec {
    type Error = std::io::Error;
    fn encode(&mut self, msg: String, dst: &mut BytesMut) -> std::io::Result<()> {
        dst.reserve(msg.len() + 1);
        dst.put_slice(msg.as_bytes());
        dst.put_u8(b'\n');
        Ok(())
    }
}

/// What the simulated controller answers a message with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Answer {
    /// 0 when every unit succeeded.
    pub code: u32,
    /// The answers of the queries that ran, `;`-joined, or `None` for no data.
    pub data: Option<String>,
}

/// Controller side: decodes messages (LF or CR LF terminated; over-long ones are an
/// error item), encodes answers in its framing with its acknowledgement style.
#[derive(Debug, Clone)]
pub struct ServerCodec {
    pub framing: Framing,
    /// The no-data acknowledgement payload: `""` (CR LF) or `"OK"`.
    pub ack: String,
    discarding: bool,
}

impl ServerCodec {
    pub fn new(framing: Framing, ack: impl Into<String>) -> Self {
        Self {
            framing,
            ack: ack.into(),
            discarding: false,
        }
    }
}

/// A message too long for the controller (it is discarded up to its end).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MessageTooLong;

impl Decoder for ServerCodec {
    type Item = Result<String, MessageTooLong>;
    type Error = std::io::Error;

    fn decode(&mut self, src: &mut BytesMut) -> std::io::Result<Option<Self::Item>> {
        loop {
            let Some(end) = src.iter().position(|b| *b == b'\n') else {
                if src.len() > MAX_MESSAGE + 1 {
                    self.discarding = true;
                    src.clear();
                }
                return Ok(None);
            };
            let line = src.split_to(end + 1);
            if std::mem::take(&mut self.discarding) || line.len() > MAX_MESSAGE + 2 {
                return Ok(Some(Err(MessageTooLong)));
            }
            let body = strip_crlf(&line);
            if body.iter().all(u8::is_ascii_whitespace) {
                continue;
            }
            return Ok(Some(Ok(String::from_utf8_lossy(body).into_owned())));
        }
    }
}

impl Encoder<Answer> for ServerCodec {
    type Error = std::io::Error;
    fn encode(&mut self, a: Answer, dst: &mut BytesMut) -> std::io::Result<()> {
        let payload = match &a.data {
            Some(d) => format!("{d}\r\n"),
            None if self.ack.is_empty() => "\r\n".to_string(),
            None => format!("{}\r\n", self.ack),
        };
        if self.framing == Framing::Header {
            dst.put_u32_le(a.code);
            dst.put_u32_le(payload.len() as u32);
        }
        dst.put_slice(payload.as_bytes());
        Ok(())
    }
}

/// Splits a reply payload into its fields (`;`), each trimmed. An acknowledgement has
/// no fields.
pub fn split_reply(payload: &str) -> Vec<String> {
    let p = payload.trim();
    if p.is_empty() || p.eq_ignore_ascii_case("OK") {
        return Vec::new();
    }
    p.split(';').map(|f| f.trim().to_string()).collect()
}

/// Splits one field into its values (`,`, spaces tolerated).
pub fn split_values(field: &str) -> Vec<&str> {
    field.split(',').map(str::trim).collect()
}

/// Parses an NR1/NR2/NR3 number (`12`, `-0.1234`, `1.5E+00`).
pub fn parse_nr(s: &str) -> Option<f64> {
    let s = s.trim();
    let plain = !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_digit() || matches!(b, b'+' | b'-' | b'.' | b'e' | b'E'));
    s.parse::<f64>().ok().filter(|v| plain && v.is_finite())
}

/// A number as the controller prints it (NR2: fixed point, no exponent, no `+`).
pub fn nr2(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$}");
    if s.starts_with('-') && s[1..].bytes().all(|b| b == b'0' || b == b'.') {
        s[1..].to_string()
    } else {
        s
    }
}

/// The per-axis interlock state (`:INT? n`), as the station shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema), schema(as = InterlockState))]
#[serde(rename_all = "lowercase")]
pub enum Interlock {
    Open,
    Closed,
    Fault,
}

impl Interlock {
    /// `Open`, `Close`/`Closed` or `Fault`, compared case-insensitively on the first
    /// three letters (spec decision).
    pub fn parse(s: &str) -> Option<Interlock> {
        let p: String = s
            .trim()
            .chars()
            .take(3)
            .collect::<String>()
            .to_ascii_uppercase();
        match p.as_str() {
            "OPE" => Some(Interlock::Open),
            "CLO" => Some(Interlock::Closed),
            "FAU" => Some(Interlock::Fault),
            _ => None,
        }
    }
}

/// `:MODE?` answer: a letter or a word (`P`/`Position`, `R`/`Rate`, `O`/`Off`, …).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AclMode {
    Off,
    Position,
    Rate,
    Arate,
    Other,
}

impl AclMode {
    pub fn parse(s: &str) -> Option<AclMode> {
        let u = s.trim().to_ascii_uppercase();
        let first = u.chars().next()?;
        Some(match (first, u.as_str()) {
            (_, "ARATE" | "A") => AclMode::Arate,
            ('P', _) => AclMode::Position,
            ('R', _) => AclMode::Rate,
            ('O', _) => AclMode::Off,
            _ => AclMode::Other,
        })
    }
}

/// `:LIM:ABS? n`: the factory ceilings ("limits on limits") of an axis; `low_deg` /
/// `high_deg` only for a limited axis.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema), schema(as = AxisLimits))]
pub struct AxisLimits {
    /// Controller axis number.
    pub axis: u8,
    pub rate_dps: f64,
    pub accel_dps2: f64,
    pub jerk_dps3: f64,
    /// Low end of the travel, deg (null: a continuous axis).
    pub low_deg: Option<f64>,
    /// High end of the travel, deg (null: a continuous axis).
    pub high_deg: Option<f64>,
    /// Over-speed trip, deg/s (when the controller gives one).
    pub vtrip_dps: Option<f64>,
}

impl AxisLimits {
    /// Parses `rate,acc,jerk[,lo,hi,vtrip[,trk]]`.
    pub fn parse(axis: u8, field: &str) -> Result<AxisLimits, String> {
        let v: Vec<Option<f64>> = split_values(field).into_iter().map(parse_nr).collect();
        let num = |i: usize| v.get(i).copied().flatten();
        let bad =
            || format!(":LIM:ABS? {axis} answered {field:?}, not rate,acc,jerk[,lo,hi,vtrip]");
        if v.len() < 3 || v.iter().any(Option::is_none) {
            return Err(bad());
        }
        let (low_deg, high_deg) = match (num(3), num(4)) {
            (Some(lo), Some(hi)) if lo < hi => (Some(lo), Some(hi)),
            (None, None) => (None, None),
            _ => return Err(bad()),
        };
        Ok(AxisLimits {
            axis,
            rate_dps: num(0).ok_or_else(bad)?,
            accel_dps2: num(1).ok_or_else(bad)?,
            jerk_dps3: num(2).ok_or_else(bad)?,
            low_deg,
            high_deg,
            vtrip_dps: num(5),
        })
    }

    pub fn is_continuous(&self) -> bool {
        self.low_deg.is_none()
    }
}

/// AnDYN bits (§4).
pub mod dyn_bits {
    pub const ACC_POS: u32 = 1 << 2;
    pub const ACC_NEG: u32 = 1 << 3;
    pub const RATE_POS: u32 = 1 << 4;
    pub const RATE_NEG: u32 = 1 << 5;
    pub const HIGH_POS: u32 = 1 << 6;
    pub const LOW_POS: u32 = 1 << 7;
    pub const POS_COMPLETE: u32 = 1 << 8;
    pub const RATE_COMPLETE: u32 = 1 << 9;
}

/// AnSTATIC bits (§4).
pub mod static_bits {
    pub const MODE_MASK: u32 = 0xF;
    pub const SERVOED: u32 = 1 << 4;
    pub const NORMAL_UNSERVO: u32 = 1 << 5;
    pub const SW_ABORT: u32 = 1 << 6;
    pub const HW_ABORT: u32 = 1 << 7;
    pub const LATCHED: u32 = 1 << 8;
}

/// SI register bits (§4): per axis n, 2n hardware interlock, 2n+1 software fault.
pub mod si_bits {
    pub fn hardware(axis: u8) -> u32 {
        1 << (2 * u32::from(axis))
    }
    pub fn software(axis: u8) -> u32 {
        1 << (2 * u32::from(axis) + 1)
    }
}

/// STB bits (§4).
pub mod stb_bits {
    pub const SI: u32 = 1 << 0;
    pub const EQ: u32 = 1 << 7;
}

/// The simulator's error codes. Only 215 is documented (TM-9389 §2.2 #76); every
/// other one is invented by this project (the manuals have no code table, spec §8.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AclErrorCode {
    /// invented
    NotRecognized = 100,
    /// invented
    HeaderSeparator = 101,
    /// invented
    ArgumentSyntax = 102,
    /// invented
    AxisOutOfRange = 103,
    /// invented
    AllInQuery = 104,
    /// invented ("PARAMETER OUT OF RANGE" of every §4 command)
    ParameterOutOfRange = 105,
    /// invented
    InterlockFaultLatched = 106,
    /// invented
    MessageTooLong = 107,
    /// documented (TM-9389 §2.2 #76)
    XmlPathNotFound = 215,
    /// invented: SWFAULT.1
    RateTrip = 301,
    /// invented: SWFAULT.2
    TrackingTrip = 302,
    /// invented: AnINTLK.7
    InterlockString = 303,
    /// invented: AnINTLK.9
    MasterInterlock = 304,
}

impl AclErrorCode {
    pub fn code(self) -> u32 {
        self as u32
    }
    pub fn text(self) -> &'static str {
        match self {
            AclErrorCode::NotRecognized => "command not recognized",
            AclErrorCode::HeaderSeparator => "header separator error",
            AclErrorCode::ArgumentSyntax => "argument syntax error",
            AclErrorCode::AxisOutOfRange => "axis out of range",
            AclErrorCode::AllInQuery => "ALL not allowed in a query",
            AclErrorCode::ParameterOutOfRange => "PARAMETER OUT OF RANGE",
            AclErrorCode::InterlockFaultLatched => "interlock fault latched, INT:RES first",
            AclErrorCode::MessageTooLong => "message longer than 32768 characters",
            AclErrorCode::XmlPathNotFound => "XML Path Not Found",
            AclErrorCode::RateTrip => "rate trip",
            AclErrorCode::TrackingTrip => "tracking-error trip",
            AclErrorCode::InterlockString => "interlock string INTLK1 open, hardware abort",
            AclErrorCode::MasterInterlock => "master interlock open, hardware abort",
        }
    }
}

/// A unit the controller refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnitError {
    pub code: AclErrorCode,
    pub detail: String,
}

impl UnitError {
    pub fn new(code: AclErrorCode, detail: impl Into<String>) -> Self {
        Self {
            code,
            detail: detail.into(),
        }
    }

    /// The QERROR entry: `code:text (detail)`.
    pub fn entry(&self) -> String {
        if self.detail.is_empty() {
            format!("{}:{}", self.code.code(), self.code.text())
        } else {
            format!(
                "{}:{} ({})",
                self.code.code(),
                self.code.text(),
                self.detail
            )
        }
    }
}

/// One mnemonic of the command tree: its long form (`DEMand`) and children.
struct Mn {
    long: &'static str,
    kids: &'static [Mn],
}

const fn mn(long: &'static str, kids: &'static [Mn]) -> Mn {
    Mn { long, kids }
}

static TREE: &[Mn] = &[
    mn("QUERy", &[mn("SYSTem", &[]), mn("ERRor", &[])]),
    mn(
        "STATus",
        &[
            mn("STB", &[]),
            mn("CSR", &[]),
            mn("ESR", &[]),
            mn("MSG", &[]),
            mn("MSGCLR", &[]),
        ],
    ),
    mn(
        "INTerlock",
        &[mn("RESet", &[]), mn("CLOSe", &[]), mn("OPEN", &[])],
    ),
    mn(
        "MODE",
        &[
            mn("POSition", &[]),
            mn("RATE", &[]),
            mn("ARATe", &[]),
            mn("OFF", &[]),
        ],
    ),
    mn(
        "DEMand",
        &[
            mn("POSition", &[]),
            mn("DELTaposition", &[]),
            mn("RATE", &[]),
        ],
    ),
    mn(
        "LIMit",
        &[
            mn("RATE", &[]),
            mn("ACCeleration", &[]),
            mn("HPOSition", &[]),
            mn("LPOSition", &[]),
            mn("VTRip", &[]),
            mn("GLOBal", &[]),
            mn("ABSolute", &[]),
        ],
    ),
    mn(
        "READ",
        &[
            mn("POSition", &[]),
            mn("RATE", &[]),
            mn("ACCeleration", &[]),
            mn("VARiable", &[]),
            mn("VECtor", &[]),
        ],
    ),
    mn("UTILity", &[mn("FORMat", &[]), mn("LOCKout", &[])]),
    mn(
        "CONFigure",
        &[mn("SCALing", &[]), mn("OPTical", &[mn("HOME", &[])])],
    ),
];

/// Legacy resolutions of ambiguous prefixes (§2.1): (parent short form, token, child).
const LEGACY: &[(&str, &str, &str)] = &[("READ", "V", "VEC")];

fn short_of(long: &str) -> String {
    long.chars().filter(char::is_ascii_uppercase).collect()
}

fn resolve<'a>(level: &'a [Mn], parent: &str, token: &str) -> Result<&'a Mn, UnitError> {
    let t = token.to_ascii_uppercase();
    if t.is_empty() || !t.bytes().all(|b| b.is_ascii_alphanumeric()) {
        return Err(UnitError::new(
            AclErrorCode::NotRecognized,
            format!("mnemonic {token:?}"),
        ));
    }
    if let Some(m) = level.iter().find(|m| short_of(m.long) == t) {
        return Ok(m);
    }
    let hits: Vec<&Mn> = level
        .iter()
        .filter(|m| m.long.to_ascii_uppercase().starts_with(&t))
        .collect();
    match hits[..] {
        [one] => Ok(one),
        [] => Err(UnitError::new(
            AclErrorCode::NotRecognized,
            format!("mnemonic {token:?}"),
        )),
        _ => LEGACY
            .iter()
            .find(|(p, k, _)| *p == parent && *k == t)
            .and_then(|(_, _, c)| level.iter().find(|m| short_of(m.long) == *c))
            .ok_or_else(|| {
                UnitError::new(
                    AclErrorCode::NotRecognized,
                    format!("mnemonic {token:?} is ambiguous"),
                )
            }),
    }
}

/// One message unit, resolved: the canonical short forms of its header (`["DEM",
/// "POS"]`, or `["*IDN"]` for a common command), whether it is a query, its arguments.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Unit {
    pub path: Vec<String>,
    pub query: bool,
    pub args: Vec<String>,
}

impl Unit {
    /// The header as `A:B`, for matching.
    pub fn header(&self) -> String {
        self.path.join(":")
    }
}

/// Splits at `sep` outside double quotes (`\"` embeds one); `Err` on an unbalanced quote.
fn split_outside_quotes(s: &str, sep: char) -> Result<Vec<&str>, ()> {
    let mut out = Vec::new();
    let mut start = 0;
    let mut quoted = false;
    let mut escaped = false;
    for (i, c) in s.char_indices() {
        if escaped {
            escaped = false;
            continue;
        }
        match c {
            '\\' if quoted => escaped = true,
            '"' => quoted = !quoted,
            c if c == sep && !quoted => {
                out.push(&s[start..i]);
                start = i + c.len_utf8();
            }
            _ => {}
        }
    }
    if quoted {
        return Err(());
    }
    out.push(&s[start..]);
    Ok(out)
}

/// Parses a whole message into its units, in order. Parsing stops at the first unit
/// in error: the units before it are returned with that error (they still run).
pub fn parse_message(msg: &str) -> (Vec<Unit>, Option<UnitError>) {
    let mut units = Vec::new();
    let pieces = match split_outside_quotes(msg.trim_end_matches(['\r', '\n']), ';') {
        Ok(p) => p,
        Err(()) => {
            return (
                units,
                Some(UnitError::new(
                    AclErrorCode::ArgumentSyntax,
                    "unbalanced quote",
                )),
            );
        }
    };
    // The node the next relative unit resolves under (a path of short forms).
    let mut node: Vec<String> = Vec::new();
    for (i, piece) in pieces.iter().enumerate() {
        let piece = piece.trim_start();
        let (header, args) = match piece.split_once(' ') {
            Some((h, a)) => (h, Some(a)),
            None => (piece.trim_end(), None),
        };
        if header.is_empty() {
            return (
                units,
                Some(UnitError::new(AclErrorCode::HeaderSeparator, "empty unit")),
            );
        }
        let args = match args.map(|a| split_outside_quotes(a.trim(), ',')) {
            None => Vec::new(),
            Some(Ok(v)) => v.into_iter().map(|a| a.trim().to_string()).collect(),
            Some(Err(())) => {
                return (
                    units,
                    Some(UnitError::new(
                        AclErrorCode::ArgumentSyntax,
                        "unbalanced quote",
                    )),
                );
            }
        };
        if args.iter().any(String::is_empty) {
            return (
                units,
                Some(UnitError::new(
                    AclErrorCode::ArgumentSyntax,
                    "empty argument",
                )),
            );
        }
        let (body, query) = match header.strip_suffix('?') {
            Some(b) => (b, true),
            None => (header, false),
        };
        if let Some(common) = body.strip_prefix('*') {
            units.push(Unit {
                path: vec![format!("*{}", common.to_ascii_uppercase())],
                query,
                args,
            });
            continue;
        }
        let (absolute, body) = match body.strip_prefix(':') {
            Some(b) => (true, b),
            None => (i == 0, body),
        };
        let mut path: Vec<String> = if absolute { Vec::new() } else { node.clone() };
        // Walk down from the node to where this unit starts.
        let mut level: &[Mn] = TREE;
        for p in &path {
            level = level
                .iter()
                .find(|m| short_of(m.long) == *p)
                .map_or(&[][..], |m| m.kids);
        }
        for token in body.split(':') {
            let parent = path.last().cloned().unwrap_or_default();
            match resolve(level, &parent, token) {
                Ok(m) => {
                    path.push(short_of(m.long));
                    level = m.kids;
                }
                Err(e) => return (units, Some(e)),
            }
        }
        let query = query || path.first().is_some_and(|p| p == "READ");
        node = path[..path.len() - 1].to_vec();
        units.push(Unit { path, query, args });
    }
    (units, None)
}

/// A message the client builds: units in order, each known to be a query or not.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Message {
    units: Vec<(String, bool)>,
}

impl Message {
    pub fn new() -> Self {
        Self::default()
    }

    /// A command unit (no answer).
    pub fn cmd(mut self, unit: impl Into<String>) -> Self {
        self.units.push((unit.into(), false));
        self
    }

    /// A query unit (one answer field).
    pub fn query(mut self, unit: impl Into<String>) -> Self {
        self.units.push((unit.into(), true));
        self
    }

    /// Number of answer fields expected.
    pub fn queries(&self) -> usize {
        self.units.iter().filter(|(_, q)| *q).count()
    }

    pub fn is_empty(&self) -> bool {
        self.units.is_empty()
    }
}

impl fmt::Display for Message {
    /// The units `;`-joined; each unit is written as given (absolute units start
    /// with `:`, relative ones resolve under the previous unit's node).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, (u, _)) in self.units.iter().enumerate() {
            if i > 0 {
                f.write_str(";")?;
            }
            f.write_str(u)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paths(msg: &str) -> Vec<String> {
        let (units, err) = parse_message(msg);
        assert_eq!(err, None, "{msg}");
        units
            .iter()
            .map(|u| format!("{}{}", u.header(), if u.query { "?" } else { "" }))
            .collect()
    }

    #[test]
    fn worked_sequence_headers_resolve() {
        assert_eq!(paths("*IDN?"), ["*IDN?"]);
        assert_eq!(paths(":QUERY:SYSTEM?"), ["QUER:SYST?"]);
        assert_eq!(paths(":UTIL:FORM?"), ["UTIL:FORM?"]);
        assert_eq!(paths(":STAT:MSG? QERROR,ALL"), ["STAT:MSG?"]);
        assert_eq!(
            paths(":LIM:RATE P,1,10;ACC P,1,20;RATE P,2,10;ACC P,2,20"),
            ["LIM:RATE", "LIM:ACC", "LIM:RATE", "LIM:ACC"]
        );
        assert_eq!(
            paths(":DEM:POS 1,0;POS 2,0;POS 3,0;:MODE:POS 1;POS 2;POS 3"),
            [
                "DEM:POS", "DEM:POS", "DEM:POS", "MODE:POS", "MODE:POS", "MODE:POS"
            ]
        );
        assert_eq!(
            paths(":READ:POS? 2;RATE? 2;:STAT:CSR? A2DYN"),
            ["READ:POS?", "READ:RATE?", "STAT:CSR?"]
        );
        assert_eq!(paths(":INT? 1;:INT? 2;:INT? 3"), ["INT?", "INT?", "INT?"]);
        assert_eq!(
            paths(":MODE:OFF ALL;:INT:OPEN ALL"),
            ["MODE:OFF", "INT:OPEN"]
        );
        assert_eq!(
            paths(":DEM:RATE 1,0;:MODE:RATE 1"),
            ["DEM:RATE", "MODE:RATE"]
        );
        // Long, short and prefix forms, any case; READ's `?` is optional.
        assert_eq!(
            paths(":Demand:Position 1,5;:dem:pos 1,5;:D:P 1,5"),
            ["DEM:POS", "DEM:POS", "DEM:POS"]
        );
        assert_eq!(paths(":READ:POS 1"), ["READ:POS?"]);
        // Legacy: R:V is READ:VECtor, R:VA is READ:VARiable.
        assert_eq!(paths(":R:V?;:r:va? 1082"), ["READ:VEC?", "READ:VAR?"]);
        assert_eq!(
            paths(":LIM:HPOS P,2,170;VTR P,2,250"),
            ["LIM:HPOS", "LIM:VTR"]
        );
    }

    #[test]
    fn parse_errors_of_section_5() {
        for (msg, done, code) in [
            (":DEM:POSN 1,5", 0, AclErrorCode::NotRecognized),
            (":DEM:POS,1,5", 0, AclErrorCode::NotRecognized),
            (":INT? 1;:FOO 2", 1, AclErrorCode::NotRecognized),
            (":LIM:A P,1,2", 0, AclErrorCode::NotRecognized),
            (":UTIL:LOCK \"ON", 0, AclErrorCode::ArgumentSyntax),
            (":INT? 1;;:INT? 2", 1, AclErrorCode::HeaderSeparator),
        ] {
            let (units, err) = parse_message(msg);
            assert_eq!(units.len(), done, "{msg}");
            assert_eq!(err.map(|e| e.code), Some(code), "{msg}");
        }
        // `;` where `:` belongs: `:DEM` parses (and fails when run, not a command);
        // `POS 1,5` then resolves under the root, where there is no POS.
        let (units, err) = parse_message(":DEM;POS 1,5");
        assert_eq!(units.len(), 1);
        assert_eq!(err.map(|e| e.code), Some(AclErrorCode::NotRecognized));
        // Quoted strings keep their separators.
        let (units, err) = parse_message(":UTIL:LOCK \"a;b,\\\"c\",x");
        assert_eq!(err, None);
        assert_eq!(units[0].args, ["\"a;b,\\\"c\"", "x"]);
    }

    fn frames(framing: Framing, bytes: &[u8]) -> Vec<Frame> {
        let mut c = ClientCodec::new(framing);
        let mut buf = BytesMut::from(bytes);
        let mut out = Vec::new();
        while let Some(f) = c.decode(&mut buf).unwrap() {
            out.push(f.unwrap());
        }
        assert!(buf.is_empty(), "left over: {buf:?}");
        out
    }

    fn header(code: u32, payload: &str) -> Vec<u8> {
        let mut v = code.to_le_bytes().to_vec();
        v.extend((payload.len() as u32).to_le_bytes());
        v.extend(payload.as_bytes());
        v
    }

    #[test]
    fn both_framings_decode_and_are_detected() {
        let idn = "Acutronic R&D USA,Acutrol3000,0,A8800-001-01.000-a\r\n";
        let mut bytes = header(0, idn);
        bytes.extend(header(0, "\r\n"));
        bytes.extend(header(215, ""));
        bytes.extend(header(0, "Open;Open;Open\r\n"));
        for configured in [Framing::Header, Framing::Line] {
            let f = frames(configured, &bytes);
            assert_eq!(f.len(), 4, "{configured}");
            assert_eq!(f[0].payload, idn.trim_end());
            assert!(f[1].is_ack() && f[1].code == 0);
            assert_eq!(f[2].code, 215);
            assert_eq!(split_reply(&f[3].payload), ["Open", "Open", "Open"]);
            assert!(f.iter().all(|f| f.framing == Framing::Header));
        }
        let lines = b"Acutronic R&D USA,Acutrol3000,0,X\r\nOK\r\n0\r\n2.5001;9.9987;4\r\n";
        for configured in [Framing::Header, Framing::Line] {
            let f = frames(configured, lines);
            assert_eq!(f.len(), 4, "{configured}");
            assert!(f.iter().all(|f| f.framing == Framing::Line && f.code == 0));
            assert!(f[1].is_ack());
            assert_eq!(f[2].payload, "0");
            assert_eq!(split_reply(&f[3].payload), ["2.5001", "9.9987", "4"]);
        }
        // A bare CR LF acknowledgement is a line only when line framing is configured.
        assert!(frames(Framing::Line, b"\r\n")[0].is_ack());
        // Split into single bytes, a header still decodes.
        let mut c = ClientCodec::new(Framing::Header);
        let mut buf = BytesMut::new();
        let mut got = None;
        for b in header(0, "3,1,2,3\r\n") {
            buf.put_u8(b);
            if let Some(f) = c.decode(&mut buf).unwrap() {
                got = Some(f.unwrap());
            }
        }
        assert_eq!(got.unwrap().payload, "3,1,2,3");
    }

    #[test]
    fn limits_numbers_and_vocabularies() {
        let l = AxisLimits::parse(2, "200.0000,500.0000,5000.0000,-170.0000,170.0000,250.0000")
            .unwrap();
        assert_eq!(
            (l.low_deg, l.high_deg, l.vtrip_dps),
            (Some(-170.0), Some(170.0), Some(250.0))
        );
        assert!(
            AxisLimits::parse(1, "400, 800, 5000")
                .unwrap()
                .is_continuous()
        );
        assert!(AxisLimits::parse(1, "400,x,5000").is_err());
        assert_eq!(parse_nr("1.5E+00"), Some(1.5));
        assert_eq!(parse_nr("-0.1234"), Some(-0.1234));
        assert_eq!(parse_nr("inf"), None);
        assert_eq!(nr2(-0.000001, 5), "0.00000");
        assert_eq!(nr2(29.99994, 4), "29.9999");
        for (s, i) in [
            ("Open", Interlock::Open),
            ("Close", Interlock::Closed),
            ("CLOSED", Interlock::Closed),
            ("fault", Interlock::Fault),
        ] {
            assert_eq!(Interlock::parse(s), Some(i));
        }
        for (s, m) in [
            ("P", AclMode::Position),
            ("Position", AclMode::Position),
            ("R", AclMode::Rate),
            ("Off", AclMode::Off),
            ("O", AclMode::Off),
        ] {
            assert_eq!(AclMode::parse(s), Some(m));
        }
    }
}
