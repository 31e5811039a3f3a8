//! The station's settings: one `clap` parser, every flag also an `STATION_*` variable.
//!
//! The first eight flags are `service-contract.md`'s; the rest are the station's own.

use std::fmt;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::str::FromStr;

use calib_solver::predict::NoiseModel;
use calib_solver::uncertainty::TypeBInputs;
use clap::Parser;
use table_driver::imu::{GyroWords, ImuFormat};
use table_driver::sim::Speed;
use table_driver::transport::DeviceSpec;

/// Where the certificate's fallback fonts are looked for unless `--font-dir` says
/// otherwise.
pub const DEFAULT_FONT_DIR: &str = "/usr/share/fonts";

/// Turntable calibration station: drives the table, logs the IMU, solves the lever arms.
#[derive(Debug, Clone, Parser)]
#[command(name = "server", version, about)]
pub struct Config {
    /// HTTP address to serve the API and the page on.
    #[arg(long, env = "STATION_LISTEN", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,

    /// Database URL (created and migrated on start).
    #[arg(long, env = "STATION_DB", default_value = "sqlite://data/station.db")]
    pub db: String,

    /// Table controller: `sim`, or `serial:PATH` with optional `?baud=N`.
    #[arg(long, env = "STATION_TABLE", default_value = "sim")]
    pub table: DeviceSpec,

    /// IMU: `sim`, or `serial:PATH` with optional `?baud=N`.
    #[arg(long, env = "STATION_IMU", default_value = "sim")]
    pub imu: DeviceSpec,

    /// IMU wire format: `kvh1750a` or `vnimu`.
    #[arg(long, env = "STATION_IMU_FORMAT", default_value = "kvh1750a")]
    pub imu_format: ImuFormat,

    /// The IMU's output rate in Hz: the sample clock.
    #[arg(long, env = "STATION_IMU_RATE", default_value_t = 1000.0, value_parser = positive_f64)]
    pub imu_rate: f64,

    /// KVH gyro words: `delta` (rad per sample) or `rate` (rad/s).
    #[arg(long, env = "STATION_IMU_GYRO", default_value = "delta")]
    pub imu_gyro: GyroWords,

    /// When set, every mutating request needs `Authorization: Bearer <token>`.
    #[arg(long, env = "STATION_API_TOKEN")]
    pub api_token: Option<String>,

    // ---- the station's own settings ----
    /// Built-in simulator speed: `max` (as fast as the station consumes) or a factor
    /// of real time (e.g. `1` = real time, `20` = twenty times faster).
    #[arg(long, env = "STATION_SIM_SPEED", default_value = "max")]
    pub sim_speed: Speed,

    /// Built-in simulator description (TOML, `table-driver` SimConfig); default: a
    /// tactical-grade unit on a slightly tilted table.
    #[arg(long, env = "STATION_SIM_CONFIG")]
    pub sim_config: Option<PathBuf>,

    /// Baud rate of `--table serial:PATH` when the spec names none.
    #[arg(long, env = "STATION_TABLE_BAUD", default_value_t = 115_200)]
    pub table_baud: u32,

    /// Baud rate of `--imu serial:PATH` when the spec names none.
    #[arg(long, env = "STATION_IMU_BAUD", default_value_t = 921_600)]
    pub imu_baud: u32,

    /// IMU warm-up before the first position, seconds of the sample clock (a run's
    /// request may set its own `warmup_s`).
    #[arg(long, env = "STATION_WARMUP_S", default_value_t = 0.0, value_parser = non_negative_f64)]
    pub warmup_s: f64,

    /// Positioning speed of every axis, deg/s.
    #[arg(long, env = "STATION_MOVE_DPS", default_value_t = 30.0, value_parser = positive_f64)]
    pub move_dps: f64,

    /// Acceleration used to reach and leave the rotation rate, deg/s².
    #[arg(long, env = "STATION_RATE_ACCEL_DPS2", default_value_t = 30.0, value_parser = positive_f64)]
    pub rate_accel_dps2: f64,

    /// Longest wait, wall-clock seconds, for the table to report in position / at rate
    /// (on top of the motion's own duration).
    #[arg(long, env = "STATION_MOTION_TIMEOUT_S", default_value_t = 60.0, value_parser = positive_f64)]
    pub motion_timeout_s: f64,

