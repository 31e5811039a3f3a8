//! What a run hands over (service-contract.md "What a run hands over"), end to end in
//! process on the built-in simulator with an ideal IMU (so U is the stated Type B part
//! and the true ρ lies inside it every time):
//!
//! - run metadata validated (422 naming the field, nothing created), stored, shown by
//!   `GET /api/runs/{id}` and the list, `?serial=` filtering;
//! - the ILAC-G8 guarded verdict: pass on the true nominal, fail on one 2 mm off, no
//!   verdict without a criterion; the χ² p-value and words per accelerometer;
//! - `calibration.json` = the result in metres;
//! - the certificate PDF: its text (`pdftotext`) states serial, operator (Cyrillic),
//!   table identity, software version, every ρ, ρ0 and U as in the result, the verdict
//!   and "page n of m"; its fonts are embedded (`pdffonts`) and its plots are vector
//!   paths, not images (`pdfimages`);
//! - history: repeatability over three runs of one unit; `DELETE` (409 active, 404
//!   unknown, 204 then gone);
//! - `samples.csv`: units comment, sample-clock time and step columns, gzip on request,
//!   attachment name; dropping a completed run's raw samples shrinks the database file
//!   and keeps the result and certificate;
//! - a stored result this version cannot read: the run still lists (no verdict), and its
//!   result, certificate and calibration file name the run and the member that failed.

use std::io::Read;
use std::process::Command;
use std::time::Duration;

use serde_json::{Value, json};
use station_tests::{Api, InProcess, artifact, ideal_imu_sim};

const RUN_TIMEOUT: Duration = Duration::from_secs(400);

/// A plan short enough for three runs in a test, still the default five positions.
fn quick_plan() -> Value {
    json!({"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 6})
}

async fn delete(api: &Api, path: &str) -> (u16, String) {
    let r = api
        .http
        .delete(format!("{}{path}", api.base))
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.text().await.unwrap())
}

async fn get_bytes(api: &Api, path: &str) -> (u16, reqwest::header::HeaderMap, Vec<u8>) {
    let r = api
        .http
        .get(format!("{}{path}", api.base))
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    (status, headers, r.bytes().await.unwrap().to_vec())
}

async fn completed_run(api: &Api, body: Value) -> (String, Value) {
    let id = api.start_run(&body).await.unwrap();
    let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (status, result) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 200, "{result}");
    (id, result)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("a number, got {v}"))
}

