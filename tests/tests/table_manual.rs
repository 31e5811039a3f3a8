//! The table outside a run, over REST on the built-in simulator (`service-contract.md`
//! "The table outside a run"): move, rate, stop, home, park; 202 / 409 / 422 / 503;
//! the token; stop aborting a run; a completed run leaving the table parked.

use std::time::Duration;

use serde_json::{Value, json};
use station_tests::{Api, InProcess, in_step, short_plan};

const WAIT: Duration = Duration::from_secs(60);
const RUN_TIMEOUT: Duration = Duration::from_secs(240);

fn axis(v: &Value, n: usize) -> &Value {
    &v["table"]["axes"][n - 1]
}

fn angle(v: &Value, n: usize) -> f64 {
    axis(v, n)["angle_deg"].as_f64().unwrap_or(f64::NAN)
}

/// Angular distance, deg (axis 1 reports in [0, 360)).
fn near(a: f64, b: f64, tol: f64) -> bool {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d) < tol
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn manual_move_rate_stop_home_and_park_over_rest() {
    let st = InProcess::start(&["--park-deg", "120,-10,15"])
        .await
        .unwrap();
    let api = st.api();

    // Move: position mode + MOVEABS, 202 at once, progress in /api/station.
    let (status, v) = api
        .post(
            "/api/table/move",
            Some(&json!({"axis": 2, "deg": 30.0, "vel_dps": 30})),
        )
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    let cmds = v["commands"].to_string();
    assert!(
        cmds.contains("MODE 2 POS") && cmds.contains("MOVEABS 2"),
        "{v}"
    );
    let v = api
        .wait_station("axis 2 at 30°", WAIT, |v| {
            near(angle(v, 2), 30.0, 0.01) && axis(v, 2)["in_position"] == true
        })
        .await;
    assert_eq!(axis(&v, 2)["mode"], "POS", "{v}");
    // The simulator's real middle gimbal went there too.
    let beta = st.monitor.gimbal_state().angle_rad[1].to_degrees();
    assert!((beta - 30.0).abs() < 0.05, "true β {beta}");

    // Beyond the protocol's travel of a limited axis: 422 naming the limit.
    let v = api
        .post_refused(
            "/api/table/move",
            &json!({"axis": 2, "deg": 300.0}),
            422,
            "travel limits of axis 2",
        )
        .await;
    assert_eq!(v["field"], "deg", "{v}");
    // Within it but beyond the controller's own (the simulator's ±170°): its text quoted.
    api.post_refused(
        "/api/table/move",
        &json!({"axis": 2, "deg": 175.0}),
        422,
        "!3,OUT OF RANGE",
    )
    .await;

    // Rate: rate mode + RATE; at rate shows.
    let (status, v) = api
        .post(
            "/api/table/rate",
            Some(&json!({"axis": 1, "dps": 20.0, "acc_dps2": 40})),
        )
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    assert!(v["commands"].to_string().contains("RATE 1 20"), "{v}");
    api.wait_station("axis 1 at 20 °/s", WAIT, |v| {
        axis(v, 1)["at_rate"] == true
            && (axis(v, 1)["rate_dps"].as_f64().unwrap_or(0.0) - 20.0).abs() < 0.01
    })
    .await;
    api.post_refused(
        "/api/table/rate",
        &json!({"axis": 1, "dps": 9000.0}),
        422,
        "--max-rate-dps",
    )
    .await;

    // Stop one axis: a controlled stop, the axis comes to rest.
    let (status, v) = api
        .post("/api/table/stop", Some(&json!({"axis": 1})))
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    assert_eq!(v["aborted_run"], Value::Null, "{v}");
    api.wait_station("axis 1 at rest", WAIT, |v| {
        axis(v, 1)["rate_dps"].as_f64() == Some(0.0) && axis(v, 1)["moving"] == false
    })
    .await;

    // Home one axis.
    let (status, v) = api
        .post("/api/table/home", Some(&json!({"axis": 2})))
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    api.wait_station("axis 2 homed at 0", WAIT, |v| {
        near(angle(v, 2), 0.0, 0.01) && axis(v, 2)["in_position"] == true
    })
    .await;

    // Park: every axis to --park-deg (controller angles).
    let (status, v) = api.post("/api/table/park", Some(&json!({}))).await.unwrap();
    assert_eq!(status, 202, "{v}");
    let v = api
        .wait_station("parked", WAIT, |v| {
            near(angle(v, 1), 120.0, 0.01)
                && near(angle(v, 2), -10.0, 0.01)
                && near(angle(v, 3), 15.0, 0.01)
                && (1..=3).all(|n| axis(v, n)["in_position"] == true)
        })
        .await;
    assert_eq!(v["table"]["park_deg"], json!([120.0, -10.0, 15.0]), "{v}");
    // Stop of every axis with an empty body.
    let (status, v) = api.post("/api/table/stop", None).await.unwrap();
    assert_eq!(status, 202, "{v}");
    assert!(v["commands"].to_string().contains("STOP ALL"), "{v}");

    // Bad bodies name the field.
    for (path, body, words) in [
        ("/api/table/move", json!({"axis": 4, "deg": 1.0}), "axis"),
        ("/api/table/move", json!({"axis": 1}), "deg"),
        (
            "/api/table/move",
            json!({"axis": 1, "deg": 1, "speed": 3}),
            "speed",
        ),
        ("/api/table/rate", json!({"axis": 0, "dps": 1.0}), "axis"),
        ("/api/table/rate", json!({"axis": 1, "dps": "fast"}), "dps"),
        ("/api/table/home", json!({"axis": "x"}), "axis"),
        ("/api/table/park", json!({"deg": 3}), "deg"),
    ] {
        let (status, v) = api.post(path, Some(&body)).await.unwrap();
        assert_eq!(status, 422, "{path} {body}: {v}");
        assert!(
            v["error"].as_str().unwrap().contains(words),
            "{path} {body}: {v}"
        );
    }
    // The OpenAPI document describes the routes.
    let (_, doc) = api.get("/api/openapi.json").await.unwrap();
    for p in ["move", "rate", "stop", "home", "park"] {
        let path = &doc["paths"][format!("/api/table/{p}")]["post"];
        assert!(
            path["responses"]["202"].is_object(),
            "/api/table/{p}: {path}"
        );
    }
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn manual_commands_need_the_token_conflict_with_a_run_and_stop_aborts_it() {
    let st = InProcess::start(&["--api-token", "s3cret"]).await.unwrap();
    let api = st.api();
    let anon = Api::new(st.base.clone());
    for path in [
        "/api/table/move",
        "/api/table/rate",
        "/api/table/stop",
        "/api/table/home",
        "/api/table/park",
    ] {
        let (status, v) = anon
            .post(path, Some(&json!({"axis": 1, "deg": 5.0, "dps": 5.0})))
            .await
            .unwrap();
        assert_eq!(status, 401, "{path}: {v}");
    }

    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    // Into the first rotation (its step says how many revolutions it turns).
    api.wait_run(&id, RUN_TIMEOUT, in_step("rotation, 12 revolutions"))
        .await
        .unwrap();
    for (path, body) in [
        ("/api/table/move", json!({"axis": 2, "deg": 10.0})),
        ("/api/table/rate", json!({"axis": 1, "dps": 10.0})),
        ("/api/table/home", json!({})),
        ("/api/table/park", json!({})),
    ] {
        let (status, v) = api.post(path, Some(&body)).await.unwrap();
        assert_eq!(status, 409, "{path}: {v}");
        assert!(v["error"].as_str().unwrap().contains(&id), "{path}: {v}");
    }
    // Stop is accepted during a run, and aborts it.
    let (status, v) = api.post("/api/table/stop", Some(&json!({}))).await.unwrap();
    assert_eq!(status, 202, "{v}");
    assert_eq!(v["aborted_run"], json!(id), "{v}");
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "aborted", "{run}");
    api.wait_station("table at rest", WAIT, |v| {
        (1..=3).all(|n| axis(v, n)["rate_dps"].as_f64() == Some(0.0))
    })
    .await;
    // The table is the technician's again.
    let (status, v) = api
        .post("/api/table/move", Some(&json!({"axis": 3, "deg": 5.0})))
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");

    // Disconnected: 503 for manual commands and for a run, naming the table.
    st.faults.drop_table_link();
    api.wait_station("table disconnected", WAIT, |v| {
        v["table"]["connected"] == false
    })
    .await;
    let (_, v) = api.get("/api/station").await.unwrap();
    assert!(
        v["table"]["error"]
            .as_str()
            .is_some_and(|e| e.contains("link lost")),
        "the station says why: {v}"
    );
    for (path, body) in [
        ("/api/table/move", json!({"axis": 2, "deg": 10.0})),
        ("/api/table/stop", json!({})),
        ("/api/table/park", json!({})),
    ] {
        let (status, v) = api.post(path, Some(&body)).await.unwrap();
        assert_eq!(status, 503, "{path}: {v}");
    }
    api.post_refused("/api/runs", &json!({"plan": short_plan()}), 503, "table")
        .await;
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_completed_run_leaves_the_table_parked() {
    let st = InProcess::start(&["--park-deg", "90,10,-20"])
        .await
        .unwrap();
    let api = st.api();
    let id = api.start_run(&json!({"plan": short_plan()})).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (_, v) = api.get("/api/station").await.unwrap();
    for (n, want) in [(1, 90.0), (2, 10.0), (3, -20.0)] {
        assert!(near(angle(&v, n), want, 0.01), "axis {n}: {v}");
        assert_eq!(axis(&v, n)["in_position"], true, "axis {n}: {v}");
    }
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    assert!(
        log.as_array()
            .unwrap()
            .iter()
            .any(|e| e["message"].as_str().unwrap().contains("table parked")),
        "{log}"
    );
    st.shutdown().await;
}

/// Issue 19: manual commands obey `--max-rate-dps` and the travel limits (422 naming
/// the limit), and a refused command changes nothing on the table: the station's own
/// checks come before any line is sent, and what the controller refuses is undone (the
/// axis keeps its mode). "At rate" is never lit at 0 °/s; the continuous axis's angle is
/// shown in [0, 360) after rounding (359.9996° is 0.000°).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_manual_commands_change_nothing_on_the_table() {
    // The station allows 600 °/s; the simulated controller only 500 °/s.
    let st = InProcess::start(&["--max-rate-dps", "600"]).await.unwrap();
    let api = st.api();
    let mode = |n: usize| {
        st.monitor
            .with_table(|t| t.mode(table_driver::table::Axis::ALL[n - 1]))
    };
    assert_eq!(mode(1), table_driver::table::Mode::Pos);

    // Above --max-rate-dps: 422 naming it, nothing sent.
    let (status, v) = api
        .post("/api/table/rate", Some(&json!({"axis": 1, "dps": 650.0})))
        .await
        .unwrap();
    assert_eq!(status, 422, "{v}");
    assert_eq!(v["field"], "dps", "{v}");
    let e = v["error"].as_str().unwrap();
    assert!(e.contains("--max-rate-dps") && e.contains("600"), "{v}");
    assert_eq!(
        mode(1),
        table_driver::table::Mode::Pos,
        "still in position mode"
    );
    // A move faster than it, likewise.
    let (status, v) = api
        .post(
            "/api/table/move",
            Some(&json!({"axis": 1, "deg": 10.0, "vel_dps": 700})),
        )
        .await
        .unwrap();
    assert_eq!(status, 422, "{v}");
    assert_eq!(v["field"], "vel_dps", "{v}");
    // A rate on a limited axis would run into its travel limits.
    api.post_refused(
        "/api/table/rate",
        &json!({"axis": 2, "dps": 5.0}),
        422,
        "travel limits",
    )
    .await;
    assert_eq!(mode(2), table_driver::table::Mode::Pos);

    // Within the station's limit, above the controller's: refused by it (!3), and the
    // MODE 1 RATE sent before it undone.
    let (status, v) = api
        .post("/api/table/rate", Some(&json!({"axis": 1, "dps": 550.0})))
        .await
        .unwrap();
    assert_eq!(status, 422, "{v}");
    let e = v["error"].as_str().unwrap();
    assert!(
        e.contains("!3,OUT OF RANGE") && e.contains("MODE 1 POS"),
        "{v}"
    );
    assert_eq!(
        mode(1),
        table_driver::table::Mode::Pos,
        "the mode was restored"
    );
    assert!(st.monitor.with_table(|t| t.at_rest()), "nothing moves");
    // (Switching the mode back brakes the axis at rest for a moment: the controller
    // says "moving" until its next cycle.)
    api.wait_station("axis 1 settled", WAIT, |v| axis(v, 1)["moving"] == false)
        .await;

    // Spinning, then stopped in rate mode: "at rate" is not lit at 0 °/s.
    let (status, v) = api
        .post("/api/table/rate", Some(&json!({"axis": 1, "dps": 30.0})))
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    api.wait_station("axis 1 at rate", WAIT, |v| axis(v, 1)["at_rate"] == true)
        .await;
    let (status, v) = api
        .post("/api/table/stop", Some(&json!({"axis": 1})))
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    api.wait_station("axis 1 at rest", WAIT, |v| {
        axis(v, 1)["rate_dps"].as_f64() == Some(0.0)
    })
    .await;
    let t0 = st.monitor.time_s();
    let v = api
        .wait_station("a second of simulated time at rest", WAIT, |_| {
            st.monitor.time_s() > t0 + 1.0
        })
        .await;
    assert_eq!(axis(&v, 1)["mode"], "RATE", "{v}");
    assert_eq!(axis(&v, 1)["at_rate"], false, "not at rate at 0 °/s: {v}");

    // One convention: 359.9996° shows as 0.0, not 360.0.
    let (status, v) = api
        .post(
            "/api/table/move",
            Some(&json!({"axis": 1, "deg": 359.9996})),
        )
        .await
        .unwrap();
    assert_eq!(status, 202, "{v}");
    let v = api
        .wait_station("axis 1 at 359.9996°", WAIT, |v| {
            axis(v, 1)["in_position"] == true
        })
        .await;
    assert_eq!(axis(&v, 1)["angle_deg"], json!(0.0), "{v}");
    st.shutdown().await;
}