    /// Longest IMU silence, wall-clock seconds, tolerated during a run.
    #[arg(long, env = "STATION_IMU_TIMEOUT_S", default_value_t = 3.0, value_parser = positive_f64)]
    pub imu_timeout_s: f64,

    /// Type B: table angle accuracy of the middle and inner axes, arcsec.
    #[arg(long, env = "STATION_TYPEB_TABLE_ANGLE_ARCSEC", default_value_t = TypeBInputs::default().table_angle_arcsec, value_parser = non_negative_f64)]
    pub typeb_table_angle_arcsec: f64,

    /// Type B: outer-axis rate accuracy, ppm.
    #[arg(long, env = "STATION_TYPEB_RATE_PPM", default_value_t = TypeBInputs::default().rate_ppm, value_parser = non_negative_f64)]
    pub typeb_rate_ppm: f64,

    /// Type B: sensitive-axis misalignment, mrad.
    #[arg(long, env = "STATION_TYPEB_MISALIGNMENT_MRAD", default_value_t = TypeBInputs::default().misalignment_mrad, value_parser = non_negative_f64)]
    pub typeb_misalignment_mrad: f64,

    /// Type B: accelerometer scale-factor uncertainty, ppm.
    #[arg(long, env = "STATION_TYPEB_SCALE_FACTOR_PPM", default_value_t = TypeBInputs::default().scale_factor_ppm, value_parser = non_negative_f64)]
    pub typeb_scale_factor_ppm: f64,

    /// Type B: distance by which the middle/inner axes may miss the outer axis, mm.
    #[arg(long, env = "STATION_TYPEB_AXIS_INTERSECTION_MM", default_value_t = TypeBInputs::default().axis_intersection_mm, value_parser = non_negative_f64)]
    pub typeb_axis_intersection_mm: f64,

    /// Type B: uncertainty of a revolution window's boundary, samples.
    #[arg(long, env = "STATION_TYPEB_GATING_SAMPLES", default_value_t = TypeBInputs::default().gating_samples, value_parser = non_negative_f64)]
    pub typeb_gating_samples: f64,

    /// Type B: IMU sample-clock accuracy, ppm.
    #[arg(long, env = "STATION_TYPEB_IMU_CLOCK_PPM", default_value_t = TypeBInputs::default().imu_clock_ppm, value_parser = non_negative_f64)]
    pub typeb_imu_clock_ppm: f64,

    /// Type B (prediction only): lever-arm magnitude assumed for ρ-proportional terms, mm.
    #[arg(long, env = "STATION_TYPEB_EXPECTED_ARM_MM", default_value_t = TypeBInputs::default().expected_arm_mm, value_parser = non_negative_f64)]
    pub typeb_expected_arm_mm: f64,

    /// Noise model for plan prediction: accelerometer white-noise density, µg/√Hz.
    #[arg(long, env = "STATION_NOISE_DENSITY_UG_RTHZ", default_value_t = NoiseModel::default().noise_density_ug_rthz, value_parser = non_negative_f64)]
    pub noise_density_ug_rthz: f64,

    /// Noise model for plan prediction: accelerometer bias random walk, µg/√s.
    #[arg(long, env = "STATION_NOISE_BIAS_WALK_UG_RTS", default_value_t = NoiseModel::default().bias_random_walk_ug_rts, value_parser = non_negative_f64)]
    pub noise_bias_walk_ug_rts: f64,

    /// Noise model for plan prediction: gyro angle random walk, °/√h (the error model's
    /// gyro figures, `estimate: ["gyro_model"]`).
    #[arg(long, env = "STATION_NOISE_GYRO_ARW_DEG_RTH", default_value_t = 0.012, value_parser = non_negative_f64)]
    pub noise_gyro_arw_deg_rth: f64,

    /// The table's rate limit, °/s: plans above it are refused (422 naming
    /// `plan.rate_dps`) and the designer stays below it.
    #[arg(long, env = "STATION_MAX_RATE_DPS", default_value_t = 300.0, value_parser = positive_f64)]
    pub max_rate_dps: f64,

    /// Largest accepted request body, bytes.
    #[arg(long, env = "STATION_BODY_LIMIT", default_value_t = 64 * 1024)]
    pub body_limit: usize,

