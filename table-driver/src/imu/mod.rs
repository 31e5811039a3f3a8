//! The IMU under test (`shared/spec/imu-formats.md`): decoders, the sample clock, running
//! counters, frame encoders (for the simulator) and the reader task.
//!
//! - [`kvh`]: KVH 1750/1775 Format A (36-byte binary frames, CRC-32/MPEG-2).
//! - [`vnimu`]: VectorNav `$VNIMU` ASCII lines (XOR checksum).
//! - [`reader`]: a task that decodes a byte stream into a bounded channel of [`Sample`]s.
//!
//! Both decoders are `tokio_util` [`Decoder`](tokio_util::codec::Decoder)s whose items are
//! [`ImuEvent`]s: a bad frame is an event (counted by [`ImuCounters`]), never a stream error.

use std::fmt;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use bytes::BytesMut;
use serde::{Deserialize, Serialize};

pub mod kvh;
pub mod reader;
pub mod vnimu;

/// One decoded IMU sample on the station's sample clock.
///
/// `index` is the sample clock of `imu-formats.md`: it advances by one per frame and,
/// for KVH Format A, by the number of samples lost in a sequence gap; time of a sample
/// is `index / rate_hz`. Gyro words are always converted to rad/s.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Sample {
    pub index: u64,
    pub accel_mps2: [f64; 3],
    pub gyro_radps: [f64; 3],
    pub temperature_c: f64,
}

/// Wire format of the IMU's serial stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema), schema(as = ImuFormatName))]
pub enum ImuFormat {
    /// KVH 1750/1775 Format A, binary.
    #[default]
    #[serde(rename = "kvh1750a")]
    Kvh1750a,
    /// VectorNav `$VNIMU`, ASCII.
    #[serde(rename = "vnimu")]
    Vnimu,
}

impl ImuFormat {
    pub fn as_str(self) -> &'static str {
        match self {
            ImuFormat::Kvh1750a => "kvh1750a",
            ImuFormat::Vnimu => "vnimu",
        }
    }
}

impl fmt::Display for ImuFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ImuFormat {
    type Err = ImuConfigError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "kvh1750a" => Ok(ImuFormat::Kvh1750a),
            "vnimu" => Ok(ImuFormat::Vnimu),
            other => Err(ImuConfigError::Format(other.to_string())),
        }
    }
}

/// What the KVH gyro words carry (a station setting; the unit's factory default is
/// delta angle). Ignored for `$VNIMU`, whose gyro fields are always rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema), schema(as = GyroWordsName))]
pub enum GyroWords {
    /// Delta angle, rad per sample (divided by the sample period to give rad/s).
    #[default]
    #[serde(rename = "delta")]
    Delta,
    /// Angular rate, rad/s.
    #[serde(rename = "rate")]
    Rate,
}

impl GyroWords {
    pub fn as_str(self) -> &'static str {
        match self {
            GyroWords::Delta => "delta",
            GyroWords::Rate => "rate",
        }
    }
}

impl fmt::Display for GyroWords {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for GyroWords {
    type Err = ImuConfigError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "delta" => Ok(GyroWords::Delta),
            "rate" => Ok(GyroWords::Rate),
            other => Err(ImuConfigError::Gyro(other.to_string())),
        }
    }
}

/// Invalid IMU settings; the message names the offending field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImuConfigError {
    #[error("format: unknown IMU format {0:?} (expected \"kvh1750a\" or \"vnimu\")")]
    Format(String),
    #[error("gyro: unknown gyro word kind {0:?} (expected \"delta\" or \"rate\")")]
    Gyro(String),
    #[error("rate_hz: output rate must be a positive finite number of Hz, got {0}")]
    RateHz(f64),
}

/// How to read the IMU: wire format, output rate (the sample clock's rate) and the kind
/// of KVH gyro words.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImuConfig {
    pub format: ImuFormat,
    pub rate_hz: f64,
    pub gyro: GyroWords,
}

impl Default for ImuConfig {
    /// The KVH unit's defaults: Format A at 1000 Hz, delta-angle gyro words.
    fn default() -> Self {
        Self {
            format: ImuFormat::Kvh1750a,
            rate_hz: 1000.0,
            gyro: GyroWords::Delta,
        }
    }
}

