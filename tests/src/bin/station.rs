//! The station's `server` binary, built inside this package so that the end-to-end
//! tests can spawn it as a process (`env!("CARGO_BIN_EXE_station")`).
fn main() -> std::process::ExitCode {
    server::main_entry()
}
