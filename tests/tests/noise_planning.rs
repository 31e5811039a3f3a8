//! Planning for the IMU at hand, over REST on the built-in simulator: noise runs
//! (validation, the recording, the Allan figures against the simulator's noise), the
//! noise model of `/api/plan/predict` and `/api/plan/design`, `--max-rate-dps`, and the
//! whole path noise run → design → run of the designed plan, within U of the truth.

use std::time::Duration;

use serde_json::{Value, json};
use station_tests::InProcess;
use table_driver::sim::SimConfig;

const RUN_TIMEOUT: Duration = Duration::from_secs(240);

/// The tactical MEMS: 35 µg/√Hz white noise, bias random walk 2 µg/√s.
fn mems_sim() -> SimConfig {
    let mut cfg = SimConfig::default();
    for a in cfg.imu.accelerometers.iter_mut() {
        a.noise_density_ug_per_sqrt_hz = 35.0;
        a.bias_random_walk_ug_per_sqrt_s = 2.0;
    }
    cfg
}

fn worst_u(pred: &Value) -> f64 {
    pred["accelerometers"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|a| a["expanded_mm"].as_array().unwrap().clone())
        .map(|v| v.as_f64().unwrap())
        .fold(0.0, f64::max)
}

async fn expect_422(api: &station_tests::Api, path: &str, body: Value, field: &str) {
    let (status, v) = api.post(path, Some(&body)).await.unwrap();
    assert_eq!(status, 422, "{body} → {v}");
    assert_eq!(v["field"], field, "{body} → {v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_noise_runs_and_plans_above_the_rate_limit_are_refused_naming_the_field() {
    let st = InProcess::start(&["--max-rate-dps", "200"]).await.unwrap();
    let api = st.api();
    let runs = "/api/runs";
    expect_422(&api, runs, json!({"kind": "noise", "plan": {}}), "plan").await;
    expect_422(
        &api,
        runs,
        json!({"kind": "noise", "duration_s": 0}),
        "duration_s",
    )
    .await;
    expect_422(
        &api,
        runs,
        json!({"kind": "noise", "duration_s": 90000}),
        "duration_s",
    )
    .await;
    expect_422(&api, runs, json!({"kind": "vibration"}), "kind").await;
    expect_422(&api, runs, json!({"duration_s": 60}), "duration_s").await;
    expect_422(
        &api,
        runs,
        json!({"plan": {"rate_dps": 250}}),
        "plan.rate_dps",
    )
    .await;
    let (status, v) = api
        .post("/api/runs", Some(&json!({"plan": {"rate_dps": 250}})))
        .await
        .unwrap();
    assert_eq!(status, 422);
    assert!(v["error"].as_str().unwrap().contains("200"), "{v}");
    expect_422(
        &api,
        "/api/plan/predict",
        json!({"plan": {"rate_dps": 250}}),
        "plan.rate_dps",
    )
    .await;
    // Nothing was started by any of these.
    let (_, list) = api.get("/api/runs").await.unwrap();
    assert_eq!(list.as_array().unwrap().len(), 0, "{list}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn predict_and_design_take_the_noise_model_from_the_request() {
    let st = InProcess::start(&["--max-rate-dps", "200"]).await.unwrap();
    let api = st.api();
    let noise = json!({"white_ug_rthz": 35, "bias_walk_ug_rts": 2});
    // The same plan predicts worse with the drifting unit than with the flags'.
    let (s, flags) = api
        .post("/api/plan/predict", Some(&json!({})))
        .await
        .unwrap();
    assert_eq!(s, 200, "{flags}");
    assert_eq!(flags["noise"]["source"], "station");
    let (s, default) = api
        .post("/api/plan/predict", Some(&json!({"noise": noise})))
        .await
        .unwrap();
    assert_eq!(s, 200, "{default}");
    assert_eq!(default["noise"]["source"], "request");
    assert!(worst_u(&default) > worst_u(&flags), "{default} vs {flags}");
    // The contract's check: 900 s within 200 °/s, at most half the default's worst U.
    let (s, d) = api
        .post(
            "/api/plan/design",
            Some(&json!({"time_budget_s": 900, "noise": noise})),
        )
        .await
        .unwrap();
    assert_eq!(s, 200, "{d}");
    let plan = &d["plan"];
    assert!(plan["rate_dps"].as_f64().unwrap() <= 200.0, "{plan}");
    assert!(
        d["predicted"]["duration_s"].as_f64().unwrap() <= 900.0,
        "{d}"
    );
    assert_eq!(d["predicted"]["observable"], true);
    let designed = worst_u(&d["predicted"]);
    assert!(
        designed <= 0.5 * worst_u(&default),
        "designed {designed} mm vs default {} mm",
        worst_u(&default)
    );
    assert_eq!(
        d["default_plan"]["worst_expanded_mm"],
        json!(worst_u(&default))
    );
    let term = d["limiting"]["term"].as_str().unwrap();
    assert!(
        ["white_noise", "bias_drift", "type_b"].contains(&term),
        "{d}"
    );
    eprintln!(
        "designed {plan} → {designed:.4} mm ({}); default {:.4} mm",
        d["limiting"]["explanation"],
        worst_u(&default)
    );
    // The designed plan is valid for POST /api/plan/predict as it stands.
    let (s, again) = api
        .post(
            "/api/plan/predict",
            Some(&json!({"plan": plan, "noise": noise})),
        )
        .await
        .unwrap();
    assert_eq!(s, 200, "{again}");
    assert_eq!(worst_u(&again), designed);
    // Bad requests name the field.
    expect_422(
        &api,
        "/api/plan/design",
        json!({"time_budget_s": 20, "noise": noise}),
        "time_budget_s",
    )
    .await;
    expect_422(
        &api,
        "/api/plan/design",
        json!({"time_budget_s": 900, "serial": "SN-NONE"}),
        "serial",
    )
    .await;
    expect_422(
        &api,
        "/api/plan/predict",
        json!({"noise": noise, "serial": "SN-0042"}),
        "noise",
    )
    .await;
    expect_422(
        &api,
        "/api/plan/predict",
        json!({"noise": {"white_ug_rthz": -1, "bias_walk_ug_rts": 2}}),
        "noise.white_ug_rthz",
    )
    .await;
    let (s, v) = api.get("/api/units/SN-NONE/noise").await.unwrap();
    assert_eq!(s, 404, "{v}");
    // `estimate`: the accelerometer model is predicted with the result's member names;
    // the gyro model without --site-latitude-deg is refused naming the gyro biases.
    let (s, p) = api
        .post(
            "/api/plan/predict",
            Some(&json!({"noise": noise, "estimate": ["lever_arms", "accelerometer_model"]})),
        )
        .await
        .unwrap();
    assert_eq!(s, 200, "{p}");
    let a = &p["model"]["accelerometers"];
    assert_eq!(a.as_array().unwrap().len(), 3, "{p}");
    assert!(a[1]["bias_expanded_mps2"].as_f64().unwrap() > 0.0, "{p}");
    assert!(
        a[1]["scale_factor_expanded_ppm"].as_f64().unwrap() > 0.0,
        "{p}"
    );
    let (s, e) = api
        .post(
            "/api/plan/predict",
            Some(&json!({"noise": noise, "estimate": ["gyro_model"]})),
        )
        .await
        .unwrap();
    assert_eq!(s, 422, "{e}");
    assert_eq!(e["field"], "estimate", "{e}");
    let msg = e["error"].as_str().unwrap();
    assert!(
        msg.contains("gyro 1 bias_dph") && msg.contains("latitude"),
        "{e}"
    );
    // The designer adds β = ±90° and 180° for the accelerometer model, within budget.
    let (s, d) = api
        .post(
            "/api/plan/design",
            Some(&json!({"time_budget_s": 1800, "noise": noise,
                "estimate": ["lever_arms", "accelerometer_model"]})),
        )
        .await
        .unwrap();
    assert_eq!(s, 200, "{d}");
    let betas: Vec<f64> = d["plan"]["positions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["beta_deg"].as_f64().unwrap())
        .collect();
    for b in [90.0, -90.0, 180.0] {
        assert!(betas.contains(&b), "{betas:?}");
    }
    assert!(
        d["predicted"]["duration_s"].as_f64().unwrap() <= 1800.0,
        "{d}"
    );
    // Y's bias with ±g is better than the default plan's +g-only prediction.
    let y_designed = d["predicted"]["model"]["accelerometers"][1]["bias_std_mps2"]
        .as_f64()
        .unwrap();
    let y_default = a[1]["bias_std_mps2"].as_f64().unwrap();
    assert!(
        y_designed < y_default,
        "{y_designed} vs default {y_default}"
    );
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_design_from_a_noise_run_too_short_for_the_walk_warns_and_names_its_model() {
    let st = InProcess::start_with(&[], mems_sim()).await.unwrap();
    let api = st.api();
    let serial = "SN-SHORT";
    // 60 s against a crossover τ of √3·35/2 ≈ 30 s: far too short to resolve K.
    let id = api
        .start_run(&json!({"kind": "noise", "duration_s": 60, "unit": {"serial": serial}}))
        .await
        .unwrap();
    let end = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(end["state"], "completed", "{end}");
    let (s, d) = api
        .post(
            "/api/plan/design",
            Some(&json!({"time_budget_s": 300, "serial": serial})),
        )
        .await
        .unwrap();
    assert_eq!(s, 200, "{d}");
    assert_eq!(d["noise"]["source"], "noise_run", "{d}");
    assert_eq!(d["noise"]["run"], id.as_str(), "{d}");
    let warnings = d["warnings"].as_array().unwrap();
    assert!(!warnings.is_empty(), "no warning for a 60 s noise run: {d}");
    assert!(
        warnings.iter().all(|w| w.as_str().is_some_and(
            |w| w.contains(&format!("noise run {id}")) && w.contains("bias random walk")
        )),
        "{warnings:?}"
    );
    // The prediction of the designed plan for the same unit uses the same model.
    let (s, p) = api
        .post(
            "/api/plan/predict",
            Some(&json!({"plan": d["plan"], "serial": serial})),
        )
        .await
        .unwrap();
    assert_eq!(s, 200, "{p}");
    assert_eq!(
        p["noise"], d["noise"],
        "prediction and design name one model"
    );
    assert_eq!(worst_u(&p), worst_u(&d["predicted"]));
    // A model given with the request resolves nothing from a run: no warning.
    let (s, d) = api
        .post(
            "/api/plan/design",
            Some(&json!({"time_budget_s": 300, "noise": {"white_ug_rthz": 35, "bias_walk_ug_rts": 2}})),
        )
        .await
        .unwrap();
    assert_eq!(s, 200, "{d}");
    assert_eq!(d["noise"]["source"], "request");
    assert_eq!(d["warnings"], json!([]), "{d}");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn noise_run_then_design_then_the_designed_run_lands_within_u() {
    let st = InProcess::start_with(&[], mems_sim()).await.unwrap();
    let api = st.api();
    let serial = "SN-T12";
    let id = api
        .start_run(&json!({
            "kind": "noise",
            "duration_s": 1800,
            "label": "noise of SN-T12",
            "unit": {"model": "MEMS-X", "serial": serial},
            "operator": "J. Doe",
        }))
        .await
        .unwrap();
    let end = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(end["state"], "completed", "{end}");
    assert_eq!(end["kind"], "noise");
    assert!(
        end["samples_logged"].as_i64().unwrap() >= 1_800_000,
        "{end}"
    );
    let (_, list) = api.get("/api/runs").await.unwrap();
    assert_eq!(list[0]["kind"], "noise", "{list}");
    let (s, r) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(s, 200, "{r}");
    assert_eq!(r["kind"], "noise");
    let accs = r["accelerometers"].as_array().unwrap();
    assert_eq!(accs.len(), 3);
    for a in accs {
        let n = a["white_ug_rthz"].as_f64().unwrap();
        let k = a["bias_walk_ug_rts"].as_f64().unwrap();
        eprintln!(
            "accelerometer {}: N = {n:.2} ± {:.2} µg/√Hz, K = {k:.3} ± {:.3} µg/√s, B = {:.2} µg",
            a["index"], a["white_ug_rthz_u"], a["bias_walk_ug_rts_u"], a["bias_instability_ug"]
        );
        assert!((n / 35.0 - 1.0).abs() <= 0.2, "{a}");
        assert!(k > 2.0 / 2.5 && k < 2.0 * 2.5, "{a}");
        assert!(a["white_ug_rthz_u"].as_f64().unwrap() > 0.0);
        let allan = a["allan"].as_array().unwrap();
        assert!(allan.len() >= 10, "{a}");
        assert!(allan[0]["tau_s"].as_f64().unwrap() < 0.01);
    }
    let gyros = r["gyros"].as_array().unwrap();
    assert_eq!(gyros.len(), 3);
    for g in gyros {
        // The simulator's default angle random walk: 0.012 °/√h.
        let arw = g["arw_deg_rth"].as_f64().unwrap();
        assert!((arw / 0.012 - 1.0).abs() <= 0.2, "{g}");
    }
    let (s, unit) = api
        .get(&format!("/api/units/{serial}/noise"))
        .await
        .unwrap();
    assert_eq!(s, 200, "{unit}");
    assert_eq!(unit["run"], id.as_str());
    // A noise run is not resumable; its figures now feed the design.
    let (s, _) = api
        .post(&format!("/api/runs/{id}/resume"), None)
        .await
        .unwrap();
    assert_eq!(s, 409);
    let (s, d) = api
        .post(
            "/api/plan/design",
            Some(&json!({"time_budget_s": 300, "serial": serial})),
        )
        .await
        .unwrap();
    assert_eq!(s, 200, "{d}");
    assert_eq!(d["noise"]["source"], "noise_run");
    assert_eq!(d["noise"]["run"], id.as_str());
    eprintln!(
        "design for 300 s: {} → {}",
        d["plan"], d["worst_expanded_mm"]
    );
    let run = api
        .start_run(&json!({"plan": d["plan"], "unit": {"serial": serial}, "label": "designed"}))
        .await
        .unwrap();
    let end = api.wait_end(&run, RUN_TIMEOUT).await.unwrap();
    assert_eq!(end["state"], "completed", "{end}");
    assert_eq!(end["kind"], "lever_arm");
    let (_, result) = api.get(&format!("/api/runs/{run}/result")).await.unwrap();
    let truth: [[f64; 3]; 3] = st.truth.imu.accelerometers.clone().map(|a| a.rho0_mm);
    let predicted = d["worst_expanded_mm"].as_f64().unwrap();
    let mut worst_err: f64 = 0.0;
    for a in result["accelerometers"].as_array().unwrap() {
        let i = a["index"].as_u64().unwrap() as usize - 1;
        for c in 0..3 {
            let err = (a["rho0_mm"][c].as_f64().unwrap() - truth[i][c]).abs();
            let u = a["expanded_mm"][c].as_f64().unwrap();
            worst_err = worst_err.max(err);
            // The solve's U is honest (the unit's noise model) and close to the design's.
            assert!(
                u < 2.0 * predicted,
                "component U {u} vs predicted worst {predicted}"
            );
            // U is the 95 % (k = 2) interval of each component: all nine inside it at
            // once is a ~65 % event (the coverage itself is checked by Monte Carlo in
            // calib-solver), so one run is held to 1.5 U (k = 3, 99.7 % each).
            assert!(
                err <= 1.5 * u,
                "accelerometer {} component {c}: |error| {err} > 1.5 U = {}",
                i + 1,
                1.5 * u
            );
        }
    }
    eprintln!(
        "designed run: worst |ρ0 − truth| = {worst_err:.4} mm, predicted worst U {predicted:.4} mm"
    );
    three_outputs_agree(&api, &run, &result, &id, &r).await;
    st.shutdown().await;
}

/// `result.model`, `calibration.json` and `kalibr-imu.yaml` of one run say the same, and
/// the YAML parses with Kalibr's keys and units (its noise from noise run `noise`).
async fn three_outputs_agree(
    api: &station_tests::Api,
    run: &str,
    result: &Value,
    noise_id: &str,
    noise: &Value,
) {
    let model = &result["model"];
    let (s, file) = api
        .get(&format!("/api/runs/{run}/calibration.json"))
        .await
        .unwrap();
    assert_eq!(s, 200, "{file}");
    let (s, yaml) = api
        .get_text(&format!("/api/runs/{run}/kalibr-imu.yaml"))
        .await
        .unwrap();
    assert_eq!(s, 200, "{yaml}");
    let y: serde_norway::Value = serde_norway::from_str(&yaml).expect("kalibr-imu.yaml parses");
    let f = |k: &str| y[k].as_f64().unwrap_or_else(|| panic!("{k} in {yaml}"));
    assert_eq!(y["rostopic"].as_str(), Some("/imu0"));
    assert_eq!(f("update_rate"), noise["rate_hz"].as_f64().unwrap());
    assert_eq!(y["model"].as_str(), Some("scale-misalignment-size-effect"));
    let g = 9.80665;
    let largest = |list: &Value, k: &str| {
        list.as_array()
            .unwrap()
            .iter()
            .map(|a| a[k].as_f64().unwrap())
            .fold(f64::MIN, f64::max)
    };
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1e-30);
    let n = largest(&noise["accelerometers"], "white_ug_rthz") * 1e-6 * g;
    assert!(close(f("accelerometer_noise_density"), n), "{yaml}");
    let k = largest(&noise["accelerometers"], "bias_walk_ug_rts") * 1e-6 * g;
    assert!(close(f("accelerometer_random_walk"), k), "{yaml}");
    let arw = largest(&noise["gyros"], "arw_deg_rth").to_radians() / 60.0;
    assert!(close(f("gyroscope_noise_density"), arw), "{yaml}");
    assert!(f("gyroscope_random_walk") > 0.0, "{yaml}");
    // M·Q rebuilds the model's sensitive vectors: rows of M are those vectors in frame i,
    // so |row i of M| = 1 + scale factor of sensor i, and M is lower-triangular.
    for (kind, yk, fk) in [
        ("accelerometers", "accelerometers", "accelerometers"),
        ("gyros", "gyroscopes", "gyros"),
    ] {
        let m = &y[yk]["M"];
        for i in 0..3 {
            let row: Vec<f64> = (0..3).map(|c| m[i][c].as_f64().unwrap()).collect();
            for (c, v) in row.iter().enumerate() {
                if c > i {
                    assert_eq!(*v, 0.0, "{kind} M not lower-triangular: {yaml}");
                }
            }
            let norm = row.iter().map(|v| v * v).sum::<f64>().sqrt();
            let sf = model[kind][i]["scale_factor_ppm"].as_f64().unwrap();
            assert!(
                (norm - (1.0 + sf * 1e-6)).abs() < 1e-9,
                "{kind} {i}: {norm} vs {sf} ppm"
            );
            // calibration.json's dimensionless scale factor is the same figure.
            let s = file["model"][fk][i]["scale_factor"].as_f64().unwrap();
            assert!((s - (1.0 + sf * 1e-6)).abs() < 1e-12, "{file}");
            assert_eq!(file["model"][fk][i]["axis"], model[kind][i]["axis"]);
        }
    }
    // The size effect: |ry_i| is |ρ_y − ρ_x| from the result, m.
    let rho = |i: usize| -> Vec<f64> {
        (0..3)
            .map(|c| result["accelerometers"][i]["rho_mm"][c].as_f64().unwrap())
            .collect()
    };
    let d: f64 = (0..3)
        .map(|c| (rho(1)[c] - rho(0)[c]).powi(2))
        .sum::<f64>()
        .sqrt()
        * 1e-3;
    let ry: f64 = (0..3)
        .map(|c| y["accelerometers"]["ry_i"][c].as_f64().unwrap().powi(2))
        .sum::<f64>()
        .sqrt();
    assert!((ry - d).abs() < 1e-9, "ry_i {ry} vs {d}");
    // Biases: calibration.json in SI, the result in its units.
    for i in 0..3 {
        assert_eq!(
            file["model"]["accelerometers"][i]["bias_mps2"],
            model["accelerometers"][i]["bias_mps2"]
        );
    }
    // Clear refusals: no such run; a noise run has no Kalibr file.
    let (s, _) = api
        .get_text("/api/runs/999999/kalibr-imu.yaml")
        .await
        .unwrap();
    assert_eq!(s, 404);
    let (s, body) = api
        .get_text(&format!("/api/runs/{noise_id}/kalibr-imu.yaml"))
        .await
        .unwrap();
    assert_eq!(s, 409, "{body}");
    assert!(body.contains("noise run"), "{body}");
}