impl ImuConfig {
    /// Checks the settings, naming the offending field.
    pub fn validate(&self) -> Result<(), ImuConfigError> {
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(ImuConfigError::RateHz(self.rate_hz));
        }
        Ok(())
    }
}

/// Why a frame or line was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RejectReason {
    /// KVH frame whose CRC-32 does not match.
    Crc,
    /// `$VN…` line whose XOR checksum does not match.
    Checksum,
    /// Malformed line or frame (wrong field count, bad number, missing checksum, over-long).
    Parse,
    /// KVH frame with a sensor-valid status bit cleared.
    Invalid,
}

impl RejectReason {
    pub fn as_str(self) -> &'static str {
        match self {
            RejectReason::Crc => "crc",
            RejectReason::Checksum => "checksum",
            RejectReason::Parse => "parse",
            RejectReason::Invalid => "invalid",
        }
    }
}

impl fmt::Display for RejectReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One thing a decoder found in the byte stream.
#[derive(Debug, Clone, PartialEq)]
pub enum ImuEvent {
    /// An accepted sample. `lost` is the number of samples missing just before it (KVH
    /// sequence gap; always 0 for `$VNIMU`), already counted into `sample.index`.
    Sample { sample: Sample, lost: u64 },
    /// A frame or line failed its check and was not used. `lost` as for `Sample` (a KVH
    /// frame with invalid status still carries a trustworthy sequence number).
    Rejected {
        reason: RejectReason,
        lost: u64,
        detail: String,
    },
    /// A recognised message of another kind (KVH Format B/C/BIT, other `$VN…` lines).
    Skipped { what: &'static str },
    /// A device error report (`$VNERR,<nn>`); `code` is `None` if unreadable.
    DeviceError { code: Option<u32>, text: String },
    /// Bytes dropped while looking for the start of a frame or line.
    Discarded { bytes: usize },
}

/// Running counters of one IMU stream, shared between the reader task and observers.
#[derive(Debug, Default)]
pub struct ImuCounters {
    frames: AtomicU64,
    rejected_crc: AtomicU64,
    rejected_checksum: AtomicU64,
    rejected_parse: AtomicU64,
    rejected_invalid: AtomicU64,
    lost: AtomicU64,
    skipped_headers: AtomicU64,
    device_errors: AtomicU64,
    discarded_bytes: AtomicU64,
    consumer_full: AtomicU64,
    disconnected: AtomicBool,
}

/// Rejected frames by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RejectedByReason {
    pub crc: u64,
    pub checksum: u64,
    pub parse: u64,
    pub invalid: u64,
}

/// One IMU stream's counters at one instant, as `ImuCounters::snapshot` copies them (the
/// station serves it as is: the IMU's `counters` in `GET /api/station` and in SSE
/// `progress` events).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema), schema(as = ImuCounters))]
pub struct ImuCountersSnapshot {
    /// Samples accepted (each one delivered to the channel).
    pub frames: u64,
    /// Frames or lines that failed a check (sum of `rejected_by_reason`).
    pub rejected: u64,
    pub rejected_by_reason: RejectedByReason,
    /// Sample-clock slots with no frame (KVH sequence gaps). A KVH frame failing its CRC
    /// cannot be trusted for its sequence number, so it shows in `rejected_by_reason.crc`
    /// *and*, as the gap it leaves, in `lost`.
    pub lost: u64,
    /// Other recognised messages skipped (KVH Format B/C/BIT, other `$VN`).
    pub skipped_headers: u64,
    /// `$VNERR` reports.
    pub device_errors: u64,
    /// Bytes dropped while resynchronising (garbage, partial frames).
    pub discarded_bytes: u64,
    /// Times the reader found the sample channel full and had to wait.
    pub consumer_full: u64,
    /// The stream ended (EOF, EIO of a closed pty, or another read error).
    pub disconnected: bool,
}

impl ImuCounters {
    pub fn new() -> Self {
        Self::default()
    }

