//! The table client against the in-process simulator: the operations a procedure uses,
//! the spec's status bits, and every injected fault ending in its typed error with the
//! table stopped.

use std::time::Duration;

use table_driver::sim::{FaultHandle, SimConfig, SimMonitor, Speed, spawn_in_process};
use table_driver::table::{
    self, Axis, AxisSel, ClientConfig, ErrorCode, Mode, Status, TableError, TableHandle,
};
use tokio::io::AsyncReadExt;

struct Rig {
    table: TableHandle,
    faults: FaultHandle,
    monitor: SimMonitor,
}

/// A simulator at max speed whose IMU stream is read (and discarded) so that its
/// clock runs, and a client with short timeouts.
fn rig(cfg: SimConfig, client: ClientConfig) -> Rig {
    let sim = spawn_in_process(cfg).unwrap();
    let mut imu = sim.imu_io;
    tokio::spawn(async move {
        let mut buf = vec![0u8; 1 << 16];
        while let Ok(n) = imu.read(&mut buf).await {
            if n == 0 {
                break;
            }
        }
    });
    let (table, _task) = table::spawn_with(sim.table_io, client);
    Rig {
        table,
        faults: sim.faults,
        monitor: sim.monitor,
    }
}

fn fast_client() -> ClientConfig {
    ClientConfig {
        reply_timeout: Duration::from_millis(300),
        ..ClientConfig::default()
    }
}

const LONG: Duration = Duration::from_secs(20);

