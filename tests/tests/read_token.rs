//! `--read-token` (env `STATION_READ_TOKEN`): for a lab whose network is shared, every
//! read of the station's records needs a token (the read token or the API token); the
//! page's files and `/healthz` stay open; the read token changes nothing.

use serde_json::json;
use station_tests::InProcess;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_read_token_every_api_read_needs_a_token_and_the_page_stays_open() {
    let st = InProcess::start(&["--api-token", "w-s3cret", "--read-token", "r-s3cret"])
        .await
        .unwrap();
    let get = |path: &str, token: Option<&str>| {
        let mut r = st.http.get(format!("{}{path}", st.base));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        async move { r.send().await.unwrap().status().as_u16() }
    };
    for path in [
        "/api/runs",
        "/api/station",
        "/api/runs/1",
        "/api/runs/1/samples.csv",
        "/api/openapi.json",
        "/api/units/SN-1/repeatability",
    ] {
        assert_eq!(get(path, None).await, 401, "{path} without a token");
        assert_eq!(
            get(path, Some("nope")).await,
            401,
            "{path} with a wrong token"
        );
        let with_read = get(path, Some("r-s3cret")).await;
        assert_ne!(with_read, 401, "{path} with the read token");
        assert_eq!(
            get(path, Some("w-s3cret")).await,
            with_read,
            "{path}: the API token reads too"
        );
    }
    assert_eq!(get("/api/runs", Some("r-s3cret")).await, 200);
    // The page and the health check are not records.
    for path in ["/", "/app.js", "/healthz"] {
        assert_eq!(get(path, None).await, 200, "{path}");
    }
    // Plan prediction reads (the unit's noise runs): the read token suffices.
    let predict = |token: Option<&str>| {
        let mut r = st
            .http
            .post(format!("{}/api/plan/predict", st.base))
            .json(&json!({}));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        async move { r.send().await.unwrap().status().as_u16() }
    };
    assert_eq!(predict(None).await, 401);
    assert_eq!(predict(Some("r-s3cret")).await, 200);
    // The read token changes nothing.
    let r = st
        .http
        .post(format!("{}/api/runs", st.base))
        .bearer_auth("r-s3cret")
        .json(&json!({}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(get("/api/runs", Some("r-s3cret")).await, 200);
    let runs: serde_json::Value = st
        .http
        .get(format!("{}/api/runs", st.base))
        .bearer_auth("r-s3cret")
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(runs, json!([]));
    st.shutdown().await;

    // Without a token every read is open, as before.
    let st = InProcess::start(&["--api-token", "w-s3cret"])
        .await
        .unwrap();
    let (status, _) = st.api().get("/api/runs").await.unwrap();
    assert_eq!(status, 200);
    st.shutdown().await;

    // A read token alone would leave the table open: refused at start, naming both.
    for args in [
        &["--read-token", "r"][..],
        &["--api-token", "w", "--read-token", " "],
    ] {
        match InProcess::start(args).await {
            Ok(s) => {
                s.shutdown().await;
                panic!("a station started with {args:?}");
            }
            Err(e) => {
                let e = e.to_string();
                assert!(e.contains("--read-token"), "{e}");
            }
        }
    }
}
