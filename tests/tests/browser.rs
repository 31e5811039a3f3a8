//! The technician's page in a real browser: headless Chromium (the system's, driven over
//! the DevTools protocol by `station_tests::browser`) against stations on the built-in simulator.
//!
//! - A short run started from the form: prediction and duration before starting, the
//!   single-axis preset accepted with a note of what it observes, a custom blind plan
//!   refused next to the positions unless "accept unobservable directions" is ticked,
//!   an out-of-range rate refused next to the field, progress seen advancing
//!   live, the result table's nine values ± U equal to the API's, plots and downloads,
//!   the history, and the banner when the table's link drops.
//! - With `--api-token`: the page asks for the token once, when a run is started; a
//!   second run is refused in words (409); Abort asks for confirmation, and "Keep running" keeps it running.
//! - A run interrupted by SIGKILL of the station is resumed from the page to its result.
//!
//! Screenshots go to `tests/artifacts/` (`browser-result.png` among them). Any JavaScript
//! exception, console error or failed request the page produces fails a test, except
//! the 4xx replies a test provokes on purpose (each forgotten explicitly).
//! Chromium missing fails the tests with how to install it.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use serde_json::json;
use station_tests::browser::{self, Chromium, fail_on_page_errors};
use station_tests::{
    Api, InProcess, artifact, fresh_db_url, reached_step, short_plan, spawn_station,
};

const WIDTH: u32 = 1366;
const HEIGHT: u32 = 900;

/// What the test reads off the page while the run goes on.
const PAGE_STATE: &str = r#"(() => {
  const cells = [...document.querySelectorAll('#result-table [data-testid="rho-value"]')];
  return {
    hash: location.hash,
    fraction: Number(document.querySelector('#progress').value),
    pct: document.querySelector('#progress-pct').textContent,
    state: document.querySelector('#run-state').dataset.state || '',
    current_step: (document.querySelector('#steps [aria-current="step"]') || {}).textContent || '',
    live_points: (((document.querySelector('#live-plot')._plotSpec || {}).panels || [])[0] || { series: [{ points: [] }] }).series[0].points.length,
    frames: (document.querySelector('#live-counters [data-counter="frames"]') || {}).textContent || '',
    cells: cells.map(c => ({ value: c.dataset.value, expanded: c.dataset.expanded, text: c.textContent })),
    errors: document.querySelector('#errors').textContent,
    run_error: document.querySelector('#run-error').hidden ? '' : document.querySelector('#run-error').textContent,
  };
})()"#;

#[test]
fn technician_runs_a_short_calibration_from_the_page() -> Result<()> {
    // Fails (not skips) when Chromium is missing, saying how to install it.
    browser::chromium_path()?;
    let rt = tokio::runtime::Runtime::new()?;
    let station = rt.block_on(InProcess::start(&[]))?;
    let outcome = drive(&station, &rt);
    rt.block_on(station.shutdown());
    outcome
}

fn drive(station: &InProcess, rt: &tokio::runtime::Runtime) -> Result<()> {
    let mut b = Chromium::launch(WIDTH, HEIGHT)?;
    let res = drive_page(&mut b, station, rt);
    if res.is_err() {
        // A picture of the failure helps more than the message alone.
        let _ = b.screenshot(&artifact("browser-failure.png"));
        eprintln!("chromium stderr (tail):\n{}", b.stderr_tail());
    }
    res
}

