//! What a run hands over, on the page, in a real browser (headless Chromium over the
//! DevTools protocol, `station_tests::browser`): the unit / operator / acceptance fields of the New
//! run form (a criterion with the wrong number of rows refused next to it), the run's
//! unit line, the verdict and goodness-of-fit words, the certificate and calibration
//! file links, the print stylesheet (print media shows the result, not the UI), one
//! unit's page with its runs side by side, mean ± std equal to the API's, each run's
//! verdict and a trend plot; History's serial / kind / operator / verdict columns and
//! filter; a link to a missing run showing nothing of the run shown before.
//!
//! Any JavaScript exception, console error or failed request fails the test, except
//! the 422 it provokes on purpose. Screenshots go to `tests/artifacts/`.

// Shared with browser.rs; this test does not use every helper.
use std::time::Duration;

use anyhow::{Result, ensure};
use serde_json::{Value, json};
use station_tests::browser::{self, Chromium, fail_on_page_errors};
use station_tests::{InProcess, artifact, ideal_imu_sim};

#[test]
fn technician_gives_unit_and_criterion_sees_verdict_prints_result_and_compares_runs() -> Result<()>
{
    browser::chromium_path()?;
    let rt = tokio::runtime::Runtime::new()?;
    let station = rt.block_on(InProcess::start_with(&[], ideal_imu_sim()))?;
    let mut b = Chromium::launch(1366, 900)?;
    let outcome = drive(&mut b, &station, &rt);
    if outcome.is_err() {
        let _ = b.screenshot(&artifact("handover-browser-failure.png"));
        eprintln!("chromium stderr (tail):\n{}", b.stderr_tail());
    }
    drop(b);
    rt.block_on(station.shutdown());
    outcome
}