    /// Counts one decoder event.
    pub fn record(&self, event: &ImuEvent) {
        let add = |c: &AtomicU64, n: u64| {
            if n > 0 {
                c.fetch_add(n, Ordering::Relaxed);
            }
        };
        match event {
            ImuEvent::Sample { lost, .. } => {
                add(&self.frames, 1);
                add(&self.lost, *lost);
            }
            ImuEvent::Rejected { reason, lost, .. } => {
                let c = match reason {
                    RejectReason::Crc => &self.rejected_crc,
                    RejectReason::Checksum => &self.rejected_checksum,
                    RejectReason::Parse => &self.rejected_parse,
                    RejectReason::Invalid => &self.rejected_invalid,
                };
                add(c, 1);
                add(&self.lost, *lost);
            }
            ImuEvent::Skipped { .. } => add(&self.skipped_headers, 1),
            ImuEvent::DeviceError { .. } => add(&self.device_errors, 1),
            ImuEvent::Discarded { bytes } => add(&self.discarded_bytes, *bytes as u64),
        }
    }

    /// Counts one time the reader found the consumer's channel full.
    pub fn record_consumer_full(&self) {
        self.consumer_full.fetch_add(1, Ordering::Relaxed);
    }

    /// Marks the stream as ended.
    pub fn set_disconnected(&self) {
        self.disconnected.store(true, Ordering::Release);
    }

    /// Marks the stream as (re)connected.
    pub fn set_connected(&self) {
        self.disconnected.store(false, Ordering::Release);
    }

    pub fn is_disconnected(&self) -> bool {
        self.disconnected.load(Ordering::Acquire)
    }

    pub fn snapshot(&self) -> ImuCountersSnapshot {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        let by = RejectedByReason {
            crc: get(&self.rejected_crc),
            checksum: get(&self.rejected_checksum),
            parse: get(&self.rejected_parse),
            invalid: get(&self.rejected_invalid),
        };
        ImuCountersSnapshot {
            frames: get(&self.frames),
            rejected: by.crc + by.checksum + by.parse + by.invalid,
            rejected_by_reason: by,
            lost: get(&self.lost),
            skipped_headers: get(&self.skipped_headers),
            device_errors: get(&self.device_errors),
            discarded_bytes: get(&self.discarded_bytes),
            consumer_full: get(&self.consumer_full),
            disconnected: self.is_disconnected(),
        }
    }
}

/// Either format's decoder, chosen by [`ImuConfig`].
#[derive(Debug)]
pub enum ImuDecoder {
    Kvh(kvh::KvhDecoder),
    Vnimu(vnimu::VnimuDecoder),
}

impl ImuDecoder {
    /// # Panics
    /// If `config` fails [`ImuConfig::validate`].
    pub fn new(config: &ImuConfig) -> Self {
        match config.format {
            ImuFormat::Kvh1750a => {
                ImuDecoder::Kvh(kvh::KvhDecoder::new(config.gyro, config.rate_hz))
            }
            ImuFormat::Vnimu => ImuDecoder::Vnimu(vnimu::VnimuDecoder::new()),
        }
    }
}

impl tokio_util::codec::Decoder for ImuDecoder {
    type Item = ImuEvent;
    type Error = std::io::Error;

    fn decode(&mut self, src: &mut BytesMut) -> Result<Option<ImuEvent>, std::io::Error> {
        match self {
            ImuDecoder::Kvh(d) => d.decode(src),
            ImuDecoder::Vnimu(d) => d.decode(src),
        }
    }

    fn decode_eof(&mut self, src: &mut BytesMut) -> Result<Option<ImuEvent>, std::io::Error> {
        match self {
            ImuDecoder::Kvh(d) => d.decode_eof(src),
            ImuDecoder::Vnimu(d) => d.decode_eof(src),
        }
    }
}

/// Encodes [`Sample`]s as the IMU's wire bytes (used by the simulator).
///
/// For KVH Format A the sequence number is `sample.index mod 128`, so samples the
/// simulator does not send show up at the station as sequence gaps.
#[derive(Debug, Clone, Copy)]
pub struct FrameEncoder {
    format: ImuFormat,
    gyro: GyroWords,
    rate_hz: f64,
}