/// Polls `cond` until it holds; panics naming `what` if it has not within `within`.
/// (The simulator's clock runs on a shared, loaded CPU: never a fixed sleep, then assert.)
async fn eventually(what: &str, within: Duration, cond: impl Fn() -> bool) {
    let deadline = std::time::Instant::now() + within;
    while !cond() {
        assert!(
            std::time::Instant::now() < deadline,
            "{what}: not within {within:?}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test]
async fn identify_move_spin_stop() {
    let r = rig(SimConfig::default(), fast_client());
    let id = r.table.identify().await.unwrap();
    assert_eq!(id.to_string(), "SIMTABLE,3AX-SIM,0001,1.0");
    assert_eq!(id.maker, "SIMTABLE");

    r.table.set_mode(Axis::Middle, Mode::Pos).await.unwrap();
    r.table
        .move_to(Axis::Middle, 45.0, Some(10.0), LONG)
        .await
        .unwrap();
    assert_eq!(r.table.position(Axis::Middle).await.unwrap(), 45.0);
    assert_eq!(
        r.table.status(Axis::Middle).await.unwrap(),
        Status::ENABLED | Status::HOMED | Status::IN_POSITION
    );
    r.table
        .move_to(Axis::Inner, -45.0, None, LONG)
        .await
        .unwrap();
    // The true angles carry the simulated offsets.
    let g = r.monitor.gimbal_state();
    assert!((g.angle_rad[1].to_degrees() - (45.0 + 0.004)).abs() < 1e-9);
    assert!((g.angle_rad[2].to_degrees() - (-45.0 - 0.003)).abs() < 1e-9);

    r.table.set_mode(Axis::Outer, Mode::Rate).await.unwrap();
    assert_eq!(r.table.mode(Axis::Outer).await.unwrap(), Mode::Rate);
    r.table
        .spin(Axis::Outer, 20.0, Some(5.0), LONG)
        .await
        .unwrap();
    assert_eq!(
        r.table.status(Axis::Outer).await.unwrap(),
        Status::ENABLED | Status::HOMED | Status::AT_RATE
    );
    assert_eq!(r.table.rate(Axis::Outer).await.unwrap(), 20.0);
    let snap = r.table.snapshot();
    assert!(snap.connected);
    assert_eq!(snap.axes[0].rate_dps, Some(20.0));
    assert_eq!(snap.axes[1].angle_deg, Some(45.0));

    let err = r
        .table
        .move_to(Axis::Outer, 10.0, None, LONG)
        .await
        .unwrap_err();
    assert_eq!(
        err,
        TableError::Rejected {
            code: 4,
            text: "WRONG MODE".into()
        }
    );
    // The client drained the FIFO after the rejection.
    assert!(r.table.errors().await.unwrap().is_empty());

    r.table.stop_and_wait(Axis::Outer, LONG).await.unwrap();
    assert_eq!(r.table.rate(Axis::Outer).await.unwrap(), 0.0);
    r.table.set_mode(Axis::Outer, Mode::Pos).await.unwrap();
    r.table.home(AxisSel::All, LONG).await.unwrap();
    for a in Axis::ALL {
        assert!(r.table.position(a).await.unwrap().abs() < 1e-9, "{a}");
    }
}

#[tokio::test]
async fn latched_fault_during_spin_is_typed_and_table_stops() {
    let r = rig(SimConfig::default(), fast_client());
    r.table.set_mode(Axis::Outer, Mode::Rate).await.unwrap();
    r.table.spin(Axis::Outer, 90.0, None, LONG).await.unwrap();
    r.faults.latch_fault(ErrorCode::FollowingError);
    let err = r
        .table
        .spin(Axis::Outer, 60.0, None, LONG)
        .await
        .unwrap_err();
    assert_eq!(
        err,
        TableError::Fault {
            code: 21,
            text: "FOLLOWING ERROR".into()
        }
    );
    // Stopped: the axis brakes to rest.
    eventually("the table at rest after the fault", LONG, || {
        r.monitor.with_table(|t| t.at_rest())
    })
    .await;
    r.table.clear().await.unwrap();
    r.table.spin(Axis::Outer, 30.0, None, LONG).await.unwrap();
}

#[tokio::test]
async fn fault_while_waiting_in_position_is_read_from_the_fifo() {
    let r = rig(
        SimConfig {
            speed: Speed::Factor(5.0),
            ..SimConfig::default()
        },
        fast_client(),
    );
    // The fault comes once the move is under way (the client then waits in position).
    let (faults, monitor) = (r.faults.clone(), r.monitor.clone());
    tokio::spawn(async move {
        eventually("the inner axis moving", LONG, || {
            monitor.with_table(|t| t.reported_rate_dps(Axis::Inner) != 0.0)
        })
        .await;
        faults.latch_fault(ErrorCode::EStop);
    });
    let t0 = std::time::Instant::now();
    let err = r
        .table
        .move_to(Axis::Inner, 150.0, Some(10.0), LONG)
        .await
        .unwrap_err();
    assert_eq!(
        err,
        TableError::Fault {
            code: 23,
            text: "E-STOP".into()
        }
    );
    assert!(t0.elapsed() < Duration::from_secs(2));
    eventually("the table at rest after the E-STOP", LONG, || {
        r.monitor.with_table(|t| t.at_rest())
    })
    .await;
    let snap = r.table.snapshot();
    assert!(snap.last_error.unwrap().contains("E-STOP"));
    assert_eq!(snap.last_fault, Some((23, "E-STOP".to_string())));
    r.table.clear().await.unwrap();
    assert_eq!(r.table.snapshot().last_fault, None);
}

#[tokio::test]
async fn interlock_blocks_motion_commands() {
    let r = rig(SimConfig::default(), fast_client());
    r.faults.set_interlock(true);
    let err = r
        .table
        .move_to(Axis::Middle, 10.0, None, LONG)
        .await
        .unwrap_err();
    assert_eq!(
        err,
        TableError::Fault {
            code: 20,
            text: "INTERLOCK OPEN".into()
        }
    );
    let st = r.table.status(Axis::Middle).await.unwrap();
    assert!(st.fault() && st.interlock_open(), "{st}");
    r.faults.set_interlock(false);
    r.table.clear().await.unwrap();
    r.table
        .move_to(Axis::Middle, 10.0, None, LONG)
        .await
        .unwrap();
}

#[tokio::test]
async fn wait_timeout_stops_the_table() {
    // Real time: a 90° move at 10°/s cannot finish within 0.5 s.
    let r = rig(
        SimConfig {
            speed: Speed::Factor(1.0),
            ..SimConfig::default()
        },
        fast_client(),
    );
    let t0 = std::time::Instant::now();
    let err = r
        .table
        .move_to(Axis::Middle, 90.0, Some(10.0), Duration::from_millis(500))
        .await
        .unwrap_err();
    assert!(matches!(err, TableError::Timeout { .. }), "{err:?}");
    assert!(
        t0.elapsed() < Duration::from_millis(2500),
        "{:?}",
        t0.elapsed()
    );
    // STOP ALL was sent: the axis brakes to rest, well short of 90°.
    eventually("the middle axis at rest after the timeout", LONG, || {
        r.monitor
            .with_table(|t| t.reported_rate_dps(Axis::Middle) == 0.0)
    })
    .await;
    let pos = r.monitor.with_table(|t| t.reported_angle_deg(Axis::Middle));
    assert!(pos < 10.0, "{pos}");
}

#[tokio::test]
async fn stalled_controller_times_out_and_stop_is_attempted() {
    let r = rig(SimConfig::default(), fast_client());
    r.table.set_mode(Axis::Outer, Mode::Rate).await.unwrap();
    r.faults.stall_replies(true);
    let t0 = std::time::Instant::now();
    let err = r
        .table
        .spin(Axis::Outer, 45.0, None, LONG)
        .await
        .unwrap_err();
    assert!(matches!(err, TableError::Timeout { .. }), "{err:?}");
    // One reply timeout (300 ms) for RATE, then STOP ALL and ABORT also unanswered,
    // each after a resync wait of 250 ms.
    assert!(
        t0.elapsed() < Duration::from_millis(2500),
        "{:?}",
        t0.elapsed()
    );
    assert_eq!(
        r.faults.stalled_commands(),
        ["RATE 1 45", "STOP ALL", "ABORT"]
    );
    // A stalled controller executed nothing: the axis never started.
    assert_eq!(
        r.monitor.with_table(|t| t.reported_rate_dps(Axis::Outer)),
        0.0
    );
    r.faults.stall_replies(false);
    assert_eq!(r.table.identify().await.unwrap().model, "3AX-SIM");
}

#[tokio::test]
async fn dropped_link_gives_disconnected_and_the_controller_stops() {
    let r = rig(
        SimConfig {
            speed: Speed::Factor(10.0),
            ..SimConfig::default()
        },
        fast_client(),
    );
    r.table.set_mode(Axis::Outer, Mode::Rate).await.unwrap();
    r.table.spin(Axis::Outer, 90.0, None, LONG).await.unwrap();
    let waiter = {
        let t = r.table.clone();
        tokio::spawn(async move { t.move_to(Axis::Middle, 100.0, Some(5.0), LONG).await })
    };
    // The link drops while the client waits for the move.
    eventually("the middle axis moving", LONG, || {
        r.monitor
            .with_table(|t| t.reported_rate_dps(Axis::Middle) != 0.0)
    })
    .await;
    r.faults.drop_table_link();
    let t0 = std::time::Instant::now();
    let err = waiter.await.unwrap().unwrap_err();
    assert_eq!(err, TableError::Disconnected);
    assert!(t0.elapsed() < Duration::from_secs(2));
    assert_eq!(
        r.table.status(Axis::Outer).await.unwrap_err(),
        TableError::Disconnected
    );
    assert!(!r.table.is_connected());
    assert!(!r.table.snapshot().connected);
    // The controller's link-loss watchdog brakes the spin.
    eventually("the table at rest after the link drop", LONG, || {
        r.monitor.with_table(|t| t.at_rest())
    })
    .await;
}

#[tokio::test]
async fn bad_arguments_never_reach_the_line() {
    let r = rig(SimConfig::default(), fast_client());
    let e = r
        .table
        .move_to(Axis::Inner, f64::NAN, None, LONG)
        .await
        .unwrap_err();
    assert!(matches!(e, TableError::InvalidArgument(_)), "{e:?}");
    let e = r
        .table
        .move_to(Axis::Inner, 1e200, None, LONG)
        .await
        .unwrap_err();
    assert!(matches!(e, TableError::InvalidArgument(_)), "{e:?}");
    let e = r
        .table
        .move_to(Axis::Inner, 175.0, None, LONG)
        .await
        .unwrap_err();
    assert_eq!(
        e,
        TableError::Rejected {
            code: 3,
            text: "OUT OF RANGE".into()
        }
    );
    assert_eq!(r.monitor.counters().commands, 3, "MOVEABS + ERR? x2");
    let reply = r.table.raw("*idn?").await.unwrap();
    assert_eq!(reply.to_string(), "%SIMTABLE,3AX-SIM,0001,1.0");
    assert!(matches!(
        r.table.raw("JOG 1").await,
        Err(TableError::InvalidArgument(_))
    ));
}

#[tokio::test]
async fn late_reply_never_answers_the_next_command() {
    let r = rig(
        SimConfig::default(),
        ClientConfig {
            reply_timeout: Duration::from_millis(150),
            ..ClientConfig::default()
        },
    );
    r.faults.delay_replies(Duration::from_millis(250));
    let err = r.table.identify().await.unwrap_err();
    assert!(matches!(err, TableError::Timeout { .. }), "{err:?}");
    r.faults.delay_replies(Duration::ZERO);
    // The late "%SIMTABLE,..." is discarded; POS? gets its own answer.
    assert_eq!(r.table.position(Axis::Middle).await.unwrap(), 0.0);
    assert_eq!(r.table.identify().await.unwrap().serial, "0001");
}