    /// A web origin (`scheme://host[:port]`) besides the station's own whose pages may
    /// send mutating requests (repeatable; the variable takes a comma-separated list).
    #[arg(long, env = "STATION_ALLOW_ORIGIN", value_delimiter = ',', value_parser = normalize_origin)]
    pub allow_origin: Vec<String>,

    /// A host name besides localhost, 127.0.0.1 and [::1] that requests may address the
    /// station by (repeatable; comma-separated in the variable).
    #[arg(long, env = "STATION_ALLOW_HOST", value_delimiter = ',')]
    pub allow_host: Vec<String>,

    /// The table's wiring (TOML: `[outer]`/`[middle]`/`[inner]` with `controller_axis`,
    /// `sign`, `zero_offset_deg`); default: axes 1, 2, 3 as calibration-method.md's.
    #[arg(long, env = "STATION_TABLE_GEOMETRY", value_name = "FILE")]
    pub table_geometry: Option<crate::table_geometry::GeometryFile>,

    /// Controller angles of axes 1, 2, 3 where a completed run and
    /// `POST /api/table/park` leave the table, deg.
    #[arg(
        long,
        env = "STATION_PARK_DEG",
        default_value = "0,0,0",
        allow_hyphen_values = true
    )]
    pub park_deg: ParkDeg,

    /// When set, every read of the API (`GET /api/*`, plan prediction and design) needs
    /// `Authorization: Bearer <this token or the --api-token>`; the page's files and
    /// `/healthz` stay open. Needs `--api-token` too. Prefer the variable: a flag's
    /// value shows in the process list.
    #[arg(long, env = "STATION_READ_TOKEN")]
    pub read_token: Option<String>,
    /// The table controller's command language: `station` (table-protocol.md) or
    /// `acutrol3000` (Acutronic's ACL; `--table tcp:HOST:PORT` or `serial:PATH`, with
    /// `?framing=header|line`).
    #[arg(long, env = "STATION_TABLE_DIALECT", default_value = "station")]
    pub table_dialect: table_driver::table::Dialect,

    /// This station's name in the lab: certificates are numbered
    /// `<station id>-<sequence>` (letters, digits, `.`, `_`, `-`); default: the host name.
    #[arg(long, env = "STATION_ID", value_parser = station_name)]
    pub station_id: Option<String>,

    /// The laboratory printed on every certificate (TOML: `[lab] name, address`;
    /// `[table] certificate, due`: the table's own calibration; `[method] name, revision`).
    #[arg(long, env = "STATION_LAB_CONFIG", value_name = "FILE")]
    pub lab_config: Option<crate::ledger::lab::LabFile>,

    /// Where the certificate looks for fonts covering CJK, Hangul and Thai (Debian's
    /// `fonts-noto-cjk`, `fonts-thai-tlwg`); without them such names print as boxes and
    /// the certificate says so.
    #[arg(long, env = "STATION_FONT_DIR", value_name = "DIR", default_value = DEFAULT_FONT_DIR)]
    pub font_dir: std::path::PathBuf,

    /// Site latitude, deg, positive north: Earth's rate in the gyro biases of the error
    /// model (service-contract.md, "The IMU's whole error model"); without it a gyro bias
    /// is null with the reason.
    #[arg(long, env = "STATION_SITE_LATITUDE_DEG", value_parser = latitude_deg, allow_hyphen_values = true)]
    pub site_latitude_deg: Option<f64>,
}

/// A station id: 1 to 64 letters, digits, `.`, `_` or `-`.
fn station_name(s: &str) -> Result<String, String> {
    let ok = !s.is_empty()
        && s.len() <= 64
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if ok {
        Ok(s.to_string())
    } else {
        Err(format!(
            "a station id is 1 to 64 letters, digits, '.', '_' or '-', not {s:?}"
        ))
    }
}

fn latitude_deg(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && (-90.0..=90.0).contains(&v) => Ok(v),
        _ => Err(format!("expected a latitude within -90..90 deg, got {s:?}")),
    }
}

fn positive_f64(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("expected a positive number, got {s:?}")),
    }
}

fn non_negative_f64(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("expected a non-negative number, got {s:?}")),
    }
}

