//! The station's log when it is not written to a terminal (a pipe, a log file): plain
//! text, no ANSI colour codes; and a device absent at start is logged with the reason
//! while the station starts anyway.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use station_tests::{Proc, fresh_db_url};

const STATION: &str = env!("CARGO_BIN_EXE_station");

#[test]
fn logs_to_a_pipe_have_no_colour_codes_and_name_an_absent_device() {
    let dir = tempfile::tempdir().unwrap();
    let db = fresh_db_url(dir.path());
    let mut child = Command::new(STATION)
        .args(["--listen", "127.0.0.1:0", "--db", &db])
        .args(["--table", "serial:/nonexistent/ttyUSB-table"])
        .args(["--imu", "serial:/nonexistent/ttyUSB-imu"])
        .env_remove("NO_COLOR")
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let _proc = Proc(child);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut lines = Vec::new();
    while !lines.iter().any(|l: &String| l.contains("http://")) {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(l) => lines.push(l),
            Err(_) => panic!("the station did not report ready: {lines:#?}"),
        }
    }
    let all = lines.join("\n");
    assert!(!all.contains('\u{1b}'), "ANSI codes in a piped log:\n{all}");
    assert!(
        all.contains("/nonexistent/ttyUSB-table") && all.contains("No such file or directory"),
        "the absent table is logged with the reason:\n{all}"
    );
}
