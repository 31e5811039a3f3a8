//! Storage faults end cleanly and recover (service-contract.md "One station per
//! database; storage faults end cleanly and recover"), on real file systems: a tmpfs
//! filled to the last byte mid-run, the database's directory removed mid-run, and a
//! database on a read-only mount. Mounting needs root (CI runs as root); where the
//! mount is refused the test says so and skips.

use std::time::{Duration, Instant};

use serde_json::{Value, json};
use station_tests::disk::{Mount, fill};
use station_tests::{InProcess, csv_rows, reached_step, short_plan, sqlite_url};
use table_driver::sim::SimConfig;

const RUN_TIMEOUT: Duration = Duration::from_secs(150);

/// A plan that completes quickly.
fn tiny_plan() -> Value {
    json!({"static_dwell_s": 0.5, "settle_s": 0.2, "rate_dps": 180, "revolutions": 2})
}

/// The run's row as on disk, read on a connection of its own.
async fn on_disk(db: &str, id: &str) -> (String, Option<String>) {
    let pool = sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(1)
        .connect(db)
        .await
        .unwrap();
    let row: (String, Option<String>) =
        sqlx::query_as("SELECT state, error FROM runs WHERE id = ?")
            .bind(id.parse::<i64>().unwrap())
            .fetch_one(&pool)
            .await
            .unwrap();
    pool.close().await;
    row
}

async fn wait_no_active_run(st: &InProcess) {
    st.api()
        .wait_station("no phantom active run", Duration::from_secs(15), |v| {
            v["active_run"].is_null()
        })
        .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_fails_the_run_naming_storage_and_the_next_run_completes() {
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("disk");
    let Some(mount) = Mount::tmpfs(&mnt, "256m") else {
        return;
    };
    let db = sqlite_url(&mnt);
    let st = InProcess::start_on(&db, &[], SimConfig::default(), tempfile::tempdir().unwrap())
        .await
        .unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, reached_step(1))
        .await
        .unwrap();
    let filler = mnt.join("filler");
    let filled = fill(&filler);
    eprintln!("filled the disk with {} MiB", filled >> 20);
    let t0 = Instant::now();
    let run = api.wait_end(&id, Duration::from_secs(60)).await.unwrap();
    eprintln!(
        "run ended {:.2} s after the disk filled",
        t0.elapsed().as_secs_f64()
    );
    assert_eq!(run["state"], "failed", "{run}");
    let error = run["error"].as_str().unwrap();
    assert!(
        error.starts_with("storage:") && error.contains("full"),
        "{error}"
    );
    wait_no_active_run(&st).await;

    // Space returns: the run's end reaches the disk without any request, and the
    // station takes the next run.
    std::fs::remove_file(&filler).unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let (state, error) = on_disk(&db, &id).await;
        if state == "failed" {
            let error = error.unwrap_or_default();
            assert!(
                error.contains("storage") && error.contains("full"),
                "{error}"
            );
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the run's failure never reached the disk: {state} {error:?}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let next = api.start_run(&json!({"plan": tiny_plan()})).await.unwrap();
    let run2 = api.wait_end(&next, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run2["state"], "completed", "{run2}");
    let (_, csv) = api
        .get_text(&format!("/api/runs/{next}/samples.csv"))
        .await
        .unwrap();
    assert_eq!(Some(csv_rows(&csv) as i64), run2["samples_logged"].as_i64());
    st.shutdown().await;

    // Across a restart: the failure and its reason are kept.
    let st = InProcess::start_on(&db, &[], SimConfig::default(), tempfile::tempdir().unwrap())
        .await
        .unwrap();
    let v = st.api().run(&id).await.unwrap();
    assert_eq!(v["state"], "failed", "{v}");
    assert!(v["error"].as_str().unwrap().contains("full"), "{v}");
    assert_eq!(st.api().run(&next).await.unwrap()["state"], "completed");
    st.shutdown().await;
    drop(mount);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn removing_the_database_directory_mid_run_fails_the_run_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("data");
    let db = sqlite_url(&sub);
    let st = InProcess::start_on(&db, &[], SimConfig::default(), tempfile::tempdir().unwrap())
        .await
        .unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, |v| v["state"] == "running")
        .await
        .unwrap();
    std::fs::remove_dir_all(&sub).unwrap();
    let run = api.wait_end(&id, Duration::from_secs(30)).await.unwrap();
    assert_eq!(run["state"], "failed", "{run}");
    let error = run["error"].as_str().unwrap();
    assert!(
        error.starts_with("storage:") && error.contains("removed") && error.contains("station.db"),
        "{error}"
    );
    wait_no_active_run(&st).await;
    // No run goes into a file nobody will see again.
    let (status, v) = api
        .post("/api/runs", Some(&json!({"plan": tiny_plan()})))
        .await
        .unwrap();
    assert_eq!(status, 409, "{v}");
    assert!(v["error"].as_str().unwrap().contains("storage"), "{v}");
    let t0 = Instant::now();
    st.shutdown().await;
    let took = t0.elapsed();
    eprintln!("shutdown took {took:?}");
    assert!(
        took < Duration::from_secs(20),
        "shutdown stays bounded: {took:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_on_a_read_only_mount_is_refused_at_start_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src");
    let db_src = sqlite_url(&src);
    let st = InProcess::start_on(
        &db_src,
        &[],
        SimConfig::default(),
        tempfile::tempdir().unwrap(),
    )
    .await
    .unwrap();
    let id = st
        .api()
        .start_run(&json!({"plan": tiny_plan()}))
        .await
        .unwrap();
    st.api().wait_end(&id, RUN_TIMEOUT).await.unwrap();
    st.shutdown().await;
    let before = std::fs::read(src.join("station.db")).unwrap();

    let ro = dir.path().join("ro");
    let Some(mount) = Mount::read_only_bind(&src, &ro) else {
        return;
    };
    let db = sqlite_url(&ro);
    let e = match InProcess::start_on(&db, &[], SimConfig::default(), tempfile::tempdir().unwrap())
        .await
    {
        Ok(st) => {
            st.shutdown().await;
            panic!("a station started on a read-only database");
        }
        Err(e) => format!("{e:#}"),
    };
    eprintln!("refused: {e}");
    assert!(e.contains(&ro.display().to_string()), "names the path: {e}");
    assert!(e.to_lowercase().contains("read-only"), "says why: {e}");
    drop(mount);
    assert_eq!(
        std::fs::read(src.join("station.db")).unwrap(),
        before,
        "the database is unchanged"
    );
}