impl Config {
    /// `--station-id`, else the host name (cleaned to a station id), else `station`.
    pub fn station_id(&self) -> String {
        if let Some(id) = &self.station_id {
            return id.clone();
        }
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .or_else(|_| std::fs::read_to_string("/etc/hostname"))
            .unwrap_or_default();
        let clean: String = host
            .trim()
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') {
                    c
                } else {
                    '-'
                }
            })
            .take(64)
            .collect();
        if clean.is_empty() {
            "station".into()
        } else {
            clean
        }
    }

    /// The Type B inputs of the uncertainty budget.
    /// The table geometry in force: `--table-geometry`'s, else the method's default.
    pub fn geometry(&self) -> calib_solver::geometry::TableGeometry {
        self.table_geometry
            .as_ref()
            .map(|g| crate::table_geometry::to_solver(&g.wiring))
            .unwrap_or_default()
    }

    pub fn type_b(&self) -> TypeBInputs {
        TypeBInputs {
            table_angle_arcsec: self.typeb_table_angle_arcsec,
            rate_ppm: self.typeb_rate_ppm,
            misalignment_mrad: self.typeb_misalignment_mrad,
            scale_factor_ppm: self.typeb_scale_factor_ppm,
            axis_intersection_mm: self.typeb_axis_intersection_mm,
            gating_samples: self.typeb_gating_samples,
            imu_clock_ppm: self.typeb_imu_clock_ppm,
            expected_arm_mm: self.typeb_expected_arm_mm,
            ..TypeBInputs::default()
        }
    }

    /// The IMU noise model used by plan prediction (at the station's sample rate).
    pub fn noise(&self) -> NoiseModel {
        NoiseModel {
            rate_hz: self.imu_rate,
            noise_density_ug_rthz: self.noise_density_ug_rthz,
            bias_random_walk_ug_rts: self.noise_bias_walk_ug_rts,
        }
    }

    /// The defaults, as if started with no flags and no environment (for tests).
    pub fn defaults() -> Config {
        Config::parse_from_env_free(["server"])
    }

    /// Parses `args` ignoring the `STATION_*` environment (for tests).
    pub fn parse_from_env_free<I, T>(args: I) -> Config
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        use clap::{CommandFactory, FromArgMatches};
        let mut cmd = Config::command();
        let ids: Vec<String> = cmd
            .get_arguments()
            .map(|a| a.get_id().to_string())
            .collect();
        for id in ids {
            cmd = cmd.mut_arg(id, |a| a.env(None::<&str>));
        }
        let m = cmd.get_matches_from(args);
        Config::from_arg_matches(&m).expect("station flags")
    }
}

/// `--park-deg A1,A2,A3`: controller angles of axes 1, 2, 3 where a completed run, and
/// `POST /api/table/park`, leave the table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParkDeg(pub [f64; 3]);

impl Default for ParkDeg {
    fn default() -> Self {
        ParkDeg([0.0; 3])
    }
}

impl FromStr for ParkDeg {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || format!("{s:?}: expected three angles A1,A2,A3 in degrees, e.g. 0,0,0");
        let v: Vec<f64> = s
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| bad())?;
        match v[..] {
            [a, b, c] => {
                for (i, x) in [a, b, c].iter().enumerate() {
                    if !(x.is_finite() && x.abs() <= 360.0) {
                        return Err(format!(
                            "{s:?}: the angle of axis {} must be within ±360°",
                            i + 1
                        ));
                    }
                }
                Ok(ParkDeg([a, b, c]))
            }
            _ => Err(bad()),
        }
    }
}

impl fmt::Display for ParkDeg {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let [a, b, c] = self.0;
        write!(f, "{a},{b},{c}")
    }
}

/// `--allow-origin` value parser: `scheme://host[:port]` (no path), normalised.
pub fn normalize_origin(s: &str) -> Result<String, String> {
    let t = s.trim().trim_end_matches('/').to_ascii_lowercase();
    let Some((scheme, rest)) = t.split_once("://") else {
        return Err(format!(
            "expected an origin like http://host:port, got {s:?}"
        ));
    };
    if !matches!(scheme, "http" | "https") || rest.is_empty() || rest.contains(['/', '?', '#']) {
        return Err(format!(
            "expected an origin like http://host:port (no path), got {s:?}"
        ));
    }
    let (host, port) = split_host_port(rest);
    let default_port = if scheme == "https" { 443 } else { 80 };
    Ok(match port {
        Some(p) if p != default_port => format!("{scheme}://{host}:{p}"),
        _ => format!("{scheme}://{host}"),
    })
}

