//! The simulated table + IMU on two real pseudo-terminals, as a process (the same
//! `table_driver::sim::pty::spawn_on_ptys` that `table-sim` serves). Prints
//! `TABLE=<path>`, `IMU=<path>` and `TRUTH=<json>` on stdout, then serves until killed.
//! Built in this package so that the tests can spawn it (`CARGO_BIN_EXE_pty-sim`).

use std::io::Write;

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let cfg = table_driver::sim::SimConfig::default();
    let sim = match table_driver::sim::pty::spawn_on_ptys(cfg, None, None) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("pty-sim: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let truth = serde_json::to_string(&sim.truth).unwrap_or_default();
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "TABLE={}", sim.table_path.display());
    let _ = writeln!(out, "IMU={}", sim.imu_path.display());
    let _ = writeln!(out, "TRUTH={truth}");
    let _ = out.flush();
    drop(out);
    let _ = tokio::signal::ctrl_c().await;
    drop(sim);
    std::process::ExitCode::SUCCESS
}
