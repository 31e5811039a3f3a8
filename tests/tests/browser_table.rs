//! The table panel in a real browser (headless Chromium over the DevTools protocol, as
//! `browser.rs`), on a station whose built-in table is rewired by `--table-geometry`
//! (outer = controller axis 3): the wiring shown; move an axis from its angle field;
//! Spin asks first (Cancel spins nothing, Spin spins); Esc stops the table; Park; the
//! STOP button stays in view wherever the page is scrolled; controls disabled with the
//! reason during a run, and the header STOP aborting that run; disabled again, saying
//! why, when the table's link drops. Also: the new-run duration says it is the time on
//! real hardware; the IMU's live gyro rate and temperature are shown.
//!
//! No dialog hides STOP: with an axis spinning and the Spin confirmation open, a real
//! click on the header STOP stops the table, and so does Esc pressed inside the Spin or
//! the Abort confirmation (aborting the run). The axes show live (the angle changes
//! several times a second while spinning) with a header banner while anything moves.

use std::time::Duration;

use anyhow::{Context, Result, bail, ensure};
use serde_json::json;
use station_tests::browser::{self, Chromium, fail_on_page_errors};
use station_tests::{InProcess, artifact, short_plan};

const T: Duration = Duration::from_secs(30);

#[test]
fn technician_moves_spins_stops_and_parks_the_table_from_the_page() -> Result<()> {
    browser::chromium_path()?;
    let dir = tempfile::tempdir()?;
    let geo = dir.path().join("geometry.toml");
    std::fs::write(
        &geo,
        "[outer]\ncontroller_axis = 3\n[inner]\ncontroller_axis = 1\nzero_offset_deg = 10\n",
    )?;
    let rt = tokio::runtime::Runtime::new()?;
    let station = rt.block_on(InProcess::start(&[
        "--table-geometry",
        geo.to_str().context("path")?,
        "--park-deg",
        "0,5,0",
    ]))?;
    let outcome = (|| {
        let mut b = Chromium::launch(1366, 800)?;
        let r = drive(&mut b, &station, &rt);
        if r.is_err() {
            let _ = b.screenshot(&artifact("browser-table-failure.png"));
            eprintln!("chromium stderr (tail):\n{}", b.stderr_tail());
        }
        r
    })();
    rt.block_on(station.shutdown());
    outcome
}

fn text(b: &mut Chromium, sel: &str) -> Result<String> {
    let s = serde_json::to_string(sel)?;
    Ok(b.eval(&format!(
        "(document.querySelector({s}) || {{}}).textContent || ''"
    ))?
    .as_str()
    .unwrap_or_default()
    .to_string())
}

