//! Sample ingest to SQLite: sustained samples/s through the station's writer task
//! (bounded channel → batched multi-row inserts in transactions, WAL), checked for zero
//! loss, beside a raw bulk insert of the same rows on one connection in the same run.
//!
//! `cargo bench -p server --bench ingest` (set INGEST_SAMPLES to change the count).

use std::time::Instant;

use server::storage::{self, Write, Writer};
use table_driver::imu::Sample;

fn sample(i: u64) -> Sample {
    let x = i as f64 * 1e-3;
    Sample {
        index: i,
        accel_mps2: [0.01 * x.sin(), 9.80665 + 1e-4 * x.cos(), 0.02],
        gyro_radps: [1e-5, 0.5 + 1e-6 * x, -2e-6],
        temperature_c: 40.0,
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let n: u64 = std::env::var("INGEST_SAMPLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2_000_000);
    let dir = tempfile::tempdir()?;

    // Through the writer task, as a run sends them (batches of 1000 samples).
    let pool = storage::open(&format!("sqlite://{}/writer.db", dir.path().display())).await?;
    let run_id = storage::insert_run(&pool, &new_run()).await?;
    let (writer, stats, task) = Writer::spawn(pool.clone(), 256);
    let t0 = Instant::now();
    let mut i = 0;
    while i < n {
        let batch: Vec<Sample> = (i..(i + 1000).min(n)).map(sample).collect();
        i += batch.len() as u64;
        writer
            .send(Write::Samples {
                run_id,
                step: Some(0),
                samples: batch,
            })
            .await?;
    }
    writer.flush().await?;
    let writer_s = t0.elapsed().as_secs_f64();
    drop(writer);
    task.await?;
    let stored = storage::sample_count(&pool, run_id).await? as u64;
    let errors = stats.errors.load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(stored, n, "writer lost samples");
    assert_eq!(errors, 0);

    // Raw bulk insert of the same rows: one connection, same multi-row statements,
    // one transaction per 8000 rows, no channel and no task.
    let raw_pool = storage::open(&format!("sqlite://{}/raw.db", dir.path().display())).await?;
    let raw_run = storage::insert_run(&raw_pool, &new_run()).await?;
    let rows: Vec<(i64, Option<i64>, Sample)> =
        (0..n).map(|i| (raw_run, Some(0), sample(i))).collect();
    let t1 = Instant::now();
    let mut conn = raw_pool.acquire().await?;
    for chunk in rows.chunks(8000) {
        let mut tx = sqlx::Connection::begin(&mut *conn).await?;
        storage::insert_sample_rows(&mut tx, chunk).await?;
        tx.commit().await?;
    }
    let raw_s = t1.elapsed().as_secs_f64();
    drop(conn);
    assert_eq!(storage::sample_count(&raw_pool, raw_run).await? as u64, n);

    let writer_rate = n as f64 / writer_s;
    let raw_rate = n as f64 / raw_s;
    println!("ingest: {n} samples");
    println!(
        "  writer task : {writer_s:7.2} s  {writer_rate:>10.0} samples/s  (zero loss: {stored} stored, {errors} errors)"
    );
    println!("  raw bulk    : {raw_s:7.2} s  {raw_rate:>10.0} samples/s");
    println!(
        "  ratio writer/raw = {:.2}  (goals: >= 50000 samples/s, >= 0.5x raw)",
        writer_rate / raw_rate
    );
    Ok(())
}

fn new_run() -> storage::NewRun {
    storage::NewRun {
        label: Some("bench".into()),
        plan_json: "{}".into(),
        imu_json: "{}".into(),
        station_json: "{}".into(),
        warmup_s: 0.0,
        steps: vec![storage::StepRow {
            index: 0,
            position: 1,
            gamma_deg: 0.0,
            beta_deg: 0.0,
            kind: server::run::StepKind::Static,
            azimuth_deg: Some(0.0),
            state: server::run::StepState::Pending,
            first_index: None,
            last_index: None,
            samples: 0,
            lost: 0,
            stats: None,
        }],
    }
}
