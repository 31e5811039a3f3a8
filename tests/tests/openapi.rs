//! The OpenAPI document is the truth (service-contract.md): a station on the built-in
//! simulator performs a short real run, and the real responses of every JSON route —
//! successes and errors — validate against the schema `/api/openapi.json` gives for that
//! route and status. A status the document does not list for a route fails too, so the
//! document cannot drift from what is served.

use std::time::Duration;

use serde_json::{Value, json};
use station_tests::InProcess;

const RUN_TIMEOUT: Duration = Duration::from_secs(150);

/// A short observable plan: the default five positions, three azimuths (so the harmonic
/// fits have no residual dof: `dof` is null), two revolutions.
fn tiny_plan() -> Value {
    json!({
        "azimuths": 3,
        "static_dwell_s": 0.5,
        "settle_s": 0.2,
        "rate_dps": 360,
        "revolutions": 2
    })
}

/// The station's OpenAPI document and a validator of responses against it.
struct Doc {
    doc: Value,
    /// (method, path template, status) checked so far.
    seen: Vec<(String, String, u16)>,
}

impl Doc {
    async fn fetch(st: &InProcess) -> Doc {
        let (status, doc) = st.api().get("/api/openapi.json").await.unwrap();
        assert_eq!(status, 200, "{doc}");
        Doc { doc, seen: vec![] }
    }

    fn operation(&self, method: &str, path: &str) -> &Value {
        let op = &self.doc["paths"][path][method];
        assert!(op.is_object(), "the document has no {method} {path}");
        op
    }

    /// The JSON schema the document gives for `method path` answering `status`.
    fn response_schema(&self, method: &str, path: &str, status: u16) -> Value {
        let op = self.operation(method, path);
        let resp = &op["responses"][status.to_string()];
        assert!(
            resp.is_object(),
            "{method} {path} answered {status}, which the document does not list: {}",
            op["responses"]
        );
        let schema = &resp["content"]["application/json"]["schema"];
        assert!(
            schema.is_object(),
            "{method} {path} {status}: no application/json schema in {resp}"
        );
        schema.clone()
    }

    /// How `body` departs from the document's schema for `method path status`.
    fn errors(&self, method: &str, path: &str, status: u16, body: &Value) -> Vec<String> {
        let mut schema = self.response_schema(method, path, status);
        // The components travel with the schema so its `$ref`s resolve.
        schema["components"] = self.doc["components"].clone();
        schema["$schema"] = json!("https://json-schema.org/draft/2020-12/schema");
        let validator = jsonschema::validator_for(&schema)
            .unwrap_or_else(|e| panic!("{method} {path} {status}: schema does not compile: {e}"));
        validator
            .iter_errors(body)
            .map(|e| format!("at {}: {e}", e.instance_path()))
            .collect()
    }

    /// Validates a real response; `path` is the route's template (`/api/runs/{id}`).
    fn check(&mut self, method: &str, path: &str, status: u16, body: &Value) {
        let errors = self.errors(method, path, status, body);
        assert!(
            errors.is_empty(),
            "{method} {path} {status}: the response does not match the document:\n{}\nbody: {body}",
            errors.join("\n")
        );
        self.seen.push((method.into(), path.into(), status));
    }
}

/// One request; returns the status and the JSON body (asserting it is JSON).
async fn call(
    st: &InProcess,
    method: &str,
    url: &str,
    body: Option<String>,
    token: Option<&str>,
) -> (u16, Value) {
    let http = &st.http;
    let full = format!("{}{url}", st.base);
    let mut req = match method {
        "get" => http.get(full),
        "post" => http.post(full),
        m => panic!("method {m}"),
    };
    if let Some(t) = token {
        req = req.bearer_auth(t);
    }
    if let Some(b) = body {
        req = req.header("content-type", "application/json").body(b);
    }
    let r = req.send().await.unwrap();
    let status = r.status().as_u16();
    let ctype = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    let text = r.text().await.unwrap();
    assert!(
        ctype.starts_with("application/json"),
        "{method} {url} → {status} with content-type {ctype:?}: {text}"
    );
    let v = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("{method} {url} → {status}: not JSON ({e}): {text}"));
    (status, v)
}

