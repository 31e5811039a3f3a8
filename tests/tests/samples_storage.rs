//! Samples on disk and out to the lab's tools (service-contract.md "Samples on disk,
//! and out to the lab's tools"): a default-plan run takes at most 24 bytes of database
//! per sample; `samples.parquet` read by pyarrow has the CSV's rows, columns and values
//! bit for bit; a database of the per-sample-row version migrates on start and exports
//! the very samples it held.
//!
//! The Parquet check runs `python3` with `pyarrow` (`.ci/run` installs it).

use std::path::Path;
use std::process::Command;
use std::str::FromStr;
use std::time::Duration;

use serde_json::json;
use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};
use station_tests::InProcess;
use table_driver::sim::SimConfig;

const RUN_TIMEOUT: Duration = Duration::from_secs(900);

async fn pool(db: &Path) -> sqlx::SqlitePool {
    let options = SqliteConnectOptions::from_str(&format!("sqlite://{}", db.display()))
        .unwrap()
        .create_if_missing(true);
    SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(options)
        .await
        .unwrap()
}

async fn get_bytes(st: &InProcess, path: &str) -> (u16, String, Vec<u8>) {
    let r = st
        .http
        .get(format!("{}{path}", st.base))
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let ctype = r
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .to_string();
    (status, ctype, r.bytes().await.unwrap().to_vec())
}

/// Reads the CSV with Python's csv module and the Parquet file with pyarrow and
/// compares them: the same columns in the same order, the same rows, every integer
/// equal, every float equal to the CSV's (Python parses decimals correctly rounded, so
/// equality is of the very f64), empty CSV fields null.
const COMPARE: &str = r##"
import csv, math, sys
import pyarrow.parquet as pq
csv_path, pq_path = sys.argv[1], sys.argv[2]
with open(csv_path, newline="") as f:
    lines = [l for l in f if not l.startswith("#")]
rows = list(csv.reader(lines))
header, rows = rows[0], rows[1:]
table = pq.read_table(pq_path)
assert table.column_names == header, (table.column_names, header)
assert table.num_rows == len(rows), (table.num_rows, len(rows))
types = {f.name: str(f.type) for f in table.schema}
for name in ["run", "step", "index", "attempt", "position"]:
    assert types[name] == "int64", (name, types[name])
for name in ["ax", "ay", "az", "gx", "gy", "gz", "temp_c", "t_s", "azimuth_deg"]:
    assert types[name] == "double", (name, types[name])
assert types["step_kind"] in ("string", "large_string"), types["step_kind"]
cols = table.to_pydict()
for j, name in enumerate(header):
    got = cols[name]
    for i, row in enumerate(rows):
        text, value = row[j], got[i]
        if text == "":
            assert value is None, (name, i, value)
        elif types[name] == "int64":
            assert value == int(text), (name, i, text, value)
        elif types[name] == "double":
            assert value == float(text) and math.copysign(1, value) == math.copysign(1, float(text)), (name, i, text, repr(value))
        else:
            assert value == text, (name, i, text, value)
print(f"{len(rows)} rows, {len(header)} columns equal")
"##;

