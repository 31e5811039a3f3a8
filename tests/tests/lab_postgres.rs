//! A lab of stations on PostgreSQL (service-contract.md "A lab of stations:
//! PostgreSQL"), end to end on a throwaway cluster ([`station_tests::pg`]): two
//! station processes with ids A and B on one lab database that neither has created
//! (the first to start creates and migrates it) run at the same time, both complete,
//! and each lists both runs with their stations; a third station with id A exits at
//! once, before it touches its devices, saying the id is held, and A and B run on.

use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use station_tests::pg::PgCluster;
use station_tests::{Api, csv_rows, spawn_station_on};

const STATION: &str = env!("CARGO_BIN_EXE_station");
const RUN_TIMEOUT: Duration = Duration::from_secs(300);

/// `(id, station)` of each run `GET path` lists.
async fn listed(api: &Api, path: &str) -> Vec<(String, Value)> {
    let (status, v) = api.get(path).await.unwrap();
    assert_eq!(status, 200, "{path}: {v}");
    v.as_array()
        .unwrap_or_else(|| panic!("{path}: a list, got {v}"))
        .iter()
        .map(|r| (r["id"].as_str().unwrap().to_string(), r["station"].clone()))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_stations_share_a_lab_database_and_a_third_with_a_held_id_exits() {
    let Some(pg) = PgCluster::start() else { return };
    let db = pg.url("lab");
    let (station_a, base) = spawn_station_on(STATION, &db, &["--station-id", "A"]).unwrap();
    let api_a = Api::new(base);
    let (station_b, base) = spawn_station_on(STATION, &db, &["--station-id", "B"]).unwrap();
    let api_b = Api::new(base);

    // One run on each, at the same time (a short plan: the default five positions).
    let plan = json!({"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 4});
    let body = |label: &str| json!({"label": label, "plan": plan, "unit": {"serial": "SN-LAB-PG"}});
    let id_a = api_a.start_run(&body("on A")).await.unwrap();
    let id_b = api_b.start_run(&body("on B")).await.unwrap();
    assert_ne!(id_a, id_b, "run ids are the lab's");
    let running = |v: &Value| v["state"] == "running";
    api_a
        .wait_run(&id_a, Duration::from_secs(60), running)
        .await
        .unwrap();
    api_b
        .wait_run(&id_b, Duration::from_secs(60), running)
        .await
        .unwrap();

    // A third station with id A, while A runs: it exits at once, non-zero, naming the
    // id, before it gets as far as its devices (serial ports that do not exist).
    let t0 = Instant::now();
    let out = Command::new(STATION)
        .args(["--listen", "127.0.0.1:0", "--db", &db, "--station-id", "A"])
        .args([
            "--table",
            "serial:/dev/no-table",
            "--imu",
            "serial:/dev/no-imu",
        ])
        .output()
        .unwrap();
    let took = t0.elapsed();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "the third station's exit: {}",
        out.status
    );
    assert!(
        err.contains("station id \"A\" is in use by another running station"),
        "{err}"
    );
    assert!(err.contains("station A (pid"), "names the holder: {err}");
    assert!(
        !err.contains("/dev/no-table"),
        "never reached the devices: {err}"
    );
    assert!(took < Duration::from_secs(10), "exited at once: {took:?}");
    eprintln!("third station exited in {took:?}: {}", err.trim());

    // Both runs complete, side by side, untouched by the third, each within its
    // uncertainty of the built-in simulator's lever arms (2 U: the gross-error check).
    let truth = table_driver::sim::SimConfig::default()
        .imu
        .accelerometers
        .map(|a| a.rho0_mm);
    for (api, id) in [(&api_a, &id_a), (&api_b, &id_b)] {
        let v = api.wait_end(id, RUN_TIMEOUT).await.unwrap();
        assert_eq!(v["state"], "completed", "{v}");
        let (status, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
        assert_eq!(status, 200, "{result}");
        station_tests::assert_within_k_uncertainty(&result, &truth, 2.0);
    }
    // Each station lists both runs, each with its station; `?station=` filters.
    let (a_, b_) = (json!("A"), json!("B"));
    let mut both = vec![(id_a.clone(), a_.clone()), (id_b.clone(), b_.clone())];
    both.sort_by_key(|(id, _)| std::cmp::Reverse(id.parse::<i64>().unwrap()));
    for api in [&api_a, &api_b] {
        assert_eq!(listed(api, "/api/runs").await, both);
        assert_eq!(
            listed(api, "/api/runs?station=B").await,
            vec![(id_b.clone(), b_.clone())]
        );
        assert!(listed(api, "/api/runs?station=C").await.is_empty());
        assert_eq!(api.run(&id_a).await.unwrap()["station"], "A");
    }
    // What one station logged, another serves: the samples (compact chunks, bytea) and
    // the unit's repeatability across both stations.
    let v = api_b.run(&id_a).await.unwrap();
    let (status, csv) = api_b
        .get_text(&format!("/api/runs/{id_a}/samples.csv"))
        .await
        .unwrap();
    assert_eq!(status, 200);
    assert_eq!(
        csv_rows(&csv) as i64,
        v["samples_logged"].as_i64().unwrap(),
        "{v}"
    );
    let (status, rep) = api_a
        .get("/api/units/SN-LAB-PG/repeatability")
        .await
        .unwrap();
    assert_eq!(status, 200, "{rep}");
    assert_eq!(
        rep["run_stations"],
        json!({id_a.clone(): "A", id_b.clone(): "B"}),
        "{rep}"
    );
    assert_eq!(rep["en"].as_array().map(Vec::len), Some(3), "{rep}");
    drop(station_a);
    drop(station_b);
    drop(pg);
}

/// A station that loses the lab database mid-run keeps serving and names the database
/// unreachable in `GET /api/station`; once the database answers again the run ends
/// `failed` naming the database within a minute, the station reconnects on its own
/// (the station id held again), and the next run completes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_station_that_loses_the_lab_database_fails_its_run_and_reconnects() {
    let Some(pg) = PgCluster::start() else { return };
    let db = pg.url("outage");
    let (station, base) = spawn_station_on(STATION, &db, &["--station-id", "A"]).unwrap();
    let api = Api::new(base);
    let (_, st) = api.get("/api/station").await.unwrap();
    assert_eq!(st["database"]["engine"], "postgres", "{st}");
    assert_eq!(st["database"]["reachable"], true, "{st}");

    // A spin long enough to be still turning through the outage.
    let plan = json!({"static_dwell_s": 3, "settle_s": 1, "rate_dps": 180, "revolutions": 1000});
    let id = api.start_run(&json!({"plan": plan})).await.unwrap();
    api.wait_run(&id, Duration::from_secs(60), |v| v["state"] == "running")
        .await
        .unwrap();

    pg.stop().unwrap();
    let st = api
        .wait_station(
            "the database named unreachable",
            Duration::from_secs(30),
            |st| st["database"]["reachable"] == false,
        )
        .await;
    let why = st["database"]["error"].as_str().unwrap_or_default();
    assert!(why.contains("lab database"), "names the database: {st}");

    pg.start_server().unwrap();
    let back = Instant::now();
    // Polled through any answer the station gives while it reconnects.
    let v = loop {
        match api.run(&id).await {
            Ok(v) if station_tests::has_ended(&v) => break v,
            Ok(v) => assert!(back.elapsed() < Duration::from_secs(60), "not ended: {v}"),
            Err(e) => assert!(back.elapsed() < Duration::from_secs(60), "GET run: {e:#}"),
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(v["state"], "failed", "{v}");
    let error = v["error"].as_str().unwrap_or_default();
    assert!(
        error.contains("database"),
        "the run's error names the database: {v}"
    );
    eprintln!(
        "run failed {:?} after the database came back: {error}",
        back.elapsed()
    );
    api.wait_station(
        "the database answering again",
        Duration::from_secs(30),
        |st| st["database"]["reachable"] == true,
    )
    .await;

    // Reconnected: the id is held again (a second A exits) and a new run completes.
    let out = Command::new(STATION)
        .args(["--listen", "127.0.0.1:0", "--db", &db, "--station-id", "A"])
        .args([
            "--table",
            "serial:/dev/no-table",
            "--imu",
            "serial:/dev/no-imu",
        ])
        .output()
        .unwrap();
    assert!(
        !out.status.success(),
        "a second A after the outage: {}",
        out.status
    );
    let plan = json!({"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 4});
    let id2 = api.start_run(&json!({"plan": plan})).await.unwrap();
    let v = api.wait_end(&id2, RUN_TIMEOUT).await.unwrap();
    assert_eq!(v["state"], "completed", "{v}");
    drop(station);
    drop(pg);
}
