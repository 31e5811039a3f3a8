//! Plans the table protocol cannot carry or that run for days are refused with 422
//! naming the field, before anything moves.

use serde_json::json;
use station_tests::InProcess;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn absurd_rates_and_plans_over_24_h_are_refused_naming_the_field() {
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();
    let cases = [
        (json!({"plan": {"rate_dps": 1e-300}}), "plan.rate_dps"),
        (json!({"plan": {"rate_dps": 0.001}}), "plan.rate_dps"),
        // 64 positions × 360 azimuths × 1 h of dwell: years.
        (
            json!({"plan": {"positions": vec![json!({"gamma_deg": 0, "beta_deg": 0}); 64],
                             "azimuths": 360, "static_dwell_s": 3600}}),
            "plan.static_dwell_s",
        ),
        // 10 000 revolutions at 1 °/s at each of five positions: 58 days.
        (
            json!({"plan": {"rate_dps": 1, "revolutions": 10000}}),
            "plan.revolutions",
        ),
        // A plan just under 24 h with two hours of warm-up on top.
        (
            json!({"plan": {"static_dwell_s": 1, "settle_s": 0, "rate_dps": 1,
                            "revolutions": 46},
                   "warmup_s": 7200}),
            "warmup_s",
        ),
    ];
    for (body, field) in cases {
        for path in ["/api/runs", "/api/plan/predict"] {
            if path == "/api/plan/predict" && field == "warmup_s" {
                continue;
            }
            let (status, v) = api.post(path, Some(&body)).await.unwrap();
            assert_eq!(status, 422, "{path} {body}: {v}");
            assert_eq!(v["field"], field, "{path} {body}: {v}");
        }
    }
    let (_, runs) = api.get("/api/runs").await.unwrap();
    assert_eq!(runs.as_array().unwrap().len(), 0, "nothing was started");
    // The smallest rate is accepted by prediction.
    let (status, v) = api
        .post(
            "/api/plan/predict",
            Some(
                &json!({"plan": {"rate_dps": 0.01, "revolutions": 2, "positions":
                [{"gamma_deg": 0, "beta_deg": 0}, {"gamma_deg": 0, "beta_deg": 45},
                 {"gamma_deg": 45, "beta_deg": 45}]}}),
            ),
        )
        .await
        .unwrap();
    assert_ne!(v["field"], "plan.rate_dps", "{status} {v}");
    st.shutdown().await;
}