fn drive_page(b: &mut Chromium, station: &InProcess, rt: &tokio::runtime::Runtime) -> Result<()> {
    let base = format!("{}/", station.base);
    b.navigate(&base)?;
    b.wait_for(
        "the page's script to start",
        "document.body && document.body.dataset.ready === 'true'",
        Duration::from_secs(20),
    )?;
    b.wait_for(
        "the station panel to show the table's axes",
        "document.querySelectorAll('#axes-table tbody tr[data-axis]').length === 3",
        Duration::from_secs(20),
    )?;
    let identity = b.eval("document.querySelector('#table-identity').textContent")?;
    ensure!(
        identity.as_str().is_some_and(|s| !s.is_empty() && s != "—"),
        "the station panel shows no table identity: {identity}"
    );
    let imu = b.eval("document.querySelector('#imu-format').textContent")?;
    ensure!(
        imu.as_str().is_some_and(|s| s.contains("kvh1750a")),
        "the station panel shows the IMU format: {imu}"
    );

    // The form starts on the default plan: five positions, every component predicted.
    ensure!(
        b.eval("document.querySelector('#plan-preset').value")? == "default",
        "default preset selected"
    );
    ensure!(
        b.eval("document.querySelectorAll('#positions-body tr').length")? == 5,
        "the default plan has five positions"
    );
    let default_duration = b
        .wait_for(
            "the default plan's predicted duration",
            "document.querySelectorAll('#prediction-values td[data-expanded]').length === 9 && document.querySelector('#predicted-duration').textContent",
            Duration::from_secs(20),
        )?
        .to_string();

    // The source's single-axis experiment sees only some lever-arm components: the
    // preset opts in to that, the prediction is accepted and a note next to the
    // positions lists what the plan observes (not an error).
    b.press_key("#plan-preset", "ArrowDown")?;
    ensure!(
        b.eval("document.querySelector('#plan-preset').value")? == "source",
        "ArrowDown selects the source preset"
    );
    let note = b.wait_for(
        "the single-axis plan's note next to the positions",
        "(() => { const n = document.querySelector('#positions-note'); return !n.hidden && document.querySelectorAll('#prediction-values td[data-expanded]').length === 9 && n.textContent; })()",
        Duration::from_secs(20),
    )?;
    ensure!(
        note.as_str().is_some_and(|t| t.contains("observes only")
            && t.contains("accelerometer 1 ρx")
            && t.contains("accelerometer 3 ρz")
            && t.contains("accelerometer 2 along (")),
        "the note lists the observed and blind components: {note}"
    );
    ensure!(
        b.eval("document.querySelector('#positions-error').hidden")? == true,
        "the accepted single-axis plan shows no refusal"
    );
    ensure!(
        b.eval("document.querySelectorAll('#prediction-values td[data-expanded=\"\"]').length")?
            == 7,
        "seven of nine components are predicted not observable"
    );
    ensure!(
        b.eval("document.querySelectorAll('#positions-body tr').length")? == 1,
        "one position in the source preset"
    );

    // A custom blind plan (the source's printed table) is refused, saying why, next to
    // the positions — until the technician accepts unobservable directions.
    let printed = [(0, 0), (45, 0), (45, 45), (-45, 0), (-45, -45)];
    for _ in 1..printed.len() {
        b.click("#add-position")?;
    }
    for (k, (g, be)) in printed.iter().enumerate() {
        b.type_into(&format!("#pos-{}-gamma", k + 1), &g.to_string())?;
        b.type_into(&format!("#pos-{}-beta", k + 1), &be.to_string())?;
    }
    ensure!(
        b.eval("document.querySelector('#plan-preset').value")? == "custom",
        "edited positions make the plan custom"
    );
    let refusal = b.wait_for(
        "the blind custom plan's refusal next to the positions",
        "(() => { const e = document.querySelector('#positions-error'); return document.querySelectorAll('#positions-body tr').length === 5 && !e.hidden && e.textContent; })()",
        Duration::from_secs(20),
    )?;
    ensure!(
        refusal
            .as_str()
            .is_some_and(|t| t.contains("cannot observe") && t.contains("accelerometer")),
        "the refusal names the blind accelerometer and direction: {refusal}"
    );
    ensure!(
        b.eval("document.querySelector('#positions-note').hidden")? == true,
        "a refused plan shows no note"
    );
    b.click("#allow-unobservable")?;
    b.wait_for(
        "the custom blind plan accepted with the checkbox",
        "(() => { const n = document.querySelector('#positions-note'); return document.querySelector('#positions-error').hidden && !n.hidden && n.textContent.includes('accelerometer 1 along ('); })()",
        Duration::from_secs(20),
    )?;
    // Chromium logs the refused request (422) itself; that one was provoked on purpose.
    let refused_predict = |e: &browser::PageError| {
        e.kind == "browser log error"
            && e.text.contains("422")
            && e.text.contains("/api/plan/predict")
    };
    b.wait_for_error(
        "the refused prediction (422)",
        refused_predict,
        Duration::from_secs(10),
    )?;
    b.forget_errors(refused_predict);
    b.click("#reset-form")?;
    b.wait_for(
        "the default plan's prediction again",
        "document.querySelector('#plan-preset').value === 'default' && !document.querySelector('#allow-unobservable').checked && document.querySelector('#positions-error').hidden && document.querySelector('#positions-note').hidden && document.querySelectorAll('#prediction-values td[data-expanded]:not([data-expanded=\"\"])').length === 9",
        Duration::from_secs(20),
    )?;
    fail_on_page_errors(b, "while choosing presets")?;

    // A rate beyond the station's limit is refused next to the rate field.
    b.type_into("#rate-dps", "5000")?;
    let rate_error = b.wait_for(
        "the refusal of the rate next to its field",
        "(() => { const e = document.querySelector('#rate-dps-error'); return e && !e.hidden && e.textContent; })()",
        Duration::from_secs(20),
    )?;
    ensure!(
        rate_error.as_str().is_some_and(|t| t.contains("rate_dps")),
        "the rate's refusal names the field: {rate_error}"
    );
    ensure!(
        b.eval("document.querySelector('#rate-dps').getAttribute('aria-invalid')")? == "true",
        "the refused rate is marked invalid"
    );
    b.type_into("#rate-dps", "180")?;
    b.wait_for(
        "the prediction at 180 °/s",
        "document.querySelector('#rate-dps-error').hidden && document.querySelectorAll('#prediction-values td[data-expanded]').length === 9",
        Duration::from_secs(20),
    )?;
    b.forget_errors(|e| {
        e.kind == "browser log error"
            && e.text.contains("422")
            && e.text.contains("/api/plan/predict")
    });

    // A short run: 2 s dwell, 1 s settle, 8 revolutions at 180 °/s.
    b.type_into("#run-label", "browser test unit")?;
    b.type_into("#dwell-s", "2")?;
    b.type_into("#settle-s", "1")?;
    b.type_into("#revolutions", "8")?;
    b.type_into("#rate-dps", "180")?;
    let short_duration = b
        .wait_for(
            "the prediction for the short plan",
            &format!(
                "(() => {{ const d = document.querySelector('#predicted-duration').textContent; \
                   const ok = [...document.querySelectorAll('#prediction-values td[data-expanded]')].filter(td => Number(td.dataset.expanded) > 0).length === 9; \
                   return ok && d !== {default_duration} && !d.startsWith('—') ? d : ''; }})()"
            ),
            Duration::from_secs(20),
        )?
        .to_string();
    eprintln!("predicted duration: default plan {default_duration}, short plan {short_duration}");
    fail_on_page_errors(b, "while filling the form")?;
    b.screenshot(&artifact("browser-form.png"))?;

    b.click("#start-run")?;
    let hash = b.wait_for(
        "the page to open the new run",
        "location.hash.startsWith('#/runs/') ? location.hash : ''",
        Duration::from_secs(20),
    )?;
    let id = hash
        .as_str()
        .unwrap_or("")
        .trim_start_matches("#/runs/")
        .to_string();
    ensure!(!id.is_empty(), "no run id in {hash}");

    // Progress must be seen advancing on the page while the run is live.
    let deadline = Instant::now() + Duration::from_secs(240);
    let mut fractions: Vec<f64> = Vec::new();
    let mut current_steps = 0usize;
    let mut live_points = 0u64;
    let mut frames_seen: Vec<String> = Vec::new();
    let mut live_shot = false;
    let final_state = loop {
        let s = b.eval(PAGE_STATE)?;
        let state = s["state"].as_str().unwrap_or("").to_string();
        let f = s["fraction"].as_f64().unwrap_or(f64::NAN);
        if matches!(state.as_str(), "running" | "pending" | "solving")
            && f.is_finite()
            && f > 0.0
            && f < 1.0
        {
            if fractions.last() != Some(&f) {
                fractions.push(f);
            }
            if !s["current_step"].as_str().unwrap_or("").is_empty() {
                current_steps += 1;
            }
            live_points = live_points.max(s["live_points"].as_u64().unwrap_or(0));
            let frames = s["frames"].as_str().unwrap_or("").to_string();
            if !frames.is_empty() && frames_seen.last() != Some(&frames) {
                frames_seen.push(frames);
            }
            if !live_shot && f > 0.3 {
                b.screenshot(&artifact("browser-live.png"))?;
                live_shot = true;
            }
        }
        let cells = s["cells"].as_array().map_or(0, Vec::len);
        if state == "completed" && cells == 9 {
            break s;
        }
        if matches!(state.as_str(), "failed" | "aborted" | "interrupted") {
            bail!("the run ended {state}: {}", s["run_error"]);
        }
        if Instant::now() > deadline {
            bail!("no result on the page after 240 s; last page state {s}");
        }
        fail_on_page_errors(b, "during the run")?;
        b.pump(Duration::from_millis(40))?;
    };
    ensure!(
        fractions.len() >= 2,
        "progress was not seen advancing live: fractions seen while running {fractions:?}"
    );
    ensure!(
        fractions.windows(2).all(|w| w[1] >= w[0]),
        "progress went backwards on the page: {fractions:?}"
    );
    ensure!(
        current_steps > 0,
        "the step list never marked a current step"
    );
    ensure!(
        live_points >= 2,
        "the live accelerometer plot got {live_points} points"
    );
    ensure!(
        frames_seen.len() >= 2,
        "the live IMU frame counter did not advance: {frames_seen:?}"
    );
    eprintln!(
        "progress seen on the page: {} values, {fractions:.3?}",
        fractions.len()
    );

    // Nine values with their expanded uncertainties, as numbers, matching the API.
    let (status, result) = rt.block_on(station.api().get(&format!("/api/runs/{id}/result")))?;
    ensure!(status == 200, "GET result: {status} {result}");
    let cells = final_state["cells"].as_array().context("cells")?;
    for (n, c) in cells.iter().enumerate() {
        let (a, j) = (n / 3, n % 3);
        let value: f64 = c["value"]
            .as_str()
            .unwrap_or("")
            .parse()
            .with_context(|| format!("cell {n} value: {c}"))?;
        let expanded: f64 = c["expanded"]
            .as_str()
            .unwrap_or("")
            .parse()
            .with_context(|| format!("cell {n} uncertainty: {c}"))?;
        let text = c["text"].as_str().unwrap_or("");
        ensure!(
            value.is_finite() && expanded.is_finite() && expanded > 0.0,
            "cell {n}: {c}"
        );
        ensure!(
            text.contains('±') && text.chars().any(|ch| ch.is_ascii_digit()),
            "cell {n} shows no number ± uncertainty: {text:?}"
        );
        let api_value = result["accelerometers"][a]["rho_mm"][j]
            .as_f64()
            .context("rho_mm")?;
        let api_u = result["accelerometers"][a]["expanded_mm"][j]
            .as_f64()
            .context("expanded_mm")?;
        ensure!(
            (value - api_value).abs() <= 1e-9 * api_value.abs().max(1.0)
                && (expanded - api_u).abs() <= 1e-9 * api_u.max(1.0),
            "cell {n} shows {value} ± {expanded}, the API says {api_value} ± {api_u}"
        );
    }
    let budget_rows = b.eval("document.querySelectorAll('#budget tbody tr').length")?;
    ensure!(
        budget_rows.as_u64().unwrap_or(0) > 0,
        "no uncertainty budget shown"
    );
    // The result's plots are drawn on the animation frame after the result renders:
    // polled with a deadline, never read once.
    for canvas in ["#per-rev-plot", "#static-fit-plot", "#live-plot"] {
        b.wait_for(
            &format!("{canvas} to be drawn"),
            &format!(
                "!!document.querySelector('{canvas}') && !!document.querySelector('{canvas}')._plotSpec"
            ),
            Duration::from_secs(20),
        )?;
    }
    let downloads = b.eval("[document.querySelector('#download-result').getAttribute('href'), document.querySelector('#download-samples').getAttribute('href')]")?;
    ensure!(
        downloads[0] == format!("/api/runs/{id}/result").as_str()
            && downloads[1] == format!("/api/runs/{id}/samples.csv").as_str(),
        "download links: {downloads}"
    );
    // The history lists the run as completed.
    b.wait_for(
        "the history to list the run as completed",
        &format!(
            "!!document.querySelector('#history-list li[data-run=\"{id}\"] .state-completed')"
        ),
        Duration::from_secs(15),
    )?;

    // Let plots settle, then keep the picture.
    b.pump(Duration::from_millis(400))?;
    b.screenshot(&artifact("browser-result.png"))?;
    fail_on_page_errors(b, "by the end of the run")?;
    let shown = b.eval("document.querySelector('#errors').textContent")?;
    ensure!(shown == "", "the page shows errors: {shown}");

    // The table's cable is pulled: the page says so in a banner.
    ensure!(
        b.eval("document.querySelector('#device-banner').hidden")? == true,
        "no device banner while both devices are connected"
    );
    station.faults.drop_table_link();
    let banner = b.wait_for(
        "the banner saying the table is disconnected",
        "(() => { const e = document.querySelector('#device-banner'); return !e.hidden && e.textContent; })()",
        Duration::from_secs(20),
    )?;
    ensure!(
        banner
            .as_str()
            .is_some_and(|t| t.contains("table controller") && t.contains("disconnected")),
        "the banner names the disconnected table: {banner}"
    );
    b.screenshot(&artifact("browser-disconnected.png"))?;
    fail_on_page_errors(b, "after the table was disconnected")?;
    Ok(())
}

