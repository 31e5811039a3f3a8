//! "Design for this unit" in a real browser (headless Chromium over the DevTools
//! protocol, `station_tests::browser`), on a station whose simulated IMU drifts like the issue's
//! tactical MEMS: the technician enters a serial that has no noise run, records one from
//! the page, sees its Allan plot and figures, designs for a budget, sees the designed
//! worst U beside the default plan's and why, and one click puts the plan in the form,
//! whose prediction then uses (and names) the same noise model, the unit's noise run.

use std::time::Duration;

use anyhow::{Result, bail, ensure};
use station_tests::browser::{self, Chromium, fail_on_page_errors};
use station_tests::{InProcess, artifact};
use table_driver::sim::SimConfig;

const WAIT: Duration = Duration::from_secs(30);

fn mems_sim() -> SimConfig {
    let mut cfg = SimConfig::default();
    for a in cfg.imu.accelerometers.iter_mut() {
        a.noise_density_ug_per_sqrt_hz = 35.0;
        a.bias_random_walk_ug_per_sqrt_s = 2.0;
    }
    cfg
}

#[test]
fn technician_records_noise_and_uses_the_designed_plan() -> Result<()> {
    browser::chromium_path()?;
    let rt = tokio::runtime::Runtime::new()?;
    let station = rt.block_on(InProcess::start_with(
        &["--max-rate-dps", "200"],
        mems_sim(),
    ))?;
    let mut b = Chromium::launch(1366, 900)?;
    let res = drive(&mut b, &station);
    if res.is_err() {
        let _ = b.screenshot(&artifact("browser-design-failure.png"));
        eprintln!("chromium stderr (tail):\n{}", b.stderr_tail());
    }
    rt.block_on(station.shutdown());
    res
}