/// Calls and validates: `path` is the template, `url` the real one.
async fn checked(
    doc: &mut Doc,
    st: &InProcess,
    method: &str,
    path: &str,
    url: &str,
    body: Option<Value>,
) -> (u16, Value) {
    let (status, v) = call(st, method, url, body.map(|b| b.to_string()), None).await;
    doc.check(method, path, status, &v);
    (status, v)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_responses_of_every_json_route_validate_against_the_document() {
    let st = InProcess::start(&[]).await.unwrap();
    let mut doc = Doc::fetch(&st).await;
    let d = &mut doc;

    let (s, _) = checked(d, &st, "get", "/healthz", "/healthz", None).await;
    assert_eq!(s, 200);
    let (s, _) = checked(d, &st, "get", "/api/station", "/api/station", None).await;
    assert_eq!(s, 200);
    let (s, _) = checked(d, &st, "get", "/api/runs", "/api/runs", None).await;
    assert_eq!(s, 200);

    // Prediction: the default plan, a blind plan accepted (null figures), refusals.
    let predict = "/api/plan/predict";
    let (s, _) = checked(d, &st, "post", predict, predict, Some(json!({}))).await;
    assert_eq!(s, 200);
    let single = json!({
        "plan": {"positions": [{"gamma_deg": 0, "beta_deg": 0}], "revolutions": 2},
        "allow_unobservable": true
    });
    let (s, v) = checked(d, &st, "post", predict, predict, Some(single)).await;
    assert_eq!(s, 200, "{v}");
    assert!(
        v["accelerometers"][1]["std_mm"][0].is_null(),
        "a blind component is served as null: {v}"
    );
    let blind = json!({"plan": {"positions": [{"gamma_deg": 0, "beta_deg": 0}]}});
    let (s, _) = checked(d, &st, "post", predict, predict, Some(blind)).await;
    assert_eq!(s, 422);

    // Errors of POST /api/runs: malformed, too large, invalid.
    let runs = "/api/runs";
    let (s, v) = call(&st, "post", runs, Some("{\"plan\": {".into()), None).await;
    assert_eq!(s, 400, "{v}");
    d.check("post", runs, s, &v);
    let big = format!("{{\"label\": \"{}\"}}", "x".repeat(200_000));
    let (s, v) = call(&st, "post", runs, Some(big), None).await;
    assert_eq!(s, 413, "{v}");
    d.check("post", runs, s, &v);
    let (s, v) = checked(
        d,
        &st,
        "post",
        runs,
        runs,
        Some(json!({"plan": {"rate_dps": -5}})),
    )
    .await;
    assert_eq!((s, v["field"].as_str()), (422, Some("plan.rate_dps")));

    // A short real run, checked while it runs and once it has completed.
    let (s, created) = checked(
        d,
        &st,
        "post",
        runs,
        runs,
        Some(json!({"label": "openapi", "plan": tiny_plan(), "warmup_s": 0})),
    )
    .await;
    assert_eq!(s, 201, "{created}");
    let id = created["id"].as_str().unwrap().to_string();
    let run = "/api/runs/{id}";
    let url = format!("/api/runs/{id}");
    let (s, _) = checked(
        d,
        &st,
        "post",
        runs,
        runs,
        Some(json!({"plan": tiny_plan()})),
    )
    .await;
    assert_eq!(s, 409, "one active run");
    let (s, station) = checked(d, &st, "get", "/api/station", "/api/station", None).await;
    assert_eq!(
        (s, station["active_run"].as_str()),
        (200, Some(id.as_str()))
    );
    let result = "/api/runs/{id}/result";
    let (s, _) = checked(d, &st, "get", result, &format!("{url}/result"), None).await;
    assert_eq!(s, 409, "no result before completion");
    let resume = "/api/runs/{id}/resume";
    let (s, _) = checked(d, &st, "post", resume, &format!("{url}/resume"), None).await;
    assert_eq!(s, 409, "an active run cannot be resumed");
    let (s, _) = checked(d, &st, "get", run, &url, None).await;
    assert_eq!(s, 200);
    let (s, _) = checked(d, &st, "get", "/api/runs", "/api/runs", None).await;
    assert_eq!(s, 200);

    let end = st.api().wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(end["state"], "completed", "{end}");
    let (s, _) = checked(d, &st, "get", run, &url, None).await;
    assert_eq!(s, 200);
    let steps = "/api/runs/{id}/steps";
    let (s, v) = checked(d, &st, "get", steps, &format!("{url}/steps"), None).await;
    assert_eq!((s, v.as_array().map(Vec::len)), (200, Some(5 * 4)));
    let log = "/api/runs/{id}/log";
    let (s, v) = checked(d, &st, "get", log, &format!("{url}/log"), None).await;
    assert!(
        s == 200 && v.as_array().is_some_and(|a| !a.is_empty()),
        "{v}"
    );
    let (s, v) = checked(d, &st, "get", result, &format!("{url}/result"), None).await;
    assert_eq!(s, 200, "{v}");
    assert!(
        v["static_fit"][0]["accelerometers"][0]["dof"].is_null(),
        "three azimuths: the constant's dof is infinite, served as null"
    );
    let (s, _) = checked(d, &st, "get", "/api/runs", "/api/runs", None).await;
    assert_eq!(s, 200);
    let abort = "/api/runs/{id}/abort";
    let (s, _) = checked(d, &st, "post", abort, &format!("{url}/abort"), None).await;
    assert_eq!(s, 409, "a completed run cannot be aborted");

    // A second run fails on a table fault, is resumed, and is aborted while it runs.
    let (s, second) = checked(
        d,
        &st,
        "post",
        runs,
        runs,
        Some(json!({"plan": tiny_plan(), "warmup_s": 0})),
    )
    .await;
    assert_eq!(s, 201, "{second}");
    let id2 = second["id"].as_str().unwrap().to_string();
    let url2 = format!("/api/runs/{id2}");
    st.faults
        .latch_fault(table_driver::table::ErrorCode::FollowingError);
    let failed = st.api().wait_end(&id2, RUN_TIMEOUT).await.unwrap();
    assert_eq!(failed["state"], "failed", "{failed}");
    let (s, _) = checked(d, &st, "get", run, &url2, None).await;
    assert_eq!(s, 200);
    let (s, v) = checked(d, &st, "post", resume, &format!("{url2}/resume"), None).await;
    assert_eq!(s, 200, "resume: {v}");
    let (s, v) = checked(d, &st, "post", abort, &format!("{url2}/abort"), None).await;
    assert!((200..300).contains(&s), "abort: {s} {v}");
    st.api().wait_end(&id2, RUN_TIMEOUT).await.unwrap();

    // Unknown runs.
    for (method, path, tail) in [
        ("get", run, ""),
        ("get", steps, "/steps"),
        ("get", log, "/log"),
        ("get", result, "/result"),
        ("post", abort, "/abort"),
        ("post", resume, "/resume"),
    ] {
        let (s, _) = checked(d, &st, method, path, &format!("/api/runs/999{tail}"), None).await;
        assert_eq!(s, 404, "{method} {path}");
    }

    // Every JSON route of the document was exercised.
    let paths = doc.doc["paths"].as_object().unwrap().clone();
    for (path, item) in &paths {
        for (method, op) in item.as_object().unwrap() {
            let json_ok = op["responses"]
                .as_object()
                .unwrap()
                .iter()
                .filter(|(st, r)| {
                    st.starts_with('2') && r["content"]["application/json"].is_object()
                })
                .count();
            if json_ok > 0 && path != "/api/openapi.json" {
                assert!(
                    doc.seen
                        .iter()
                        .any(|(m, p, s)| m == method && p == path && *s < 300),
                    "{method} {path} has a JSON body in the document but no real response was checked"
                );
            }
        }
    }
    st.shutdown().await;
}

/// With `--api-token`, a mutating request without it gets the documented 401 body.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unauthorized_answers_match_the_document() {
    let st = InProcess::start(&["--api-token", "s3cret"]).await.unwrap();
    let mut doc = Doc::fetch(&st).await;
    for (path, url, body) in [
        (
            "/api/runs",
            "/api/runs".to_string(),
            Some(json!({}).to_string()),
        ),
        ("/api/runs/{id}/abort", "/api/runs/1/abort".into(), None),
        ("/api/runs/{id}/resume", "/api/runs/1/resume".into(), None),
    ] {
        let (s, v) = call(&st, "post", &url, body, None).await;
        assert_eq!(s, 401, "{url}: {v}");
        doc.check("post", path, s, &v);
        let (s, v) = call(&st, "post", &url, Some("{}".into()), Some("wrong")).await;
        assert_eq!(s, 401, "{url} with a wrong token: {v}");
    }
    st.shutdown().await;
}

