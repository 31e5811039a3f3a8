//! The README's examples run as printed: every `curl` command in README.md that talks
//! to the station, pasted into a shell (only `localhost:8080` replaced by the test
//! station's address, and run 4 of the amendment and retire examples by a short run
//! measured and certified first), succeeds (2xx), in the README's order, on the built-in
//! simulator.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde_json::json;
use station_tests::{Api, InProcess, short_plan};

const RUN_TIMEOUT: Duration = Duration::from_secs(240);

/// The README's `curl … localhost:8080 …` commands: inline (`` `curl …` ``) and in
/// indented blocks (with `\` continuations and quoted bodies over several lines).
fn readme_curls(readme: &str) -> Vec<String> {
    let mut out = Vec::new();
    let lines: Vec<&str> = readme.lines().collect();
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i];
        let t = line.trim_start();
        if line.starts_with("    ") && t.starts_with("curl ") {
            let mut cmd = t.to_string();
            while (cmd.ends_with('\\') || cmd.matches('\'').count() % 2 == 1) && i + 1 < lines.len()
            {
                i += 1;
                cmd.push('\n');
                cmd.push_str(lines[i]);
            }
            out.push(cmd);
        } else {
            let mut rest = line;
            while let Some(start) = rest.find("`curl ") {
                let after = &rest[start + 1..];
                let Some(end) = after.find('`') else { break };
                out.push(after[..end].to_string());
                rest = &after[end + 1..];
            }
        }
        i += 1;
    }
    out.retain(|c| c.contains("localhost:8080"));
    out
}

/// Aborts whatever run is active and waits for it to end.
async fn settle(api: &Api) {
    let (_, runs) = api.get("/api/runs").await.unwrap();
    for r in runs.as_array().unwrap() {
        let id = r["id"].as_str().unwrap();
        if matches!(r["state"].as_str(), Some("pending" | "running" | "solving")) {
            let _ = api.post(&format!("/api/runs/{id}/abort"), None).await;
            api.wait_end(id, RUN_TIMEOUT).await.unwrap();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_curl_in_the_readme_succeeds_as_printed() {
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../README.md"))
            .unwrap();
    let cmds = readme_curls(&readme);
    assert!(cmds.len() >= 10, "the README's curl examples: {cmds:#?}");
    let st = InProcess::start(&[]).await.unwrap();
    let api = st.api();
    let addr = st.base.trim_start_matches("http://").to_string();
    // `curl` with its answer's status on stdout and its body in a file, whatever the
    // command line after it.
    let dir = tempfile::tempdir().unwrap();
    let real_curl = ["/usr/bin/curl", "/bin/curl", "/usr/local/bin/curl"]
        .into_iter()
        .find(|p| Path::new(p).exists())
        .expect("curl is installed (.ci/run installs it)");
    let wrapper = dir.path().join("curl");
    std::fs::write(
        &wrapper,
        format!("#!/bin/sh\nexec {real_curl} -sS -o \"$BODY_FILE\" -w '%{{http_code}}' \"$@\"\n"),
    )
    .unwrap();
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&wrapper, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    let body_file = dir.path().join("body");
    let path = format!(
        "{}:{}",
        dir.path().display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let mut certified: Option<String> = None;
    for cmd in cmds {
        settle(&api).await;
        if cmd.contains("/api/plan/design") && cmd.contains("SN-0042") {
            // The README's step 1 measured the unit's noise first: a short one here.
            let id = api
                .start_run(&json!({"kind": "noise", "duration_s": 30,
                    "unit": {"model": "KVH 1750", "serial": "SN-0042"}, "operator": "J. Doe"}))
                .await
                .unwrap();
            let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
            assert_eq!(run["state"], "completed", "{run}");
        }
        // The README's amendment and retire examples name run 4, the technician's run
        // with an issued certificate: here a short one, measured and issued first.
        let mut line = cmd.replace("localhost:8080", &addr);
        if cmd.contains("/api/runs/4/") {
            if certified.is_none() {
                let id = api
                    .start_run(&json!({"plan": short_plan(),
                        "unit": {"model": "KVH 1750", "serial": "SN-0042"},
                        "operator": "J. Doe"}))
                    .await
                    .unwrap();
                let run = api.wait_end(&id, RUN_TIMEOUT).await.unwrap();
                assert_eq!(run["state"], "completed", "{run}");
                let (status, _) = api
                    .get_text(&format!("/api/runs/{id}/certificate.pdf"))
                    .await
                    .unwrap();
                assert_eq!(status, 200, "the certificate of run {id} is issued");
                certified = Some(id);
            }
            let id = certified.as_deref().unwrap();
            line = line.replace("/api/runs/4/", &format!("/api/runs/{id}/"));
        }
        let out = tokio::task::spawn_blocking({
            let (path, body_file) = (path.clone(), body_file.clone());
            move || {
                Command::new("sh")
                    .arg("-c")
                    .arg(&line)
                    .env("PATH", path)
                    .env("BODY_FILE", body_file)
                    .output()
                    .unwrap()
            }
        })
        .await
        .unwrap();
        let status = String::from_utf8_lossy(&out.stdout).trim().to_string();
        let body = std::fs::read_to_string(&body_file).unwrap_or_default();
        assert!(
            out.status.success() && status.starts_with('2'),
            "README example failed: {cmd}\nstatus {status}: {body}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        eprintln!("{status} {}", cmd.lines().next().unwrap_or_default());
        // Manual commands: let the table finish before the next one.
        if cmd.contains("/api/table/") {
            let deadline = std::time::Instant::now() + Duration::from_secs(60);
            while st
                .monitor
                .gimbal_state()
                .rate_rads
                .iter()
                .any(|r| r.abs() > 1e-9)
                && !cmd.contains("/rate")
            {
                assert!(
                    std::time::Instant::now() < deadline,
                    "{cmd}: the table never settled"
                );
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    }
    settle(&api).await;
    st.shutdown().await;
}