fn drive(b: &mut Chromium, station: &InProcess) -> Result<()> {
    b.navigate(&format!("{}/", station.base))?;
    b.wait_for(
        "the page's script to start",
        "document.body && document.body.dataset.ready === 'true'",
        WAIT,
    )?;
    // A unit without a noise run: the page offers to record one.
    b.type_into("#design-serial", "SN-B12")?;
    b.wait_for(
        "the offer to record a noise run",
        "!document.querySelector('#noise-run-form').hidden && document.querySelector('#design-run').disabled",
        WAIT,
    )?;
    // Chromium logs the unit's 404 (no noise run yet) on its own, after the page has
    // shown the offer: waited for with a deadline, then forgotten (provoked on purpose).
    b.wait_for_error(
        "the unit's noise lookup refused (404)",
        |e| e.text.contains("404") && e.text.contains("/api/units/"),
        WAIT,
    )?;
    b.forget_errors(|e| e.text.contains("404") || e.text.contains("/api/units/"));
    b.type_into("#noise-duration", "60")?;
    b.click("#noise-start")?;
    b.wait_for(
        "the noise run's page",
        "location.hash.startsWith('#/runs/')",
        WAIT,
    )?;
    b.wait_for(
        "the noise run's result with its Allan plot",
        "document.querySelector('#run-state').textContent.includes('completed') && document.querySelectorAll('#noise-accel-table tbody tr').length === 3 && document.querySelector('[data-testid=\"allan-accel\"]')",
        Duration::from_secs(180),
    )?;
    let white = b.eval(
        "[...document.querySelectorAll('#noise-accel-table tbody tr td:first-of-type')].map(td => parseFloat(td.textContent))",
    )?;
    for w in white.as_array().into_iter().flatten() {
        let w = w.as_f64().unwrap_or(f64::NAN);
        ensure!(
            (w / 35.0 - 1.0).abs() < 0.25,
            "white noise shown {w} µg/√Hz, simulated 35"
        );
    }
    // The plot is drawn (on the next animation frame after the result renders): the
    // canvas gets ink. Polled with a deadline, never read once.
    b.wait_for(
        "the Allan plot to be drawn (over 1000 inked pixels)",
        "(() => { const c = document.querySelector('[data-testid=\"allan-accel\"]'); if (!c || !c.width || !c.height) return false; const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n > 1000; })()",
        WAIT,
    )?;
    b.screenshot(&artifact("browser-allan.png"))?;

    // Back to New run: the unit's noise run is found, the design is one click away.
    b.eval("location.hash = '#/new'")?;
    b.type_into("#design-serial", "SN-B12")?;
    b.wait_for(
        "the unit's latest noise run",
        "document.querySelector('#design-noise-link') && !document.querySelector('#design-run').disabled",
        WAIT,
    )?;
    b.type_into("#design-budget", "600")?;
    b.click("#design-run")?;
    b.wait_for(
        "the designed plan beside the default",
        "document.querySelector('#design-worst-u') && document.querySelector('#design-why')",
        WAIT,
    )?;
    let u = |b: &mut Chromium, sel: &str| -> Result<f64> {
        let v = b.eval(&format!(
            "parseFloat(document.querySelector('{sel}').textContent)"
        ))?;
        match v.as_f64() {
            Some(x) if x.is_finite() && x > 0.0 => Ok(x),
            _ => bail!("{sel} shows no figure: {v}"),
        }
    };
    let designed = u(b, "#design-worst-u")?;
    let default = u(b, "#default-worst-u")?;
    ensure!(
        designed < default,
        "designed U {designed} mm not below the default's {default} mm"
    );
    let why = b.eval("document.querySelector('#design-why').textContent")?;
    ensure!(
        why.as_str()
            .is_some_and(|t| t.contains("white noise") && t.contains("Type B")),
        "the page says what limits U: {why}"
    );
    b.click("#design-use")?;
    let rate = b.wait_for(
        "the designed plan in the form and its prediction",
        "(() => { const r = Number(document.querySelector('#rate-dps').value); return document.querySelector('#plan-preset').value === 'custom' && r !== 90 && document.querySelectorAll('#prediction-values td[data-expanded]').length === 9 && r; })()",
        WAIT,
    )?;
    ensure!(
        rate.as_f64().is_some_and(|r| r <= 200.0),
        "rate {rate} within --max-rate-dps"
    );
    // The prediction beside the design uses the same model (the unit's noise run), and
    // both name it; the design's worst U is the prediction's.
    let models = b.wait_for(
        "the prediction with the unit's noise model",
        "(() => { const p = document.querySelector('#prediction-noise'); const d = document.querySelector('#design-noise-used');            return p && d && p.dataset.source === 'noise_run' && [p.dataset.run, d.dataset.source, d.dataset.run, p.textContent]; })()",
        WAIT,
    )?;
    ensure!(
        models[0] == models[2] && models[1] == "noise_run",
        "prediction and design name one noise model: {models}"
    );
    ensure!(
        models[3].as_str().is_some_and(
            |t| t.contains(&format!("noise run {}", models[0].as_str().unwrap_or("?")))
        ),
        "{models}"
    );
    // The prediction of the designed plan follows the design's (it is asked again
    // once the plan lands in the form): wait for it, with a deadline.
    let worst = "Math.max(...[...document.querySelectorAll('#prediction-values td[data-expanded]')].map(td => Number(td.dataset.expanded)))";
    let agrees = b.wait_for(
        "the prediction of the designed plan",
        &format!(
            "(() => {{ const p = {worst}; return Math.abs(p - {designed}) <= 0.05 * {designed} + 1e-3; }})()"
        ),
        WAIT,
    );
    if agrees.is_err() {
        let predicted = b.eval(worst)?;
        bail!("the prediction's worst U {predicted} vs the design's {designed} mm");
    }
    b.screenshot(&artifact("browser-design.png"))?;
    // The look-ups made while the unit had no noise run answer 404 on purpose.
    b.forget_errors(|e| e.text.contains("404") && e.text.contains("/api/units/SN-B12/noise"));
    fail_on_page_errors(b, "while recording noise and designing the plan")
}
