//! Stations of a lab (service-contract.md "A lab of stations: PostgreSQL"), the parts
//! that do not depend on the engine, on SQLite: every run records the station that made
//! it (`--station-id`), `GET /api/runs` and `GET /api/runs/{id}` show it, `?station=`
//! filters on it, and a unit's repeatability names each run's station and gives the En
//! numbers of each pair of runs made by different stations.
//!
//! Two stations cannot share one SQLite file at once (one station per database file),
//! so they take turns on it: station A, then station B with another id. The file starts
//! as a database of the version before stations were recorded, with one run in it: the
//! first station to open it names that run as its own.

use std::path::Path;
use std::time::Duration;

use serde_json::{Value, json};
use station_tests::{Api, InProcess, sqlite_url};
use table_driver::sim::SimConfig;

const RUN_TIMEOUT: Duration = Duration::from_secs(400);

/// A plan short enough for two runs in a test, still the default five positions.
fn quick_plan() -> Value {
    json!({"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 6})
}

const SERIAL: &str = "SN-LAB-1";

/// A completed lever-arm run of the unit on `api`'s station: its id and result.
async fn unit_run(api: &Api, label: &str) -> (String, Value) {
    let id = api
        .start_run(&json!({"label": label, "plan": quick_plan(),
            "unit": {"model": "KVH 1750", "serial": SERIAL}}))
        .await
        .unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (status, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 200, "{result}");
    (id, result)
}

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

/// A database as the version before migration 0008 left it (migrations 0001–0007),
/// holding one failed run; returns that run's id.
async fn database_before_stations(db: &Path) -> i64 {
    let old = db.parent().unwrap().join("migrations-before-stations");
    std::fs::create_dir(&old).unwrap();
    let migrations = Path::new(env!("CARGO_MANIFEST_DIR")).join("../migrations/sqlite");
    for e in std::fs::read_dir(&migrations).unwrap() {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        if name.as_str() < "0008" {
            std::fs::copy(e.path(), old.join(&name)).unwrap();
        }
    }
    let options = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(db)
        .create_if_missing(true);
    let pool = sqlx::SqlitePool::connect_with(options).await.unwrap();
    sqlx::migrate::Migrator::new(old.as_path())
        .await
        .unwrap()
        .run(&pool)
        .await
        .unwrap();
    let plan = serde_json::to_string(&calib_solver::Plan::default()).unwrap();
    let imu = serde_json::to_string(&calib_solver::ImuLayout::default()).unwrap();
    let (id,): (i64,) = sqlx::query_as(
        "INSERT INTO runs (label, state, error, plan_json, imu_json, station_json) \
         VALUES ('before stations', 'failed', 'the IMU stopped sending', ?, ?, '{}') \
         RETURNING id",
    )
    .bind(plan)
    .bind(imu)
    .fetch_one(&pool)
    .await
    .unwrap();
    pool.close().await;
    id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_stations_on_one_database_each_run_names_its_station_and_en_compares_them() {
    let dir = tempfile::tempdir().unwrap();
    let url = sqlite_url(dir.path());
    let old = database_before_stations(&dir.path().join("station.db"))
        .await
        .to_string();
    let start = |id: &'static str| {
        let url = url.clone();
        // A noisy IMU: the two stations' results differ, so En is not trivially zero.
        async move {
            InProcess::start_on(
                &url,
                &["--station-id", id],
                SimConfig::default(),
                tempfile::tempdir().unwrap(),
            )
            .await
            .unwrap()
        }
    };

    // Station A opens the earlier version's file: its run becomes A's.
    let a = start("A").await;
    let api = a.api();
    let run = api.run(&old).await.unwrap();
    assert_eq!(
        (&run["label"], &run["station"]),
        (&json!("before stations"), &json!("A")),
        "{run}"
    );
    let (id_a, result_a) = unit_run(&api, "on A").await;
    assert_eq!(api.run(&id_a).await.unwrap()["station"], "A");
    a.shutdown().await;

    // Station B on the same file, after A: its own run, and A's runs stay A's.
    let b = start("B").await;
    let api = b.api();
    let (id_b, result_b) = unit_run(&api, "on B").await;
    let (a_, b_) = (json!("A"), json!("B"));
    assert_eq!(
        listed(&api, "/api/runs").await,
        vec![
            (id_b.clone(), b_.clone()),
            (id_a.clone(), a_.clone()),
            (old.clone(), a_.clone())
        ],
        "every station's runs, newest first, each with its station"
    );
    assert_eq!(
        listed(&api, "/api/runs?station=A").await,
        vec![(id_a.clone(), a_.clone()), (old.clone(), a_.clone())]
    );
    assert_eq!(
        listed(&api, "/api/runs?station=B").await,
        vec![(id_b.clone(), b_.clone())]
    );
    assert!(
        listed(&api, "/api/runs?station=NO-SUCH-STATION")
            .await
            .is_empty(),
        "a station that made no run lists none"
    );
    assert_eq!(
        listed(&api, &format!("/api/runs?serial={SERIAL}&station=A")).await,
        vec![(id_a.clone(), a_.clone())]
    );
    // The unit's history spans both stations.
    assert_eq!(
        listed(&api, &format!("/api/runs?serial={SERIAL}")).await,
        vec![(id_b.clone(), b_.clone()), (id_a.clone(), a_.clone())]
    );
    assert_eq!(api.run(&id_a).await.unwrap()["station"], "A");
    assert_eq!(api.run(&id_b).await.unwrap()["station"], "B");

    // Repeatability: each run's station, and En per accelerometer for the pair (A, B):
    // (ρ_a − ρ_b) / √(U_a² + U_b²) per component, from each run's own result.
    let (status, rep) = api
        .get(&format!("/api/units/{SERIAL}/repeatability"))
        .await
        .unwrap();
    assert_eq!(status, 200, "{rep}");
    assert_eq!(rep["runs"], json!([id_a, id_b]), "{rep}");
    assert_eq!(
        rep["run_stations"],
        json!({id_a.clone(): "A", id_b.clone(): "B"}),
        "{rep}"
    );
    let en = rep["en"].as_array().expect("en");
    assert_eq!(en.len(), 3, "one pair of runs, three accelerometers: {rep}");
    let num = |v: &Value| v.as_f64().unwrap_or_else(|| panic!("a number, got {v}"));
    let mut largest = 0.0_f64;
    for (i, e) in en.iter().enumerate() {
        assert_eq!(e["runs"], json!([id_a, id_b]), "{e}");
        assert_eq!(e["stations"], json!(["A", "B"]), "{e}");
        assert_eq!(e["accelerometer"], i + 1, "{e}");
        let (ra, rb) = (
            &result_a["accelerometers"][i],
            &result_b["accelerometers"][i],
        );
        assert_eq!((&ra["index"], &rb["index"]), (&json!(i + 1), &json!(i + 1)));
        for c in 0..3 {
            let (ua, ub) = (num(&ra["expanded_mm"][c]), num(&rb["expanded_mm"][c]));
            assert!(ua > 0.0 && ub > 0.0, "{ra} {rb}");
            let want = (num(&ra["rho_mm"][c]) - num(&rb["rho_mm"][c])) / (ua * ua + ub * ub).sqrt();
            let got = num(&e["en"][c]);
            assert!(
                (got - want).abs() <= 1e-9 * want.abs().max(1.0),
                "accelerometer {} component {c}: En {got}, from the results {want}",
                i + 1
            );
            largest = largest.max(got.abs());
        }
    }
    assert!(largest > 0.0, "two noisy runs do not agree exactly: {rep}");
    // One simulator, one unit: the stations agree. |En| ≤ 1 is expected of about 95 %
    // of the components (U is a ≈95 % interval); 2 is a gross-error check that holds
    // essentially always, and that a wrong U or a ρ of the wrong run fails by far.
    assert!(largest <= 2.0, "|En| up to {largest}: {rep}");
    eprintln!("largest |En| between stations A and B: {largest:.3}");
    b.shutdown().await;
}