/// Every schema of a body has named properties (no bare `object`), the states are
/// string enums, and every mutating route names the bearer scheme.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn document_names_every_property_state_and_the_bearer_scheme() {
    let st = InProcess::start(&[]).await.unwrap();
    let doc = Doc::fetch(&st).await.doc;
    let schemas = doc["components"]["schemas"].as_object().unwrap();
    fn hollow(v: &Value, at: &str, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => {
                let is_object = m.get("type").is_some_and(|t| {
                    t == "object" || t.as_array().is_some_and(|a| a.contains(&json!("object")))
                });
                if is_object && !m.contains_key("properties") {
                    out.push(at.to_string());
                }
                for (k, x) in m {
                    hollow(x, &format!("{at}/{k}"), out);
                }
            }
            Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    hollow(x, &format!("{at}/{i}"), out);
                }
            }
            _ => {}
        }
    }
    let mut bare = Vec::new();
    hollow(&doc["components"], "#/components", &mut bare);
    hollow(&doc["paths"], "#/paths", &mut bare);
    assert!(
        bare.is_empty(),
        "objects without named properties: {bare:?}"
    );

    let names = |s: &str| schemas[s]["enum"].clone();
    assert_eq!(
        names("RunStateName"),
        json!([
            "pending",
            "running",
            "solving",
            "completed",
            "failed",
            "aborted",
            "interrupted"
        ])
    );
    assert_eq!(names("StepKindName"), json!(["static", "rotation"]));
    assert_eq!(
        names("StepStateName"),
        json!(["pending", "running", "done"])
    );
    let state = &schemas["RunView"]["properties"]["state"];
    assert_eq!(
        state["$ref"], "#/components/schemas/RunStateName",
        "{state}"
    );

    let scheme = &doc["components"]["securitySchemes"]["bearer"];
    assert_eq!(
        (&scheme["type"], &scheme["scheme"]),
        (&json!("http"), &json!("bearer"))
    );
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            // A prediction is a POST that changes nothing: open like a GET.
            let mutating = method != "get" && path != "/api/plan/predict";
            let names_bearer = op["security"]
                .as_array()
                .is_some_and(|s| s.iter().any(|r| r.get("bearer").is_some()));
            assert_eq!(
                names_bearer, mutating,
                "{method} {path}: bearer scheme {names_bearer}, mutating {mutating}"
            );
            if mutating {
                assert!(
                    op["responses"]["401"].is_object(),
                    "{method} {path} lists 401"
                );
            }
        }
    }
    let error = &schemas["ErrorBody"];
    assert_eq!(error["required"], json!(["error", "field"]), "{error}");
    st.shutdown().await;
}

