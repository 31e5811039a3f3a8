//! The table client in the Acutrol3000 dialect against the simulated Acutrol3000, over
//! `tokio::io::duplex` in both reply framings and over TCP: the spec's worked sequence
//! (§6) message by message, the status words mapped to the station's bits, limits
//! enforced before anything is sent, faults quoted from the controller's error queue,
//! and the interlocks opened on a fault and on a regained link.

use std::time::Duration;

use table_driver::sim::acl::AclFault;
use table_driver::sim::table_model::SimDialect;
use table_driver::sim::{FaultHandle, SimConfig, SimMonitor, Simulator, spawn_in_process};
use table_driver::table::acl::{Framing, Interlock};
use table_driver::table::{
    self, Axis, AxisSel, ClientConfig, Dialect, ErrorCode, Mode, Status, TableError, TableHandle,
};
use tokio::io::AsyncReadExt;

struct Rig {
    table: TableHandle,
    faults: FaultHandle,
    monitor: SimMonitor,
}

fn acl_config(framing: Framing) -> SimConfig {
    let mut cfg = SimConfig::default();
    cfg.table.dialect = SimDialect::Acutrol3000;
    cfg.table.acutrol.framing = framing.to_string();
    cfg
}

fn client() -> ClientConfig {
    ClientConfig {
        reply_timeout: Duration::from_millis(500),
        ..ClientConfig::default()
    }
}

fn drain_imu(mut imu: impl tokio::io::AsyncRead + Unpin + Send + 'static) {
    tokio::spawn(async move {
        let mut buf = vec![0u8; 1 << 16];
        while let Ok(n) = imu.read(&mut buf).await {
            if n == 0 {
                break;
            }
        }
    });
}

fn rig(framing: Framing) -> Rig {
    let sim = spawn_in_process(acl_config(framing)).unwrap();
    drain_imu(sim.imu_io);
    let (table, _task) =
        table::spawn_dialect(sim.table_io, client(), Dialect::Acutrol3000 { framing });
    Rig {
        table,
        faults: sim.faults,
        monitor: sim.monitor,
    }
}

const LONG: Duration = Duration::from_secs(30);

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

/// The messages the controller received, without the `;:STAT:STB?` line framing adds.
fn messages(m: &SimMonitor) -> Vec<String> {
    m.acl_messages()
        .into_iter()
        .map(|s| s.trim_end_matches(";:STAT:STB?").to_string())
        .collect()
}

