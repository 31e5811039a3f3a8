//! The simulated table + IMU on two real pseudo-terminals, as a process (the same
//! `table_driver::sim::pty::spawn_on_ptys` that `table-sim` serves). Prints
//! `TABLE=<path>`, `IMU=<path>` and `TRUTH=<json>` on stdout, then serves until killed.
//! Built in this package so that the tests can spawn it (`CARGO_BIN_EXE_pty-sim`).
//!
//! Options (all optional): `--table-geometry FILE` (wire the table as the station's
//! `--table-geometry` file says), `--ideal-imu` (a perfect IMU), `--table-link PATH` and
//! `--imu-link PATH` (symlinks to the ptys, replaced if they exist), `--dialect
//! acutrol3000` with `--framing header|line` (the controller speaks ACL), `--tcp ADDR`
//! (the controller listens on TCP: `TABLE=tcp:HOST:PORT`). With the Acutrol3000 every
//! interlock transition is printed as `INTERLOCK axis=<n> state=<open|closed|fault>`.

use std::io::Write;
use std::path::PathBuf;

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let mut cfg = table_driver::sim::SimConfig::default();
    let (mut table_link, mut imu_link) = (None::<PathBuf>, None::<PathBuf>);
    let mut tcp = None::<String>;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().map(PathBuf::from);
        match a.as_str() {
            "--table-geometry" => {
                let Some(p) = value() else {
                    eprintln!("pty-sim: --table-geometry needs a FILE");
                    return std::process::ExitCode::FAILURE;
                };
                match table_driver::table::Wiring::load(&p) {
                    Ok(w) => cfg.set_wiring(w),
                    Err(e) => {
                        eprintln!("pty-sim: --table-geometry {e}");
                        return std::process::ExitCode::FAILURE;
                    }
                }
            }
            "--ideal-imu" => cfg.imu = cfg.imu.ideal(),
            "--table-link" => table_link = value(),
            "--imu-link" => imu_link = value(),
            "--dialect" | "--framing" | "--tcp" => {
                let Some(v) = args.next() else {
                    eprintln!("pty-sim: {a} needs a value");
                    return std::process::ExitCode::FAILURE;
                };
                match a.as_str() {
                    "--dialect" => match v.parse() {
                        Ok(d) => cfg.table.dialect = d,
                        Err(e) => {
                            eprintln!("pty-sim: --dialect: {e}");
                            return std::process::ExitCode::FAILURE;
                        }
                    },
                    "--framing" => cfg.table.acutrol.framing = v,
                    _ => tcp = Some(v),
                }
            }
            other => {
                eprintln!("pty-sim: unknown argument {other:?}");
                return std::process::ExitCode::FAILURE;
            }
        }
    }
    use table_driver::sim::pty::TableLink;
    if let Err(e) = cfg.validate() {
        eprintln!("pty-sim: {e}");
        return std::process::ExitCode::FAILURE;
    }
    let link = match &tcp {
        None => TableLink::Pty(table_link.as_deref()),
        Some(addr) => match std::net::TcpListener::bind(addr) {
            Ok(l) => TableLink::Tcp(l),
            Err(e) => {
                eprintln!("pty-sim: --tcp {addr}: {e}");
                return std::process::ExitCode::FAILURE;
            }
        },
    };
    let sim = match table_driver::sim::pty::spawn_with(cfg, link, imu_link.as_deref()) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("pty-sim: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let truth = serde_json::to_string(&sim.truth).unwrap_or_default();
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
    let _ = writeln!(out, "TRUTH={truth}");
    let _ = out.flush();
    drop(out);
    let monitor = sim.monitor.clone();
    tokio::spawn(async move {
        let mut shown = 0;
        loop {
            let log = monitor.interlock_log();
            if log.len() > shown {
                let mut out = std::io::stdout().lock();
                for e in &log[shown..] {
                    let state = serde_json::to_value(e.state).unwrap_or_default();
                    let state = state.as_str().unwrap_or_default();
                    let _ = writeln!(out, "INTERLOCK axis={} state={state}", e.axis);
                }
                let _ = out.flush();
                shown = log.len();
            }
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
    });
    let _ = tokio::signal::ctrl_c().await;
    drop(sim);
    std::process::ExitCode::SUCCESS
}
