//! Where a device's bytes travel: `sim` (the in-process simulator's duplex streams),
//! `serial:PATH[?baud=N]` (a serial port or pty, 8N1, via tokio-serial) or
//! `tcp:HOST[:PORT]` (a controller on the network; the Acutrol3000's port 9878 when
//! omitted). `serial:` and `tcp:` also take `framing=header|line` (the Acutrol3000's
//! reply framing), e.g. `tcp:192.168.53.1:9878?framing=line`.

use std::fmt;
use std::str::FromStr;

use crate::table::acl::{DEFAULT_PORT, Framing};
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
    /// device default, see [`DeviceSpec::baud_or`]); `framing` as given.
    Serial {
        path: String,
        baud: Option<u32>,
        framing: Option<Framing>,
    },
    /// A TCP stream to `host:port`; `framing` as given.
    Tcp {
        host: String,
        port: u16,
        framing: Option<Framing>,
    },
}

/// Why a device spec string was not understood; the message names the part.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceSpecError {
    #[error(
        "device spec is empty (expected \"sim\", \"serial:PATH[?baud=N]\" or \"tcp:HOST:PORT\")"
    )]
    Empty,
    #[error(
        "device spec {0:?}: unknown kind (expected \"sim\", \"serial:PATH[?baud=N]\" or \"tcp:HOST:PORT\")"
    )]
    UnknownKind(String),
    #[error("device spec {0:?}: serial path is empty")]
    EmptyPath(String),
    #[error(
        "device spec {spec:?}: unknown option {option:?} (only \"baud=N\" and \"framing=header|line\")"
    )]
    UnknownOption { spec: String, option: String },
    #[error("device spec {spec:?}: baud {value:?} is not a positive whole number")]
    BadBaud { spec: String, value: String },
    #[error("device spec {spec:?}: {problem}")]
    BadFraming { spec: String, problem: String },
    #[error("device spec {0:?}: the host is empty (expected tcp:HOST:PORT)")]
    EmptyHost(String),
    #[error("device spec {spec:?}: port {value:?} is not a number 1..65535")]
    BadPort { spec: String, value: String },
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
        let (kind, rest) = if let Some(r) = spec.strip_prefix("serial:") {
            ("serial", r)
        } else if let Some(r) = spec.strip_prefix("tcp:") {
            ("tcp", r)
        } else {
            return Err(DeviceSpecError::UnknownKind(spec.to_string()));
        };
        let (path, query) = match rest.split_once('?') {
            Some((p, q)) => (p, Some(q)),
            None => (rest, None),
        };
        let mut baud = None;
        let mut framing = None;
        for option in query
            .into_iter()
            .flat_map(|q| q.split('&'))
            .filter(|o| !o.is_empty())
        {
            match option.split_once('=') {
                Some(("baud", v)) if kind == "serial" => match v.parse::<u32>() {
                    Ok(b) if b > 0 => baud = Some(b),
                    _ => {
                        return Err(DeviceSpecError::BadBaud {
                            spec: spec.to_string(),
                            value: v.to_string(),
                        });
                    }
                },
                Some(("framing", v)) => {
                    framing = Some(v.parse::<Framing>().map_err(|problem| {
                        DeviceSpecError::BadFraming {
                            spec: spec.to_string(),
                            problem,
                        }
                    })?)
                }
                _ => {
                    return Err(DeviceSpecError::UnknownOption {
                        spec: spec.to_string(),
                        option: option.to_string(),
                    });
                }
            }
        }
        if kind == "tcp" {
            let (host, port) = match path.rsplit_once(':') {
                // A bracketed IPv6 address without a port.
                Some((h, p)) if !p.contains(']') => (h, Some(p)),
                _ => (path, None),
            };
            let host = host.trim_start_matches('[').trim_end_matches(']');
            if host.is_empty() {
                return Err(DeviceSpecError::EmptyHost(spec.to_string()));
            }
            let port = match port {
                None => DEFAULT_PORT,
                Some(p) => match p.parse::<u16>() {
                    Ok(n) if n > 0 => n,
                    _ => {
                        return Err(DeviceSpecError::BadPort {
                            spec: spec.to_string(),
                            value: p.to_string(),
                        });
                    }
                },
            };
            return Ok(DeviceSpec::Tcp {
                host: host.to_string(),
                port,
                framing,
            });
        }
        if path.is_empty() {
            return Err(DeviceSpecError::EmptyPath(spec.to_string()));
        }
        Ok(DeviceSpec::Serial {
            path: path.to_string(),
            baud,
            framing,
        })
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceSpec::Sim => f.write_str("sim"),
            DeviceSpec::Serial {
                path,
                baud,
                framing,
            } => {
                write!(f, "serial:{path}")?;
                let mut sep = '?';
                if let Some(b) = baud {
                    write!(f, "{sep}baud={b}")?;
                    sep = '&';
                }
                if let Some(fr) = framing {
                    write!(f, "{sep}framing={fr}")?;
                }
                Ok(())
            }
            DeviceSpec::Tcp {
                host,
                port,
                framing,
            } => {
                if host.contains(':') {
                    write!(f, "tcp:[{host}]:{port}")?;
                } else {
                    write!(f, "tcp:{host}:{port}")?;
                }
                if let Some(fr) = framing {
                    write!(f, "?framing={fr}")?;
                }
                Ok(())
            }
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
            DeviceSpec::Serial {
                path,
                baud,
                framing,
            } => DeviceSpec::Serial {
                path,
                baud: Some(baud.unwrap_or(default_baud)),
                framing,
            },
            other => other,
        })
    }

    /// The baud rate given, else `default_baud`; `None` for `sim` and `tcp:`.
    pub fn baud_or(&self, default_baud: u32) -> Option<u32> {
        match self {
            DeviceSpec::Sim | DeviceSpec::Tcp { .. } => None,
            DeviceSpec::Serial { baud, .. } => Some(baud.unwrap_or(default_baud)),
        }
    }

    /// The `framing=` option given (`None`: not given, or `sim`).
    pub fn framing(&self) -> Option<Framing> {
        match self {
            DeviceSpec::Sim => None,
            DeviceSpec::Serial { framing, .. } | DeviceSpec::Tcp { framing, .. } => *framing,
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

/// Connects a TCP stream to `host:port` (no Nagle delay: one short message at a time),
/// within `timeout`; the error reads `connect HOST:PORT: reason`.
pub async fn open_tcp(
    host: &str,
    port: u16,
    timeout: std::time::Duration,
) -> Result<tokio::net::TcpStream, String> {
    let addr = format!("{host}:{port}");
    match tokio::time::timeout(timeout, tokio::net::TcpStream::connect((host, port))).await {
        Ok(Ok(s)) => {
            let _ = s.set_nodelay(true);
            Ok(s)
        }
        Ok(Err(e)) => Err(format!("connect {addr}: {e}")),
        Err(_) => Err(format!("connect {addr}: no answer within {timeout:?}")),
    }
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
                baud: None,
                framing: None,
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
                baud: Some(115_200),
                framing: None,
            }
        );
        let json = serde_json::to_string(&s).unwrap();
        assert_eq!(serde_json::from_str::<DeviceSpec>(&json).unwrap(), s);
    }

    #[test]
    fn parses_tcp_specs_and_framing() {
        let t: DeviceSpec = "tcp:192.168.53.1:9888?framing=line".parse().unwrap();
        assert_eq!(
            t,
            DeviceSpec::Tcp {
                host: "192.168.53.1".into(),
                port: 9888,
                framing: Some(Framing::Line)
            }
        );
        assert_eq!(t.to_string(), "tcp:192.168.53.1:9888?framing=line");
        assert_eq!(t.baud_or(9600), None);
        let d: DeviceSpec = "tcp:acutrol".parse().unwrap();
        assert_eq!(d.to_string(), "tcp:acutrol:9878");
        let v6: DeviceSpec = "tcp:[::1]:7000".parse().unwrap();
        assert_eq!(v6.to_string(), "tcp:[::1]:7000");
        let s: DeviceSpec = "serial:/dev/ttyS0?baud=9600&framing=header"
            .parse()
            .unwrap();
        assert_eq!(s.framing(), Some(Framing::Header));
        assert_eq!(s.to_string(), "serial:/dev/ttyS0?baud=9600&framing=header");
        assert_eq!(s.to_string().parse::<DeviceSpec>().unwrap(), s);
    }

    #[test]
    fn bad_specs_name_what_is_wrong() {
        let cases = [
            ("", "empty"),
            ("udp:1.2.3.4", "unknown kind"),
            ("tcp::9878", "host is empty"),
            ("tcp:h:0", "port \"0\""),
            ("tcp:h:http", "port \"http\""),
            ("tcp:h:1?baud=9600", "unknown option \"baud=9600\""),
            ("serial:/dev/x?framing=binary", "framing \"binary\""),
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
