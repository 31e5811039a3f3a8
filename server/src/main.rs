//! The calibration station (`cargo run --release -p server -- --help`).
fn main() -> std::process::ExitCode {
    server::main_entry()
}