fn pdf_tool(tool: &str, args: &[&str]) -> String {
    let out = Command::new(tool).args(args).output().unwrap_or_else(|e| {
        panic!("{tool} (Debian package poppler-utils, installed by .ci/run) could not run: {e}")
    });
    assert!(
        out.status.success(),
        "{tool} {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metadata_is_validated_naming_the_field_and_creates_nothing() {
    let st = InProcess::start_with(&[], ideal_imu_sim()).await.unwrap();
    let api = st.api();
    let nominal = json!([[28, 0, 0], [0, 36, 0], [0, 0, 66]]);
    let cases = [
        (
            json!({"acceptance": {"nominal_rho_mm": [[28, 0, 0], [0, 36, 0]], "tolerance_mm": 0.5}}),
            "acceptance.nominal_rho_mm",
            "one row",
        ),
        (
            json!({"acceptance": {"nominal_rho_mm": nominal, "tolerance_mm": 0}}),
            "acceptance.tolerance_mm",
            "> 0",
        ),
        (
            json!({"acceptance": {"nominal_rho_mm": nominal, "tolerance_mm": -0.5}}),
            "acceptance.tolerance_mm",
            "> 0",
        ),
        (
            json!({"acceptance": {"nominal_rho_mm": nominal}}),
            "acceptance",
            "tolerance_mm",
        ),
        (
            json!({"acceptance": {"nominal_rho_mm": [[28, 0], [0, 36, 0], [0, 0, 66]], "tolerance_mm": 0.5}}),
            "acceptance.nominal_rho_mm",
            "",
        ),
        (
            json!({"unit": {"serial": "SN-1", "colour": "red"}}),
            "unit",
            "colour",
        ),
        (json!({"unit": {"serial": 42}}), "unit.serial", ""),
        (json!({"operator": "x".repeat(201)}), "operator", "200"),
        (json!({"operator": "J.\nDoe"}), "operator", "control"),
    ];
    for (body, field, words) in cases {
        let (status, v) = api.post("/api/runs", Some(&body)).await.unwrap();
        assert_eq!(status, 422, "{body} → {v}");
        let got = v["field"].as_str().unwrap_or_default();
        assert!(
            got.starts_with(field),
            "{body}: field {got:?}, want {field}: {v}"
        );
        assert!(
            v["error"].as_str().unwrap_or_default().contains(words),
            "{body}: {v}"
        );
    }
    let (_, list) = api.get("/api/runs").await.unwrap();
    assert_eq!(list, json!([]), "no run was created by an invalid request");
    st.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_runs_of_one_unit_verdicts_certificate_calibration_file_history_delete() {
    let st = InProcess::start_with(&[], ideal_imu_sim()).await.unwrap();
    let api = st.api();
    let truth = st.truth.rho0_mm(); // ПО = 0: ρ = ρ0
    let serial = "SN-0042/β";
    let operator = "Олена Коваленко";
    let tolerance = 1.0;

    // Run A: the true nominal → pass.
    let id_a = api
        .start_run(&json!({
            "label": "unit 0042 · first",
            "plan": quick_plan(),
            "unit": {"model": "KVH 1750", "serial": serial},
            "operator": operator,
            "acceptance": {"nominal_rho_mm": truth, "tolerance_mm": tolerance},
        }))
        .await
        .unwrap();
    // While it is active nothing it hands over exists, and it cannot be deleted.
    for path in ["certificate.pdf", "calibration.json"] {
        let (status, _, _) = get_bytes(&api, &format!("/api/runs/{id_a}/{path}")).await;
        assert_eq!(status, 409, "{path} of an active run");
    }
    let (status, body) = delete(&api, &format!("/api/runs/{id_a}")).await;
    assert_eq!(status, 409, "deleting the active run: {body}");
    let (status, body) = delete(&api, &format!("/api/runs/{id_a}/samples")).await;
    assert_eq!(status, 409, "dropping the active run's samples: {body}");

    let run = api.run(&id_a).await.unwrap();
    assert_eq!(run["unit"], json!({"model": "KVH 1750", "serial": serial}));
    assert_eq!(run["operator"], operator);
    assert_eq!(run["acceptance"]["tolerance_mm"], tolerance);
    let run = api.wait_end(&id_a, RUN_TIMEOUT).await.unwrap();
    assert_eq!(run["state"], "completed", "{run}");
    let (_, result_a) = api.get(&format!("/api/runs/{id_a}/result")).await.unwrap();
    let acc = &result_a["acceptance"];
    assert_eq!(acc["verdict"], "pass", "{acc}");
    assert!(acc["rule"].as_str().unwrap().contains("ILAC-G8"), "{acc}");
    assert!(acc["rule"].as_str().unwrap().contains("k = 2"), "{acc}");
    let comps = acc["components"].as_array().unwrap();
    assert_eq!(comps.len(), 9);
    for c in comps {
        let (d, u) = (f(&c["deviation_mm"]), f(&c["expanded_mm"]));
        assert!(d.abs() + u <= tolerance, "{c}");
        assert_eq!(c["verdict"], "pass");
    }
    let gof = &result_a["goodness_of_fit"];
    let per_acc = gof["accelerometers"].as_array().unwrap();
    assert_eq!(per_acc.len(), 3, "{gof}");
    for g in per_acc {
        let p = f(&g["p_value"]);
        assert!((0.0..=1.0).contains(&p), "{g}");
        assert!(g["words"].as_str().unwrap().contains("stated noise"), "{g}");
    }
    assert!(gof["summary"].as_str().is_some_and(|s| !s.is_empty()));

    // calibration.json: the result in metres, from П.
    let (status, headers, body) =
        get_bytes(&api, &format!("/api/runs/{id_a}/calibration.json")).await;
    assert_eq!(status, 200);
    assert!(
        headers["content-type"]
            .to_str()
            .unwrap()
            .starts_with("application/json")
    );
    let cal: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(cal["format"], "imu-calibration/1");
    assert_eq!(cal["run"], id_a.as_str());
    assert_eq!(cal["unit"]["serial"], serial);
    assert_eq!(cal["frame"], "instrument");
    assert_eq!(cal["date"], run["finished_at"]);
    let cal_accs = cal["accelerometers"].as_array().unwrap();
    assert_eq!(cal_accs.len(), 3);
    for (c, r) in cal_accs
        .iter()
        .zip(result_a["accelerometers"].as_array().unwrap())
    {
        assert_eq!(c["index"], r["index"]);
        assert_eq!(c["axis"], r["axis"]);
        assert_eq!(f(&c["coverage_factor"]), f(&r["coverage_factor"]));
        for j in 0..3 {
            let (m, mm) = (f(&c["rho_m"][j]), f(&r["rho_mm"][j]));
            assert!((m * 1000.0 - mm).abs() < 1e-9, "ρ {m} m vs {mm} mm");
            let (um, umm) = (f(&c["expanded_m"][j]), f(&r["expanded_mm"][j]));
            assert!((um * 1000.0 - umm).abs() < 1e-9);
        }
    }

    check_certificate(&api, &st, &id_a, &result_a, serial, operator, "PASS").await;

    // Run B: a nominal 2 mm off on accelerometer 2, y → fail, on that component.
    let mut wrong = truth;
    wrong[1][1] += 2.0;
    let (id_b, result_b) = completed_run(
        &api,
        json!({"plan": quick_plan(), "unit": {"serial": serial}, "operator": operator,
               "acceptance": {"nominal_rho_mm": wrong, "tolerance_mm": tolerance}}),
    )
    .await;
    let acc = &result_b["acceptance"];
    assert_eq!(acc["verdict"], "fail", "{acc}");
    let c = &acc["components"][4];
    assert_eq!(
        (c["accelerometer"].as_u64(), c["component"].as_str()),
        (Some(2), Some("y"))
    );
    assert_eq!(c["verdict"], "fail", "{c}");
    assert_eq!(acc["components"][0]["verdict"], "pass");

    // Run C: another unit, no criterion → no verdict.
    let (id_c, result_c) = completed_run(
        &api,
        json!({"plan": quick_plan(), "unit": {"serial": "SN-OTHER"}}),
    )
    .await;
    assert!(
        result_c.get("acceptance").is_none(),
        "no criterion, no verdict"
    );
    // Run D: the first unit again, no criterion.
    let (id_d, result_d) = completed_run(
        &api,
        json!({"plan": quick_plan(), "unit": {"serial": serial}}),
    )
    .await;

    // History: the unit's runs only, newest first.
    let enc = "SN-0042%2F%CE%B2";
    let (status, list) = api.get(&format!("/api/runs?serial={enc}")).await.unwrap();
    assert_eq!(status, 200, "{list}");
    let ids: Vec<&str> = list
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, vec![id_d.as_str(), id_b.as_str(), id_a.as_str()]);
    assert!(
        list.as_array()
            .unwrap()
            .iter()
            .all(|r| r["unit"]["serial"] == serial)
    );
    let (_, all) = api.get("/api/runs").await.unwrap();
    assert_eq!(all.as_array().unwrap().len(), 4);
    assert_eq!(all[1]["unit"]["serial"], "SN-OTHER");

    // Repeatability over the three runs: mean and sample std (n − 1) of ρ.
    let (status, rep) = api
        .get(&format!("/api/units/{enc}/repeatability"))
        .await
        .unwrap();
    assert_eq!(status, 200, "{rep}");
    assert_eq!(rep["serial"], serial);
    assert_eq!(rep["runs"], json!([id_a, id_b, id_d]));
    let results = [&result_a, &result_b, &result_d];
    for (i, a) in rep["accelerometers"].as_array().unwrap().iter().enumerate() {
        assert_eq!(a["index"], i + 1);
        assert_eq!(a["n"], 3);
        for j in 0..3 {
            let vals: Vec<f64> = results
                .iter()
                .map(|r| f(&r["accelerometers"][i]["rho_mm"][j]))
                .collect();
            let mean = vals.iter().sum::<f64>() / 3.0;
            let std = (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 2.0).sqrt();
            assert!((f(&a["mean_mm"][j]) - mean).abs() < 1e-9, "{a}");
            assert!((f(&a["std_mm"][j]) - std).abs() < 1e-9, "{a}");
        }
    }
    let (status, one) = api.get("/api/units/SN-OTHER/repeatability").await.unwrap();
    assert_eq!(status, 200);
    assert_eq!(one["accelerometers"][0]["n"], 1);
    assert_eq!(
        one["accelerometers"][0]["std_mm"],
        json!([null, null, null]),
        "below 2 runs"
    );
    let (status, _) = api
        .get("/api/units/NO-SUCH-UNIT/repeatability")
        .await
        .unwrap();
    assert_eq!(status, 404);

    // DELETE: 204, then the run and its parts are gone; unknown ids are 404.
    let (status, body) = delete(&api, &format!("/api/runs/{id_c}")).await;
    assert_eq!(status, 204, "{body}");
    for path in ["", "/result", "/steps", "/log", "/samples.csv"] {
        let (status, _) = api.get(&format!("/api/runs/{id_c}{path}")).await.unwrap();
        assert_eq!(status, 404, "/api/runs/{id_c}{path} after DELETE");
    }
    let (status, _) = delete(&api, &format!("/api/runs/{id_c}")).await;
    assert_eq!(status, 404);
    let (status, _) = delete(&api, "/api/runs/999999").await;
    assert_eq!(status, 404);
    let (_, all) = api.get("/api/runs").await.unwrap();
    assert_eq!(all.as_array().unwrap().len(), 3);
    let (status, _) = api.get("/api/units/SN-OTHER/repeatability").await.unwrap();
    assert_eq!(status, 404, "the deleted run was that unit's only one");
    st.shutdown().await;
}

async fn check_certificate(
    api: &Api,
    st: &InProcess,
    id: &str,
    result: &Value,
    serial: &str,
    operator: &str,
    verdict: &str,
) {
    let (status, headers, pdf) = get_bytes(api, &format!("/api/runs/{id}/certificate.pdf")).await;
    assert_eq!(status, 200);
    assert_eq!(headers["content-type"], "application/pdf");
    assert!(pdf.starts_with(b"%PDF-"), "a PDF");
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("certificate.pdf");
    std::fs::write(&file, &pdf).unwrap();
    let out = artifact("certificate.pdf");
    std::fs::create_dir_all(out.parent().unwrap()).unwrap();
    let _ = std::fs::write(out, &pdf);
    let path = file.to_str().unwrap();
    let text = pdf_tool("pdftotext", &["-layout", "-enc", "UTF-8", path, "-"]);

    let (_, station) = api.get("/api/station").await.unwrap();
    let identity = station["table"]["identity"].as_str().unwrap();
    for needle in [
        id,
        serial,
        operator,
        "KVH 1750",
        identity,
        env!("CARGO_PKG_VERSION"),
        verdict,
        "ILAC-G8",
        "kvh1750a",
        "1000 Hz",
        "Type B inputs",
        "table_angle_arcsec",
    ] {
        assert!(
            text.contains(needle),
            "certificate lacks {needle:?}:\n{text}"
        );
    }
    // Every ρ, ρ0 and U as in the result (0.001 mm), on its component's row.
    let lines: Vec<&str> = text.lines().collect();
    for a in result["accelerometers"].as_array().unwrap() {
        let k = f(&a["coverage_factor"]);
        for j in 0..3 {
            let cells = [
                format!("{:.3}", f(&a["rho_mm"][j])),
                format!("{:.3}", f(&a["rho0_mm"][j])),
                format!("{:.3}", f(&a["expanded_mm"][j])),
                format!("{k:.2}"),
            ];
            let found = lines.iter().any(|l| {
                let mut rest = *l;
                cells.iter().all(|c| match rest.find(c.as_str()) {
                    Some(i) => {
                        rest = &rest[i + c.len()..];
                        true
                    }
                    None => false,
                })
            });
            assert!(found, "no row with ρ, ρ0, U, k = {cells:?}:\n{text}");
            // And digit for digit as the JSON states them (the annex).
            for key in ["rho_mm", "rho0_mm", "expanded_mm"] {
                let exact = a[key][j].to_string();
                assert!(
                    text.contains(&exact),
                    "{key}[{j}] = {exact} not in the annex:\n{text}"
                );
            }
        }
    }
    // "page n of m" on every page.
    let pages: usize = pdf_tool("pdfinfo", &[path])
        .lines()
        .find_map(|l| l.strip_prefix("Pages:"))
        .and_then(|v| v.trim().parse().ok())
        .expect("pdfinfo Pages");
    assert!(pages >= 2, "{pages} pages");
    for n in 1..=pages {
        let page = pdf_tool(
            "pdftotext",
            &[
                "-f",
                &n.to_string(),
                "-l",
                &n.to_string(),
                "-enc",
                "UTF-8",
                path,
                "-",
            ],
        );
        assert!(
            page.contains(&format!("page {n} of {pages}")),
            "page {n}:\n{page}"
        );
    }
    // Fonts embedded; plots are paths, not images.
    let fonts = pdf_tool("pdffonts", &[path]);
    let rows: Vec<&str> = fonts
        .lines()
        .skip(2)
        .filter(|l| !l.trim().is_empty())
        .collect();
    assert!(!rows.is_empty(), "{fonts}");
    for r in &rows {
        let cols: Vec<&str> = r.split_whitespace().collect();
        // name type encoding emb sub uni object ID: "emb" is the fourth from the end.
        assert_eq!(
            cols[cols.len() - 5],
            "yes",
            "font not embedded: {r}\n{fonts}"
        );
    }
    let images = pdf_tool("pdfimages", &["-list", path]);
    assert_eq!(
        images.lines().skip(2).count(),
        0,
        "no raster images: {images}"
    );
    let ops = String::from_utf8_lossy(&inflate_streams(&pdf)).into_owned();
    assert!(
        ops.matches(" l\n").count() + ops.matches(" l ").count() > 100,
        "vector line paths"
    );
    let _ = st;
}

/// The decompressed content of every Flate stream of the PDF (to look at its drawing
/// operators).
fn inflate_streams(pdf: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut rest = pdf;
    while let Some(i) = find(rest, b"stream") {
        let mut start = i + b"stream".len();
        if rest.get(start) == Some(&b'\r') {
            start += 1;
        }
        if rest.get(start) == Some(&b'\n') {
            start += 1;
        }
        let Some(end) = find(&rest[start..], b"endstream") else {
            break;
        };
        let data = &rest[start..start + end];
        let mut dec = flate2::read::ZlibDecoder::new(data);
        let mut buf = Vec::new();
        if dec.read_to_end(&mut buf).is_ok() {
            out.extend_from_slice(&buf);
            out.push(b'\n');
        }
        rest = &rest[start + end + b"endstream".len()..];
    }
    out
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn samples_csv_has_units_time_steps_gzip_and_dropping_it_shrinks_the_database() {
    let st = InProcess::start_with(&[], ideal_imu_sim()).await.unwrap();
    let api = st.api();
    let (id, result) = completed_run(
        &api,
        json!({"plan": quick_plan(), "warmup_s": 0.5,
               "unit": {"model": "M", "serial": "S"}, "operator": "O"}),
    )
    .await;
    let run = api.run(&id).await.unwrap();
    let logged = run["samples_logged"].as_i64().unwrap();
    assert!(logged > 50_000, "{logged}");

    // Plain: a units comment, the header, then rows with t_s and the step's columns.
    let (status, headers, body) = get_bytes(&api, &format!("/api/runs/{id}/samples.csv")).await;
    assert_eq!(status, 200);
    assert!(
        headers.get("content-encoding").is_none(),
        "identity unless asked"
    );
    assert_eq!(
        headers["content-disposition"],
        format!("attachment; filename=\"run-{id}-samples.csv\"").as_str()
    );
    let csv = String::from_utf8(body).unwrap();
    let mut lines = csv.lines();
    let units = lines.next().unwrap();
    assert!(
        units.starts_with("# units:") && units.contains("m/s^2") && units.contains("rad/s"),
        "{units}"
    );
    assert_eq!(
        lines.next().unwrap(),
        "run,step,index,ax,ay,az,gx,gy,gz,temp_c,attempt,t_s,step_kind,position,azimuth_deg"
    );
    let (_, steps) = api.get(&format!("/api/runs/{id}/steps")).await.unwrap();
    let steps = steps.as_array().unwrap();
    let mut rows = 0;
    let mut warmup = 0;
    let mut kinds = std::collections::BTreeSet::new();
    for line in lines {
        let c: Vec<&str> = line.split(',').collect();
        assert_eq!(c.len(), 15, "{line}");
        assert_eq!(c[10], "1", "a run never resumed is attempt 1: {line}");
        let index: f64 = c[2].parse().unwrap();
        let t: f64 = c[11].parse().unwrap();
        assert!(
            (t - index / 1000.0).abs() < 1e-9,
            "t_s = index / rate: {line}"
        );
        if c[1].is_empty() {
            warmup += 1;
            assert_eq!(&c[12..], ["", "", ""], "{line}");
        } else {
            let s = &steps[c[1].parse::<usize>().unwrap()];
            assert_eq!(c[12], s["kind"].as_str().unwrap(), "{line}");
            assert_eq!(c[13], s["position"].to_string(), "{line}");
            match s["azimuth_deg"].as_f64() {
                Some(az) => assert_eq!(c[14].parse::<f64>().unwrap(), az, "{line}"),
                None => assert_eq!(c[14], "", "{line}"),
            }
            kinds.insert(c[12].to_string());
        }
        rows += 1;
    }
    assert_eq!(rows, logged, "every logged sample is a row");
    assert!(warmup >= 500, "warm-up samples have no step: {warmup}");
    assert_eq!(kinds.len(), 2, "{kinds:?}");

    // Gzip when the client accepts it: the same bytes, compressed.
    let r = api
        .http
        .get(format!("{}/api/runs/{id}/samples.csv", api.base))
        .header("accept-encoding", "gzip")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-encoding"], "gzip");
    let gz = r.bytes().await.unwrap();
    assert!(
        gz.len() * 3 < csv.len(),
        "compressed {} of {}",
        gz.len(),
        csv.len()
    );
    let mut plain = String::new();
    flate2::read::GzDecoder::new(&gz[..])
        .read_to_string(&mut plain)
        .unwrap();
    assert_eq!(plain, csv);

    // Dropping the raw samples: the file shrinks (SQLite: the station's own file; the
    // lab engine's server gives space back by autovacuum), the result and certificate
    // stay.
    let db = st.db_path();
    let size = |p: &Option<std::path::PathBuf>| -> u64 {
        let Some(p) = p else { return 0 };
        let wal = p.with_extension("db-wal");
        std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
            + std::fs::metadata(wal).map(|m| m.len()).unwrap_or(0)
    };
    let before = size(&db);
    let (status, body) = delete(&api, &format!("/api/runs/{id}/samples")).await;
    assert_eq!(status, 204, "{body}");
    let after = size(&db);
    if db.is_some() {
        eprintln!("database + WAL: {before} bytes before, {after} after dropping {logged} samples");
        assert!(
            after * 3 < before,
            "the file shrinks: {before} → {after} bytes"
        );
    }
    let run = api.run(&id).await.unwrap();
    assert_eq!(run["samples_logged"], 0);
    let (_, csv) = api
        .get_text(&format!("/api/runs/{id}/samples.csv"))
        .await
        .unwrap();
    assert_eq!(
        csv.lines().count(),
        2,
        "only the units and header lines: {csv}"
    );
    let (status, kept) = api.get(&format!("/api/runs/{id}/result")).await.unwrap();
    assert_eq!(status, 200);
    assert_eq!(kept["accelerometers"], result["accelerometers"]);
    let (status, _, pdf) = get_bytes(&api, &format!("/api/runs/{id}/certificate.pdf")).await;
    assert_eq!(status, 200);
    assert!(pdf.starts_with(b"%PDF-"));
    // Dropping them is an audit entry (tests/tests/record.rs), not a line of the log.
    let (_, audit) = api.get("/api/audit").await.unwrap();
    assert!(
        audit
            .as_array()
            .unwrap()
            .iter()
            .any(|e| e["path"] == format!("/api/runs/{id}/samples") && e["status"] == 204),
        "{audit}"
    );
    st.shutdown().await;
}

/// A stored result this version cannot read (a member's type changed, as a later version
/// might write it): the run still lists, without a verdict, `GET /api/runs/{id}` still
/// answers, and what the result feeds (the result, the certificate, the calibration file)
/// answers an error naming the run and the member that does not decode. Nothing is lost.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_result_that_does_not_decode_keeps_the_run_listed_and_names_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("station.db");
    let url = format!("sqlite://{}", db.display());
    let st = InProcess::start_on(&url, &[], ideal_imu_sim(), tempfile::tempdir().unwrap())
        .await
        .unwrap();
    let truth = st.truth.rho0_mm();
    let (id, _) = completed_run(
        &st.api(),
        json!({"label": "unreadable later", "plan": quick_plan(),
               "unit": {"model": "M", "serial": "SN-U"},
               "acceptance": {"nominal_rho_mm": truth, "tolerance_mm": 1.0}}),
    )
    .await;
    let (_, listed) = st.api().get("/api/runs").await.unwrap();
    assert_eq!(listed[0]["verdict"], "pass", "{listed}");
    st.shutdown().await;

    let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
    sqlx::query(
        "UPDATE results SET result_json = json_set(result_json, '$.accelerometers', 'three') \
         WHERE run_id = ?",
    )
    .bind(id.parse::<i64>().unwrap())
    .execute(&pool)
    .await
    .unwrap();
    pool.close().await;

    let st = InProcess::start_on(&url, &[], ideal_imu_sim(), tempfile::tempdir().unwrap())
        .await
        .unwrap();
    let api = st.api();
    let (status, listed) = api.get("/api/runs").await.unwrap();
    assert_eq!(status, 200, "{listed}");
    let run = &listed.as_array().unwrap()[0];
    assert_eq!(run["id"], id.as_str(), "{listed}");
    assert_eq!(run["label"], "unreadable later");
    assert_eq!(run["state"], "completed");
    assert!(
        run["verdict"].is_null(),
        "no verdict without a readable result: {run}"
    );
    let (status, _) = api.get("/api/runs?serial=SN-U").await.unwrap();
    assert_eq!(status, 200);
    let (status, view) = api.get(&format!("/api/runs/{id}")).await.unwrap();
    assert_eq!(status, 200, "{view}");
    assert_eq!(view["state"], "completed");
    for path in ["result", "certificate.pdf", "calibration.json"] {
        let (status, body) = api.get(&format!("/api/runs/{id}/{path}")).await.unwrap();
        assert_eq!(status, 500, "{path}: {body}");
        let words = body["error"].as_str().unwrap_or_default();
        assert!(
            words.starts_with(&format!(
                "run {id}: the stored lever-arm result does not decode at `accelerometers`"
            )),
            "{path}: {body}"
        );
    }
    st.shutdown().await;

    // The stored result is as it was left: nothing rewrote or dropped it.
    let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
    let after: (String,) = sqlx::query_as("SELECT result_json FROM results WHERE run_id = ?")
        .bind(id.parse::<i64>().unwrap())
        .fetch_one(&pool)
        .await
        .unwrap();
    assert!(
        after.0.contains("\"accelerometers\":\"three\""),
        "{}",
        after.0
    );
    pool.close().await;
}
