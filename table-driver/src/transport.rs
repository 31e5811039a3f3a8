//! Where a device's bytes travel: `sim` (the in-process simulator's duplex streams) or
//! `serial:PATH[?baud=N]` (a serial port or pty, 8N1, via tokio-serial).

use std::fmt;
use std::str::FromStr;

use tokio_serial::{DataBits, FlowControl, Parity, SerialPortBuilderExt, SerialStream, StopBits};

/// Default baud rate of the table controller line (`table-protocol.md`).
pub const TABLE_DEFAULT_BAUD: u32 = 115_200;
/// Default baud rate of the IMU line (KVH 1750 at 1000 Hz, `imu-formats.md`).
pub const IMU_DEFAULT_BAUD: u32 = 921_600;

/// A device address as the operator writes it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceSpec {
    /// The in-process simulator.
    Sim,
    /// A serial device (or pty) at `path`; `baud` as given, else `None` (the caller's
    /// device default, see [`DeviceSpec::baud_or`]).
    Serial { path: String, baud: Option<u32> },
}

/// Why a device spec string was not understood; the message names the part.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceSpecError {
    #[error("device spec is empty (expected \"sim\" or \"serial:PATH[?baud=N]\")")]
    Empty,
    #[error("device spec {0:?}: unknown kind (expected \"sim\" or \"serial:PATH[?baud=N]\")")]
    UnknownKind(String),
    #[error("device spec {0:?}: serial path is empty")]
    EmptyPath(String),
    #[error("device spec {spec:?}: unknown option {option:?} (only \"baud=N\")")]
    UnknownOption { spec: String, option: String },
    #[error("device spec {spec:?}: baud {value:?} is not a positive whole number")]
    BadBaud { spec: String, value: String },
}

impl FromStr for DeviceSpec {
    type Err = DeviceSpecError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let spec = s.trim();
        if spec.is_empty() {
            return Err(DeviceSpecError::Empty);
        }
        if spec.eq_ignore_ascii_case("sim") {
            return Ok(DeviceSpec::Sim);
        }
        let Some(rest) = spec.strip_prefix("serial:") else {
            return Err(DeviceSpecError::UnknownKind(spec.to_string()));
        };
        let (path, query) = match rest.split_once('?') {
            Some((p, q)) => (p, Some(q)),
            None => (rest, None),
        };
        if path.is_empty() {
            return Err(DeviceSpecError::EmptyPath(spec.to_string()));
        }
        let mut baud = None;
        for option in query
            .into_iter()
            .flat_map(|q| q.split('&'))
            .filter(|o| !o.is_empty())
        {
            match option.split_once('=') {
                Some(("baud", v)) => match v.parse::<u32>() {
                    Ok(b) if b > 0 => baud = Some(b),
                    _ => {
                        return Err(DeviceSpecError::BadBaud {
                            spec: spec.to_string(),
                            value: v.to_string(),
                        });
                    }
                },
                _ => {
                    return Err(DeviceSpecError::UnknownOption {
                        spec: spec.to_string(),
                        option: option.to_string(),
                    });
                }
            }
        }
        Ok(DeviceSpec::Serial {
            path: path.to_string(),
            baud,
        })
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceSpec::Sim => f.write_str("sim"),
            DeviceSpec::Serial { path, baud: None } => write!(f, "serial:{path}"),
            DeviceSpec::Serial {
                path,
                baud: Some(b),
            } => write!(f, "serial:{path}?baud={b}"),
        }
    }
}

impl serde::Serialize for DeviceSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for DeviceSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl DeviceSpec {
    /// Parses `s`, filling a missing baud with `default_baud` (use [`TABLE_DEFAULT_BAUD`]
    /// or [`IMU_DEFAULT_BAUD`]).
    pub fn parse_with_default_baud(s: &str, default_baud: u32) -> Result<Self, DeviceSpecError> {
        Ok(match s.parse()? {
            DeviceSpec::Serial { path, baud } => DeviceSpec::Serial {
                path,
                baud: Some(baud.unwrap_or(default_baud)),
            },
            DeviceSpec::Sim => DeviceSpec::Sim,
        })
    }

    /// The baud rate given, else `default_baud`; `None` for `sim`.
    pub fn baud_or(&self, default_baud: u32) -> Option<u32> {
        match self {
            DeviceSpec::Sim => None,
            DeviceSpec::Serial { baud, .. } => Some(baud.unwrap_or(default_baud)),
        }
    }

    pub fn is_sim(&self) -> bool {
        matches!(self, DeviceSpec::Sim)
    }
}

/// Opening a serial device failed.
#[derive(Debug, thiserror::Error)]
#[error("cannot open serial device {path} at {baud} baud: {source}")]
pub struct OpenError {
    pub path: String,
    pub baud: u32,
    #[source]
    pub source: tokio_serial::Error,
}

/// Opens `path` as a serial line, 8N1, no flow control, raw.
pub fn open_serial(path: &str, baud: u32) -> Result<SerialStream, OpenError> {
    // serialport opens a port exclusively (TIOCEXCL + flock) and releases it on drop.
    tokio_serial::new(path, baud)
        .data_bits(DataBits::Eight)
        .parity(Parity::None)
        .stop_bits(StopBits::One)
        .flow_control(FlowControl::None)
        .open_native_async()
        .map_err(|source| OpenError {
            path: path.to_string(),
            baud,
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_sim_and_serial_specs() {
        assert_eq!("sim".parse(), Ok(DeviceSpec::Sim));
        assert_eq!(
            "serial:/dev/ttyUSB0".parse(),
            Ok(DeviceSpec::Serial {
                path: "/dev/ttyUSB0".into(),
                baud: None
            })
        );
        let s: DeviceSpec = "serial:/dev/ttyS1?baud=921600".parse().unwrap();
        assert_eq!(s.baud_or(TABLE_DEFAULT_BAUD), Some(921_600));
        assert_eq!(s.to_string(), "serial:/dev/ttyS1?baud=921600");
        let d =
            DeviceSpec::parse_with_default_baud("serial:/dev/pts/3", TABLE_DEFAULT_BAUD).unwrap();
        assert_eq!(
            d,
            DeviceSpec::Serial {
                path: "/dev/pts/3".into(),
                baud: Some(115_200)
            }
        );
        let json = serde_json::to_string(&s).unwrap();
        assert_eq!(serde_json::from_str::<DeviceSpec>(&json).unwrap(), s);
    }

    #[test]
    fn bad_specs_name_what_is_wrong() {
        let cases = [
            ("", "empty"),
            ("tcp:1.2.3.4", "unknown kind"),
            ("serial:", "path is empty"),
            ("serial:?baud=9600", "path is empty"),
            ("serial:/dev/x?baud=fast", "baud \"fast\""),
            ("serial:/dev/x?baud=0", "baud \"0\""),
            (
                "serial:/dev/x?parity=even",
                "unknown option \"parity=even\"",
            ),
        ];
        for (spec, words) in cases {
            let e = spec.parse::<DeviceSpec>().unwrap_err().to_string();
            assert!(e.contains(words), "{spec:?}: {e}");
        }
    }

    #[tokio::test]
    async fn open_serial_names_the_path() {
        let e = open_serial("/dev/does-not-exist-table", 115_200).unwrap_err();
        assert!(e.to_string().contains("/dev/does-not-exist-table"), "{e}");
    }
}
