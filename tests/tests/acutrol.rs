//! The station driving an Acutrol3000 (ACL, `table-dialect-acutrol3000.md`) — the
//! simulated one: a full calibration over TCP (header framing) and over a real pty
//! (line framing) within its uncertainty, manual moves and the controller's limit (422
//! naming it), a latched controller fault failing the run with the controller's text,
//! and SIGTERM mid-run leaving every interlock open (the simulator's record).

use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::{Value, json};
use station_tests::{
    Api, InProcess, Proc, PtySim, assert_within_k_uncertainty, fresh_db_url, has_ended, in_step,
    short_plan, spawn_pty_sim, spawn_station_on,
};
use table_driver::sim::SimConfig;
use table_driver::sim::table_model::SimDialect;
use table_driver::table::acl::Interlock;
use table_driver::table::{Axis, ErrorCode};

const STATION: &str = env!("CARGO_BIN_EXE_station");
const PTY_SIM: &str = env!("CARGO_BIN_EXE_pty-sim");
const RUN_TIMEOUT: Duration = Duration::from_secs(240);

/// A simulated Acutrol3000 process: its table address, IMU pty, truth, and the
/// `INTERLOCK …` lines it prints as they happen.
struct AclSim {
    _proc: Proc,
    table: String,
    imu: String,
    truth: table_driver::sim::SimTruth,
    interlocks: Arc<Mutex<Vec<String>>>,
}

fn acl_sim(framing: &str, tcp: bool) -> AclSim {
    let mut args = vec!["--dialect", "acutrol3000", "--framing", framing];
    if tcp {
        args.extend(["--tcp", "127.0.0.1:0"]);
    }
    let PtySim {
        proc,
        table,
        imu,
        truth,
        lines,
    } = spawn_pty_sim(PTY_SIM, &args).unwrap();
    let interlocks = Arc::new(Mutex::new(Vec::new()));
    let seen = interlocks.clone();
    std::thread::spawn(move || {
        for l in lines.map_while(Result::ok) {
            seen.lock().unwrap().push(l);
        }
    });
    AclSim {
        _proc: proc,
        table,
        imu,
        truth,
        interlocks,
    }
}

impl AclSim {
    /// The last recorded state of each axis (`None` before any transition).
    fn last_states(&self) -> [Option<String>; 3] {
        let mut out = [None, None, None];
        for l in self.interlocks.lock().unwrap().iter() {
            let mut axis = None;
            let mut state = None;
            for w in l.split_whitespace() {
                if let Some(a) = w.strip_prefix("axis=") {
                    axis = a.parse::<usize>().ok();
                }
                if let Some(s) = w.strip_prefix("state=") {
                    state = Some(s.to_string());
                }
            }
            if let (Some(a @ 1..=3), Some(s)) = (axis, state) {
                out[a - 1] = Some(s);
            }
        }
        out
    }

    fn closed_count(&self) -> usize {
        self.interlocks
            .lock()
            .unwrap()
            .iter()
            .filter(|l| l.contains("state=closed"))
            .count()
    }
}