fn drive(b: &mut Chromium, st: &InProcess, rt: &tokio::runtime::Runtime) -> Result<()> {
    b.navigate(&format!("{}/", st.base))?;
    b.wait_for(
        "the page's script to start",
        "document.body && document.body.dataset.ready === 'true'",
        T,
    )?;
    b.wait_for(
        "the table panel's live angles",
        "/\\d/.test(document.querySelector('[data-testid=table-axis-3-angle]').textContent)",
        T,
    )?;
    // The wiring in force, and which controller axis is which.
    let outer = text(b, "#table-geometry dd[data-role=outer]")?;
    ensure!(outer.contains("controller axis 3"), "wiring shown: {outer}");
    let inner = text(b, "#table-geometry dd[data-role=inner]")?;
    ensure!(
        inner.contains("zero 10.000°"),
        "inner zero offset shown: {inner}"
    );
    ensure!(
        text(b, "#axis-3-role")?.contains("outer"),
        "axis 3 labelled outer"
    );
    ensure!(
        text(b, ".hint")?.contains("Esc") || text(b, "#table-panel .hint")?.contains("Esc"),
        "the Esc shortcut is documented on the page"
    );

    // The new-run form says what its duration is.
    let note = b.wait_for(
        "the duration note",
        "(document.querySelector('[data-testid=duration-note]') || {}).textContent",
        T,
    )?;
    ensure!(
        note.as_str()
            .is_some_and(|n| n.contains("real hardware") && n.contains("simulator")),
        "{note}"
    );
    // Live gyro rate and temperature beside the accelerations.
    b.wait_for(
        "live gyro and temperature",
        "/°C/.test((document.querySelector('#imu-live-temp') || {}).textContent || '') && !!document.querySelector('#imu-live-gyro')",
        T,
    )?;

    // Move axis 2 from its field.
    b.type_into("#axis-2-deg", "25")?;
    b.click("#axis-2-move")?;
    b.wait_for(
        "axis 2 at 25°",
        "document.querySelector('[data-testid=table-axis-2-angle]').textContent.startsWith('25.000')",
        T,
    )?;

    // Spin asks first: Cancel spins nothing.
    b.type_into("#axis-3-dps", "15")?;
    b.click("#axis-3-spin")?;
    b.wait_for(
        "the spin confirmation",
        "document.querySelector('#spin-dialog').open",
        T,
    )?;
    let what = text(b, "#spin-what")?;
    ensure!(what.contains("axis 3") && what.contains("15.00"), "{what}");
    b.click("#spin-cancel")?;
    b.wait_for(
        "the spin cancelled",
        "!document.querySelector('#spin-dialog').open && document.querySelector('#table-status').textContent.includes('cancelled')",
        T,
    )?;
    b.pump(Duration::from_millis(1500))?;
    let rate = rt.block_on(st.api().get("/api/station"))?.1["table"]["axes"][2]["rate_dps"].clone();
    ensure!(rate == json!(0.0), "Cancel must not spin: {rate}");
    // Spin confirmed.
    b.click("#axis-3-spin")?;
    b.wait_for(
        "the spin confirmation",
        "document.querySelector('#spin-dialog').open",
        T,
    )?;
    b.click("#spin-confirm")?;
    b.wait_for(
        "axis 3 at 15 °/s",
        "document.querySelector('[data-testid=table-axis-3-rate]').textContent === '15.00 °/s'",
        T,
    )?;
    // The STOP button is in view with the page scrolled to its end.
    let in_view = b.eval(
        "(() => { window.scrollTo(0, document.body.scrollHeight); const r = document.querySelector('#table-stop-all').getBoundingClientRect(); return r.top >= 0 && r.bottom <= innerHeight && r.height >= 44; })()",
    )?;
    ensure!(
        in_view == json!(true),
        "STOP not in view when scrolled down"
    );
    // Esc stops the table.
    b.press_key("body", "Escape")?;
    b.wait_for(
        "axis 3 stopped by Esc",
        "document.querySelector('[data-testid=table-axis-3-rate]').textContent === '0.00 °/s'",
        T,
    )?;

    // Park: every axis to --park-deg.
    b.click("#table-park")?;
    b.wait_for(
        "parked",
        "document.querySelector('[data-testid=table-axis-2-angle]').textContent.startsWith('5.000') && document.querySelector('[data-testid=table-axis-3-angle]').textContent.startsWith('0.000')",
        T,
    )?;
    b.screenshot(&artifact("browser-table.png"))?;

    // During a run: controls disabled with the reason; the header STOP aborts the run.
    let id = rt.block_on(st.api().start_run(&json!({"plan": short_plan()})))?;
    let reason = b.wait_for(
        "the controls disabled during the run",
        "(() => { const n = document.querySelector('#table-disabled'); return !n.hidden && document.querySelector('#axis-2-move').disabled && n.textContent; })()",
        T,
    )?;
    ensure!(
        reason
            .as_str()
            .is_some_and(|r| r.contains(&format!("run {id}"))),
        "{reason}"
    );
    b.click("#table-stop-all")?;
    let run = rt.block_on(st.api().wait_end(&id, Duration::from_secs(60)))?;
    ensure!(run["state"] == "aborted", "STOP aborts the run: {run}");
    // The run page shows the run's event log, the abort among it.
    b.eval(&format!("location.hash = '#/runs/{id}'"))?;
    let log = b.wait_for(
        "the run's event log",
        "(() => { const l = document.querySelector('#run-log'); return l && l.querySelector('li[data-kind=stop]') && l.textContent; })()",
        T,
    )?;
    ensure!(
        log.as_str()
            .is_some_and(|l| l.contains("aborted") && l.contains("started")),
        "{log}"
    );
    b.wait_for(
        "the controls enabled again",
        "!document.querySelector('#axis-2-move').disabled",
        T,
    )?;

    // The link drops: disabled, saying so.
    st.faults.drop_table_link();
    let reason = b.wait_for(
        "the controls disabled while disconnected",
        "(() => { const n = document.querySelector('#table-disabled'); return !n.hidden && document.querySelector('#axis-1-move').disabled && n.textContent; })()",
        T,
    )?;
    ensure!(
        reason.as_str().is_some_and(|r| r.contains("disconnected")),
        "{reason}"
    );
    fail_on_page_errors(b, "while driving the table panel")
}

