//! `table-sim`: the simulated table + IMU on two pseudo-terminals.
//!
//! Prints one line per device, `TABLE=<path>` and `IMU=<path>` (then, with
//! `--print-truth`, `TRUTH=<json>`), and serves until killed. Settings come from
//! `--config FILE` (TOML, see `table_driver::sim::SimConfig`), overridden by flags.
//!
//! `--dialect acutrol3000` makes the controller speak ACL (`--framing header|line`);
//! `--tcp ADDR` serves the controller on TCP instead of a pty (`TABLE=tcp:HOST:PORT`).
//! With the Acutrol3000 every interlock transition is printed as it happens:
//! `INTERLOCK axis=<n> state=<open|closed|fault> t=<sim s>`.

use std::io::Write;
use std::path::PathBuf;

use clap::Parser;
use table_driver::imu::{GyroWords, ImuFormat};
use table_driver::sim::pty::{TableLink, spawn_with};
use table_driver::sim::{SimConfig, Speed};

#[derive(Debug, Parser)]
#[command(
    name = "table-sim",
    about = "Simulated three-axis table + IMU on two ptys"
)]
struct Args {
    /// TOML file with a SimConfig (flags below override it).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Also make a symlink to the table pty here.
    #[arg(long)]
    table_link: Option<PathBuf>,
    /// Also make a symlink to the IMU pty here.
    #[arg(long)]
    imu_link: Option<PathBuf>,
    /// Print the truth (lever arms, axes, imperfections) as `TRUTH=<json>`.
    #[arg(long)]
    print_truth: bool,
    /// Print the effective configuration as TOML to stderr.
    #[arg(long)]
    print_config: bool,
    /// Wire the table as this file says: the station's `--table-geometry` format
    /// (`[outer]`/`[middle]`/`[inner]` with `controller_axis`, `sign`, `zero_offset_deg`).
    #[arg(long, value_name = "FILE")]
    table_geometry: Option<PathBuf>,

    #[arg(long)]
    seed: Option<u64>,
    /// `max` (as fast as the IMU reader reads), `realtime`, or a factor (`10`).
    #[arg(long)]
    speed: Option<Speed>,
    /// IMU format: `kvh1750a` or `vnimu`.
    #[arg(long)]
    format: Option<ImuFormat>,
    /// IMU output rate, Hz.
    #[arg(long)]
    rate_hz: Option<f64>,
    /// KVH gyro words: `delta` or `rate`.
    #[arg(long)]
    gyro: Option<GyroWords>,

    /// Outer axis tilt from the vertical, arcsec.
    #[arg(long)]
    tilt_arcsec: Option<f64>,
    /// Direction of the tilt, deg (from X_B towards Z_B).
    #[arg(long)]
    tilt_azimuth_deg: Option<f64>,
    /// True β = reported + this, deg.
    #[arg(long, allow_hyphen_values = true)]
    middle_offset_deg: Option<f64>,
    /// True γ = reported + this, deg.
    #[arg(long, allow_hyphen_values = true)]
    inner_offset_deg: Option<f64>,
    /// ε: true outer-axis rate = commanded × (1 + ε).
    #[arg(long, allow_hyphen_values = true)]
    rate_scale_error: Option<f64>,

    /// Lever arm of accelerometer K from O, mm: `K=X,Y,Z` (repeatable), e.g. `1=28,-4,6`.
    #[arg(long = "rho0-mm", value_name = "K=X,Y,Z", allow_hyphen_values = true)]
    rho0_mm: Vec<String>,
    /// White noise density of every accelerometer, µg/√Hz.
    #[arg(long)]
    accel_noise_ug_per_sqrt_hz: Option<f64>,
    /// Angle random walk of every gyro, °/√h.
    #[arg(long)]
    gyro_arw_deg_per_sqrt_h: Option<f64>,
    /// A perfect IMU: no bias, noise, scale, misalignment or quantisation.
    #[arg(long)]
    ideal_imu: bool,

    /// The controller's command language: `station` or `acutrol3000`.
    #[arg(long)]
    dialect: Option<table_driver::sim::table_model::SimDialect>,
    /// Acutrol3000 reply framing: `header` or `line`.
    #[arg(long)]
    framing: Option<table_driver::table::acl::Framing>,
    /// Serve the controller on TCP at this address (e.g. `127.0.0.1:0`) instead of a pty.
    #[arg(long, value_name = "ADDR")]
    tcp: Option<String>,
}

fn parse_rho(s: &str) -> Result<(usize, [f64; 3]), String> {
    let bad = || format!("--rho0-mm {s:?}: expected K=X,Y,Z with K in 1..3, e.g. 1=28,-4,6");
    let (k, v) = s.split_once('=').ok_or_else(bad)?;
    let k: usize = k.trim().parse().map_err(|_| bad())?;
    if !(1..=3).contains(&k) {
        return Err(bad());
    }
    let v: Vec<f64> = v
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    match v[..] {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok((k - 1, [x, y, z])),
        _ => Err(bad()),
    }
}

