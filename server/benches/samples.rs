//! Samples on disk and out to the lab's tools (service-contract.md "Samples on disk,
//! and out to the lab's tools"), through the whole station on the built-in simulator
//! at maximum speed (KVH 1750, 1 kHz):
//! - bytes of database per sample (file size after a WAL checkpoint over the samples)
//!   for the default plan's run and for a noise run;
//! - export rates of `samples.csv` and `samples.parquet` (rows/s, bytes/row) through
//!   the station's router;
//! - the chunk codec's choices measured on the default run's own samples: the device's
//!   float32 words or the f64s, byte planes or not, zstd levels, chunk sizes.
//!
//! `cargo bench -p server --bench samples` (NOISE_S sets the noise run's length, 3600).

use std::time::{Duration, Instant};

use futures::StreamExt;
use server::storage::chunks::{self, Codec, Hints};
use server::{AppState, Config, Station};
use table_driver::imu::Sample;

async fn wait_end(state: &AppState, id: i64) -> anyhow::Result<server::api::RunView> {
    loop {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let v = server::api::run_view(state, id)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if v.state.is_terminal() {
            anyhow::ensure!(
                v.state == server::model::RunState::Completed,
                "run ended {}: {:?}",
                v.state,
                v.error
            );
            return Ok(v);
        }
    }
}

/// The database file's size after a WAL checkpoint (a connection of its own).
async fn db_bytes(path: &std::path::Path) -> anyhow::Result<u64> {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", path.display())).await?;
    sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
        .execute(&pool)
        .await?;
    pool.close().await;
    Ok(std::fs::metadata(path)?.len())
}