/// Every axis at rest, as `GET /api/station` reports it, within `T`.
fn wait_table_at_rest(st: &InProcess, rt: &tokio::runtime::Runtime, what: &str) -> Result<()> {
    let deadline = std::time::Instant::now() + T;
    loop {
        let (_, s) = rt.block_on(st.api().get("/api/station"))?;
        let axes = s["table"]["axes"].as_array().cloned().unwrap_or_default();
        let at_rest = !axes.is_empty()
            && axes
                .iter()
                .all(|a| a["rate_dps"] == json!(0.0) && a["moving"] == json!(false));
        if at_rest {
            return Ok(());
        }
        if std::time::Instant::now() > deadline {
            bail!(
                "{what}: the table is still moving after {T:?}: {}",
                s["table"]
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Spins controller axis `axis` over the API and waits until the station sees it move.
fn spin_over_api(st: &InProcess, rt: &tokio::runtime::Runtime, axis: u8, dps: f64) -> Result<()> {
    let (status, v) = rt.block_on(
        st.api()
            .post("/api/table/rate", Some(&json!({"axis": axis, "dps": dps}))),
    )?;
    ensure!(status == 202, "POST /api/table/rate: {status} {v}");
    let deadline = std::time::Instant::now() + T;
    loop {
        let (_, s) = rt.block_on(st.api().get("/api/station"))?;
        let r = &s["table"]["axes"][usize::from(axis) - 1]["rate_dps"];
        if r.as_f64().is_some_and(|r| r.abs() > 1.0) {
            return Ok(());
        }
        if std::time::Instant::now() > deadline {
            bail!("axis {axis} never started spinning: {}", s["table"]);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn stop_and_esc_get_through_the_spin_and_abort_dialogs() -> Result<()> {
    browser::chromium_path()?;
    let rt = tokio::runtime::Runtime::new()?;
    let station = rt.block_on(InProcess::start(&[]))?;
    let outcome = (|| {
        let mut b = Chromium::launch(1366, 800)?;
        let r = stop_through_dialogs(&mut b, &station, &rt);
        if r.is_err() {
            let _ = b.screenshot(&artifact("browser-stop-dialog-failure.png"));
            eprintln!("chromium stderr (tail):\n{}", b.stderr_tail());
        }
        r
    })();
    rt.block_on(station.shutdown());
    outcome
}

fn stop_through_dialogs(
    b: &mut Chromium,
    st: &InProcess,
    rt: &tokio::runtime::Runtime,
) -> Result<()> {
    b.navigate(&format!("{}/", st.base))?;
    b.wait_for(
        "the page's script to start",
        "document.body && document.body.dataset.ready === 'true' && /\\d/.test(document.querySelector('[data-testid=table-axis-1-angle]').textContent)",
        T,
    )?;

    // An axis spinning, the Spin confirmation open for another: the header STOP is
    // what a real mouse press at its centre hits, and it stops the table.
    spin_over_api(st, rt, 1, 60.0)?;
    b.type_into("#axis-3-dps", "20")?;
    b.click("#axis-3-spin")?;
    b.wait_for(
        "the spin confirmation",
        "document.querySelector('#spin-dialog').open",
        T,
    )?;
    let hit = b.eval(
        "(() => { const r = document.querySelector('#table-stop-all').getBoundingClientRect(); const e = document.elementFromPoint(r.left + r.width / 2, r.top + r.height / 2); return !!e && !!e.closest('#table-stop-all'); })()",
    )?;
    ensure!(hit == json!(true), "the Spin dialog covers the header STOP");
    b.click("#table-stop-all")?;
    wait_table_at_rest(st, rt, "STOP clicked with the Spin dialog open")?;
    b.wait_for(
        "the Spin dialog closed by STOP",
        "!document.querySelector('#spin-dialog').open",
        T,
    )?;

    // The spin confirmed by nobody stays undone: the table is still at rest.
    b.pump(Duration::from_millis(300))?;
    wait_table_at_rest(st, rt, "the cancelled spin")?;

    // Esc with the Spin confirmation open (focus inside it): the table stops too.
    spin_over_api(st, rt, 1, 60.0)?;
    b.type_into("#axis-2-dps", "10")?;
    b.click("#axis-2-spin")?;
    b.wait_for(
        "the spin confirmation",
        "document.querySelector('#spin-dialog').open",
        T,
    )?;
    b.press_key("#spin-cancel", "Escape")?;
    wait_table_at_rest(st, rt, "Esc pressed in the Spin dialog")?;
    b.wait_for(
        "the Spin dialog closed by Esc",
        "!document.querySelector('#spin-dialog').open",
        T,
    )?;

    // A run, its Abort confirmation open: Esc aborts the run and closes the dialog.
    let id = rt.block_on(st.api().start_run(&json!({"plan": short_plan()})))?;
    b.eval(&format!("location.hash = '#/runs/{id}'"))?;
    b.wait_for(
        "the Abort button",
        "!document.querySelector('#abort-run').hidden",
        T,
    )?;
    b.click("#abort-run")?;
    b.wait_for(
        "the abort confirmation",
        "document.querySelector('#abort-dialog').open",
        T,
    )?;
    b.press_key("#abort-cancel", "Escape")?;
    let run = rt.block_on(st.api().wait_end(&id, Duration::from_secs(60)))?;
    ensure!(
        run["state"] == "aborted",
        "Esc in the Abort dialog aborts the run: {run}"
    );
    wait_table_at_rest(st, rt, "Esc pressed in the Abort dialog")?;
    b.wait_for(
        "the Abort dialog closed",
        "!document.querySelector('#abort-dialog').open",
        T,
    )?;
    fail_on_page_errors(b, "while stopping through dialogs")
}

#[test]
fn axes_show_live_with_a_header_banner_while_anything_moves() -> Result<()> {
    browser::chromium_path()?;
    let rt = tokio::runtime::Runtime::new()?;
    let station = rt.block_on(InProcess::start(&[]))?;
    let outcome = (|| {
        let mut b = Chromium::launch(1366, 800)?;
        let r = live_display(&mut b, &station, &rt);
        if r.is_err() {
            let _ = b.screenshot(&artifact("browser-live-axes-failure.png"));
            eprintln!("chromium stderr (tail):\n{}", b.stderr_tail());
        }
        r
    })();
    rt.block_on(station.shutdown());
    outcome
}

fn live_display(b: &mut Chromium, st: &InProcess, rt: &tokio::runtime::Runtime) -> Result<()> {
    b.navigate(&format!("{}/", st.base))?;
    b.wait_for(
        "the page's script to start",
        "document.body && document.body.dataset.ready === 'true' && /\\d/.test(document.querySelector('[data-testid=table-axis-1-angle]').textContent)",
        T,
    )?;
    ensure!(
        b.eval("document.querySelector('#motion-banner').hidden")? == json!(true),
        "a banner with the table at rest"
    );
    spin_over_api(st, rt, 1, 90.0)?;
    let banner = b.wait_for(
        "the SPINNING banner",
        "(() => { const e = document.querySelector('#motion-banner'); return !e.hidden && e.textContent.includes('SPINNING axis 1 at 90.0 °/s') && e.textContent; })()",
        T,
    )?;
    eprintln!("banner: {banner}");
    // The angle shown changes several times within one second (the stream's 10 Hz,
    // fewer on a loaded machine; a 1 Hz poll changes it once or twice).
    let changes = b.eval(
        "new Promise((resolve) => { const e = document.querySelector('[data-testid=table-axis-1-angle]'); \
           const seen = new Set([e.textContent]); const o = new MutationObserver(() => seen.add(e.textContent)); \
           o.observe(e, {childList: true, characterData: true, subtree: true}); \
           setTimeout(() => { o.disconnect(); resolve(seen.size); }, 1000); })",
    )?;
    let changes = changes.as_u64().unwrap_or(0);
    eprintln!("distinct axis-1 angles shown within 1 s while spinning: {changes}");
    ensure!(
        changes >= 4,
        "the angle changed {changes} times in a second: not live"
    );
    // The station panel's table follows too, with a fixed number of decimals.
    let angle = text(b, "#station-body [data-testid=axis-1-angle]")?;
    ensure!(
        angle
            .trim_end_matches('°')
            .split_once('.')
            .is_some_and(|(_, d)| d.len() == 3),
        "{angle}"
    );
    b.click("#table-stop-all")?;
    wait_table_at_rest(st, rt, "STOP")?;
    b.wait_for(
        "the banner gone after STOP",
        "document.querySelector('#motion-banner').hidden",
        T,
    )?;
    // A slow move shows MOVING while it lasts.
    let (status, v) = rt.block_on(st.api().post(
        "/api/table/move",
        Some(&json!({"axis": 2, "deg": 80, "vel_dps": 20})),
    ))?;
    ensure!(status == 202, "POST /api/table/move: {status} {v}");
    b.wait_for(
        "the MOVING banner",
        "(() => { const e = document.querySelector('#motion-banner'); return !e.hidden && e.textContent.includes('MOVING axis 2'); })()",
        T,
    )?;
    b.press_key("body", "Escape")?;
    wait_table_at_rest(st, rt, "Esc")?;
    b.wait_for(
        "the banner gone after Esc",
        "document.querySelector('#motion-banner').hidden",
        T,
    )?;
    fail_on_page_errors(b, "while the axes moved")
}