#[test]
fn technician_with_a_token_is_refused_a_second_run_and_aborts_with_confirmation() -> Result<()> {
    browser::chromium_path()?;
    let rt = tokio::runtime::Runtime::new()?;
    // Real time, so the run is still going while the page is driven; changes need a token.
    let station = rt.block_on(InProcess::start(&[
        "--sim-speed",
        "1",
        "--api-token",
        "lab-secret",
    ]))?;
    let outcome = (|| {
        let mut b = Chromium::launch(WIDTH, HEIGHT)?;
        let res = abort_from_page(&mut b, &station.base);
        if res.is_err() {
            let _ = b.screenshot(&artifact("browser-abort-failure.png"));
        }
        res
    })();
    rt.block_on(station.shutdown());
    outcome
}

fn abort_from_page(b: &mut Chromium, base: &str) -> Result<()> {
    b.navigate(&format!("{base}/"))?;
    b.wait_for(
        "the page's script to start",
        "document.body && document.body.dataset.ready === 'true'",
        Duration::from_secs(20),
    )?;
    // A prediction changes nothing and needs no token.
    b.wait_for(
        "the default plan's prediction",
        "document.querySelectorAll('#prediction-values td[data-expanded]').length === 9",
        Duration::from_secs(20),
    )?;
    b.type_into("#run-label", "to be aborted")?;
    b.press_key("#start-run", "Enter")?;
    // Starting a run needs the bearer token: the page asks for it once, keeps it for the
    // tab and retries.
    b.wait_for(
        "the token dialog",
        "document.querySelector('#token-dialog').open",
        Duration::from_secs(10),
    )?;
    b.type_into("#token-input", "lab-secret")?;
    b.press_key("#token-input", "Enter")?;
    let hash = b.wait_for(
        "the page to open the new run",
        "location.hash.startsWith('#/runs/') ? location.hash : ''",
        Duration::from_secs(20),
    )?;
    let id = hash
        .as_str()
        .unwrap_or("")
        .trim_start_matches("#/runs/")
        .to_string();
    b.wait_for(
        "the run to be running with its Abort button",
        "document.querySelector('#run-state').dataset.state === 'running' && !document.querySelector('#abort-run').hidden",
        Duration::from_secs(20),
    )?;

    // A second run is refused (409) and the page says so in words.
    b.click("#nav-new")?;
    b.wait_for(
        "the form",
        "!document.querySelector('#view-new').hidden",
        Duration::from_secs(5),
    )?;
    // From the keyboard: the live motion banner reflows the header while the table turns.
    // Pressed at once: the prediction the view switch starts (on a timer, slow on a
    // loaded machine) must not wipe the refusal that arrives before it (it did).
    b.press_key("#start-run", "Enter")?;
    let refusal = b.wait_for(
        "the refusal of a second run",
        "(() => { const e = document.querySelector('#form-error'); return !e.hidden && e.textContent; })()",
        Duration::from_secs(20),
    )?;
    // Still shown once the prediction the view started (350 ms debounce) has come back.
    std::thread::sleep(Duration::from_millis(1000));
    b.wait_for(
        "the view's prediction",
        "document.querySelector('#prediction-status').textContent !== 'Computing…'",
        Duration::from_secs(20),
    )?;
    let shown = b.eval("(() => { const e = document.querySelector('#form-error'); return !e.hidden && e.textContent; })()")?;
    ensure!(
        shown == refusal,
        "the refusal stays after the prediction: {shown}"
    );
    ensure!(
        refusal
            .as_str()
            .is_some_and(|t| t.contains(&format!("run {id} is active"))),
        "the form shows why a second run cannot start: {refusal}"
    );
    let banner = b.wait_for(
        "the banner pointing at the active run",
        "document.querySelector('#active-run-banner').hidden ? '' : document.querySelector('#active-run-banner').textContent",
        Duration::from_secs(5),
    )?;
    ensure!(
        banner
            .as_str()
            .is_some_and(|t| t.contains(&format!("Run {id} is active"))),
        "the banner points at the active run: {banner}"
    );
    // Chromium logs the refused requests itself: the first start's 401 before the
    // token was given, and (last) the second run's 409.
    b.wait_for_error(
        "the refused second run (409)",
        |e| e.kind == "browser log error" && e.text.contains("/api/runs") && e.text.contains("409"),
        Duration::from_secs(10),
    )?;
    b.forget_errors(|e| {
        e.kind == "browser log error"
            && e.text.contains("/api/runs")
            && (e.text.contains("409") || e.text.contains("401"))
    });

    // Back to the run: Abort asks first; "Keep running" keeps it running.
    b.click("#active-run-banner a")?;
    b.wait_for(
        "the run view",
        "!document.querySelector('#view-run').hidden && !document.querySelector('#abort-run').hidden",
        Duration::from_secs(10),
    )?;
    b.click("#abort-run")?;
    b.wait_for(
        "the confirmation dialog",
        "document.querySelector('#abort-dialog').open",
        Duration::from_secs(5),
    )?;
    b.click("#abort-cancel")?;
    b.wait_for(
        "the dialog to close",
        "!document.querySelector('#abort-dialog').open",
        Duration::from_secs(5),
    )?;
    b.holds_for(
        "cancelling the dialog leaves the run running",
        "document.querySelector('#run-state').dataset.state === 'running'",
        Duration::from_millis(500),
    )?;
    b.click("#abort-run")?;
    b.wait_for(
        "the confirmation dialog",
        "document.querySelector('#abort-dialog').open",
        Duration::from_secs(5),
    )?;
    b.click("#abort-confirm")?;
    b.wait_for(
        "the run to end aborted",
        "document.querySelector('#run-state').dataset.state === 'aborted' && document.querySelector('#abort-run').hidden",
        Duration::from_secs(30),
    )?;
    ensure!(
        b.eval("document.querySelector('#resume-run').hidden")? == true,
        "an aborted run offers no Resume"
    );
    ensure!(
        b.eval("document.querySelector('#result').hidden")? == true,
        "an aborted run shows no result"
    );
    let samples = b.eval(
        "(() => { const a = document.querySelector('#download-samples'); return a.offsetParent ? a.getAttribute('href') : 'hidden'; })()",
    )?;
    ensure!(
        samples == format!("/api/runs/{id}/samples.csv").as_str(),
        "the logged samples stay downloadable: {samples}"
    );
    b.wait_for(
        "the history to list the run as aborted",
        &format!("!!document.querySelector('#history-list li[data-run=\"{id}\"] .state-aborted')"),
        Duration::from_secs(15),
    )?;
    b.screenshot(&artifact("browser-aborted.png"))?;
    fail_on_page_errors(b, "while aborting")?;
    let shown = b.eval("document.querySelector('#errors').textContent")?;
    ensure!(shown == "", "the page shows errors: {shown}");
    Ok(())
}