/// The check bites: a body that departs from the document (a state outside the enum, a
/// missing required field, a string where a number goes) is reported, naming where.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_response_unlike_the_document_is_reported() {
    let st = InProcess::start(&[]).await.unwrap();
    let doc = Doc::fetch(&st).await;
    let (_, real) = call(&st, "post", "/api/plan/predict", Some("{}".into()), None).await;
    assert!(
        doc.errors("post", "/api/plan/predict", 200, &real)
            .is_empty()
    );
    let mut wrong = real.clone();
    wrong["duration_s"] = json!("long");
    let errors = doc.errors("post", "/api/plan/predict", 200, &wrong);
    assert!(
        errors.iter().any(|e| e.contains("/duration_s")),
        "{errors:?}"
    );
    let mut wrong = real;
    wrong["accelerometers"][0]
        .as_object_mut()
        .unwrap()
        .remove("index");
    let errors = doc.errors("post", "/api/plan/predict", 200, &wrong);
    assert!(errors.iter().any(|e| e.contains("index")), "{errors:?}");
    let run = json!({"id": "1", "label": null, "state": "exploded",
        "created_at": "", "finished_at": null});
    let errors = doc.errors("get", "/api/runs", 200, &json!([run]));
    assert!(errors.iter().any(|e| e.contains("/0/state")), "{errors:?}");
    st.shutdown().await;
}
