//! Sample ingest to SQLite: sustained samples/s through the station's writer task
//! (bounded channel → compact chunks in batched transactions, WAL), checked for zero
//! loss, beside the same chunk inserts on one connection and beside the per-sample row
//! insert of earlier versions (the `samples` table, 1000-row multi-row inserts, 8000
//! rows a transaction) of the same samples; bytes of database per sample for each
//! (after a WAL checkpoint).
//!
//! `cargo bench -p server --bench ingest` (set INGEST_SAMPLES to change the count).

use std::time::Instant;

use server::model::{RunKind, RunPlan, StationRecord, StepKind, StepRow, StepState};
use server::storage::{self, Store, Write};
use sqlx::{QueryBuilder, Sqlite};
use table_driver::imu::Sample;
use table_driver::sim::kinematics::STANDARD_GRAVITY;

/// A KVH 1750 sample as its decoder makes it: float32 words (g, radians per sample)
/// with white noise, converted to SI.
fn sample(i: u64, noise: &mut impl FnMut() -> f64) -> Sample {
    let x = i as f64 * 1e-3;
    let accel_g = [
        0.001 * x.sin() + 2e-5 * noise(),
        1.0 + 1e-5 * x.cos() + 2e-5 * noise(),
        0.002 + 2e-5 * noise(),
    ];
    let delta_rad = [
        1e-8 + 1e-8 * noise(),
        5e-4 + 1e-8 * noise(),
        -2e-9 + 1e-8 * noise(),
    ];
    Sample {
        index: i,
        accel_mps2: accel_g.map(|a| f64::from(a as f32) * STANDARD_GRAVITY),
        gyro_radps: delta_rad.map(|d| f64::from(d as f32) * 1000.0),
        temperature_c: 40.0,
    }
}

fn samples(n: u64) -> Vec<Sample> {
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut noise = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        // A sum of uniforms: near-Gaussian.
        (0..4)
            .map(|_| (x >> 11) as f64 / (1u64 << 53) as f64)
            .sum::<f64>()
            - 2.0
    };
    (0..n).map(|i| sample(i, &mut noise)).collect()
}

