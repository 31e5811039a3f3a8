//! The lab's record (service-contract.md "STOP is never refused; an issued certificate
//! never changes"), end to end in process on the built-in simulator:
//!
//! - a certificate is issued once, the first time it is fetched: numbered
//!   `<station id>-<sequence>`, its SHA-256 in `GET /api/runs/{id}`, the same bytes after
//!   dropping the raw samples (which is an audit entry, not a line of the run's log);
//!   a correction is a numbered amendment stating what it replaces and why;
//! - it states the lab, method, table traceability (`--lab-config`), ambient
//!   temperature, approver, wiring, and SIMULATED on every page;
//! - deleting a certified run is 409 naming the certificate; retire hides it from the
//!   list, keeps it, and leaves an audit entry with the reason; `GET /api/audit` lists
//!   every mutating request with who sent it;
//! - `"certificate": true` requires unit serial, model and operator (422 naming the
//!   field); a run without them says why no certificate can be issued (409);
//! - a noise run hands over a noise report, never `calibration.json`; a noise run a
//!   certificate cites cannot be deleted.

use std::process::Command;
use std::time::Duration;

use serde_json::{Value, json};
use station_tests::{Api, InProcess, ideal_imu_sim};

const RUN_TIMEOUT: Duration = Duration::from_secs(400);