/// Rows/s and bytes of a full GET of `path` through the router (the body streamed).
async fn time_export(state: &AppState, path: &str, rows: i64) -> anyhow::Result<(f64, u64)> {
    use tower::ServiceExt;
    let req = axum::http::Request::get(path)
        .header("host", "localhost")
        .body(axum::body::Body::empty())?;
    let t = Instant::now();
    let resp = server::app(state.clone()).oneshot(req).await?;
    anyhow::ensure!(resp.status().is_success(), "GET {path}: {}", resp.status());
    let mut body = resp.into_body().into_data_stream();
    let mut bytes = 0u64;
    while let Some(piece) = body.next().await {
        bytes += piece?.len() as u64;
    }
    Ok((rows as f64 / t.elapsed().as_secs_f64(), bytes))
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let noise_s: f64 = std::env::var("NOISE_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3600.0);
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("station.db");
    let db = format!("sqlite://{}", path.display());
    let station = Station::start(Config::parse_from_env_free(["server", "--db", &db])).await?;
    let state = station.state.clone();
    let empty = db_bytes(&path).await?;

    let t0 = Instant::now();
    let lever = state
        .runs
        .start(&state.run_deps(), server::api::CreateRun::default())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let run = wait_end(&state, lever).await?;
    let lever_s = t0.elapsed().as_secs_f64();
    let lever_n = run.samples_logged.unwrap_or(0);
    let after_lever = db_bytes(&path).await?;

    let noise = state
        .runs
        .start(
            &state.run_deps(),
            server::api::CreateRun {
                kind: Some(server::model::RunKind::Noise),
                duration_s: Some(noise_s),
                ..Default::default()
            },
        )
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let run = wait_end(&state, noise).await?;
    let noise_n = run.samples_logged.unwrap_or(0);
    let after_noise = db_bytes(&path).await?;

    println!("samples on disk (built-in simulator, KVH 1750 at 1 kHz, max speed):");
    println!(
        "  default plan: {lever_n} samples in {lever_s:.1} s, {:.2} bytes of database per sample \
         (whole file {:.1} MB; goal <= 24; rows of earlier versions ~85)",
        after_lever as f64 / lever_n as f64,
        after_lever as f64 / 1e6
    );
    println!(
        "  noise run {noise_s} s: {noise_n} samples, {:.2} bytes per sample (file growth {:.1} MB)",
        (after_noise - after_lever) as f64 / noise_n as f64,
        (after_noise - after_lever) as f64 / 1e6
    );
    println!("  (empty database {empty} bytes)");

    for ext in ["csv", "parquet"] {
        let (rate, bytes) =
            time_export(&state, &format!("/api/runs/{lever}/samples.{ext}"), lever_n).await?;
        println!(
            "  export samples.{ext:<7}: {rate:>10.0} rows/s, {:.1} bytes/row ({:.1} MB)",
            bytes as f64 / lever_n as f64,
            bytes as f64 / 1e6
        );
    }

    // The codec's choices, on the default run's samples as stored.
    let samples: Vec<Sample> = state
        .store
        .samples(lever)
        .map(|r| {
            r.map(|r| Sample {
                index: r.idx as u64,
                accel_mps2: [r.ax, r.ay, r.az],
                gyro_radps: [r.gx, r.gy, r.gz],
                temperature_c: r.temp_c,
            })
        })
        .collect::<Vec<_>>()
        .await
        .into_iter()
        .collect::<Result<_, _>>()?;
    let hints = Hints::kvh(true, 1000.0);
    println!(
        "chunk codec on those {} samples (payload bytes per sample, encode rate):",
        samples.len()
    );
    let variants = [
        (
            "f64 values, zstd 3",
            Codec {
                words: false,
                split: false,
                level: 3,
            },
            chunks::CHUNK_SAMPLES,
        ),
        (
            "f64 values, byte planes, zstd 3",
            Codec {
                words: false,
                split: true,
                level: 3,
            },
            chunks::CHUNK_SAMPLES,
        ),
        (
            "float32 words, zstd 3",
            Codec {
                words: true,
                split: false,
                level: 3,
            },
            chunks::CHUNK_SAMPLES,
        ),
        (
            "float32 words, byte planes, zstd 1",
            Codec {
                words: true,
                split: true,
                level: 1,
            },
            chunks::CHUNK_SAMPLES,
        ),
        (
            "float32 words, byte planes, zstd 3 (stored)",
            Codec::STORED,
            chunks::CHUNK_SAMPLES,
        ),
        (
            "float32 words, byte planes, zstd 9",
            Codec {
                words: true,
                split: true,
                level: 9,
            },
            chunks::CHUNK_SAMPLES,
        ),
        (
            "float32 words, byte planes, zstd 19",
            Codec {
                words: true,
                split: true,
                level: 19,
            },
            chunks::CHUNK_SAMPLES,
        ),
        ("stored codec, 256-sample chunks", Codec::STORED, 256),
        (
            "stored codec, 1000-sample chunks (1 kHz in real time)",
            Codec::STORED,
            1000,
        ),
        ("stored codec, 16384-sample chunks", Codec::STORED, 16384),
    ];
    for (name, codec, size) in variants {
        let t = Instant::now();
        let bytes: usize = samples
            .chunks(size)
            .map(|c| chunks::encode_with(c, hints, codec).len())
            .sum();
        let rate = samples.len() as f64 / t.elapsed().as_secs_f64();
        println!(
            "  {name:<62} {:6.2} B/sample  {:>9.2e} samples/s",
            bytes as f64 / samples.len() as f64,
            rate
        );
    }
    let t = Instant::now();
    let stored: Vec<Vec<u8>> = samples
        .chunks(chunks::CHUNK_SAMPLES)
        .map(|c| chunks::encode(c, hints))
        .collect();
    let encode_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut back = 0;
    for c in &stored {
        back += chunks::decode(c)?.len();
    }
    println!(
        "  stored codec: encode {:.2e} samples/s, decode {:.2e} samples/s",
        samples.len() as f64 / encode_s,
        back as f64 / t.elapsed().as_secs_f64()
    );
    station.stop().await;
    Ok(())
}