fn compare_with_pyarrow(dir: &Path, csv: &[u8], parquet: &[u8]) {
    let (c, p) = (dir.join("samples.csv"), dir.join("samples.parquet"));
    std::fs::write(&c, csv).unwrap();
    std::fs::write(&p, parquet).unwrap();
    let out = Command::new("python3")
        .arg("-c")
        .arg(COMPARE)
        .arg(&c)
        .arg(&p)
        .output()
        .expect("python3 runs (with pyarrow: .ci/run installs it)");
    assert!(
        out.status.success(),
        "pyarrow's reading differs from the CSV (or pyarrow is missing):\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{}", String::from_utf8_lossy(&out.stdout).trim());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_default_plan_run_takes_at_most_24_bytes_of_database_per_sample() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("station.db");
    let url = format!("sqlite://{}", db.display());
    let st = InProcess::start_on(&url, &[], SimConfig::default(), dir)
        .await
        .unwrap();
    let id = st.api().start_run(&json!({})).await.unwrap();
    let run = st.api().wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let samples = run["samples_logged"].as_i64().unwrap();
    assert!(
        samples > 3_000_000,
        "the default plan logs millions: {samples}"
    );
    let db = st.db_path().expect("a SQLite station");
    let p = pool(&db).await;
    sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
        .execute(&p)
        .await
        .unwrap();
    let bytes = std::fs::metadata(&db).unwrap().len();
    let per_sample = bytes as f64 / samples as f64;
    eprintln!("{bytes} bytes for {samples} samples: {per_sample:.2} bytes per sample");
    assert!(
        per_sample <= 24.0,
        "{per_sample:.2} bytes of database per sample"
    );
    // Every stored sample is the KVH's float32 words converted: ax / g is a float32.
    let g = table_driver::sim::kinematics::STANDARD_GRAVITY;
    let run_id: i64 = id.parse().unwrap();
    let store = server::storage::Store::open(&format!("sqlite://{}", db.display()))
        .await
        .unwrap();
    let mut rows = store.samples(run_id);
    let mut seen = 0;
    while let Some(r) = futures::StreamExt::next(&mut rows).await {
        let r = r.unwrap();
        for a in [r.ax, r.ay, r.az] {
            assert_eq!(f64::from((a / g) as f32) * g, a, "sample {}", r.idx);
        }
        seen += 1;
    }
    assert_eq!(seen, samples, "every sample reads back");
    p.close().await;
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn parquet_read_by_pyarrow_has_the_csvs_rows_and_values_bit_for_bit() {
    let st = InProcess::start(&["--warmup-s", "1"]).await.unwrap();
    let plan = json!({"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 2,
                      "azimuths": 4});
    let id = st.api().start_run(&json!({"plan": plan})).await.unwrap();
    let run = st.api().wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (status, _, csv) = get_bytes(&st, &format!("/api/runs/{id}/samples.csv")).await;
    assert_eq!(status, 200);
    let (status, ctype, parquet) = get_bytes(&st, &format!("/api/runs/{id}/samples.parquet")).await;
    assert_eq!(status, 200);
    assert_eq!(ctype, "application/vnd.apache.parquet");
    assert_eq!(&parquet[..4], b"PAR1");
    let rows = String::from_utf8_lossy(&csv).lines().count() - 2;
    assert_eq!(rows as i64, run["samples_logged"].as_i64().unwrap());
    // Warm-up rows (no step) are in both, with null step columns.
    assert!(
        String::from_utf8_lossy(&csv)
            .lines()
            .skip(2)
            .any(|l| l.split(',').nth(1) == Some("")),
        "warm-up rows"
    );
    let (status, _, missing) = get_bytes(&st, "/api/runs/999/samples.parquet").await;
    assert_eq!(status, 404, "{}", String::from_utf8_lossy(&missing));
    let dir = tempfile::tempdir().unwrap();
    compare_with_pyarrow(dir.path(), &csv, &parquet);
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_of_sample_rows_migrates_on_start_and_exports_the_same_samples() {
    // The schema of the per-sample-row version: migrations 0001–0006 as they were.
    let dir = tempfile::tempdir().unwrap();
    let old = dir.path().join("old-migrations");
    std::fs::create_dir(&old).unwrap();
    let migrations = Path::new(env!("CARGO_MANIFEST_DIR")).join("../migrations/sqlite");
    for e in std::fs::read_dir(&migrations).unwrap() {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        if name.as_str() < "0007" {
            std::fs::copy(e.path(), old.join(&name)).unwrap();
        }
    }
    let db = dir.path().join("station.db");
    let p = pool(&db).await;
    sqlx::migrate::Migrator::new(old.as_path())
        .await
        .unwrap()
        .run(&p)
        .await
        .unwrap();
    // A completed run of that version: its steps and its sample rows (KVH words as
    // SI, two attempts, warm-up rows), and a run whose values are no device's words.
    let plan = serde_json::to_string(&calib_solver::Plan::default()).unwrap();
    let imu = serde_json::to_string(&calib_solver::ImuLayout::default()).unwrap();
    let station = r#"{"table":"sim","imu":"sim","imu_format":"kvh1750a","imu_rate_hz":1000.0,"imu_gyro":"delta"}"#;
    let mut ids = Vec::new();
    for label in ["kvh", "doubles"] {
        let (id,): (i64,) = sqlx::query_as(
            "INSERT INTO runs (label, state, plan_json, imu_json, station_json, finished_at) \
             VALUES (?, 'completed', ?, ?, ?, '2026-01-01T00:00:00.000Z') RETURNING id",
        )
        .bind(label)
        .bind(&plan)
        .bind(&imu)
        .bind(station)
        .fetch_one(&p)
        .await
        .unwrap();
        sqlx::query(
            "INSERT INTO steps (run_id, idx, position, gamma_deg, beta_deg, kind, azimuth_deg, state) \
             VALUES (?, 0, 1, 0, 0, 'static', 0, 'done'), (?, 1, 1, 0, 0, 'rotation', NULL, 'done')",
        )
        .bind(id)
        .bind(id)
        .execute(&p)
        .await
        .unwrap();
        ids.push(id);
    }
    let g = table_driver::sim::kinematics::STANDARD_GRAVITY;
    let n: i64 = 30_000;
    let mut x: u64 = 0x853c_49e6_748f_ea9b;
    let mut noise = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    for &id in &ids {
        let kvh = id == ids[0];
        for from in (0..n).step_by(900) {
            let mut sql = String::from(
                "INSERT INTO samples (run_id, step, idx, ax, ay, az, gx, gy, gz, temp_c, attempt) VALUES ",
            );
            for i in from..(from + 900).min(n) {
                let step = match i {
                    0..1000 => "NULL".to_string(),
                    _ => ((i / 10_000) % 2).to_string(),
                };
                let v: Vec<f64> = (0..6)
                    .map(|k| {
                        let v = [0.01, 0.7, -0.7, 1e-6, 1.5e-3, -1e-7][k] + 1e-4 * noise();
                        let scale = if k < 3 { g } else { 1000.0 };
                        if kvh {
                            f64::from(v as f32) * scale
                        } else {
                            v * scale
                        }
                    })
                    .collect();
                let attempt = 1 + i / 20_000;
                sql.push_str(&format!(
                    "({id}, {step}, {}, {:e}, {:e}, {:e}, {:e}, {:e}, {:e}, 40.0, {attempt}),",
                    i % 20_000,
                    v[0],
                    v[1],
                    v[2],
                    v[3],
                    v[4],
                    v[5]
                ));
            }
            sql.pop();
            sqlx::query(&sql).execute(&p).await.unwrap();
        }
        sqlx::query("UPDATE runs SET samples_logged = ? WHERE id = ?")
            .bind(n)
            .bind(id)
            .execute(&p)
            .await
            .unwrap();
    }
    // What the old rows read back as, in arrival order: the export must say the same.
    // (run_id, step, idx, ax, ay, az, gx, gy, gz, temp_c, attempt)
    type OldSampleRow = (
        i64,
        Option<i64>,
        i64,
        f64,
        f64,
        f64,
        f64,
        f64,
        f64,
        f64,
        i64,
    );
    let mut expected = Vec::new();
    for &id in &ids {
        let rows: Vec<OldSampleRow> = sqlx::query_as(
            "SELECT run_id, step, idx, ax, ay, az, gx, gy, gz, temp_c, attempt \
                 FROM samples WHERE run_id = ? ORDER BY rowid",
        )
        .bind(id)
        .fetch_all(&p)
        .await
        .unwrap();
        expected.push(rows);
    }
    p.close().await;

    let url = format!("sqlite://{}", db.display());
    let st = InProcess::start_on(&url, &[], SimConfig::default(), dir)
        .await
        .unwrap();
    let p = pool(&st.db_path().expect("a SQLite station")).await;
    let (left,): (i64,) = sqlx::query_as(
        "SELECT COUNT(*) FROM sqlite_master WHERE type = 'table' AND name = 'samples'",
    )
    .fetch_one(&p)
    .await
    .unwrap();
    assert_eq!(left, 0, "the per-sample table is converted and gone");
    for (&id, rows) in ids.iter().zip(&expected) {
        let (s, v) = st.api().get(&format!("/api/runs/{id}")).await.unwrap();
        assert_eq!(s, 200, "{v}");
        assert_eq!(v["samples_logged"], n, "{v}");
        let (status, _, csv) = get_bytes(&st, &format!("/api/runs/{id}/samples.csv")).await;
        assert_eq!(status, 200);
        let csv = String::from_utf8(csv).unwrap();
        let got: Vec<&str> = csv.lines().skip(2).collect();
        assert_eq!(got.len(), rows.len());
        for (line, r) in got.iter().zip(rows) {
            let f: Vec<&str> = line.split(',').collect();
            let num = |k: usize| f[k].parse::<f64>().unwrap().to_bits();
            assert_eq!(f[0].parse::<i64>().unwrap(), r.0);
            assert_eq!(f[1].parse::<i64>().ok(), r.1, "{line}");
            assert_eq!(f[2].parse::<i64>().unwrap(), r.2, "{line}");
            assert_eq!(
                [num(3), num(4), num(5), num(6), num(7), num(8), num(9)],
                [r.3, r.4, r.5, r.6, r.7, r.8, r.9].map(f64::to_bits),
                "{line}"
            );
            assert_eq!(f[10].parse::<i64>().unwrap(), r.10, "{line}");
        }
        let (status, _, parquet) = get_bytes(&st, &format!("/api/runs/{id}/samples.parquet")).await;
        assert_eq!(status, 200);
        let out = tempfile::tempdir().unwrap();
        compare_with_pyarrow(out.path(), csv.as_bytes(), &parquet);
    }
    // The words were found for the KVH run: its chunks are far smaller than the
    // doubles run's (this synthetic noise fills every mantissa bit, so the absolute
    // figure is not the simulator's: that bound is the default-plan test's above).
    let sizes: Vec<(i64,)> = sqlx::query_as(
        "SELECT SUM(LENGTH(data)) FROM sample_chunks GROUP BY run_id ORDER BY run_id",
    )
    .fetch_all(&p)
    .await
    .unwrap();
    eprintln!("chunk bytes per run: {sizes:?} for {n} samples each");
    assert!(
        10 * sizes[0].0 < 7 * sizes[1].0,
        "the KVH run's chunks are not below 70 % of the doubles run's: {sizes:?}"
    );
    p.close().await;
    st.shutdown().await;
}