async fn eventually(what: &str, within: Duration, cond: impl Fn() -> bool) {
    let deadline = std::time::Instant::now() + within;
    while !cond() {
        assert!(
            std::time::Instant::now() < deadline,
            "{what}: not within {within:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn all_open(s: &[Option<String>; 3]) -> bool {
    s.iter().all(|x| x.as_deref() == Some("open"))
}

async fn full_run(framing: &str, tcp: bool) {
    let sim = acl_sim(framing, tcp);
    let dir = tempfile::tempdir().unwrap();
    let table = if tcp {
        format!("{}?framing={framing}", sim.table)
    } else {
        format!("serial:{}?baud=9600&framing={framing}", sim.table)
    };
    let imu = format!("serial:{}", sim.imu);
    let (station, base) = spawn_station_on(
        STATION,
        &fresh_db_url(dir.path()),
        &[
            "--table",
            &table,
            "--table-dialect",
            "acutrol3000",
            "--imu",
            &imu,
        ],
    )
    .unwrap();
    let api = Api::new(base);
    let (_, st) = api.get("/api/station").await.unwrap();
    assert_eq!(st["table"]["connected"], true, "{st}");
    assert_eq!(st["table"]["dialect"], "acutrol3000", "{st}");
    assert_eq!(
        st["table"]["interlocks"],
        json!(["open", "open", "open"]),
        "{st}"
    );
    assert_eq!(st["table"]["limits"][1]["high_deg"], 170.0, "{st}");
    assert_eq!(st["table"]["limits"][0]["high_deg"], Value::Null, "{st}");
    assert!(
        st["table"]["identity"]
            .as_str()
            .unwrap()
            .contains("Acutrol3000"),
        "{st}"
    );
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (status, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 200);
    assert_within_k_uncertainty(&result, &sim.truth.rho0_mm(), 2.0);
    // The run closed the interlocks and opened them all when it ended.
    assert!(sim.closed_count() >= 3, "{:?}", sim.interlocks);
    eventually(
        "interlocks open after the run",
        Duration::from_secs(20),
        || all_open(&sim.last_states()),
    )
    .await;
    drop(station);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_run_over_tcp_header_framing_completes_within_2u() {
    full_run("header", true).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_run_over_a_pty_line_framing_completes_within_2u() {
    full_run("line", false).await;
}

fn acl_config() -> SimConfig {
    let mut cfg = SimConfig::default();
    cfg.table.dialect = SimDialect::Acutrol3000;
    cfg.table.tilt_limit_deg = 120.0;
    cfg.table.max_rate_dps[0] = 250.0;
    cfg
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn manual_moves_and_the_controllers_limit() {
    let st = InProcess::start_with(&[], acl_config()).await.unwrap();
    let api = st.api();
    let (status, v) = api
        .post("/api/table/move", Some(&json!({"axis": 2, "deg": 30.0})))
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    eventually("axis 2 at 30°", Duration::from_secs(30), || {
        st.monitor
            .with_table(|t| (t.reported_angle_deg(Axis::Middle) - 30.0).abs() < 1e-3)
    })
    .await;
    let (_, view) = api.get("/api/station").await.unwrap();
    assert_eq!(view["table"]["dialect"], "acutrol3000", "{view}");
    assert_eq!(view["table"]["interlocks"][1], "closed", "{view}");
    assert_eq!(view["table"]["limits"][1]["high_deg"], 120.0, "{view}");
    // 150° is inside the station's own ±170° but beyond this controller's ±120°.
    let before = st.monitor.acl_messages().len();
    let (status, v) = api
        .post("/api/table/move", Some(&json!({"axis": 2, "deg": 150.0})))
        .await
        .unwrap();
    assert_eq!(status, 422, "{v}");
    let e = v["error"].as_str().unwrap();
    assert!(
        e.contains("high position limit 120") && e.contains(":LIM:ABS? 2"),
        "{e}"
    );
    let sent = st.monitor.acl_messages();
    assert!(
        !sent[before..].iter().any(|m| m.contains("DEM:POS 2,150")),
        "the refused move was sent: {sent:?}"
    );
    api.post_refused(
        "/api/table/rate",
        &json!({"axis": 1, "dps": 900.0}),
        422,
        "--max-rate-dps",
    )
    .await;
    // Within --max-rate-dps (300) but above this controller's 250 °/s.
    api.post_refused(
        "/api/table/rate",
        &json!({"axis": 1, "dps": 280.0}),
        422,
        "rate limit 250",
    )
    .await;
    // A plan beyond the controller's travel or rate is refused before it starts.
    let plan =
        json!({"positions": [{"gamma_deg": 0, "beta_deg": 0}, {"gamma_deg": 90, "beta_deg": 150}]});
    let v = api
        .post_refused(
            "/api/runs",
            &json!({"plan": plan}),
            422,
            "high position limit 120° (:LIM:ABS? 2)",
        )
        .await;
    assert_eq!(v["field"], "plan.positions[1].beta_deg", "{v}");
    let v = api
        .post_refused(
            "/api/runs",
            &json!({"plan": {"rate_dps": 280.0}}),
            422,
            "controller's rate limit 250",
        )
        .await;
    assert_eq!(v["field"], "plan.rate_dps", "{v}");
    // Park and home work as on the station's protocol.
    let (status, v) = api.post("/api/table/home", Some(&json!({}))).await.unwrap();
    assert_eq!(status, 202, "{v}");
    eventually("homed", Duration::from_secs(30), || {
        st.monitor
            .with_table(|t| t.reported_angle_deg(Axis::Middle).abs() < 1e-3)
    })
    .await;
    st.shutdown().await;
}

/// `POST /api/plan/design` for the error model on this controller: its positions and
/// rate stay within what the controller states (`:LIM:ABS?`), and the designed plan is
/// one `POST /api/runs` accepts; a travel too short for the model is refused naming it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_design_keeps_within_the_controllers_travel_and_rate() {
    let design = json!({"time_budget_s": 3600,
        "noise": {"white_ug_rthz": 100, "bias_walk_ug_rts": 0.1},
        "estimate": ["lever_arms", "accelerometer_model"]});
    let mut cfg = acl_config();
    cfg.table.tilt_limit_deg = 150.0;
    let st = InProcess::start_with(&[], cfg).await.unwrap();
    let api = st.api();
    api.wait_station(
        "the controller's limits read",
        Duration::from_secs(30),
        |v| v["table"]["limits"][1]["high_deg"] == 150.0,
    )
    .await;
    let (s, d) = api.post("/api/plan/design", Some(&design)).await.unwrap();
    assert_eq!(s, 200, "{d}");
    let plan = &d["plan"];
    let betas: Vec<f64> = plan["positions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["beta_deg"].as_f64().unwrap())
        .collect();
    // Not the 180° set: the ±135° one, within ±150°.
    assert!(betas.iter().all(|b| b.abs() <= 150.0), "{betas:?}");
    assert!(
        betas.contains(&135.0) || betas.contains(&-135.0),
        "{betas:?}"
    );
    assert!(plan["rate_dps"].as_f64().unwrap() <= 250.0, "{plan}");
    assert!(d["max_rate_dps"].as_f64().unwrap() <= 250.0, "{d}");
    // The station takes the designed plan as it is (then the run is aborted).
    let id = api.start_run(&json!({"plan": plan})).await.unwrap();
    let (s, v) = api
        .post(&format!("/api/runs/{id}/abort"), None)
        .await
        .unwrap();
    assert!(s == 200 || s == 202, "{s} {v}");
    api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    st.shutdown().await;

    // ±120°: neither the 180° nor the ±135° positions fit.
    let st = InProcess::start_with(&[], acl_config()).await.unwrap();
    let api = st.api();
    api.wait_station(
        "the controller's limits read",
        Duration::from_secs(30),
        |v| v["table"]["limits"][1]["high_deg"] == 120.0,
    )
    .await;
    let v = api
        .post_refused("/api/plan/design", &design, 422, "β travel of ±120°")
        .await;
    assert_eq!(v["field"], "estimate", "{v}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_latched_controller_fault_fails_the_run_quoting_the_controller() {
    let st = InProcess::start_with(&[], acl_config()).await.unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, |v| {
        has_ended(v)
            || v["progress"]["step"]
                .as_str()
                .is_some_and(|s| s.contains("position"))
    })
    .await
    .unwrap();
    st.faults
        .latch_fault_on_move(Axis::Middle, 1, ErrorCode::FollowingError);
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    let error = run["error"].as_str().unwrap();
    assert!(
        error.contains("302:tracking-error trip (axis 2)"),
        "the controller's queued text is quoted: {error}"
    );
    eventually("no axis left servoed", Duration::from_secs(20), || {
        st.monitor
            .interlocks()
            .is_some_and(|i| !i.contains(&Interlock::Closed))
    })
    .await;
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_mid_run_leaves_every_interlock_open() {
    let sim = acl_sim("header", true);
    let dir = tempfile::tempdir().unwrap();
    let imu = format!("serial:{}", sim.imu);
    let (mut station, base) = spawn_station_on(
        STATION,
        &fresh_db_url(dir.path()),
        &[
            "--table",
            &sim.table,
            "--table-dialect",
            "acutrol3000",
            "--imu",
            &imu,
        ],
    )
    .unwrap();
    let api = Api::new(base);
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, in_step("rotation"))
        .await
        .unwrap();
    assert!(sim.closed_count() >= 3, "the run closed the interlocks");
    assert!(!all_open(&sim.last_states()));
    let pid = station.0.id().to_string();
    let term = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    assert!(term.success());
    let status = station.0.wait().unwrap();
    assert!(status.success(), "clean exit on SIGTERM: {status}");
    drop(station);
    eventually(
        "every interlock open after SIGTERM",
        Duration::from_secs(10),
        || all_open(&sim.last_states()),
    )
    .await;
}
