//! VectorNav `$VNIMU` ASCII lines (`imu-formats.md` §2).
//!
//! `$VNIMU,magX,magY,magZ,accX,accY,accZ,gyrX,gyrY,gyrZ,temp,pres*CS\r\n`, with `CS` the
//! XOR of the bytes between `$` and `*` as two hex digits (either case accepted; the
//! encoder writes uppercase). Decoding rules of [`VnimuDecoder`]:
//! - Bytes before a `$` are discarded ([`ImuEvent::Discarded`]); a line is ended by LF
//!   (a CR before it is dropped). A `$` before the line's end means the line was cut:
//!   the cut part is rejected as `parse` and decoding resumes at the new `$`. A line
//!   longer than [`MAX_LINE`] bytes is rejected as `parse`.
//! - Bad checksum → rejected `checksum`; no or malformed checksum, wrong field count, or
//!   a number that does not parse as a finite float → rejected `parse`.
//! - `$VNERR,<nn>` is logged (tracing warn) and reported as a device error; any other
//!   well-formed line (`$VNYMR`, …) is skipped.
//! - No sequence counter: the sample index advances by one per accepted `$VNIMU` line,
//!   so lost or rejected lines cannot be counted into the clock.

use std::fmt::Write as _;

use bytes::{Buf, BytesMut};

use super::{ImuEvent, RejectReason, Sample};

/// Longest line accepted, bytes including `$`, `*CS` and CRLF.
pub const MAX_LINE: usize = 512;

/// XOR of the bytes (the VectorNav 8-bit checksum of the text between `$` and `*`).
pub fn checksum(body: &[u8]) -> u8 {
    body.iter().fold(0, |a, b| a ^ b)
}

/// Appends `$<body>*CS\r\n` to `dst`, with the checksum in uppercase hex.
pub fn write_sentence(body: &str, dst: &mut BytesMut) {
    let cs = checksum(body.as_bytes());
    dst.reserve(body.len() + 6);
    dst.extend_from_slice(b"$");
    dst.extend_from_slice(body.as_bytes());
    dst.extend_from_slice(format!("*{cs:02X}\r\n").as_bytes());
}

/// Encodes one sample as a `$VNIMU` line. The simulator has no magnetometer or barometer:
/// magnetic field is written as 0 gauss and pressure as 101.325 kPa. Accelerations and
/// rates carry enough digits (1e-6 m/s², 1e-8 rad/s) not to limit a calibration.
pub fn encode_line(sample: &Sample, dst: &mut BytesMut) {
    let mut body = String::with_capacity(128);
    body.push_str("VNIMU,+0.0000,+0.0000,+0.0000");
    for a in sample.accel_mps2 {
        let _ = write!(body, ",{a:+.6}");
    }
    for w in sample.gyro_radps {
        let _ = write!(body, ",{w:+.8}");
    }
    let _ = write!(body, ",{:+.2},+101.325", sample.temperature_c);
    write_sentence(&body, dst);
}

fn hex_digit(b: u8) -> Option<u8> {
    match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'a'..=b'f' => Some(b - b'a' + 10),
        b'A'..=b'F' => Some(b - b'A' + 10),
        _ => None,
    }
}

/// Decoder for `$VN…` lines with the sample clock (see module docs).
#[derive(Debug, Clone, Default)]
pub struct VnimuDecoder {
    next_index: u64,
}

fn rejected(reason: RejectReason, detail: String) -> ImuEvent {
    ImuEvent::Rejected {
        reason,
        lost: 0,
        detail,
    }
}

