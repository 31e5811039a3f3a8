//! KVH 1750/1775 Format A: 36-byte big-endian frames with a CRC-32/MPEG-2
//! (`imu-formats.md` §1).
//!
//! Decoding rules (what [`KvhDecoder`] does, byte for byte):
//! - Frames start with `FE 81 FF 55`. Bytes that do not begin a known header are
//!   discarded (reported as [`ImuEvent::Discarded`]) until one does; after a bad CRC only
//!   the 4 header bytes are consumed and the search restarts right after them, so a
//!   truncated frame followed by a good one loses only the truncated one.
//! - Format B (`FE 81 FF 56`), Format C (`FE 81 FF 57`) and built-in-test
//!   (`FE 81 00 AA`) messages are skipped, not errors: their header is counted
//!   ([`ImuEvent::Skipped`]) and everything up to the next known header is the skipped
//!   message's body (not counted as discarded). Their lengths are not needed.
//! - The status byte's six sensor-valid bits (0–2 gyro, 4–6 accel) must all be set; a
//!   frame with any of them clear is rejected as `invalid` (its values are not used, but
//!   its CRC-checked sequence number still advances the sample clock). Bits 3 and 7 are
//!   ignored.
//! - Sample clock: the first CRC-valid frame has index 0; each later one advances the
//!   index by its sequence step mod 128, so a jump other than +1 counts `step − 1` lost
//!   samples (a repeated sequence number counts as 127 lost: gaps of 128 or more alias).

use bytes::{Buf, BytesMut};
use crc::{CRC_32_MPEG_2, Crc};

use super::{GyroWords, ImuEvent, RejectReason, Sample};
use crate::sim::kinematics::STANDARD_GRAVITY;

/// Length of a Format A frame.
pub const FRAME_LEN: usize = 36;
/// Format A header.
pub const HEADER_A: [u8; 4] = [0xFE, 0x81, 0xFF, 0x55];
/// Format B header (skipped).
pub const HEADER_B: [u8; 4] = [0xFE, 0x81, 0xFF, 0x56];
/// Format C header (skipped).
pub const HEADER_C: [u8; 4] = [0xFE, 0x81, 0xFF, 0x57];
/// Built-in-test message header (skipped).
pub const HEADER_BIT: [u8; 4] = [0xFE, 0x81, 0x00, 0xAA];
/// All six sensor-valid bits of the status byte.
pub const STATUS_ALL_VALID: u8 = 0x77;

const HEADERS: [([u8; 4], Option<&str>); 4] = [
    (HEADER_A, None),
    (HEADER_B, Some("kvh format B")),
    (HEADER_C, Some("kvh format C")),
    (HEADER_BIT, Some("kvh built-in test")),
];

/// CRC-32/MPEG-2: poly 0x04C11DB7, init 0xFFFFFFFF, no reflection, no final XOR.
pub static CRC32_MPEG2: Crc<u32> = Crc::<u32>::new(&CRC_32_MPEG_2);

/// The raw fields of one Format A frame, as on the wire.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KvhFrame {
    /// Gyro words X, Y, Z: delta angle (rad) or rate (rad/s), see [`GyroWords`].
    pub gyro: [f32; 3],
    /// Accelerations X, Y, Z in g.
    pub accel_g: [f32; 3],
    pub status: u8,
    /// 0–127.
    pub seq: u8,
    pub temperature_c: i16,
}

impl KvhFrame {
    /// The frame's 36 bytes, CRC included.
    pub fn to_bytes(&self) -> [u8; FRAME_LEN] {
        let mut b = [0u8; FRAME_LEN];
        b[0..4].copy_from_slice(&HEADER_A);
        for k in 0..3 {
            b[4 + 4 * k..8 + 4 * k].copy_from_slice(&self.gyro[k].to_be_bytes());
            b[16 + 4 * k..20 + 4 * k].copy_from_slice(&self.accel_g[k].to_be_bytes());
        }
        b[28] = self.status;
        b[29] = self.seq;
        b[30..32].copy_from_slice(&self.temperature_c.to_be_bytes());
        let crc = CRC32_MPEG2.checksum(&b[0..32]);
        b[32..36].copy_from_slice(&crc.to_be_bytes());
        b
    }

