//! Issue 19: `DELETE /api/runs/{id}` is all-or-nothing across a crash. The run row goes
//! first (one statement: the run, its steps, events and result), its samples after in
//! chunks; whatever a crash leaves of them (and any step, event or result row whose run
//! is gone) is swept at the next start-up and the space given back to the disk.

use std::path::Path;
use std::str::FromStr;
use std::time::{Duration, Instant};

use serde_json::json;
use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};
use station_tests::InProcess;
use table_driver::sim::SimConfig;

const RUN_TIMEOUT: Duration = Duration::from_secs(150);
const ORPHAN_SAMPLES: i64 = 300_000;

/// Bytes of the database file and its WAL.
fn on_disk(db: &Path) -> u64 {
    let wal = db.with_extension("db-wal");
    std::fs::metadata(db).map_or(0, |m| m.len()) + std::fs::metadata(wal).map_or(0, |m| m.len())
}

async fn pool(db: &Path, foreign_keys: bool) -> sqlx::SqlitePool {
    let o = SqliteConnectOptions::from_str(&format!("sqlite://{}", db.display()))
        .unwrap()
        .foreign_keys(foreign_keys)
        .busy_timeout(Duration::from_secs(10));
    SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(o)
        .await
        .unwrap()
}

async fn count(p: &sqlx::SqlitePool, sql: &str) -> i64 {
    sqlx::query_as::<_, (i64,)>(sql)
        .fetch_one(p)
        .await
        .unwrap()
        .0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rows_a_crash_left_of_a_deleted_run_are_swept_at_start_up_and_the_file_shrinks() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("station.db");
    let url = format!("sqlite://{}", db.display());
    // A real run to keep.
    let st = InProcess::start_on(
        &url,
        &[],
        SimConfig::default(),
        tempfile::tempdir().unwrap(),
    )
    .await
    .unwrap();
    let plan = json!({"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 4,
                      "azimuths": 4});
    let id = st.api().start_run(&json!({"plan": plan})).await.unwrap();
    let run = st.api().wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let kept = run["samples_logged"].as_i64().unwrap();
    st.shutdown().await;

    // What a kill -9 in the middle of deleting run 4242 leaves: its row gone, its samples
    // not (and, written without foreign keys, a step, an event and a result of it).
    let p = pool(&db, false).await;
    {
        // Noisy values (no float32 words to find): chunks of f64s, over 10 MB.
        let mut x: u64 = 0x2545_f491_4f6c_dd1d;
        let mut noise = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let rows: Vec<(i64, Option<i64>, table_driver::imu::Sample)> = (0..ORPHAN_SAMPLES)
            .map(|i| {
                let sample = table_driver::imu::Sample {
                    index: i as u64,
                    accel_mps2: [noise(), noise(), 9.8],
                    gyro_radps: [noise() * 1e-2, noise() * 1e-2, noise() * 1e-2],
                    temperature_c: 25.0,
                };
                (4242, Some(i / 1000), sample)
            })
            .collect();
        let store = server::storage::Store::open(&url).await.unwrap();
        for chunk in rows.chunks(20_000) {
            store.insert_samples_direct(chunk).await.unwrap();
        }
    }
    sqlx::query(
        "INSERT INTO steps (run_id, idx, position, gamma_deg, beta_deg, kind, state) \
         VALUES (4242, 0, 0, 0, 0, 'static', 'done')",
    )
    .execute(&p)
    .await
    .unwrap();
    sqlx::query("INSERT INTO events (run_id, kind, message) VALUES (4242, 'start', 'x')")
        .execute(&p)
        .await
        .unwrap();
    sqlx::query("INSERT INTO results (run_id, result_json) VALUES (4242, '{}')")
        .execute(&p)
        .await
        .unwrap();
    sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
        .execute(&p)
        .await
        .unwrap();
    p.close().await;
    let before = on_disk(&db);
    eprintln!("with the orphans: {before} bytes");

    let st = InProcess::start_on(
        &url,
        &[],
        SimConfig::default(),
        tempfile::tempdir().unwrap(),
    )
    .await
    .unwrap();
    let p = pool(&db, true).await;
    let deadline = Instant::now() + Duration::from_secs(120);
    let orphans = "SELECT (SELECT COALESCE(SUM(samples), 0) FROM sample_chunks \
                   WHERE run_id NOT IN (SELECT id FROM runs)) \
                   + (SELECT COUNT(*) FROM steps WHERE run_id NOT IN (SELECT id FROM runs)) \
                   + (SELECT COUNT(*) FROM events WHERE run_id NOT IN (SELECT id FROM runs)) \
                   + (SELECT COUNT(*) FROM results WHERE run_id NOT IN (SELECT id FROM runs))";
    loop {
        let left = count(&p, orphans).await;
        let size = on_disk(&db);
        // 300 000 noisy f64 samples are well over 10 MB.
        if left == 0 && size + 10_000_000 < before {
            eprintln!("swept: {size} bytes");
            break;
        }
        assert!(
            Instant::now() < deadline,
            "after the start-up sweep: {left} orphan rows, {size} bytes (before {before})"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // The run that exists keeps every sample.
    let n = count(
        &p,
        &format!("SELECT SUM(samples) FROM sample_chunks WHERE run_id = {id}"),
    )
    .await;
    assert_eq!(n, kept, "the kept run's samples");
    let run = st.api().run(&id).await.unwrap();
    assert_eq!(run["samples_logged"].as_i64(), Some(kept), "{run}");
    p.close().await;
    st.shutdown().await;
}