fn build_config(args: &Args) -> Result<SimConfig, String> {
    let mut cfg = match &args.config {
        Some(p) => SimConfig::load(p).map_err(|e| e.to_string())?,
        None => SimConfig::default(),
    };
    if let Some(v) = args.seed {
        cfg.seed = v;
    }
    if let Some(v) = args.speed {
        cfg.speed = v;
    }
    if let Some(v) = args.format {
        cfg.format = v;
    }
    if let Some(v) = args.rate_hz {
        cfg.rate_hz = v;
    }
    if let Some(v) = args.gyro {
        cfg.gyro = v;
    }
    let t = &mut cfg.table;
    for (dst, src) in [
        (&mut t.tilt_arcsec, args.tilt_arcsec),
        (&mut t.tilt_azimuth_deg, args.tilt_azimuth_deg),
        (&mut t.middle_offset_deg, args.middle_offset_deg),
        (&mut t.inner_offset_deg, args.inner_offset_deg),
        (&mut t.rate_scale_error, args.rate_scale_error),
    ] {
        if let Some(v) = src {
            *dst = v;
        }
    }
    if let Some(p) = &args.table_geometry {
        let w =
            table_driver::table::Wiring::load(p).map_err(|e| format!("--table-geometry {e}"))?;
        cfg.set_wiring(w);
    }
    if args.ideal_imu {
        cfg.imu = cfg.imu.ideal();
    }
    if let Some(d) = args.dialect {
        cfg.table.dialect = d;
    }
    if let Some(f) = args.framing {
        cfg.table.acutrol.framing = f.to_string();
    }
    for s in &args.rho0_mm {
        let (k, rho) = parse_rho(s)?;
        cfg.imu.accelerometers[k].rho0_mm = rho;
    }
    if let Some(v) = args.accel_noise_ug_per_sqrt_hz {
        for a in &mut cfg.imu.accelerometers {
            a.noise_density_ug_per_sqrt_hz = v;
        }
    }
    if let Some(v) = args.gyro_arw_deg_per_sqrt_h {
        for g in &mut cfg.imu.gyros {
            g.arw_deg_per_sqrt_h = v;
        }
    }
    cfg.validate().map_err(|e| e.to_string())?;
    Ok(cfg)
}

#[tokio::main]
async fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let cfg = match build_config(&args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("table-sim: {e}");
            std::process::exit(2);
        }
    };
    if args.print_config {
        match toml::to_string(&cfg) {
            Ok(t) => eprintln!("{t}"),
            Err(e) => eprintln!("table-sim: cannot print config: {e}"),
        }
    }
    let link = match &args.tcp {
        None => TableLink::Pty(args.table_link.as_deref()),
        Some(addr) => match std::net::TcpListener::bind(addr) {
            Ok(l) => TableLink::Tcp(l),
            Err(e) => {
                eprintln!("table-sim: --tcp {addr}: {e}");
                std::process::exit(1);
            }
        },
    };
    let sim = match spawn_with(cfg, link, args.imu_link.as_deref()) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("table-sim: {e}");
            std::process::exit(1);
        }
    };
    let mut out = std::io::stdout().lock();
    match sim.table_tcp {
        Some(a) => {
            let _ = writeln!(out, "TABLE=tcp:{a}");
        }
        None => {
            let _ = writeln!(out, "TABLE={}", sim.table_path.display());
        }
    }
    let _ = writeln!(out, "IMU={}", sim.imu_path.display());
    if args.print_truth {
        match serde_json::to_string(&sim.truth) {
            Ok(j) => {
                let _ = writeln!(out, "TRUTH={j}");
            }
            Err(e) => eprintln!("table-sim: cannot print truth: {e}"),
        }
    }
    let _ = out.flush();
    drop(out);
    tracing::info!(
        table = %sim.table_path.display(),
        imu = %sim.imu_path.display(),
        format = %sim.imu_config.format,
        rate_hz = sim.imu_config.rate_hz,
        "table-sim serving"
    );

    let monitor = sim.monitor.clone();
    tokio::spawn(async move {
        let mut shown = 0;
        loop {
            let log = monitor.interlock_log();
            if log.len() > shown {
                let mut out = std::io::stdout().lock();
                for e in &log[shown..] {
                    let state = serde_json::to_value(e.state)
                        .ok()
                        .and_then(|v| v.as_str().map(str::to_string))
                        .unwrap_or_default();
                    let _ = writeln!(
                        out,
                        "INTERLOCK axis={} state={state} t={:.3}",
                        e.axis, e.t_s
                    );
                }
                let _ = out.flush();
                shown = log.len();
            }
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
    });
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("install SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
    tracing::info!("table-sim: shutting down");
    // Dropping the simulator closes the ptys and removes the symlinks.
    drop(sim);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rho_flags_parse_and_bad_ones_are_named() {
        assert_eq!(parse_rho("1=28,-4,6"), Ok((0, [28.0, -4.0, 6.0])));
        assert_eq!(parse_rho("3=7, -6, 42"), Ok((2, [7.0, -6.0, 42.0])));
        for bad in ["4=1,2,3", "1=1,2", "x=1,2,3", "1=a,b,c", "1,2,3"] {
            assert!(parse_rho(bad).unwrap_err().contains(bad), "{bad}");
        }
    }

    #[test]
    fn flags_override_the_defaults() {
        let args = Args::parse_from([
            "table-sim",
            "--seed",
            "9",
            "--speed",
            "10",
            "--format",
            "vnimu",
            "--rate-hz",
            "200",
            "--tilt-arcsec",
            "5",
            "--inner-offset-deg",
            "-0.01",
            "--rho0-mm",
            "2=-5,35,3",
            "--ideal-imu",
        ]);
        let c = build_config(&args).unwrap();
        assert_eq!(c.seed, 9);
        assert_eq!(c.speed, Speed::Factor(10.0));
        assert_eq!(c.format, ImuFormat::Vnimu);
        assert_eq!(c.rate_hz, 200.0);
        assert_eq!(c.table.tilt_arcsec, 5.0);
        assert_eq!(c.table.inner_offset_deg, -0.01);
        assert_eq!(c.imu.accelerometers[1].rho0_mm, [-5.0, 35.0, 3.0]);
        assert_eq!(c.imu.accelerometers[0].noise_density_ug_per_sqrt_hz, 0.0);
        let bad = Args::parse_from(["table-sim", "--rate-hz", "0"]);
        assert!(build_config(&bad).unwrap_err().contains("rate_hz"));
    }
}