    /// Parses a frame, checking header and CRC. `Err` carries the reason and a message.
    pub fn parse(b: &[u8; FRAME_LEN]) -> Result<KvhFrame, (RejectReason, String)> {
        if b[0..4] != HEADER_A {
            return Err((
                RejectReason::Parse,
                format!("not a Format A header: {:02X?}", &b[0..4]),
            ));
        }
        let want = u32::from_be_bytes([b[32], b[33], b[34], b[35]]);
        let got = CRC32_MPEG2.checksum(&b[0..32]);
        if want != got {
            return Err((
                RejectReason::Crc,
                format!("CRC mismatch: frame says {want:08X}, bytes give {got:08X}"),
            ));
        }
        let f = |o: usize| f32::from_be_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        Ok(KvhFrame {
            gyro: [f(4), f(8), f(12)],
            accel_g: [f(16), f(20), f(24)],
            status: b[28],
            seq: b[29],
            temperature_c: i16::from_be_bytes([b[30], b[31]]),
        })
    }

    /// True if all six sensor-valid status bits are set.
    pub fn all_valid(&self) -> bool {
        self.status & STATUS_ALL_VALID == STATUS_ALL_VALID
    }

    /// Converts to SI: accel g → m/s², gyro words → rad/s (delta angle × `rate_hz`).
    pub fn to_sample(&self, index: u64, gyro: GyroWords, rate_hz: f64) -> Sample {
        let gk = match gyro {
            GyroWords::Delta => rate_hz,
            GyroWords::Rate => 1.0,
        };
        Sample {
            index,
            accel_mps2: self.accel_g.map(|a| f64::from(a) * STANDARD_GRAVITY),
            gyro_radps: self.gyro.map(|w| f64::from(w) * gk),
            temperature_c: f64::from(self.temperature_c),
        }
    }
}

/// Encodes a sample as a Format A frame with all sensors valid and sequence `seq` (taken
/// mod 128). Accel m/s² → g, gyro rad/s → delta angle (÷ `rate_hz`) or rate, temperature
/// rounded (and saturated) to whole °C.
pub fn encode_frame(sample: &Sample, seq: u8, gyro: GyroWords, rate_hz: f64) -> [u8; FRAME_LEN] {
    let gk = match gyro {
        GyroWords::Delta => 1.0 / rate_hz,
        GyroWords::Rate => 1.0,
    };
    KvhFrame {
        gyro: sample.gyro_radps.map(|w| (w * gk) as f32),
        accel_g: sample.accel_mps2.map(|a| (a / STANDARD_GRAVITY) as f32),
        status: STATUS_ALL_VALID,
        seq: seq % 128,
        temperature_c: sample.temperature_c.round() as i16,
    }
    .to_bytes()
}

enum Found {
    /// A complete known header at the position; `None` = Format A, `Some(name)` skipped.
    Header(usize, Option<&'static str>),
    /// The buffer ends with a possible header prefix at the position.
    Partial(usize),
    Nothing,
}

fn find_header(buf: &[u8]) -> Found {
    let mut from = 0;
    while let Some(p) = buf[from..].iter().position(|&b| b == 0xFE) {
        let i = from + p;
        let rest = &buf[i..];
        if rest.len() >= 4 {
            if let Some((_, kind)) = HEADERS.iter().find(|(h, _)| rest[..4] == h[..]) {
                return Found::Header(i, *kind);
            }
        } else if HEADERS.iter().any(|(h, _)| h.starts_with(rest)) {
            return Found::Partial(i);
        }
        from = i + 1;
    }
    Found::Nothing
}

/// Format A decoder with header resync and the sample clock (see module docs).
#[derive(Debug, Clone)]
pub struct KvhDecoder {
    gyro: GyroWords,
    rate_hz: f64,
    last_seq: Option<u8>,
    next_index: u64,
    /// Inside the body of a skipped (Format B/C/BIT) message.
    skipping: bool,
}

impl KvhDecoder {
    /// # Panics
    /// If `rate_hz` is not positive and finite (it scales delta-angle words).
    pub fn new(gyro: GyroWords, rate_hz: f64) -> Self {
        assert!(
            rate_hz.is_finite() && rate_hz > 0.0,
            "rate_hz must be positive and finite, got {rate_hz}"
        );
        Self {
            gyro,
            rate_hz,
            last_seq: None,
            next_index: 0,
            skipping: false,
        }
    }

    /// Index the next frame gets if its sequence number follows on.
    pub fn next_index(&self) -> u64 {
        self.next_index
    }

    /// Places a CRC-valid frame on the sample clock: (index, lost before it).
    fn clock(&mut self, seq: u8) -> (u64, u64) {
        let lost = match self.last_seq {
            None => 0,
            Some(last) => u64::from(seq.wrapping_sub(last).wrapping_sub(1) % 128),
        };
        let index = self.next_index + lost;
        self.next_index = index + 1;
        self.last_seq = Some(seq % 128);
        (index, lost)
    }