impl FrameEncoder {
    /// # Panics
    /// If `rate_hz` is not positive and finite.
    pub fn new(format: ImuFormat, gyro: GyroWords, rate_hz: f64) -> Self {
        let cfg = ImuConfig {
            format,
            rate_hz,
            gyro,
        };
        if let Err(e) = cfg.validate() {
            panic!("FrameEncoder: {e}");
        }
        Self {
            format,
            gyro,
            rate_hz,
        }
    }

    pub fn from_config(config: &ImuConfig) -> Self {
        Self::new(config.format, config.gyro, config.rate_hz)
    }

    /// Appends the wire bytes of one sample to `dst`.
    pub fn encode(&self, sample: &Sample, dst: &mut BytesMut) {
        match self.format {
            ImuFormat::Kvh1750a => {
                let seq = (sample.index % 128) as u8;
                dst.extend_from_slice(&kvh::encode_frame(sample, seq, self.gyro, self.rate_hz));
            }
            ImuFormat::Vnimu => vnimu::encode_line(sample, dst),
        }
    }
}

impl tokio_util::codec::Encoder<Sample> for FrameEncoder {
    type Error = std::io::Error;
    fn encode(&mut self, item: Sample, dst: &mut BytesMut) -> Result<(), std::io::Error> {
        FrameEncoder::encode(self, &item, dst);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn format_and_gyro_spellings_round_trip() {
        for f in [ImuFormat::Kvh1750a, ImuFormat::Vnimu] {
            assert_eq!(f.to_string().parse::<ImuFormat>().unwrap(), f);
            let j = serde_json::to_string(&f).unwrap();
            assert_eq!(j, format!("\"{f}\""));
        }
        for g in [GyroWords::Delta, GyroWords::Rate] {
            assert_eq!(g.to_string().parse::<GyroWords>().unwrap(), g);
            assert_eq!(serde_json::to_string(&g).unwrap(), format!("\"{g}\""));
        }
        let e = "kvh1750b".parse::<ImuFormat>().unwrap_err();
        assert!(e.to_string().starts_with("format:"), "{e}");
        let e = "angle".parse::<GyroWords>().unwrap_err();
        assert!(e.to_string().starts_with("gyro:"), "{e}");
    }

    #[test]
    fn config_validation_names_rate_hz() {
        assert!(ImuConfig::default().validate().is_ok());
        for bad in [0.0, -5.0, f64::NAN, f64::INFINITY] {
            let c = ImuConfig {
                rate_hz: bad,
                ..Default::default()
            };
            assert!(
                c.validate()
                    .unwrap_err()
                    .to_string()
                    .starts_with("rate_hz:")
            );
        }
        let c: ImuConfig =
            serde_json::from_str(r#"{"format":"vnimu","rate_hz":200,"gyro":"rate"}"#).unwrap();
        assert_eq!(c.format, ImuFormat::Vnimu);
        assert_eq!(c.gyro, GyroWords::Rate);
    }

    #[test]
    fn counters_snapshot_field_names() {
        let c = ImuCounters::new();
        c.record(&ImuEvent::Rejected {
            reason: RejectReason::Crc,
            lost: 0,
            detail: String::new(),
        });
        c.record(&ImuEvent::Rejected {
            reason: RejectReason::Invalid,
            lost: 2,
            detail: String::new(),
        });
        c.record(&ImuEvent::Discarded { bytes: 7 });
        c.record_consumer_full();
        c.set_disconnected();
        let s = c.snapshot();
        assert_eq!(s.rejected, 2);
        assert_eq!(s.lost, 2);
        let v = serde_json::to_value(s).unwrap();
        for k in [
            "frames",
            "rejected",
            "rejected_by_reason",
            "lost",
            "skipped_headers",
            "device_errors",
            "discarded_bytes",
            "consumer_full",
            "disconnected",
        ] {
            assert!(v.get(k).is_some(), "missing {k} in {v}");
        }
        assert_eq!(v["rejected_by_reason"]["crc"], 1);
        assert_eq!(v["rejected_by_reason"]["invalid"], 1);
        assert_eq!(v["rejected_by_reason"]["checksum"], 0);
        assert_eq!(v["rejected_by_reason"]["parse"], 0);
        assert_eq!(v["discarded_bytes"], 7);
        assert_eq!(v["consumer_full"], 1);
        assert_eq!(v["disconnected"], true);
    }
}
