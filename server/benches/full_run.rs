//! The full default plan (calibration-method.md: 5 positions, 8 azimuths × 60 s,
//! 64 revolutions at 90 °/s) on the built-in simulator at maximum speed, through the
//! whole station (devices, procedure, SQLite logging of every sample, solve): wall time
//! and peak memory (VmHWM); then the time `GET /api/runs/{id}` and `GET
//! /api/runs/{id}/steps` take on that run of millions of samples, through the station's
//! router (service-contract.md: milliseconds for any run size).
//!
//! `cargo bench -p server --bench full_run`

use std::time::{Duration, Instant};

use server::{Config, Station};

fn vm_hwm_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let db = format!("sqlite://{}/station.db", dir.path().display());
    let config = Config::parse_from_env_free(["server", "--db", &db]);
    let station = Station::start(config).await?;
    let state = station.state.clone();
    let t0 = Instant::now();
    let id = state
        .runs
        .start(&state.run_deps(), server::api::CreateRun::default())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let run = loop {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let v = server::api::run_view(&state, id)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if v.state.is_terminal() {
            break v;
        }
    };
    let wall = t0.elapsed().as_secs_f64();
    anyhow::ensure!(
        run.state == server::model::RunState::Completed,
        "run ended {}: {:?}",
        run.state,
        run.error
    );
    let samples = run.samples_logged.unwrap_or(0);
    let truth = station.sim.as_ref().map(|s| s.truth.rho0_mm());
    let result = state.store.result(id).await?;
    let calibration = result
        .as_ref()
        .and_then(|r| r.lever_arm())
        .ok_or_else(|| anyhow::anyhow!("run {id} completed without a lever-arm result"))?;
    println!("full default plan on the built-in simulator (max speed):");
    println!(
        "  wall time {wall:.1} s for {samples} samples ({:.0} samples/s), goal <= 30 s",
        samples as f64 / wall
    );
    if let Some(kib) = vm_hwm_kib() {
        println!("  peak memory (VmHWM) {:.1} MiB", kib as f64 / 1024.0);
    }
    for path in [format!("/api/runs/{id}"), format!("/api/runs/{id}/steps")] {
        let (median, max) = time_get(&state, &path, 50).await?;
        println!(
            "  GET {path}: median {median:.2} ms, max {max:.2} ms over 50 requests ({samples} samples logged)"
        );
    }
    if let Some(truth) = truth {
        for (k, a) in calibration.accelerometers.iter().enumerate() {
            let rho = a.rho0_mm;
            let u = a.expanded_mm.map(|u| u.unwrap_or(f64::NAN));
            println!(
                "  accelerometer {}: error [{:+.4}, {:+.4}, {:+.4}] mm, U [{:.4}, {:.4}, {:.4}] mm",
                k + 1,
                rho[0] - truth[k][0],
                rho[1] - truth[k][1],
                rho[2] - truth[k][2],
                u[0],
                u[1],
                u[2]
            );
        }
    }
    station.stop().await;
    Ok(())
}

/// Median and largest time of `n` GETs of `path` through the station's router.
async fn time_get(state: &server::AppState, path: &str, n: usize) -> anyhow::Result<(f64, f64)> {
    use tower::ServiceExt;
    let app = server::app(state.clone());
    let mut ms = Vec::with_capacity(n);
    for _ in 0..n {
        let req = axum::http::Request::get(path)
            .header("host", "localhost")
            .body(axum::body::Body::empty())?;
        let t = Instant::now();
        let resp = app.clone().oneshot(req).await?;
        anyhow::ensure!(resp.status().is_success(), "GET {path}: {}", resp.status());
        axum::body::to_bytes(resp.into_body(), usize::MAX).await?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    Ok((ms[n / 2], ms[n - 1]))
}