    fn frame(&mut self, src: &mut BytesMut) -> ImuEvent {
        let bytes: &[u8; FRAME_LEN] = src[..FRAME_LEN].try_into().expect("length checked");
        match KvhFrame::parse(bytes) {
            Ok(frame) => {
                src.advance(FRAME_LEN);
                let (index, lost) = self.clock(frame.seq);
                if frame.all_valid() {
                    ImuEvent::Sample {
                        sample: frame.to_sample(index, self.gyro, self.rate_hz),
                        lost,
                    }
                } else {
                    ImuEvent::Rejected {
                        reason: RejectReason::Invalid,
                        lost,
                        detail: format!(
                            "status 0x{:02X}: sensor-valid bits clear (seq {})",
                            frame.status, frame.seq
                        ),
                    }
                }
            }
            Err((reason, detail)) => {
                // Consume only the header: the next frame may start inside these 36 bytes.
                src.advance(HEADER_A.len());
                ImuEvent::Rejected {
                    reason,
                    lost: 0,
                    detail,
                }
            }
        }
    }
}

impl tokio_util::codec::Decoder for KvhDecoder {
    type Item = ImuEvent;
    type Error = std::io::Error;

    fn decode(&mut self, src: &mut BytesMut) -> Result<Option<ImuEvent>, std::io::Error> {
        loop {
            // Fast path: in sync, a whole Format A frame at the front.
            if src.len() >= FRAME_LEN && src[..4] == HEADER_A {
                self.skipping = false;
                return Ok(Some(self.frame(src)));
            }
            match find_header(src) {
                Found::Header(0, None) => {
                    self.skipping = false;
                    src.reserve(FRAME_LEN);
                    return Ok(None);
                }
                Found::Header(0, Some(what)) => {
                    src.advance(4);
                    self.skipping = true;
                    return Ok(Some(ImuEvent::Skipped { what }));
                }
                Found::Partial(0) => return Ok(None),
                Found::Header(i, _) | Found::Partial(i) => {
                    src.advance(i);
                    if !self.skipping {
                        return Ok(Some(ImuEvent::Discarded { bytes: i }));
                    }
                }
                Found::Nothing => {
                    let n = src.len();
                    src.clear();
                    if self.skipping || n == 0 {
                        return Ok(None);
                    }
                    return Ok(Some(ImuEvent::Discarded { bytes: n }));
                }
            }
        }
    }

    fn decode_eof(&mut self, src: &mut BytesMut) -> Result<Option<ImuEvent>, std::io::Error> {
        if let Some(ev) = self.decode(src)? {
            return Ok(Some(ev));
        }
        // A truncated frame (or header prefix) at the end of the stream.
        let n = src.len();
        src.clear();
        if n == 0 || self.skipping {
            Ok(None)
        } else {
            Ok(Some(ImuEvent::Discarded { bytes: n }))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio_util::codec::Decoder;

    const GOLDEN: &str = "FE81FF5537A96A6E38586C1FB75BF862BF803E78BB650D283B0A37AC773D00284BFA34D8";

    fn golden() -> [u8; 36] {
        let v: Vec<u8> = (0..36)
            .map(|i| u8::from_str_radix(&GOLDEN[2 * i..2 * i + 2], 16).unwrap())
            .collect();
        v.try_into().unwrap()
    }

    #[test]
    fn crc_is_mpeg2_check_value() {
        // The catalogue's check value for "123456789".
        assert_eq!(CRC32_MPEG2.checksum(b"123456789"), 0x0376E6E7);
        assert_eq!(CRC32_MPEG2.checksum(&golden()[..32]), 0x4BFA34D8);
    }

    #[test]
    fn partial_header_waits_for_more() {
        let mut d = KvhDecoder::new(GyroWords::Rate, 1000.0);
        let mut b = BytesMut::from(&[0x00, 0x11, 0xFE, 0x81][..]);
        assert_eq!(
            d.decode(&mut b).unwrap(),
            Some(ImuEvent::Discarded { bytes: 2 })
        );
        assert_eq!(d.decode(&mut b).unwrap(), None);
        assert_eq!(&b[..], &[0xFE, 0x81]);
        b.extend_from_slice(&golden()[2..]);
        assert!(matches!(
            d.decode(&mut b).unwrap(),
            Some(ImuEvent::Sample { lost: 0, .. })
        ));
    }

    #[test]
    fn clock_counts_gaps_and_wraps() {
        let mut d = KvhDecoder::new(GyroWords::Rate, 1000.0);
        assert_eq!(d.clock(126), (0, 0));
        assert_eq!(d.clock(127), (1, 0));
        assert_eq!(d.clock(0), (2, 0));
        assert_eq!(d.clock(3), (5, 2));
        assert_eq!(d.clock(1), (131, 125));
        assert_eq!(d.clock(1), (259, 127));
    }
}
