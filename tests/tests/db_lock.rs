//! One station per database: a second station process started on a database that a
//! running station holds exits at once, non-zero, naming the database, and changes
//! nothing in it (the first station's live run stays running and completes).

use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::json;
use station_tests::{Api, spawn_station};

const STATION: &str = env!("CARGO_BIN_EXE_station");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_station_on_a_held_database_exits_and_touches_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let db_path = dir.path().join("station.db");
    let db = format!("sqlite://{}", db_path.display());
    let (first, base) = spawn_station(STATION, &["--listen", "127.0.0.1:0", "--db", &db]).unwrap();
    let api = Api::new(base);
    let plan = json!({"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 4});
    let id = api.start_run(&json!({"plan": plan})).await.unwrap();
    api.wait_run(&id, Duration::from_secs(60), |v| v["state"] == "running")
        .await
        .unwrap();

    // Same database, serial devices that do not exist: it must not get as far as them.
    let t0 = Instant::now();
    let out = Command::new(STATION)
        .args(["--listen", "127.0.0.1:0", "--db", &db])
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
        "second station exit status: {}",
        out.status
    );
    assert!(err.contains("in use by another station"), "{err}");
    assert!(
        err.contains(&db_path.display().to_string()),
        "names the database: {err}"
    );
    assert!(
        !err.contains("/dev/no-table"),
        "never reached the devices: {err}"
    );
    assert!(took < Duration::from_secs(10), "exited at once: {took:?}");
    eprintln!("second station exited in {took:?}: {}", err.trim());

    // The first station's run was not marked interrupted and completes.
    let v = api.run(&id).await.unwrap();
    assert!(
        matches!(v["state"].as_str(), Some("running" | "completed")),
        "the live run is untouched: {v}"
    );
    let v = api.wait_end(&id, Duration::from_secs(150)).await.unwrap();
    assert_eq!(v["state"], "completed", "{v}");
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    assert!(!log.to_string().contains("interrupted"), "{log}");
    drop(first);

    // Once the first has exited, a station starts on the database again.
    let (again, base) = spawn_station(STATION, &["--listen", "127.0.0.1:0", "--db", &db]).unwrap();
    let v = Api::new(base).run(&id).await.unwrap();
    assert_eq!(v["state"], "completed", "{v}");
    drop(again);
}

/// Issue 19: the lock follows the database file, not its path: a second station on the
/// same file through a symlink, a hard link or another spelling of the path exits at
/// once, non-zero, saying the database is in use, and the first keeps its run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_database_through_a_symlink_or_a_hard_link_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let db_path = dir.path().join("station.db");
    let db = format!("sqlite://{}", db_path.display());
    let (first, base) = spawn_station(STATION, &["--listen", "127.0.0.1:0", "--db", &db]).unwrap();
    let api = Api::new(base);
    let plan = json!({"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 4});
    let id = api.start_run(&json!({"plan": plan})).await.unwrap();

    let other = tempfile::tempdir().unwrap();
    let symlink = other.path().join("linked.db");
    std::os::unix::fs::symlink(&db_path, &symlink).unwrap();
    let hard = dir.path().join("hard-linked.db");
    std::fs::hard_link(&db_path, &hard).unwrap();
    let dotted = format!("{}/./station.db", dir.path().display());
    for path in [
        symlink.display().to_string(),
        hard.display().to_string(),
        dotted,
    ] {
        let t0 = Instant::now();
        let out = Command::new(STATION)
            .args([
                "--listen",
                "127.0.0.1:0",
                "--db",
                &format!("sqlite://{path}"),
            ])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{path}: exit {}: {err}", out.status);
        assert!(err.contains("in use by another station"), "{path}: {err}");
        assert!(err.contains(&path), "{path}: names the database: {err}");
        assert!(
            err.contains(&format!("pid {}", first.0.id())),
            "{path}: names the holder: {err}"
        );
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "{path}: exited at once"
        );
    }
    let v = api.wait_end(&id, Duration::from_secs(150)).await.unwrap();
    assert_eq!(
        v["state"], "completed",
        "the first station's run is untouched: {v}"
    );
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    assert!(!log.to_string().contains("interrupted"), "{log}");
    drop(first);
}