fn quick_plan() -> Value {
    json!({"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 6})
}

async fn send(api: &Api, method: &str, path: &str, body: Option<&Value>) -> (u16, Value) {
    let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
    let mut req = api.http.request(m, format!("{}{path}", api.base));
    if let Some(t) = &api.token {
        req = req.bearer_auth(t);
    }
    if let Some(b) = body {
        req = req.json(b);
    }
    let r = req.send().await.unwrap();
    let status = r.status().as_u16();
    let text = r.text().await.unwrap();
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

async fn get_bytes(api: &Api, path: &str) -> (u16, Vec<u8>) {
    let r = api
        .http
        .get(format!("{}{path}", api.base))
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.bytes().await.unwrap().to_vec())
}

fn tool(tool: &str, args: &[&str]) -> String {
    let out = Command::new(tool).args(args).output().unwrap_or_else(|e| {
        panic!("{tool} (poppler-utils / coreutils, installed by .ci/run) could not run: {e}")
    });
    assert!(
        out.status.success(),
        "{tool} {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The SHA-256 of `bytes` by coreutils' `sha256sum` (not the station's code).
fn sha256(bytes: &[u8]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("doc.pdf");
    std::fs::write(&f, bytes).unwrap();
    tool("sha256sum", &[f.to_str().unwrap()])
        .split_whitespace()
        .next()
        .unwrap()
        .to_string()
}

/// The text of every page of a PDF, one string per page.
fn pages(pdf: &[u8]) -> Vec<String> {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("doc.pdf");
    std::fs::write(&f, pdf).unwrap();
    let path = f.to_str().unwrap();
    let n: usize = tool("pdfinfo", &[path])
        .lines()
        .find_map(|l| l.strip_prefix("Pages:"))
        .and_then(|v| v.trim().parse().ok())
        .expect("pdfinfo Pages");
    (1..=n)
        .map(|p| {
            let p = p.to_string();
            tool(
                "pdftotext",
                &["-f", &p, "-l", &p, "-layout", "-enc", "UTF-8", path, "-"],
            )
        })
        .collect()
}

async fn audit(api: &Api) -> Vec<Value> {
    let (status, v) = api.get("/api/audit").await.unwrap();
    assert_eq!(status, 200, "{v}");
    v.as_array().unwrap().clone()
}

fn lab_config(dir: &std::path::Path) -> String {
    let path = dir.join("lab.toml");
    std::fs::write(
        &path,
        "[lab]\nname = \"Inertial Test Lab\"\naddress = \"1 Gyro Road, Turnton\"\n\
         [table]\ncertificate = \"TBL-CAL-0117\"\ndue = \"2027-03-01\"\n\
         [method]\nname = \"Lever arms on a three-axis table\"\nrevision = \"C.2\"\n",
    )
    .unwrap();
    path.to_str().unwrap().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_certificate_is_issued_once_amended_by_number_and_kept_when_retired() {
    let dir = tempfile::tempdir().unwrap();
    let lab = lab_config(dir.path());
    // No fallback fonts here: a CJK label still gives a certificate, which says so.
    let no_fonts = dir.path().join("no-fonts");
    std::fs::create_dir_all(&no_fonts).unwrap();
    let st = InProcess::start_with(
        &[
            "--station-id",
            "LAB-A",
            "--lab-config",
            &lab,
            "--font-dir",
            no_fonts.to_str().unwrap(),
        ],
        ideal_imu_sim(),
    )
    .await
    .unwrap();
    let api = st.api();
    let id = api
        .start_run(&json!({
            "label": "試験 7",
            "plan": quick_plan(),
            "certificate": true,
            "unit": {"model": "KVH 1750", "serial": "SN-7"},
            "operator": "J. Doe",
            "approver": "A. Approver",
            "ambient_c": 21.5,
        }))
        .await
        .unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    assert_eq!(
        run["certificate"],
        Value::Null,
        "not issued before its first fetch"
    );
    assert_eq!(run["certificate_unavailable"], Value::Null, "{run}");
    assert_eq!(run["ambient_c"], 21.5);
    assert_eq!(run["approver"], "A. Approver");

    // Issued at the first fetch; the same bytes after, and after dropping the samples.
    let cert = format!("/api/runs/{id}/certificate.pdf");
    let (status, first) = get_bytes(&api, &cert).await;
    assert_eq!(status, 200);
    let run = api.run(&id).await.unwrap();
    let c = &run["certificate"];
    assert_eq!(c["number"], "LAB-A-1", "{run}");
    assert_eq!(c["kind"], "certificate");
    assert_eq!(c["sha256"], sha256(&first).as_str(), "{c}");
    assert_eq!(c["amendments"], json!([]));
    let (_, again) = get_bytes(&api, &cert).await;
    assert!(again == first, "a second fetch serves the issued bytes");
    let (status, v) = send(&api, "DELETE", &format!("/api/runs/{id}/samples"), None).await;
    assert_eq!(status, 204, "{v}");
    let (status, after) = get_bytes(&api, &cert).await;
    assert_eq!(status, 200);
    assert!(
        after == first,
        "dropping the raw samples leaves the certificate's bytes"
    );
    assert_eq!(sha256(&after), c["sha256"].as_str().unwrap());
    assert_eq!(api.run(&id).await.unwrap()["certificate"], *c);
    // Dropping the samples is an audit entry, not a line of the run's log.
    let (_, log) = api.get(&format!("/api/runs/{id}/log")).await.unwrap();
    assert!(
        !log.to_string().contains("samples_dropped") && !log.to_string().contains("deleted"),
        "{log}"
    );
    let entries = audit(&api).await;
    let drop = entries
        .iter()
        .find(|e| e["method"] == "DELETE" && e["path"] == format!("/api/runs/{id}/samples"))
        .unwrap_or_else(|| panic!("no audit entry for dropping samples: {entries:?}"));
    assert_eq!(drop["status"], 204);
    assert_eq!(drop["run"], id.as_str());
    assert!(
        drop["detail"]
            .as_str()
            .unwrap()
            .contains("raw samples deleted"),
        "{drop}"
    );

    // What it states, and SIMULATED on every page.
    let text = pages(&first);
    let all = text.join("\n");
    for needle in [
        "LAB-A-1",
        "Inertial Test Lab",
        "1 Gyro Road, Turnton",
        "Lever arms on a three-axis table, revision C.2",
        "TBL-CAL-0117",
        "2027-03-01",
        "21.5 °C",
        "A. Approver",
        "J. Doe",
        "controller axis 1",
        "no font on this station covers the characters",
    ] {
        assert!(all.contains(needle), "certificate lacks {needle:?}:\n{all}");
    }
    for (n, page) in text.iter().enumerate() {
        assert!(
            page.contains("SIMULATED"),
            "page {} lacks SIMULATED:\n{page}",
            n + 1
        );
    }

    // An amendment: a reason is required; a new number stating what it replaces.
    let amend = format!("/api/runs/{id}/amendments");
    let (status, v) = send(&api, "POST", &amend, Some(&json!({"reason": " "}))).await;
    assert_eq!((status, v["field"].as_str()), (422, Some("reason")), "{v}");
    let (status, a) = send(
        &api,
        "POST",
        &amend,
        Some(&json!({"reason": "approver's name corrected", "approver": "B. Boss"})),
    )
    .await;
    assert_eq!(status, 201, "{a}");
    assert_eq!(a["number"], "LAB-A-2");
    assert_eq!(a["amends"], "LAB-A-1");
    assert_eq!(a["amendment"], 1);
    let (status, amended) = get_bytes(&api, a["pdf"].as_str().unwrap()).await;
    assert_eq!(status, 200);
    assert_eq!(sha256(&amended), a["sha256"].as_str().unwrap());
    let atext = pages(&amended).join("\n");
    for needle in [
        "LAB-A-2",
        "amendment 1",
        "LAB-A-1",
        "approver's name corrected",
        "B. Boss",
    ] {
        assert!(
            atext.contains(needle),
            "amendment lacks {needle:?}:\n{atext}"
        );
    }
    let (_, still) = get_bytes(&api, &cert).await;
    assert!(
        still == first,
        "the original certificate is unchanged by its amendment"
    );
    let run = api.run(&id).await.unwrap();
    assert_eq!(run["certificate"]["amendments"][0]["number"], "LAB-A-2");
    assert_eq!(run["certificate"]["sha256"], c["sha256"]);

    // Deleting it is refused naming the certificate; retire keeps it whole.
    let (status, v) = send(&api, "DELETE", &format!("/api/runs/{id}"), None).await;
    assert_eq!(status, 409, "{v}");
    assert!(v["error"].as_str().unwrap().contains("LAB-A-1"), "{v}");
    let retire = format!("/api/runs/{id}/retire");
    let (status, v) = send(&api, "POST", &retire, Some(&json!({}))).await;
    assert_eq!(status, 422, "a retire needs a reason: {v}");
    let (status, v) = send(
        &api,
        "POST",
        &retire,
        Some(&json!({"reason": "unit returned to the maker"})),
    )
    .await;
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["retired"]["reason"], "unit returned to the maker");
    let (_, list) = api.get("/api/runs").await.unwrap();
    assert!(
        list.as_array()
            .unwrap()
            .iter()
            .all(|r| r["id"] != id.as_str()),
        "a retired run is not listed: {list}"
    );
    let run = api.run(&id).await.unwrap();
    assert_eq!(run["state"], "completed");
    assert_eq!(run["certificate"]["number"], "LAB-A-1");
    let (_, kept) = get_bytes(&api, &cert).await;
    assert!(kept == first);
    let (status, _) = send(&api, "POST", &retire, Some(&json!({"reason": "again"}))).await;
    assert_eq!(status, 409, "already retired");

    // The audit log: every mutating request, who, the outcome, the reason.
    let entries = audit(&api).await;
    let find = |method: &str, path: &str, status: u16| {
        entries
            .iter()
            .find(|e| e["method"] == method && e["path"] == path && e["status"] == status)
            .unwrap_or_else(|| panic!("no audit entry {method} {path} {status}: {entries:?}"))
    };
    let created = find("POST", "/api/runs", 201);
    assert_eq!(created["who"], "anonymous");
    assert_eq!(created["run"], id.as_str());
    let retired = find("POST", &retire, 200);
    assert_eq!(retired["reason"], "unit returned to the maker");
    assert!(retired["at"].as_str().unwrap().ends_with('Z'));
    find("POST", &retire, 422);
    find("DELETE", &format!("/api/runs/{id}"), 409);
    let amended = find("POST", &amend, 201);
    assert_eq!(amended["reason"], "approver's name corrected");
    assert!(
        entries.iter().all(|e| e["method"] != "GET"),
        "reads are not audited"
    );
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn certificates_need_serial_model_and_operator() {
    let st = InProcess::start_with(&["--api-token", "s3cret"], ideal_imu_sim())
        .await
        .unwrap();
    let api = st.api();
    let full = json!({"model": "M", "serial": "S"});
    for (body, field) in [
        (
            json!({"certificate": true, "unit": {"serial": "S"}, "operator": "O"}),
            "unit.model",
        ),
        (
            json!({"certificate": true, "unit": {"model": "M"}, "operator": "O"}),
            "unit.serial",
        ),
        (json!({"certificate": true, "unit": full}), "operator"),
        (
            json!({"certificate": true, "unit": full, "operator": "  "}),
            "operator",
        ),
        (json!({"ambient_c": 400, "unit": full}), "ambient_c"),
        (json!({"approver": "A\u{1b}B"}), "approver"),
    ] {
        let (status, v) = api.post("/api/runs", Some(&body)).await.unwrap();
        assert_eq!(status, 422, "{body}: {v}");
        assert_eq!(v["field"], field, "{body}: {v}");
    }
    let (_, list) = api.get("/api/runs").await.unwrap();
    assert_eq!(list, json!([]), "nothing created");

    // Without asking for one: the run completes and says why it can have none.
    let (id, _) = {
        let id = api
            .start_run(&json!({"plan": quick_plan(), "unit": {"serial": "S"}}))
            .await
            .unwrap();
        (id.clone(), api.wait_end(&id, RUN_TIMEOUT).await.unwrap())
    };
    let run = api.run(&id).await.unwrap();
    let why = run["certificate_unavailable"]
        .as_str()
        .unwrap_or_else(|| panic!("{run}"));
    assert!(
        why.contains("unit.model") && why.contains("operator"),
        "{why}"
    );
    let (status, v) = api
        .get(&format!("/api/runs/{id}/certificate.pdf"))
        .await
        .unwrap();
    assert_eq!(status, 409);
    assert_eq!(v["error"], why, "{v}");
    assert_eq!(api.run(&id).await.unwrap()["certificate"], Value::Null);

    // Who: the token holder; a request without the token is audited as anonymous (401).
    let anonymous = Api::new(st.base.clone());
    let (status, _) = anonymous.post("/api/table/stop", None).await.unwrap();
    assert_eq!(status, 401);
    let entries = audit(&api).await;
    assert!(
        entries.iter().any(|e| e["path"] == "/api/table/stop"
            && e["status"] == 401
            && e["who"] == "anonymous"),
        "{entries:?}"
    );
    assert!(
        entries
            .iter()
            .any(|e| e["path"] == "/api/runs" && e["status"] == 201 && e["who"] == "token"),
        "{entries:?}"
    );
    assert!(
        entries
            .iter()
            .filter(|e| e["path"] == "/api/runs" && e["status"] == 422)
            .count()
            == 6,
        "every refused request too: {entries:?}"
    );
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_noise_run_hands_over_a_noise_report_and_a_cited_one_is_kept() {
    let st = InProcess::start_with(&["--station-id", "N1"], ideal_imu_sim())
        .await
        .unwrap();
    let api = st.api();
    let unit = json!({"model": "KVH 1750", "serial": "SN-N"});
    let noise = api
        .start_run(&json!({"kind": "noise", "duration_s": 30, "unit": unit, "operator": "O"}))
        .await
        .unwrap();
    let run = api.wait_end(&noise, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (status, v) = api
        .get(&format!("/api/runs/{noise}/calibration.json"))
        .await
        .unwrap();
    assert_eq!(status, 409);
    assert!(
        v["error"]
            .as_str()
            .unwrap()
            .contains("a noise run has no calibration file"),
        "{v}"
    );
    let (status, report) = get_bytes(&api, &format!("/api/runs/{noise}/certificate.pdf")).await;
    assert_eq!(status, 200);
    let text = pages(&report).join("\n");
    for needle in [
        "Noise report",
        "N1-1",
        "Allan",
        "white noise",
        "SN-N",
        "SIMULATED",
    ] {
        assert!(
            text.contains(needle),
            "noise report lacks {needle:?}:\n{text}"
        );
    }
    assert!(!text.contains("Calibration certificate"), "{text}");
    assert!(
        !text.contains("ρ0"),
        "a noise report states no lever arms:\n{text}"
    );
    let run = api.run(&noise).await.unwrap();
    assert_eq!(run["certificate"]["kind"], "noise_report");
    assert_eq!(run["certificate"]["sha256"], sha256(&report).as_str());

    // A second noise run, its report never fetched: the unit's latest, so the next
    // lever-arm run is solved with it, and the certificate cites it.
    let noise2 = api
        .start_run(&json!({"kind": "noise", "duration_s": 30, "unit": unit}))
        .await
        .unwrap();
    assert_eq!(
        api.wait_end(&noise2, RUN_TIMEOUT).await.unwrap()["state"],
        "completed"
    );
    let lever = api
        .start_run(
            &json!({"plan": quick_plan(), "unit": unit, "operator": "李华 · 김민준 · สมชาย"}),
        )
        .await
        .unwrap();
    assert_eq!(
        api.wait_end(&lever, RUN_TIMEOUT).await.unwrap()["state"],
        "completed"
    );
    // Before the certificate is issued, the noise run is nobody's record yet.
    let (status, cert) = get_bytes(&api, &format!("/api/runs/{lever}/certificate.pdf")).await;
    assert_eq!(status, 200);
    let text = pages(&cert).join("\n");
    assert!(text.contains(&format!("noise run {noise2}")), "{text}");
    // CJK, Hangul and Thai names print as real glyphs from the fonts found (Debian's
    // fonts-noto-cjk and fonts-thai-tlwg, installed by .ci/run), embedded.
    for name in ["李华", "김민준", "สมชาย"] {
        assert!(
            text.contains(name),
            "{name} not in the certificate's text:\n{text}"
        );
    }
    assert!(!text.contains("no font on this station covers"), "{text}");
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("c.pdf");
    std::fs::write(&f, &cert).unwrap();
    let fonts = tool("pdffonts", &[f.to_str().unwrap()]);
    for family in ["NotoSansCJK", "Garuda", "DejaVuSans"] {
        let row = fonts
            .lines()
            .find(|l| l.contains(family))
            .unwrap_or_else(|| panic!("no {family} font in the PDF:\n{fonts}"));
        let cols: Vec<&str> = row.split_whitespace().collect();
        assert_eq!(
            cols[cols.len() - 5],
            "yes",
            "{family} not embedded:\n{fonts}"
        );
    }
    assert_eq!(
        api.run(&lever).await.unwrap()["certificate"]["number"],
        "N1-2"
    );
    let (status, v) = send(&api, "DELETE", &format!("/api/runs/{noise2}"), None).await;
    assert_eq!(status, 409, "{v}");
    let words = v["error"].as_str().unwrap();
    assert!(
        words.contains("N1-2") && words.contains(&format!("run {lever}")),
        "{v}"
    );
    // The first noise run: its own report is issued, so it is kept too.
    let (status, v) = send(&api, "DELETE", &format!("/api/runs/{noise}"), None).await;
    assert_eq!(status, 409, "{v}");
    assert!(v["error"].as_str().unwrap().contains("N1-1"), "{v}");
    st.shutdown().await;
}