async fn worked_sequence(framing: Framing) {
    let r = rig(framing);
    let id = r.table.identify().await.unwrap();
    assert_eq!(
        id.to_string(),
        "Acutronic R&D USA,Acutrol3000,0,A8800-001-01.000-a"
    );
    let snap = r.table.snapshot();
    assert_eq!(snap.dialect.name(), "acutrol3000");
    assert_eq!(snap.interlocks, [Some(Interlock::Open); 3]);
    let l2 = snap.limits[1].unwrap();
    assert_eq!((l2.low_deg, l2.high_deg), (Some(-170.0), Some(170.0)));
    assert!(snap.limits[0].unwrap().is_continuous());

    // Close (drive-enable delay on the simulated clock), then move axis 2 to 30°.
    r.table.enable(AxisSel::All).await.unwrap();
    assert_eq!(r.table.snapshot().interlocks, [Some(Interlock::Closed); 3]);
    r.table.set_mode(Axis::Middle, Mode::Pos).await.unwrap();
    r.table
        .move_to(Axis::Middle, 30.0, Some(10.0), LONG)
        .await
        .unwrap();
    assert!((r.table.position(Axis::Middle).await.unwrap() - 30.0).abs() < 1e-3);
    assert_eq!(
        r.table.status(Axis::Middle).await.unwrap(),
        Status::ENABLED | Status::HOMED | Status::IN_POSITION
    );
    // Spin axis 1 at 20°/s with 10°/s², then stop it.
    r.table.set_mode(Axis::Outer, Mode::Rate).await.unwrap();
    r.table
        .spin(Axis::Outer, 20.0, Some(10.0), LONG)
        .await
        .unwrap();
    assert_eq!(
        r.table.status(Axis::Outer).await.unwrap(),
        Status::ENABLED | Status::HOMED | Status::AT_RATE
    );
    assert!((r.table.rate(Axis::Outer).await.unwrap() - 20.0).abs() < 1e-3);
    // The continuous axis reads ±180° on the controller and [0, 360) at the client.
    let p = r.table.position(Axis::Outer).await.unwrap();
    assert!((0.0..360.0).contains(&p), "{p}");
    r.table.stop_and_wait(Axis::Outer, LONG).await.unwrap();
    assert!(r.table.rate(Axis::Outer).await.unwrap().abs() < 1e-3);
    // Safe shutdown.
    r.table.release().await.unwrap();
    assert_eq!(r.table.snapshot().interlocks, [Some(Interlock::Open); 3]);
    assert_eq!(r.monitor.interlocks(), Some([Interlock::Open; 3]));

    // The messages of §6, in its order.
    let sent = messages(&r.monitor);
    let order = [
        "*IDN?",
        ":QUERY:SYSTEM?",
        ":UTIL:FORM?",
        ":UTIL:LOCK ON",
        ":STAT:MSG? QERROR,ALL",
        "*CLS",
        ":INT:RES",
        ":MODE:OFF ALL;:INT:OPEN ALL",
        ":LIM:ABS? 1;ABS? 2;ABS? 3",
        ":INT:CLOS ALL",
        ":INT? 1;:INT? 2;:INT? 3",
        ":LIM:RATE P,2,10;:DEM:POS 2,30;:MODE:POS 2",
        ":STAT:CSR? A2DYN;:STAT:CSR? A2STATIC;:STAT:CSR? SI;:READ:POS? 2;RATE? 2;:DEM:POS? 2;RATE? 2;:MODE? 2;:INT? 2",
        ":DEM:RATE 1,0;:MODE:RATE 1",
        ":LIM:RATE R,1,500;ACC R,1,10;:DEM:RATE 1,20;:MODE:RATE 1",
        ":MODE:OFF 1",
        ":MODE:OFF ALL;:INT:OPEN ALL",
    ];
    let mut at = 0;
    for m in order {
        let i = at
            + sent[at..]
                .iter()
                .position(|s| s == m)
                .unwrap_or_else(|| panic!("{m:?} not sent after #{at}; sent: {sent:#?}"));
        at = i + 1;
    }
    // Every interlock closed once and opened again, on the simulator's record.
    let log = r.monitor.interlock_log();
    for axis in 1..=3u8 {
        let states: Vec<Interlock> = log
            .iter()
            .filter(|e| e.axis == axis)
            .map(|e| e.state)
            .collect();
        assert_eq!(states, [Interlock::Closed, Interlock::Open], "axis {axis}");
    }
}

#[tokio::test]
async fn worked_sequence_header_framing() {
    worked_sequence(Framing::Header).await;
}

#[tokio::test]
async fn worked_sequence_line_framing() {
    worked_sequence(Framing::Line).await;
}

#[tokio::test]
async fn a_command_beyond_the_controllers_limit_is_refused_and_nothing_sent() {
    let r = rig(Framing::Header);
    r.table.identify().await.unwrap();
    let before = r.monitor.acl_messages().len();
    let err = r
        .table
        .move_to(Axis::Middle, 175.0, Some(10.0), LONG)
        .await
        .unwrap_err();
    let TableError::Rejected { code, text } = &err else {
        panic!("{err:?}")
    };
    assert_eq!(*code, ErrorCode::OutOfRange.code());
    assert!(
        text.contains("high position limit 170") && text.contains(":LIM:ABS? 2"),
        "{text}"
    );
    let err = r
        .table
        .spin(Axis::Outer, 600.0, Some(10.0), LONG)
        .await
        .unwrap_err();
    assert!(err.to_string().contains("rate limit 500"), "{err}");
    let err = r
        .table
        .move_to(Axis::Inner, 10.0, Some(150.0), LONG)
        .await
        .unwrap_err();
    assert!(err.to_string().contains("rate limit 100"), "{err}");
    assert_eq!(r.monitor.acl_messages().len(), before, "something was sent");
    assert_eq!(r.monitor.interlocks(), Some([Interlock::Open; 3]));
}