/// The file's size after a checkpoint (a connection of its own on the file).
async fn file_bytes(path: &std::path::Path) -> anyhow::Result<u64> {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", path.display())).await?;
    sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
        .execute(&pool)
        .await?;
    pool.close().await;
    Ok(std::fs::metadata(path)?.len())
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let n: u64 = std::env::var("INGEST_SAMPLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2_000_000);
    let dir = tempfile::tempdir()?;
    let all = samples(n);

    // Through the writer task, as a run sends them (batches of 1000 samples).
    let writer_db = dir.path().join("writer.db");
    let store = Store::open(&format!("sqlite://{}", writer_db.display())).await?;
    store.convert_legacy_samples(None).await?;
    let run_id = store.create_run(&new_run()).await?;
    let (writer, stats, task) = store.spawn_writer(256);
    let t0 = Instant::now();
    for batch in all.chunks(1000) {
        writer
            .send(Write::Samples {
                run_id,
                step: Some(0),
                samples: batch.to_vec(),
            })
            .await?;
    }
    writer.flush().await?;
    let writer_s = t0.elapsed().as_secs_f64();
    drop(writer);
    task.await?;
    let stored = store.sample_count(run_id).await? as u64;
    let errors = stats.errors.load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(stored, n, "writer lost samples");
    assert_eq!(errors, 0);
    let writer_bytes = file_bytes(&writer_db).await?;

    // The same chunk inserts on one pooled connection, 8000 samples a transaction, no
    // channel and no task.
    let raw = Store::open(&format!("sqlite://{}/raw.db", dir.path().display())).await?;
    let raw_run = raw.create_run(&new_run()).await?;
    let rows: Vec<storage::SampleOf> = all.iter().map(|s| (raw_run, Some(0), *s)).collect();
    let t1 = Instant::now();
    for chunk in rows.chunks(8000) {
        raw.insert_samples_direct(chunk).await?;
    }
    let raw_s = t1.elapsed().as_secs_f64();
    assert_eq!(raw.sample_count(raw_run).await? as u64, n);

    // Earlier versions: a row per sample in `samples` (the migrations still create it;
    // the station converts and drops it at start-up), 1000-row multi-row inserts, 8000
    // rows a transaction, as the writer did then.
    let old_db = dir.path().join("rows.db");
    let old = Store::open(&format!("sqlite://{}", old_db.display())).await?;
    let old_run = old.create_run(&new_run()).await?;
    let old_pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", old_db.display())).await?;
    let t2 = Instant::now();
    let mut conn = old_pool.acquire().await?;
    for chunk in all.chunks(8000) {
        let mut tx = sqlx::Connection::begin(&mut *conn).await?;
        for rows in chunk.chunks(1000) {
            let mut qb: QueryBuilder<Sqlite> = QueryBuilder::new(
                "INSERT INTO samples (run_id, step, idx, ax, ay, az, gx, gy, gz, temp_c, attempt) ",
            );
            qb.push_values(rows, |mut b, s| {
                b.push_bind(old_run)
                    .push_bind(Some(0i64))
                    .push_bind(s.index as i64)
                    .push_bind(s.accel_mps2[0])
                    .push_bind(s.accel_mps2[1])
                    .push_bind(s.accel_mps2[2])
                    .push_bind(s.gyro_radps[0])
                    .push_bind(s.gyro_radps[1])
                    .push_bind(s.gyro_radps[2])
                    .push_bind(s.temperature_c)
                    .push_bind(1i64);
            });
            qb.build().persistent(true).execute(&mut *tx).await?;
        }
        tx.commit().await?;
    }
    let old_s = t2.elapsed().as_secs_f64();
    drop(conn);
    old_pool.close().await;
    let old_bytes = file_bytes(&old_db).await?;

    let writer_rate = n as f64 / writer_s;
    let raw_rate = n as f64 / raw_s;
    let old_rate = n as f64 / old_s;
    let per = |b: u64| b as f64 / n as f64;
    println!("ingest: {n} samples (KVH 1750 float32 words with noise)");
    println!(
        "  writer task, chunks   : {writer_s:7.2} s  {writer_rate:>10.0} samples/s  {:6.2} bytes/sample  (zero loss: {stored} stored, {errors} errors)",
        per(writer_bytes)
    );
    println!("  chunks, one connection: {raw_s:7.2} s  {raw_rate:>10.0} samples/s");
    println!(
        "  old row insert        : {old_s:7.2} s  {old_rate:>10.0} samples/s  {:6.2} bytes/sample",
        per(old_bytes)
    );
    println!(
        "  writer/old rows = {:.2}, writer/raw chunks = {:.2}  (goals: >= 50000 samples/s, >= 1x the old row insert)",
        writer_rate / old_rate,
        writer_rate / raw_rate
    );

    // The lab engine, when a PostgreSQL server is named (`INGEST_PG=postgres://USER@HOST:PORT`):
    // the same writer task into a fresh database (chunks as bytea).
    if let Some(server) = std::env::var("INGEST_PG").ok().filter(|s| !s.is_empty()) {
        let url = format!(
            "{}/ingest_{}",
            server.trim_end_matches('/'),
            std::process::id()
        );
        let store = Store::open(&url).await?;
        let run_id = store.create_run(&new_run()).await?;
        let (writer, stats, task) = store.spawn_writer(256);
        let t0 = Instant::now();
        for batch in all.chunks(1000) {
            writer
                .send(Write::Samples {
                    run_id,
                    step: Some(0),
                    samples: batch.to_vec(),
                })
                .await?;
        }
        writer.flush().await?;
        let pg_s = t0.elapsed().as_secs_f64();
        drop(writer);
        task.await?;
        assert_eq!(
            store.sample_count(run_id).await? as u64,
            n,
            "writer lost samples"
        );
        assert_eq!(stats.errors.load(std::sync::atomic::Ordering::Relaxed), 0);
        println!(
            "  PostgreSQL writer     : {pg_s:7.2} s  {:>10.0} samples/s  (bytea chunks, {url})",
            n as f64 / pg_s
        );
        store.close().await;
    }
    Ok(())
}

fn new_run() -> storage::NewRun {
    storage::NewRun {
        label: Some("bench".into()),
        kind: RunKind::LeverArm,
        plan: RunPlan::LeverArm(Default::default()),
        imu: Default::default(),
        station: StationRecord {
            imu_format: Some(table_driver::imu::ImuFormat::Kvh1750a),
            imu_rate_hz: Some(1000.0),
            imu_gyro: Some(table_driver::imu::GyroWords::Delta),
            ..Default::default()
        },
        station_id: "bench".into(),
        warmup_s: 0.0,
        metadata: Default::default(),
        ambient_c: None,
        approver: None,
        steps: vec![StepRow {
            index: 0,
            position: 1,
            gamma_deg: 0.0,
            beta_deg: 0.0,
            kind: StepKind::Static,
            azimuth_deg: Some(0.0),
            state: StepState::Pending,
            first_index: None,
            last_index: None,
            samples: 0,
            lost: 0,
            stats: None,
        }],
    }
}
