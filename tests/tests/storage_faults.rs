//! Storage faults end cleanly and recover (service-contract.md "One station per
//! database; storage faults end cleanly and recover"), on real file systems: a tmpfs
//! filled to the last byte mid-run, the database's directory removed mid-run, and a
//! database on a read-only mount. Mounting needs root (CI runs as root); where the
//! mount is refused the test says so and skips.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use station_tests::{InProcess, csv_rows, short_plan};
use table_driver::sim::SimConfig;

const RUN_TIMEOUT: Duration = Duration::from_secs(150);

/// A mounted file system, unmounted when dropped.
struct Mount {
    path: PathBuf,
}

impl Mount {
    fn tmpfs(at: &Path, size: &str) -> Option<Mount> {
        std::fs::create_dir_all(at).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .output();
        match out {
            Ok(o) if o.status.success() => Some(Mount {
                path: at.to_path_buf(),
            }),
            Ok(o) => {
                eprintln!(
                    "SKIPPED: cannot mount a tmpfs at {} ({}); this test needs root",
                    at.display(),
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                None
            }
            Err(e) => {
                eprintln!("SKIPPED: cannot run mount ({e}); this test needs root");
                None
            }
        }
    }

    /// A read-only bind mount of `src` at `at`.
    fn read_only_bind(src: &Path, at: &Path) -> Option<Mount> {
        std::fs::create_dir_all(at).unwrap();
        let ok = |args: &[&str]| {
            Command::new("mount")
                .args(args)
                .output()
                .map(|o| o.status.success())
                .unwrap_or(false)
        };
        let (s, a) = (src.to_str().unwrap(), at.to_str().unwrap());
        if !ok(&["--bind", s, a]) {
            eprintln!("SKIPPED: cannot bind-mount {s}; this test needs root");
            return None;
        }
        let m = Mount {
            path: at.to_path_buf(),
        };
        if !ok(&["-o", "remount,bind,ro", a]) {
            eprintln!("SKIPPED: cannot remount {a} read-only");
            return None;
        }
        Some(m)
    }
}

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.path).status();
    }
}

/// Writes `path` until the file system is full; returns the bytes written.
fn fill(path: &Path) -> u64 {
    let mut f = std::fs::File::create(path).unwrap();
    let chunk = vec![0xA5u8; 1 << 20];
    let mut written = 0u64;
    loop {
        match f.write(&chunk) {
            Ok(0) => break,
            Ok(n) => written += n as u64,
            Err(_) => break,
        }
    }
    // Whatever is left below a MiB.
    let small = [0u8; 512];
    while let Ok(n) = f.write(&small) {
        if n == 0 {
            break;
        }
        written += n as u64;
    }
    let _ = f.sync_all();
    written
}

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
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let (_, station) = st.api().get("/api/station").await.unwrap();
        if station["active_run"].is_null() {
            return;
        }
        assert!(Instant::now() < deadline, "a phantom active run: {station}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_fails_the_run_naming_storage_and_the_next_run_completes() {
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("disk");
    let Some(mount) = Mount::tmpfs(&mnt, "256m") else {
        return;
    };
    let db = format!("sqlite://{}/station.db", mnt.display());
    let st = InProcess::start_on(&db, &[], SimConfig::default(), tempfile::tempdir().unwrap())
        .await
        .unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    api.wait_run(&id, RUN_TIMEOUT, |v| {
        v["progress"]["step_index"].as_i64().is_some_and(|i| i >= 1)
    })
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
    let db = format!("sqlite://{}/station.db", sub.display());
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
    let db_src = format!("sqlite://{}/station.db", src.display());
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
    let db = format!("sqlite://{}/station.db", ro.display());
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
