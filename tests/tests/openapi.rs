//! The OpenAPI document is the truth (service-contract.md): a station on the built-in
//! simulator performs a short real run, and the real responses of every JSON route —
//! successes and errors — validate against the schema `/api/openapi.json` gives for that
//! route and status. A status the document does not list for a route fails too, so the
//! document cannot drift from what is served.

use std::time::Duration;

use eventsource_stream::Eventsource;
use futures::StreamExt;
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
        "rate_dps": 300,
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
        let schemas = &self.doc["components"]["schemas"];
        let mut schema = closed(&self.response_schema(method, path, status), schemas);
        // The components travel with the schema so its `$ref`s resolve; every object
        // is closed, so a member the document does not name is reported too.
        schema["components"] = closed(&self.doc["components"], schemas);
        schema["$schema"] = json!("https://json-schema.org/draft/2020-12/schema");
        let validator = jsonschema::validator_for(&schema)
            .unwrap_or_else(|e| panic!("{method} {path} {status}: schema does not compile: {e}"));
        validator
            .iter_errors(body)
            .map(|e| format!("at {}: {e}", e.instance_path()))
            .collect()
    }

    /// How `body` departs from the component schema `name` (every object closed).
    fn component_errors(&self, name: &str, body: &Value) -> Vec<String> {
        let schemas = &self.doc["components"]["schemas"];
        assert!(
            schemas[name].is_object(),
            "the document has no schema {name}"
        );
        let mut schema = json!({"$ref": format!("#/components/schemas/{name}")});
        schema["components"] = closed(&self.doc["components"], schemas);
        schema["$schema"] = json!("https://json-schema.org/draft/2020-12/schema");
        let validator = jsonschema::validator_for(&schema)
            .unwrap_or_else(|e| panic!("{name}: schema does not compile: {e}"));
        validator
            .iter_errors(body)
            .map(|e| format!("at {}: {e}", e.instance_path()))
            .collect()
    }

    /// Checks a real response without a JSON body (204, CSV, PDF): the document lists
    /// the status for the route, with the content type served (none for 204).
    fn check_other(&mut self, method: &str, path: &str, status: u16, ctype: &str) {
        let op = self.operation(method, path);
        let resp = &op["responses"][status.to_string()];
        assert!(
            resp.is_object(),
            "{method} {path} answered {status}, which the document does not list: {}",
            op["responses"]
        );
        let documented: Vec<&String> = resp["content"]
            .as_object()
            .map(|c| c.keys().collect())
            .unwrap_or_default();
        let essence = ctype.split(';').next().unwrap_or("").trim();
        if status == 204 {
            assert!(
                documented.is_empty(),
                "{method} {path} 204 has content: {resp}"
            );
        } else {
            assert!(
                documented.iter().any(|d| d.as_str() == essence),
                "{method} {path} {status} served {ctype:?}, the document says {documented:?}"
            );
        }
        self.seen.push((method.into(), path.into(), status));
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
    call_with(st, method, url, body, token, &[]).await
}

/// One request with `headers` (a `content-type` among them replaces the JSON one);
/// returns the status, the content type and the body as text.
async fn raw(
    st: &InProcess,
    method: &str,
    url: &str,
    body: Option<String>,
    token: Option<&str>,
    headers: &[(&str, &str)],
) -> (u16, String, String) {
    let http = &st.http;
    let full = format!("{}{url}", st.base);
    let mut req = match method {
        "get" => http.get(full),
        "post" => http.post(full),
        "delete" => http.delete(full),
        m => panic!("method {m}"),
    };
    if let Some(t) = token {
        req = req.bearer_auth(t);
    }
    if let Some(b) = body {
        if !headers
            .iter()
            .any(|(k, _)| k.eq_ignore_ascii_case("content-type"))
        {
            req = req.header("content-type", "application/json");
        }
        req = req.body(b);
    }
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    let r = req.send().await.unwrap();
    let status = r.status().as_u16();
    let ctype = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    let bytes = r.bytes().await.unwrap();
    (status, ctype, String::from_utf8_lossy(&bytes).into_owned())
}