fn drive(b: &mut Chromium, station: &InProcess, rt: &tokio::runtime::Runtime) -> Result<()> {
    let api = station.api();
    let truth = station.truth.rho0_mm();
    let serial = "SN-7781";
    let operator = "Ірина Шевченко";

    // An earlier run of the same unit, made by a script: the unit page compares both.
    let first = rt.block_on(api.start_run(&json!({
        "plan": {"static_dwell_s": 1, "settle_s": 0.5, "rate_dps": 180, "revolutions": 6},
        "unit": {"model": "KVH 1750", "serial": serial},
    })))?;
    let end = rt.block_on(api.wait_end(&first, Duration::from_secs(400)))?;
    ensure!(end["state"] == "completed", "{end}");

    b.navigate(&format!("{}/", station.base))?;
    b.wait_for(
        "the page's script to start",
        "document.body && document.body.dataset.ready === 'true'",
        Duration::from_secs(20),
    )?;
    b.type_into("#run-label", "handover from the page")?;
    b.type_into("#dwell-s", "1")?;
    b.type_into("#settle-s", "0.5")?;
    b.type_into("#revolutions", "6")?;
    b.type_into("#rate-dps", "180")?;
    b.type_into("#unit-model", "KVH 1750")?;
    b.type_into("#unit-serial", serial)?;
    b.type_into("#operator", operator)?;
    b.click("#acceptance-details summary")?;
    // Two rows for three accelerometers: the station refuses, the page says so there.
    b.type_into("#nominal-rho", "28 0 0\n0 36 0")?;
    b.type_into("#tolerance-mm", "1")?;
    b.click("#start-run")?;
    let msg = b.wait_for(
        "the refusal next to the nominal ρ",
        "(() => { const e = document.querySelector('#nominal-error'); return !e.hidden && e.textContent; })()",
        Duration::from_secs(20),
    )?;
    ensure!(
        msg.as_str().is_some_and(|m| m.contains("one row")),
        "the refusal names the problem: {msg}"
    );
    b.forget_errors(|e| e.text.contains("422"));
    let rows: Vec<String> = truth
        .iter()
        .map(|r| format!("{} {} {}", r[0], r[1], r[2]))
        .collect();
    b.type_into("#nominal-rho", &rows.join("\n"))?;
    b.click("#start-run")?;
    let hash = b.wait_for(
        "the run page",
        "location.hash.startsWith('#/runs/') && location.hash",
        Duration::from_secs(20),
    )?;
    let id = hash
        .as_str()
        .unwrap_or_default()
        .trim_start_matches("#/runs/")
        .to_string();
    b.wait_for(
        "the result with its verdict",
        "document.querySelector('#acceptance [data-testid=verdict]') && document.querySelector('#run-state').dataset.state === 'completed'",
        Duration::from_secs(400),
    )?;
    fail_on_page_errors(b, "while the run went on")?;

    let (_, run) = rt.block_on(api.get(&format!("/api/runs/{id}")))?;
    ensure!(
        run["unit"]["serial"] == serial && run["operator"] == operator,
        "{run}"
    );
    let (_, result) = rt.block_on(api.get(&format!("/api/runs/{id}/result")))?;
    ensure!(
        result["acceptance"]["verdict"] == "pass",
        "{}",
        result["acceptance"]
    );

    let page: Value = b.eval(
        r#"(() => ({
      meta: document.querySelector('#run-meta').textContent,
      unit_href: (document.querySelector('#run-meta [data-testid=unit-link]') || {}).getAttribute?.('href'),
      verdict: document.querySelector('#acceptance-h [data-testid=verdict]').dataset.verdict,
      verdict_text: document.querySelector('#acceptance-h [data-testid=verdict]').textContent,
      rule: document.querySelector('#acceptance-rule').textContent,
      components: [...document.querySelectorAll('#acceptance-table tbody tr')].map(r => r.dataset.verdict),
      fit: document.querySelector('#fit-summary').textContent,
      fit_items: [...document.querySelectorAll('#fit-list li')].map(li => li.textContent),
      cert: { href: document.querySelector('#download-certificate').getAttribute('href'), hidden: document.querySelector('#download-certificate').hidden },
      cal: { href: document.querySelector('#download-calibration').getAttribute('href'), hidden: document.querySelector('#download-calibration').hidden },
      model: [...document.querySelectorAll('#model-table tbody tr')].map(r => ({
        sensor: r.dataset.sensor, index: Number(r.dataset.index), figure: r.dataset.figure,
        value: r.querySelector('.model-value').textContent, u: r.querySelector('.model-u').textContent })),
    }))()"#,
    )?;
    ensure!(
        page["meta"]
            .as_str()
            .is_some_and(|m| m.contains(serial) && m.contains(operator) && m.contains("KVH 1750")),
        "the run's unit line: {page}"
    );
    ensure!(
        page["verdict"] == "pass" && page["verdict_text"] == "PASS",
        "{page}"
    );
    ensure!(
        page["rule"].as_str().is_some_and(|r| r.contains("ILAC-G8")),
        "{page}"
    );
    ensure!(
        page["components"].as_array().map(Vec::len) == Some(9),
        "{page}"
    );
    ensure!(
        page["fit"] == result["goodness_of_fit"]["summary"],
        "{page}"
    );
    ensure!(
        page["fit_items"].as_array().map(Vec::len) == Some(3),
        "{page}"
    );
    ensure!(
        page["cert"] == json!({"href": format!("/api/runs/{id}/certificate.pdf"), "hidden": false}),
        "{page}"
    );
    ensure!(
        page["cal"] == json!({"href": format!("/api/runs/{id}/calibration.json"), "hidden": false}),
        "{page}"
    );
    // The model's table: every figure of the three accelerometers and three gyros, each
    // value and U as the result states them (n/o where it is null).
    let rows = page["model"].as_array().cloned().unwrap_or_default();
    ensure!(rows.len() == 18, "model rows: {page}");
    for r in &rows {
        let kind = if r["sensor"] == "gyro" {
            "gyros"
        } else {
            "accelerometers"
        };
        let i = r["index"].as_u64().unwrap_or(0) as usize;
        let m = &result["model"][kind][i.saturating_sub(1)];
        let figure = r["figure"].as_str().unwrap_or_default();
        let (value, u, decimals) = if figure.starts_with("bias") {
            let key = if kind == "gyros" { "dph" } else { "mps2" };
            (
                &m[format!("bias_{key}")],
                &m[format!("bias_expanded_{key}")],
                if kind == "gyros" { 3 } else { 6 },
            )
        } else if figure.starts_with("scale") {
            (&m["scale_factor_ppm"], &m["scale_factor_expanded_ppm"], 1)
        } else {
            (&m["axis_cone95_mrad"], &m["axis_cone95_mrad"], 3)
        };
        // As the page's fmt: a real minus sign, no "−0".
        let shown = |v: &Value| {
            v.as_f64().map_or("n/o".to_string(), |v| {
                let s = format!("{v:.decimals$}");
                match s.strip_prefix('-') {
                    Some(rest) if rest.chars().any(|c| c.is_ascii_digit() && c != '0') => {
                        format!("−{rest}")
                    }
                    Some(rest) => rest.to_string(),
                    None => s,
                }
            })
        };
        ensure!(
            r["u"] == json!(shown(u)),
            "{figure} of {kind} {i}: {r} vs {m}"
        );
        if !figure.starts_with("axis") {
            ensure!(
                r["value"] == json!(shown(value)),
                "{figure} of {kind} {i}: {r} vs {m}"
            );
        }
    }
    // The links fetch what they name.
    let got = b.eval(&format!(
        "Promise.all([fetch('/api/runs/{id}/certificate.pdf').then(r => [r.status, r.headers.get('content-type')]), \
          fetch('/api/runs/{id}/calibration.json').then(r => r.json()).then(j => j.format)])"
    ))?;
    ensure!(
        got == json!([[200, "application/pdf"], "imu-calibration/1"]),
        "{got}"
    );
    b.screenshot(&artifact("handover-result.png"))?;

    // Printing prints the result, not the UI.
    b.call("Emulation.setEmulatedMedia", json!({"media": "print"}))?;
    let shown = b.eval(
        r#"(() => { const vis = s => { const e = document.querySelector(s); if (!e) return null; const st = getComputedStyle(e); return st.display !== 'none' && st.visibility !== 'hidden' && e.getClientRects().length > 0; };
      return { result: vis('#result-table'), verdict: vis('#acceptance'), head: vis('#run-h'), meta: vis('#run-meta'),
               top: vis('.top'), side: vis('.side'), form: vis('#view-new'), live: vis('#live'), steps: vis('#live-grid'),
               actions: vis('#result .actions') }; })()"#,
    )?;
    ensure!(
        shown
            == json!({"result": true, "verdict": true, "head": true, "meta": true, "top": false, "side": false,
                       "form": false, "live": false, "steps": false, "actions": false}),
        "print media shows the result only: {shown}"
    );
    let pdf = b.call("Page.printToPDF", json!({"printBackground": true}))?;
    ensure!(
        pdf["data"].as_str().is_some_and(|d| d.len() > 1000),
        "the page prints"
    );
    b.call("Emulation.setEmulatedMedia", json!({"media": ""}))?;

    // One unit: both runs side by side, mean ± std as the API computes them.
    b.click("#run-meta [data-testid=unit-link]")?;
    b.wait_for(
        "the unit's page",
        "document.querySelectorAll('#unit-table tbody tr').length === 9",
        Duration::from_secs(20),
    )?;
    let (_, rep) = rt.block_on(api.get(&format!("/api/units/{serial}/repeatability")))?;
    ensure!(rep["runs"] == json!([first, id]), "{rep}");
    let cells = b.eval(
        "[...document.querySelectorAll('#unit-table td.mean')].map(td => [Number(td.dataset.mean), Number(td.dataset.std)])",
    )?;
    let heads = b.eval("document.querySelectorAll('#unit-table thead th').length")?;
    ensure!(
        heads == json!(1 + 2 + 2), // component, one per run, mean ± std, n
        "two runs side by side: {heads} header cells"
    );
    for (n, cell) in cells.as_array().into_iter().flatten().enumerate() {
        let (i, j) = (n / 3, n % 3);
        let mean = rep["accelerometers"][i]["mean_mm"][j]
            .as_f64()
            .unwrap_or(f64::NAN);
        let std = rep["accelerometers"][i]["std_mm"][j]
            .as_f64()
            .unwrap_or(f64::NAN);
        ensure!(
            (cell[0].as_f64().unwrap_or(f64::NAN) - mean).abs() < 1e-9
                && (cell[1].as_f64().unwrap_or(f64::NAN) - std).abs() < 1e-9,
            "accelerometer {} {}: page {cell}, API mean {mean} std {std}",
            i + 1,
            ["x", "y", "z"][j]
        );
    }
    // Each run's verdict under its column, the trend plot drawn, the (absent) noise runs.
    let unit = b.eval(
        r#"(() => {
      const v = Object.fromEntries([...document.querySelectorAll('[data-testid=unit-verdict]')].map(e => [e.dataset.run, e.textContent]));
      const c = document.querySelector('#unit-trend');
      let inked = 0;
      if (c) { const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; for (let i = 3; i < d.length; i += 4) if (d[i]) inked++; }
      const st = Object.fromEntries([...document.querySelectorAll('[data-testid=unit-station]')].map(e => [e.dataset.run, e.textContent]));
      return { verdicts: v, stations: st, en_none: !!document.querySelector('#unit-en-none'), trend: !!c, inked, noise: (document.querySelector('#unit-noise') || {}).textContent || '' };
    })()"#,
    )?;
    ensure!(
        unit["verdicts"][&id] == "PASS" && unit["verdicts"][&first] == "no criterion",
        "the unit page's verdicts: {unit}"
    );
    ensure!(
        unit["stations"] == rep["run_stations"] && unit["en_none"] == true,
        "each run's station under its column, one station so no En: {unit} {rep}"
    );
    ensure!(
        unit["trend"] == true && unit["inked"].as_u64().unwrap_or(0) > 1000,
        "the trend plot is drawn: {unit}"
    );
    ensure!(
        unit["noise"]
            .as_str()
            .is_some_and(|t| t.contains("No noise run")),
        "{unit}"
    );
    b.screenshot(&artifact("handover-unit.png"))?;

    // History: serial, kind, operator and verdict columns; the filter box.
    b.eval("location.hash = '#/history'")?;
    let row = b.wait_for(
        "the history table",
        &format!(
            "(() => {{ const r = document.querySelector('#history-table tr[data-run=\"{id}\"]'); return r && [...r.cells].map(c => c.textContent); }})()"
        ),
        Duration::from_secs(20),
    )?;
    let cells: Vec<&str> = row
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default();
    ensure!(
        cells.get(2) == Some(&serial)
            && cells.get(3) == Some(&"lever arm")
            && cells.get(4) == Some(&operator)
            && cells.get(8) == Some(&"PASS"),
        "history row {cells:?}"
    );
    let (_, view) = rt.block_on(api.get(&format!("/api/runs/{id}")))?;
    ensure!(
        view["station"].is_string() && cells.get(9).copied() == view["station"].as_str(),
        "the history row names the run's station {}: {cells:?}",
        view["station"]
    );
    b.type_into("#history-filter", "noise")?;
    b.wait_for(
        "no run matching “noise”",
        "!!document.querySelector('#history-none')",
        Duration::from_secs(20),
    )?;
    b.type_into("#history-filter", serial)?;
    b.wait_for(
        "the unit's two runs",
        "document.querySelectorAll('#history-table tbody tr').length === 2",
        Duration::from_secs(20),
    )?;

    // A link to a run that does not exist, followed from this completed run's page:
    // nothing of the run before stays beside "There is no run", its log says so.
    b.eval(&format!("location.hash = '#/runs/{id}'"))?;
    b.wait_for(
        "the run page again",
        "document.querySelector('#run-state').dataset.state === 'completed' && document.querySelector('#run-log li[data-kind]')",
        Duration::from_secs(20),
    )?;
    b.eval("location.hash = '#/runs/999'")?;
    let stale = b.wait_for(
        "the missing run's page",
        r#"(() => { const log = document.querySelector('#run-log').textContent; return document.querySelector('#run-error').textContent.includes('There is no run 999') && log.includes('no run 999') && {
        times: document.querySelector('#run-times').textContent, state: document.querySelector('#run-state').textContent,
        meta_hidden: document.querySelector('#run-meta').hidden, result_hidden: document.querySelector('#result').hidden, log }; })()"#,
        Duration::from_secs(20),
    )?;
    ensure!(
        stale["times"] == ""
            && stale["state"] == ""
            && stale["meta_hidden"] == true
            && stale["result_hidden"] == true,
        "the previous run's dates, badge or result stay beside the missing one: {stale}"
    );
    ensure!(
        !stale["log"]
            .as_str()
            .unwrap_or_default()
            .contains("Loading"),
        "{stale}"
    );
    // The two 404s of the missing run (its body, its log) are the answers expected.
    b.wait_for_error(
        "the missing run's 404",
        |e| e.text.contains("404"),
        Duration::from_secs(10),
    )?;
    b.pump(Duration::from_millis(300))?;
    b.forget_errors(|e| e.text.contains("404") && e.text.contains("/api/runs/999"));
    fail_on_page_errors(b, "at the end")?;
    Ok(())
}