impl VnimuDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Index the next accepted `$VNIMU` line gets.
    pub fn next_index(&self) -> u64 {
        self.next_index
    }

    /// Decodes one complete line (starting with `$`, without CR/LF).
    pub fn line(&mut self, line: &[u8]) -> ImuEvent {
        let shown = || String::from_utf8_lossy(&line[..line.len().min(80)]).into_owned();
        let Some(star) = line.iter().rposition(|&b| b == b'*') else {
            return rejected(RejectReason::Parse, format!("no '*' checksum: {}", shown()));
        };
        let cs = &line[star + 1..];
        let want = match cs {
            [h, l] => match (hex_digit(*h), hex_digit(*l)) {
                (Some(h), Some(l)) => h << 4 | l,
                _ => {
                    return rejected(
                        RejectReason::Parse,
                        format!("checksum is not two hex digits: {}", shown()),
                    );
                }
            },
            _ => {
                return rejected(
                    RejectReason::Parse,
                    format!("checksum is not two hex digits: {}", shown()),
                );
            }
        };
        let body = &line[1..star];
        let got = checksum(body);
        if got != want {
            return rejected(
                RejectReason::Checksum,
                format!("checksum {want:02X} but bytes give {got:02X}: {}", shown()),
            );
        }
        let Ok(body) = std::str::from_utf8(body) else {
            return rejected(RejectReason::Parse, format!("not text: {}", shown()));
        };
        let mut fields = body.split(',');
        let name = fields.next().unwrap_or("");
        match name {
            "VNIMU" => {
                let mut v = [0.0f64; 11];
                let mut n = 0;
                for (i, f) in fields.enumerate() {
                    if i >= v.len() {
                        n = i + 1;
                        break;
                    }
                    match f.trim().parse::<f64>() {
                        Ok(x) if x.is_finite() => v[i] = x,
                        _ => {
                            return rejected(
                                RejectReason::Parse,
                                format!("field {} is not a finite number ({f:?})", i + 1),
                            );
                        }
                    }
                    n = i + 1;
                }
                if n != v.len() {
                    return rejected(
                        RejectReason::Parse,
                        format!(
                            "$VNIMU needs 11 numbers, line has {}",
                            body.split(',').count() - 1
                        ),
                    );
                }
                let index = self.next_index;
                self.next_index += 1;
                ImuEvent::Sample {
                    sample: Sample {
                        index,
                        accel_mps2: [v[3], v[4], v[5]],
                        gyro_radps: [v[6], v[7], v[8]],
                        temperature_c: v[9],
                    },
                    lost: 0,
                }
            }
            "VNERR" => {
                let text = fields.collect::<Vec<_>>().join(",");
                let code = text.trim().parse::<u32>().ok();
                tracing::warn!(code = ?code, text = %text, "IMU reports $VNERR");
                ImuEvent::DeviceError { code, text }
            }
            _ => ImuEvent::Skipped {
                what: if name.starts_with("VN") {
                    "vectornav message"
                } else {
                    "other sentence"
                },
            },
        }
    }
}

impl tokio_util::codec::Decoder for VnimuDecoder {
    type Item = ImuEvent;
    type Error = std::io::Error;

    fn decode(&mut self, src: &mut BytesMut) -> Result<Option<ImuEvent>, std::io::Error> {
        if src.is_empty() {
            return Ok(None);
        }
        let Some(start) = src.iter().position(|&b| b == b'$') else {
            let n = src.len();
            src.clear();
            return Ok(Some(ImuEvent::Discarded { bytes: n }));
        };
        if start > 0 {
            src.advance(start);
            return Ok(Some(ImuEvent::Discarded { bytes: start }));
        }
        let end = src[1..]
            .iter()
            .position(|&b| b == b'\n' || b == b'$')
            .map(|p| p + 1);
        match end {
            Some(e) if src[e] == b'$' => {
                let cut = src.split_to(e);
                Ok(Some(rejected(
                    RejectReason::Parse,
                    format!(
                        "line cut short by a new '$': {}",
                        String::from_utf8_lossy(&cut[..cut.len().min(80)])
                    ),
                )))
            }
            Some(e) => {
                let raw = src.split_to(e + 1);
                let mut line = &raw[..e];
                if let [rest @ .., b'\r'] = line {
                    line = rest;
                }
                Ok(Some(self.line(line)))
            }
            None if src.len() > MAX_LINE => {
                let n = src.len();
                src.clear();
                Ok(Some(rejected(
                    RejectReason::Parse,
                    format!("no line end within {n} bytes (limit {MAX_LINE})"),
                )))
            }
            None => {
                src.reserve(MAX_LINE);
                Ok(None)
            }
        }
    }

    fn decode_eof(&mut self, src: &mut BytesMut) -> Result<Option<ImuEvent>, std::io::Error> {
        if let Some(ev) = self.decode(src)? {
            return Ok(Some(ev));
        }
        if src.is_empty() {
            return Ok(None);
        }
        let n = src.len();
        src.clear();
        Ok(Some(rejected(
            RejectReason::Parse,
            format!("stream ended inside a line ({n} bytes)"),
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vnymr_manual_checksum_example() {
        let line = "$VNYMR,-078.104,+005.642,+023.096,+00.0125,+00.1252,-00.1042,+00.878,-03.762,-08.854,-00.010387,-00.028062,-00.061305*68";
        let star = line.find('*').unwrap();
        assert_eq!(checksum(&line.as_bytes()[1..star]), 0x68);
        // A valid non-IMU message is skipped, not rejected.
        let mut d = VnimuDecoder::new();
        assert_eq!(
            d.line(line.as_bytes()),
            ImuEvent::Skipped {
                what: "vectornav message"
            }
        );
    }
}