#[test]
fn technician_resumes_an_interrupted_run_from_the_page() -> Result<()> {
    browser::chromium_path()?;
    let rt = tokio::runtime::Runtime::new()?;
    let dir = tempfile::tempdir()?;
    let db = fresh_db_url(dir.path());
    let args = ["--listen", "127.0.0.1:0", "--db", &db];
    let station = env!("CARGO_BIN_EXE_station");

    // A run killed (SIGKILL) in its first position is `interrupted` after a restart.
    let (mut first, base) = spawn_station(station, &args)?;
    let id = rt.block_on(async {
        let api = Api::new(base);
        let id = api
            .start_run(&json!({"label": "resumed", "plan": short_plan()}))
            .await?;
        api.wait_run(&id, Duration::from_secs(120), reached_step(2))
            .await?;
        anyhow::Ok(id)
    })?;
    first.0.kill()?;
    first.0.wait()?;
    drop(first);
    let (_second, base) = spawn_station(station, &args)?;

    let mut b = Chromium::launch(WIDTH, HEIGHT)?;
    let res = resume_from_page(&mut b, &base, &id);
    if res.is_err() {
        let _ = b.screenshot(&artifact("browser-resume-failure.png"));
    }
    res
}

fn resume_from_page(b: &mut Chromium, base: &str, id: &str) -> Result<()> {
    // Opened from the history, as a technician would after a power cut.
    b.navigate(&format!("{base}/#/history"))?;
    b.wait_for(
        "the history to list the interrupted run",
        &format!("!!document.querySelector('#history-table tr[data-run=\"{id}\"][data-state=\"interrupted\"]')"),
        Duration::from_secs(20),
    )?;
    b.click(&format!("#history-table tr[data-run=\"{id}\"] a"))?;
    b.wait_for(
        "the interrupted run with its Resume button",
        "document.querySelector('#run-state').dataset.state === 'interrupted' && !document.querySelector('#resume-run').hidden && document.querySelector('#abort-run').hidden",
        Duration::from_secs(20),
    )?;
    // The steps done before the kill are listed done (the list loads after the header).
    b.wait_for(
        "the steps done before the kill, listed done",
        "document.querySelectorAll('#steps .step-done').length >= 2",
        Duration::from_secs(10),
    )?;
    b.click("#resume-run")?;
    b.wait_for(
        "the resumed run to complete with its result",
        "document.querySelector('#run-state').dataset.state === 'completed' && document.querySelectorAll('#result-table [data-testid=\"rho-value\"][data-expanded]').length === 9",
        Duration::from_secs(180),
    )?;
    ensure!(
        b.eval("document.querySelector('#resume-run').hidden")? == true,
        "no Resume on a completed run"
    );
    b.screenshot(&artifact("browser-resumed.png"))?;
    fail_on_page_errors(b, "while resuming")?;
    let shown = b.eval("document.querySelector('#errors').textContent")?;
    ensure!(shown == "", "the page shows errors: {shown}");
    Ok(())
}