async fn fault_is_quoted_and_opens_the_interlocks(framing: Framing) {
    let r = rig(framing);
    r.table.identify().await.unwrap();
    r.table.enable(AxisSel::All).await.unwrap();
    r.table.set_mode(Axis::Middle, Mode::Pos).await.unwrap();
    // The next position demand of axis 2 trips its tracking error.
    r.faults
        .latch_fault_on_move(Axis::Middle, 1, ErrorCode::FollowingError);
    let err = r
        .table
        .move_to(Axis::Middle, 40.0, Some(10.0), LONG)
        .await
        .unwrap_err();
    let TableError::Fault { code, text } = &err else {
        panic!("{err:?}")
    };
    assert_eq!(*code, 302, "{text}");
    assert!(
        text.contains("302:tracking-error trip (axis 2)"),
        "the controller's queued text is quoted: {text}"
    );
    // No axis is left servoed: the faulted one is latched, the others opened.
    assert_eq!(
        r.monitor.interlocks(),
        Some([Interlock::Open, Interlock::Fault, Interlock::Open])
    );
    // Closing is refused until the fault is cleared (`INT:RES`), quoting the queue.
    let err = r.table.enable(AxisSel::All).await.unwrap_err();
    assert!(err.to_string().contains("106:"), "{err}");
    r.table.clear().await.unwrap();
    assert_eq!(r.table.snapshot().interlocks, [Some(Interlock::Open); 3]);
    r.table.enable(Axis::Middle).await.unwrap();
    r.table
        .move_to(Axis::Middle, 20.0, Some(10.0), LONG)
        .await
        .unwrap();
    assert!(!r.table.status(Axis::Middle).await.unwrap().fault());
}

#[tokio::test]
async fn fault_header_framing() {
    fault_is_quoted_and_opens_the_interlocks(Framing::Header).await;
}

#[tokio::test]
async fn fault_line_framing() {
    fault_is_quoted_and_opens_the_interlocks(Framing::Line).await;
}

#[tokio::test]
async fn an_injected_rate_trip_shows_as_a_fault_with_its_text() {
    let r = rig(Framing::Line);
    r.table.identify().await.unwrap();
    r.table.enable(AxisSel::All).await.unwrap();
    r.faults.acl_fault(Axis::Outer, AclFault::RateTrip);
    let st = r.table.status(Axis::Outer).await.unwrap();
    assert!(st.fault() && !st.enabled(), "{st}");
    let fault = r.table.snapshot().last_fault.unwrap();
    assert!(fault.1.contains("301:rate trip (axis 1)"), "{fault:?}");
    assert_eq!(
        r.monitor.interlocks(),
        Some([Interlock::Fault, Interlock::Open, Interlock::Open])
    );
    assert!(
        r.table.errors().await.unwrap()[0].contains("301:rate trip"),
        "ERR? answers the fault"
    );
}

#[tokio::test]
async fn tcp_link_reconnects_and_opens_the_interlocks_it_finds_closed() {
    let sim = Simulator::new(acl_config(Framing::Header)).unwrap();
    let faults = sim.faults();
    let monitor = sim.monitor();
    let (imu_loop, server) = sim.into_parts();
    let (imu_a, imu_b) = tokio::io::duplex(1 << 16);
    tokio::spawn(async move {
        let _ = imu_loop.run(imu_a).await;
    });
    drain_imu(imu_b);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(table_driver::sim::serve_tcp(server, listener));
    let (table, _task) = table::spawn_reconnecting_async(
        move || {
            Box::pin(async move {
                table_driver::transport::open_tcp("127.0.0.1", addr.port(), Duration::from_secs(1))
                    .await
                    .map(|s| Box::new(s) as Box<dyn table::LineIo>)
            })
        },
        client(),
        Duration::from_millis(50),
        Dialect::Acutrol3000 {
            framing: Framing::Header,
        },
    );
    eventually("connected", LONG, || table.is_connected()).await;
    table.enable(AxisSel::All).await.unwrap();
    assert_eq!(monitor.interlocks(), Some([Interlock::Closed; 3]));
    // The link drops; the controller keeps its axes servoed (no host watchdog) until
    // the station is back and opens them.
    faults.drop_table_link();
    eventually("reconnected", LONG, || {
        let s = table.snapshot();
        s.connected && s.link == 2
    })
    .await;
    eventually("interlocks opened", LONG, || {
        monitor.interlocks() == Some([Interlock::Open; 3])
    })
    .await;
    assert_eq!(table.snapshot().interlocks, [Some(Interlock::Open); 3]);
}