/// `host[:port]` → (host lower-cased, port); IPv6 literals keep their brackets.
pub(crate) fn split_host_port(s: &str) -> (String, Option<u16>) {
    let s = s.trim();
    if s.starts_with('[') {
        if let Some(end) = s.find(']') {
            let host = s[..=end].to_ascii_lowercase();
            let port = s[end + 1..].strip_prefix(':').and_then(|p| p.parse().ok());
            return (host, port);
        }
        return (s.to_ascii_lowercase(), None);
    }
    match s.rsplit_once(':') {
        Some((h, p)) if !h.contains(':') => (h.to_ascii_lowercase(), p.parse().ok()),
        _ => (s.to_ascii_lowercase(), None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_contract() {
        let c = Config::defaults();
        assert_eq!(c.listen.to_string(), "127.0.0.1:8080");
        assert_eq!(c.db, "sqlite://data/station.db");
        assert_eq!(c.table, DeviceSpec::Sim);
        assert_eq!(c.imu, DeviceSpec::Sim);
        assert_eq!(c.imu_format, ImuFormat::Kvh1750a);
        assert_eq!(c.imu_rate, 1000.0);
        assert_eq!(c.imu_gyro, GyroWords::Delta);
        assert_eq!(c.api_token, None);
        assert_eq!(c.sim_speed, Speed::Max);
    }

    #[test]
    fn every_flag_has_a_station_env_var() {
        use clap::CommandFactory;
        for a in Config::command().get_arguments() {
            let id = a.get_id().as_str();
            if id == "help" || id == "version" {
                continue;
            }
            let env = a
                .get_env()
                .unwrap_or_else(|| panic!("--{id} has no env var"));
            // The contract names `--station-id`'s variable `STATION_ID`.
            let expected = match id {
                "station_id" => "STATION_ID".to_string(),
                _ => format!("STATION_{}", id.to_uppercase()),
            };
            assert_eq!(env.to_str(), Some(expected.as_str()), "--{id}");
        }
    }

    #[test]
    fn bad_values_are_rejected_naming_the_flag() {
        let e = Config::command_for_test()
            .try_get_matches_from(["server", "--imu-rate", "0"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("--imu-rate"), "{e}");
        let e = Config::command_for_test()
            .try_get_matches_from(["server", "--imu-format", "xyz"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("--imu-format"), "{e}");
        let c =
            Config::parse_from_env_free(["server", "--sim-speed", "20", "--imu-format", "vnimu"]);
        assert_eq!(c.sim_speed, Speed::Factor(20.0));
        assert_eq!(c.imu_format, ImuFormat::Vnimu);
    }

    /// `--site-latitude-deg`: optional, −90..90 (negative south), refused outside naming it.
    #[test]
    fn site_latitude_is_optional_and_checked() {
        assert_eq!(Config::defaults().site_latitude_deg, None);
        let c = Config::parse_from_env_free(["server", "--site-latitude-deg", "-33.9"]);
        assert_eq!(c.site_latitude_deg, Some(-33.9));
        let e = Config::command_for_test()
            .try_get_matches_from(["server", "--site-latitude-deg", "91"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("--site-latitude-deg"), "{e}");
    }

    impl Config {
        fn command_for_test() -> clap::Command {
            use clap::CommandFactory;
            Config::command()
        }
    }

    #[test]
    fn park_deg_parses_three_angles_and_names_the_problem() {
        assert_eq!("0,0,0".parse::<ParkDeg>(), Ok(ParkDeg([0.0; 3])));
        assert_eq!(
            " 90, -45 ,10.5".parse::<ParkDeg>(),
            Ok(ParkDeg([90.0, -45.0, 10.5]))
        );
        assert_eq!(ParkDeg([90.0, -45.0, 10.5]).to_string(), "90,-45,10.5");
        for bad in ["", "1,2", "1,2,3,4", "a,b,c", "0,0,nan"] {
            assert!(bad.parse::<ParkDeg>().is_err(), "{bad}");
        }
        let e = "0,400,0".parse::<ParkDeg>().unwrap_err();
        assert!(e.contains("axis 2"), "{e}");
    }
}