/// [`call`] with more headers.
async fn call_with(
    st: &InProcess,
    method: &str,
    url: &str,
    body: Option<String>,
    token: Option<&str>,
    headers: &[(&str, &str)],
) -> (u16, Value) {
    let (status, ctype, text) = raw(st, method, url, body, token, headers).await;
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

/// `v` with every `allOf` of objects merged into one object and every object with
/// named properties closed (`additionalProperties: false`): the check then reports a
/// member the document does not describe, not only a missing or mistyped one.
fn closed(v: &Value, schemas: &Value) -> Value {
    match v {
        Value::Object(m) => {
            let mut out: serde_json::Map<String, Value> = m
                .iter()
                .map(|(k, x)| (k.clone(), closed(x, schemas)))
                .collect();
            if let Some(Value::Array(parts)) = out.get("allOf").cloned() {
                let mut props = serde_json::Map::new();
                let mut required = Vec::new();
                let mut objects = true;
                for p in &parts {
                    let p = match p["$ref"].as_str() {
                        Some(r) => {
                            let name = r.trim_start_matches("#/components/schemas/");
                            closed(&schemas[name], schemas)
                        }
                        None => p.clone(),
                    };
                    match p["properties"].as_object() {
                        Some(pp) => {
                            props.extend(pp.clone());
                            required.extend(p["required"].as_array().cloned().unwrap_or_default());
                        }
                        None => objects = false,
                    }
                }
                if objects {
                    out.remove("allOf");
                    out.insert("type".into(), json!("object"));
                    out.insert("properties".into(), Value::Object(props));
                    out.insert("required".into(), Value::Array(required));
                }
            }
            if out.get("properties").is_some_and(Value::is_object)
                && !out.contains_key("additionalProperties")
            {
                out.insert("additionalProperties".into(), json!(false));
            }
            Value::Object(out)
        }
        Value::Array(a) => Value::Array(a.iter().map(|x| closed(x, schemas)).collect()),
        x => x.clone(),
    }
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
    // The station's live stream: each `station` event's data is a StationView.
    let resp = st
        .api()
        .http
        .get(format!("{}/api/station/events", st.base))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    d.seen
        .push(("get".into(), "/api/station/events".into(), 200));
    let mut events = resp.bytes_stream().eventsource();
    let read = async {
        for _ in 0..3 {
            let ev = events
                .next()
                .await
                .expect("a station event")
                .expect("a well-formed SSE event");
            assert_eq!(ev.event, "station", "{}", ev.data);
            let v: Value = serde_json::from_str(&ev.data).expect("SSE data is JSON");
            let errors = d.component_errors("StationView", &v);
            assert!(
                errors.is_empty(),
                "SSE `station` does not match StationView:\n{}\ndata: {v}",
                errors.join("\n")
            );
        }
    };
    tokio::time::timeout(std::time::Duration::from_secs(30), read)
        .await
        .expect("three station events within 30 s");
    drop(events);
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

    // Design: the station's noise model, a request's; a unit without a noise run.
    let design = "/api/plan/design";
    for body in [
        json!({"time_budget_s": 600}),
        json!({"time_budget_s": 900, "noise": {"white_ug_rthz": 35, "bias_walk_ug_rts": 2}}),
    ] {
        let (s, v) = checked(d, &st, "post", design, design, Some(body)).await;
        assert_eq!(s, 200, "{v}");
    }
    let none = json!({"time_budget_s": 600, "serial": "SN-NONE"});
    let (s, _) = checked(d, &st, "post", design, design, Some(none)).await;
    assert_eq!(s, 422);
    let unit_noise = "/api/units/{serial}/noise";
    let (s, _) = checked(d, &st, "get", unit_noise, "/api/units/SN-NONE/noise", None).await;
    assert_eq!(s, 404);
    // A short noise run: the unit's noise, then predict and design from it.
    let (s, v) = checked(
        d,
        &st,
        "post",
        "/api/runs",
        "/api/runs",
        Some(json!({"kind": "noise", "duration_s": 60, "unit": {"serial": "SN-OA"}})),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let noise_id = v["id"].as_str().unwrap().to_string();
    // Its live events: each `progress` event's data is a ProgressEvent, `end`'s a RunView.
    let resp = st
        .api()
        .http
        .get(format!("{}/api/runs/{noise_id}/events", st.base))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 200);
    d.seen
        .push(("get".into(), "/api/runs/{id}/events".into(), 200));
    let (mut progress, mut end) = (0, None);
    let mut events = resp.bytes_stream().eventsource();
    let read = async {
        while let Some(ev) = events.next().await {
            let ev = ev.expect("a well-formed SSE event");
            let v: Value = serde_json::from_str(&ev.data).expect("SSE data is JSON");
            let schema = match ev.event.as_str() {
                "progress" => "ProgressEvent",
                "end" => "RunView",
                other => panic!("unexpected SSE event `{other}`: {v}"),
            };
            let errors = d.component_errors(schema, &v);
            assert!(
                errors.is_empty(),
                "SSE `{}` does not match {schema}:\n{}\ndata: {v}",
                ev.event,
                errors.join("\n")
            );
            if ev.event == "end" {
                end = Some(v);
                break;
            }
            progress += 1;
        }
    };
    tokio::time::timeout(std::time::Duration::from_secs(120), read)
        .await
        .expect("the noise run's events end within 120 s");
    let end = end.expect("an `end` event");
    assert!(progress > 0, "no `progress` event before the end");
    assert_eq!(end["state"], "completed", "{end}");
    let (s, _) = checked(
        d,
        &st,
        "get",
        "/api/runs/{id}",
        &format!("/api/runs/{noise_id}"),
        None,
    )
    .await;
    assert_eq!(s, 200);
    let (s, _) = checked(
        d,
        &st,
        "get",
        "/api/runs/{id}/result",
        &format!("/api/runs/{noise_id}/result"),
        None,
    )
    .await;
    assert_eq!(s, 200);
    let (s, _) = checked(d, &st, "get", unit_noise, "/api/units/SN-OA/noise", None).await;
    assert_eq!(s, 200);
    let by_unit = json!({"serial": "SN-OA"});
    let (s, v) = checked(d, &st, "post", predict, predict, Some(by_unit)).await;
    assert_eq!(s, 200, "{v}");
    let by_unit = json!({"time_budget_s": 600, "serial": "SN-OA"});
    let (s, v) = checked(d, &st, "post", design, design, Some(by_unit)).await;
    assert_eq!(s, 200, "{v}");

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
        Some(json!({
            "label": "openapi",
            "plan": tiny_plan(),
            "warmup_s": 0,
            "unit": {"model": "IMU-X", "serial": "SN-OA-1"},
            "operator": "A. Tester",
            "acceptance": {
                "nominal_rho_mm": [[0, 0, 0], [0, 0, 0], [0, 0, 0]],
                "tolerance_mm": 1000
            }
        })),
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
    // What a completed run hands over does not exist yet; an active run is not deleted;
    // the table is the run's.
    let calibration = "/api/runs/{id}/calibration.json";
    let certificate = "/api/runs/{id}/certificate.pdf";
    let samples = "/api/runs/{id}/samples";
    for (method, path, tail) in [
        ("get", calibration, "/calibration.json"),
        ("get", certificate, "/certificate.pdf"),
        ("delete", samples, "/samples"),
        ("delete", run, ""),
    ] {
        let (s, _) = checked(d, &st, method, path, &format!("{url}{tail}"), None).await;
        assert_eq!(s, 409, "{method} {path} of an active run");
    }
    let table_move = "/api/table/move";
    let (s, _) = checked(
        d,
        &st,
        "post",
        table_move,
        table_move,
        Some(json!({"axis": 1, "deg": 10})),
    )
    .await;
    assert_eq!(s, 409, "manual move during a run");
    // The guard's refusals, in the error body.
    let (s, v) = call_with(
        &st,
        "post",
        runs,
        Some("{}".into()),
        None,
        &[("origin", "http://evil.example")],
    )
    .await;
    assert_eq!(s, 403, "{v}");
    d.check("post", runs, s, &v);
    let (s, v) = call_with(
        &st,
        "delete",
        &url,
        None,
        None,
        &[("sec-fetch-site", "cross-site")],
    )
    .await;
    assert_eq!(s, 403, "{v}");
    d.check("delete", run, s, &v);
    let (s, v) = call_with(
        &st,
        "post",
        table_move,
        Some("axis=1".into()),
        None,
        &[("content-type", "text/plain")],
    )
    .await;
    assert_eq!(s, 415, "{v}");
    d.check("post", table_move, s, &v);
    let (s, v) = call_with(
        &st,
        "get",
        "/api/station",
        None,
        None,
        &[("host", "rebound.example")],
    )
    .await;
    assert_eq!(s, 403, "{v}");
    d.check("get", "/api/station", s, &v);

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
    assert!(
        v["acceptance"]["verdict"].is_string() && v["goodness_of_fit"]["summary"].is_string(),
        "the result carries the verdict and the goodness of fit: {v}"
    );
    let (s, _) = checked(d, &st, "get", "/api/runs", "/api/runs", None).await;
    assert_eq!(s, 200);
    let (s, v) = checked(d, &st, "get", "/api/runs", "/api/runs?serial=SN-OA-1", None).await;
    assert_eq!((s, v.as_array().map(Vec::len)), (200, Some(1)), "{v}");
    assert_eq!(v[0]["unit"]["serial"], "SN-OA-1", "{v}");
    // `?station=`: this station's runs; a station that made none lists none.
    let station = v[0]["station"].as_str().expect("the run names its station");
    let path = format!("/api/runs?station={station}");
    let (s, mine) = checked(d, &st, "get", "/api/runs", &path, None).await;
    assert_eq!(s, 200, "{mine}");
    let mine = mine.as_array().unwrap();
    assert!(
        !mine.is_empty() && mine.iter().all(|r| r["station"] == station),
        "{mine:?}"
    );
    let (s, none) = checked(
        d,
        &st,
        "get",
        "/api/runs",
        "/api/runs?station=NO-SUCH",
        None,
    )
    .await;
    assert_eq!((s, none), (200, json!([])));
    let (s, v) = checked(
        d,
        &st,
        "get",
        calibration,
        &format!("{url}/calibration.json"),
        None,
    )
    .await;
    assert_eq!(
        (s, v["accelerometers"].as_array().map(Vec::len)),
        (200, Some(3)),
        "{v}"
    );
    let repeatability = "/api/units/{serial}/repeatability";
    let (s, v) = checked(
        d,
        &st,
        "get",
        repeatability,
        "/api/units/SN-OA-1/repeatability",
        None,
    )
    .await;
    assert_eq!(
        (s, v["per_run"].as_array().map(Vec::len)),
        (200, Some(1)),
        "{v}"
    );
    // One station's runs: each named, no pair of stations to compare.
    assert_eq!(
        (v["run_stations"].as_object().map(|m| m.len()), &v["en"]),
        (Some(1), &json!([])),
        "{v}"
    );
    let (s, _) = checked(
        d,
        &st,
        "get",
        repeatability,
        "/api/units/NO-SUCH-UNIT/repeatability",
        None,
    )
    .await;
    assert_eq!(s, 404);
    let csv = "/api/runs/{id}/samples.csv";
    let parquet = "/api/runs/{id}/samples.parquet";
    for (path, tail) in [
        (csv, "/samples.csv"),
        (parquet, "/samples.parquet"),
        (certificate, "/certificate.pdf"),
    ] {
        let (s, ctype, body) = raw(&st, "get", &format!("{url}{tail}"), None, None, &[]).await;
        assert_eq!(s, 200, "{path}: {body}");
        assert!(!body.is_empty(), "{path}");
        d.check_other("get", path, s, &ctype);
    }
    // The record: the certificate just issued shows in the run; an amendment, its PDF,
    // a refused one (no reason); the audit log.
    let (s, v) = checked(d, &st, "get", run, &url, None).await;
    assert_eq!(s, 200);
    assert!(v["certificate"]["sha256"].is_string(), "{v}");
    let amendments = "/api/runs/{id}/amendments";
    let (s, v) = checked(
        d,
        &st,
        "post",
        amendments,
        &format!("{url}/amendments"),
        Some(json!({"reason": "checked by the OpenAPI test", "approver": "A. Checker"})),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let (s, ctype, body) = raw(&st, "get", v["pdf"].as_str().unwrap(), None, None, &[]).await;
    assert_eq!(s, 200, "{body}");
    d.check_other(
        "get",
        "/api/runs/{id}/amendments/{n}/certificate.pdf",
        s,
        &ctype,
    );
    let (s, _) = checked(
        d,
        &st,
        "post",
        amendments,
        &format!("{url}/amendments"),
        Some(json!({"reason": ""})),
    )
    .await;
    assert_eq!(s, 422);
    let (s, v) = checked(d, &st, "get", "/api/audit", "/api/audit", None).await;
    assert_eq!(s, 200);
    assert!(!v.as_array().unwrap().is_empty(), "{v}");
    let (s, v) = checked(d, &st, "get", run, &url, None).await;
    assert_eq!(s, 200);
    assert_eq!(
        v["certificate"]["amendments"].as_array().unwrap().len(),
        1,
        "{v}"
    );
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
        ("get", "/api/runs/{id}/events", "/events"),
        ("get", result, "/result"),
        ("get", csv, "/samples.csv"),
        ("get", parquet, "/samples.parquet"),
        ("get", calibration, "/calibration.json"),
        ("get", certificate, "/certificate.pdf"),
        ("post", abort, "/abort"),
        ("post", resume, "/resume"),
        ("delete", run, ""),
        ("delete", samples, "/samples"),
    ] {
        let (s, _) = checked(d, &st, method, path, &format!("/api/runs/999{tail}"), None).await;
        assert_eq!(s, 404, "{method} {path}");
    }

    // The handover routes take run ids as the others do: `+1`/`01` name no run (a
    // DELETE of `/api/runs/+1` must not delete run 1).
    for (method, path, tail) in [
        ("get", calibration, "/calibration.json"),
        ("delete", run, ""),
        ("delete", samples, "/samples"),
    ] {
        for bad in ["+", "0"] {
            let u = format!("/api/runs/{bad}{id}{tail}");
            let (s, v) = checked(d, &st, method, path, &u, None).await;
            assert_eq!(s, 404, "{method} {u}: {v}");
        }
    }

    // Deleting: an aborted run's samples cannot be dropped (no result), a completed
    // run's can; a run is deleted whole.
    let (s, _) = checked(d, &st, "delete", samples, &format!("{url2}/samples"), None).await;
    assert_eq!(s, 409, "an aborted run's raw samples are kept");
    for (path, u) in [(samples, format!("{url}/samples")), (run, url2.clone())] {
        let (s, ctype, body) = raw(&st, "delete", &u, None, None, &[]).await;
        assert_eq!(s, 204, "DELETE {u}: {body}");
        d.check_other("delete", path, s, &ctype);
    }
    let (s, _) = checked(d, &st, "get", run, &url2, None).await;
    assert_eq!(s, 404, "the deleted run is gone");
    // A run with an issued certificate is not deleted but retired.
    let (s, _) = checked(d, &st, "delete", run, &url, None).await;
    assert_eq!(s, 409, "a certified run is kept");
    let retire = "/api/runs/{id}/retire";
    let (s, v) = checked(
        d,
        &st,
        "post",
        retire,
        &format!("{url}/retire"),
        Some(json!({"reason": "retired by the OpenAPI test"})),
    )
    .await;
    assert_eq!(s, 200, "{v}");
    let (s, _) = checked(
        d,
        &st,
        "post",
        retire,
        &format!("{url}/retire"),
        Some(json!({})),
    )
    .await;
    assert_eq!(s, 422);

    // The table outside a run: every manual command, and a refused body.
    for (path, body) in [
        ("/api/table/rate", json!({"axis": 1, "dps": 10})),
        ("/api/table/stop", json!({})),
        (
            "/api/table/move",
            json!({"axis": 2, "deg": 5, "vel_dps": 50}),
        ),
        ("/api/table/clear", json!({})),
        ("/api/table/park", json!({})),
        ("/api/table/home", json!({"axis": 3})),
    ] {
        let body = (path != "/api/table/clear").then_some(body);
        let (s, v) = checked(d, &st, "post", path, path, body).await;
        assert_eq!(s, 202, "{path}: {v}");
    }
    let (s, v) = checked(
        d,
        &st,
        "post",
        table_move,
        table_move,
        Some(json!({"axis": 9, "deg": 5})),
    )
    .await;
    assert_eq!((s, v["field"].as_str()), (422, Some("axis")), "{v}");
    let (s, v) = call(&st, "post", table_move, Some("{\"axis\": ".into()), None).await;
    assert_eq!(s, 400, "{v}");
    d.check("post", table_move, s, &v);
    // Empty bodies are every field's default (the document says the body is optional).
    let (s, v) = call(&st, "post", "/api/table/stop", None, None).await;
    assert_eq!(s, 202, "{v}");
    d.check("post", "/api/table/stop", s, &v);

    // The table unplugged: the station view says so, commands and runs are 503.
    st.faults.drop_table_link();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        let (_, v) = call(&st, "get", "/api/station", None, None).await;
        if v["table"]["connected"] == false {
            break;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "the table is never reported disconnected: {v}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (s, _) = checked(d, &st, "get", "/api/station", "/api/station", None).await;
    assert_eq!(s, 200);
    let (s, _) = checked(
        d,
        &st,
        "post",
        table_move,
        table_move,
        Some(json!({"axis": 1, "deg": 1})),
    )
    .await;
    assert_eq!(s, 503);
    let (s, _) = checked(
        d,
        &st,
        "post",
        runs,
        runs,
        Some(json!({"plan": tiny_plan()})),
    )
    .await;
    assert_eq!(s, 503);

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
    let mut mutating = vec![
        (
            "post",
            "/api/runs",
            "/api/runs".to_string(),
            Some("{}".to_string()),
        ),
        (
            "post",
            "/api/runs/{id}/abort",
            "/api/runs/1/abort".into(),
            None,
        ),
        (
            "post",
            "/api/runs/{id}/resume",
            "/api/runs/1/resume".into(),
            None,
        ),
        ("delete", "/api/runs/{id}", "/api/runs/1".into(), None),
        (
            "post",
            "/api/runs/{id}/retire",
            "/api/runs/1/retire".into(),
            Some("{\"reason\": \"r\"}".into()),
        ),
        (
            "post",
            "/api/runs/{id}/amendments",
            "/api/runs/1/amendments".into(),
            Some("{\"reason\": \"r\"}".into()),
        ),
        (
            "delete",
            "/api/runs/{id}/samples",
            "/api/runs/1/samples".into(),
            None,
        ),
    ];
    for cmd in ["move", "rate", "stop", "home", "park", "clear"] {
        let path = format!("/api/table/{cmd}");
        mutating.push(("post", path.clone().leak(), path, Some("{}".into())));
    }
    for (method, path, url, body) in mutating {
        let (s, v) = call(&st, method, &url, body, None).await;
        assert_eq!(s, 401, "{method} {url}: {v}");
        doc.check(method, path, s, &v);
        let (s, v) = call(&st, method, &url, Some("{}".into()), Some("wrong")).await;
        assert_eq!(s, 401, "{method} {url} with a wrong token: {v}");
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
                // An object that admits no member at all (`{}` bodies) is described.
                let closed_empty = m.get("additionalProperties") == Some(&json!(false));
                // A map whose values have a schema (`run_stations`: run id → station) is
                // described too.
                let typed_map = m
                    .get("additionalProperties")
                    .and_then(Value::as_object)
                    .is_some_and(|v| v.contains_key("type") || v.contains_key("$ref"));
                if is_object && !m.contains_key("properties") && !closed_empty && !typed_map {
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
        names("FitConsistency"),
        json!(["consistent", "too_large", "too_small", "unchecked"])
    );
    assert_eq!(
        names("StepStateName"),
        json!(["pending", "running", "done"])
    );
    // RunView flattens RunMetadata (an `allOf`): its state is in the merged object.
    let run_view = closed(&schemas["RunView"], &doc["components"]["schemas"]);
    let state = &run_view["properties"]["state"];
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
            // So is a design.
            let mutating =
                method != "get" && path != "/api/plan/predict" && path != "/api/plan/design";
            let names_bearer = op["security"]
                .as_array()
                .is_some_and(|s| s.iter().any(|r| r.get("bearer").is_some()));
            assert_eq!(
                names_bearer, mutating,
                "{method} {path}: bearer scheme {names_bearer}, mutating {mutating}"
            );
            if path == "/api/table/stop" {
                // STOP is never refused by the guard: only the token's 401 applies.
                for status in ["403", "415"] {
                    assert!(op["responses"][status].is_null(), "STOP lists {status}");
                }
                assert!(op["responses"]["401"].is_object(), "STOP lists 401");
                continue;
            }
            assert!(
                op["responses"]["403"].is_object(),
                "{method} {path} lists the guard's 403"
            );
            if mutating {
                for status in ["401", "415"] {
                    assert!(
                        op["responses"][status].is_object(),
                        "{method} {path} lists {status}"
                    );
                }
            }
        }
    }
    // An empty body is every field's default: a body whose schema requires nothing is
    // optional, one with required members is not.
    for (path, required) in [
        ("/api/runs", false),
        ("/api/plan/predict", false),
        ("/api/table/stop", false),
        ("/api/table/park", false),
        ("/api/table/move", true),
        ("/api/table/rate", true),
    ] {
        let body = &doc["paths"][path]["post"]["requestBody"];
        assert_eq!(body["required"], json!(required), "POST {path}: {body}");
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
    // A member the document does not name is reported too (also through a flattened
    // part: RunSummary carries RunMetadata's members).
    let (_, created) = call(&st, "post", "/api/runs", Some("{}".into()), None).await;
    assert!(created["id"].is_string(), "{created}");
    let (_, runs) = call(&st, "get", "/api/runs", None, None).await;
    assert!(
        doc.errors("get", "/api/runs", 200, &runs).is_empty(),
        "{runs}"
    );
    let mut listed = runs;
    listed[0]["surprise"] = json!(1);
    let errors = doc.errors("get", "/api/runs", 200, &listed);
    assert!(errors.iter().any(|e| e.contains("surprise")), "{errors:?}");
    st.shutdown().await;
}
