//! A controller slow to take up a command: for a while after `MOVEABS` / `RATE` its
//! `STAT?` still shows the previous command's "in position" / "at rate". The client's
//! waits read the position or rate back and end only once the controller shows the new
//! command done, whatever that lag (no fixed pause after the command).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use table_driver::table::{self, Axis, ClientConfig};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader, DuplexStream};

/// How many `STAT?` answers still show the previous command's state after a new one.
const LAG: u32 = 8;

/// The lagging controller's one axis: what it reports, and the command it has yet to
/// take up (after `LAG` more status reads).
#[derive(Default)]
struct Axis1 {
    pos: f64,
    rate: f64,
    rate_mode: bool,
    pending: Option<(f64, u32)>,
    stat_reads: u32,
    /// `STAT?` reads before a command is taken up.
    lag: u32,
}

impl Axis1 {
    fn status(&mut self) -> &'static str {
        self.stat_reads += 1;
        if let Some((to, left)) = self.pending {
            if left > 0 {
                self.pending = Some((to, left - 1));
            } else {
                self.pending = None;
                if self.rate_mode {
                    self.rate = to;
                } else {
                    self.pos = to;
                }
            }
        }
        // enabled | homed | in position (0x7), or enabled | homed | at rate (0x13).
        if self.rate_mode { "0x13" } else { "0x7" }
    }
}

/// Answers the station protocol for axis 1 with the lag; `state` is shared with the test.
async fn controller(io: DuplexStream, state: Arc<Mutex<Axis1>>) {
    let (r, mut w) = tokio::io::split(io);
    let mut lines = BufReader::new(r).lines();
    while let Ok(Some(line)) = lines.next_line().await {
        let words: Vec<&str> = line.split_whitespace().collect();
        let reply = {
            let mut a = state.lock().unwrap();
            match words.as_slice() {
                ["MODE", "1", "POS"] => {
                    a.rate_mode = false;
                    "%".to_string()
                }
                ["MODE", "1", "RATE"] => {
                    a.rate_mode = true;
                    "%".to_string()
                }
                ["MOVEABS", "1", deg, ..] | ["RATE", "1", deg, ..] => {
                    a.pending = Some((deg.parse().unwrap(), a.lag));
                    "%".to_string()
                }
                ["STOP", ..] | ["ABORT"] => {
                    a.pending = None;
                    "%".to_string()
                }
                ["STAT?", "1"] => format!("%{}", a.status()),
                ["POS?", "1"] => format!("%{:+.6}", a.pos),
                ["VEL?", "1"] => format!("%{:+.6}", a.rate),
                ["ERR?"] => "%0,NO ERROR".to_string(),
                _ => "!1,UNKNOWN COMMAND".to_string(),
            }
        };
        if w.write_all(format!("{reply}\n").as_bytes()).await.is_err() {
            break;
        }
    }
}

/// A client on the lagging controller (`lag`: `STAT?` reads before it takes a command
/// up; `u32::MAX` is never, within any test's time).
fn rig(lag: u32) -> (table::TableHandle, Arc<Mutex<Axis1>>) {
    let (station, device) = tokio::io::duplex(4096);
    let state = Arc::new(Mutex::new(Axis1 {
        lag,
        ..Axis1::default()
    }));
    tokio::spawn(controller(device, state.clone()));
    let cfg = ClientConfig {
        poll_period: Duration::from_millis(1),
        ..ClientConfig::default()
    };
    let (table, _task) = table::spawn_with(station, cfg);
    (table, state)
}

const LONG: Duration = Duration::from_secs(20);

#[tokio::test]
async fn a_move_waits_until_the_controller_shows_the_new_position() {
    let (table, state) = rig(LAG);
    table.set_mode(Axis::Outer, table::Mode::Pos).await.unwrap();
    table.move_to(Axis::Outer, 90.0, None, LONG).await.unwrap();
    let a = state.lock().unwrap();
    assert_eq!(
        a.pos, 90.0,
        "move_to returned before the controller got there"
    );
    assert!(a.stat_reads > LAG, "{} status reads", a.stat_reads);
}

#[tokio::test]
async fn a_spin_waits_until_the_controller_shows_the_new_rate() {
    let (table, state) = rig(LAG);
    table
        .set_mode(Axis::Outer, table::Mode::Rate)
        .await
        .unwrap();
    table.spin(Axis::Outer, 20.0, None, LONG).await.unwrap();
    assert_eq!(state.lock().unwrap().rate, 20.0);
    // From one rate to another: the old "at rate" is not the new one's.
    table.spin(Axis::Outer, -45.0, None, LONG).await.unwrap();
    assert_eq!(
        state.lock().unwrap().rate,
        -45.0,
        "spin returned at the old rate"
    );
}

#[tokio::test]
async fn a_move_the_controller_never_takes_up_times_out() {
    let (table, state) = rig(u32::MAX);
    table.set_mode(Axis::Outer, table::Mode::Pos).await.unwrap();
    let err = table
        .move_to(Axis::Outer, 45.0, None, Duration::from_millis(500))
        .await
        .unwrap_err();
    assert!(
        matches!(err, table::TableError::Timeout { .. }),
        "a stale in-position is not arrival: {err:?}"
    );
    assert_eq!(state.lock().unwrap().pos, 0.0);
}
