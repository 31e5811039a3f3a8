//! A small Chrome DevTools Protocol client for the browser tests: launches the system
//! Chromium headless (never downloads one), attaches to one page over the protocol's
//! WebSocket, sends commands and keeps every JavaScript exception, console error and
//! browser log error the page produces.
//!
//! Written here rather than taken from a crate: the CDP client crates compile the whole
//! generated protocol (minutes on the CI's two cores) for the handful of commands used.

use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use base64::Engine;
use serde_json::{Value, json};
use tungstenite::{Message, WebSocket, stream::MaybeTlsStream};

/// Where Debian installs Chromium; `CHROMIUM` overrides it.
pub const DEFAULT_CHROMIUM: &str = "/usr/bin/chromium";

/// The flags that work as root in a container (no sandbox, no GPU, no network chatter).
const FLAGS: &[&str] = &[
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--disable-dev-shm-usage",
    "--disable-features=Translate,MediaRouter,OptimizationHints",
    "--metrics-recording-only",
    "--password-store=basic",
    "--use-mock-keychain",
    "--hide-scrollbars",
    "--remote-debugging-port=0",
];

/// What the page reported as an error: an uncaught exception, `console.error`, or a
/// browser log entry of level error (failed requests among them).
#[derive(Debug, Clone)]
pub struct PageError {
    pub kind: &'static str,
    pub text: String,
}

pub struct Chromium {
    child: Killed,
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    session: String,
    next_id: u64,
    /// The fresh profile, removed after Chromium exits.
    _profile: tempfile::TempDir,
    stderr: mpsc::Receiver<String>,
    /// Every error the page reported so far, in order.
    pub errors: Vec<PageError>,
}

/// The Chromium binary to drive, or an error saying how to install it.
pub fn chromium_path() -> Result<PathBuf> {
    let path =
        std::env::var_os("CHROMIUM").map_or_else(|| PathBuf::from(DEFAULT_CHROMIUM), PathBuf::from);
    if !path.is_file() {
        bail!(
            "Chromium is not installed at {} (set CHROMIUM to another path): the browser test \
             needs it. Install it with `apt-get install -y chromium` (.ci/run does this).",
            path.display()
        );
    }
    Ok(path)
}

impl Chromium {
    /// Starts a headless Chromium with a fresh profile and a `width`×`height` viewport,
    /// attached to one blank page.
    pub fn launch(width: u32, height: u32) -> Result<Chromium> {
        let exe = chromium_path()?;
        let profile = tempfile::Builder::new()
            .prefix("station-browser-profile-")
            .tempdir()?;
        let mut child = Killed(
            Command::new(&exe)
                .args(FLAGS)
                .arg(format!("--user-data-dir={}", profile.path().display()))
                .arg(format!("--window-size={width},{height}"))
                .arg("about:blank")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .with_context(|| format!("starting {}", exe.display()))?,
        );

        // Chromium prints the browser's WebSocket address on stderr; keep draining it
        // afterwards so it never blocks on a full pipe.
        let (tx, rx) = mpsc::channel();
        let stderr = child.0.stderr.take().context("chromium stderr")?;
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let deadline = Instant::now() + Duration::from_secs(30);
        let mut seen = Vec::new();
        let url = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(line) => {
                    if let Some(u) = line.split("DevTools listening on ").nth(1) {
                        break u.trim().to_string();
                    }
                    seen.push(line);
                }
                Err(_) => {
                    let _ = child.0.kill();
                    let status = child.0.wait().ok();
                    bail!(
                        "Chromium did not announce its DevTools address within 30 s (exit: {status:?}); its stderr:\n{}",
                        seen.join("\n")
                    );
                }
            }
        };
        let (ws, _) =
            tungstenite::connect(url.as_str()).with_context(|| format!("connecting to {url}"))?;
        if let MaybeTlsStream::Plain(s) = ws.get_ref() {
            s.set_read_timeout(Some(Duration::from_millis(50)))?;
            s.set_nodelay(true)?;
        }
        let mut c = Chromium {
            child,
            ws,
            session: String::new(),
            next_id: 0,
            _profile: profile,
            stderr: rx,
            errors: Vec::new(),
        };
        let target = c.call_browser("Target.createTarget", json!({"url": "about:blank"}))?;
        let target_id = target["targetId"]
            .as_str()
            .context("Target.createTarget: no targetId")?
            .to_string();
        let attached = c.call_browser(
            "Target.attachToTarget",
            json!({"targetId": target_id, "flatten": true}),
        )?;
        c.session = attached["sessionId"]
            .as_str()
            .context("Target.attachToTarget: no sessionId")?
            .to_string();
        c.call("Runtime.enable", json!({}))?;
        c.call("Log.enable", json!({}))?;
        c.call("Page.enable", json!({}))?;
        c.call(
            "Emulation.setDeviceMetricsOverride",
            json!({"width": width, "height": height, "deviceScaleFactor": 1, "mobile": false}),
        )?;
        Ok(c)
    }

    fn send(&mut self, method: &str, params: Value, session: Option<&str>) -> Result<u64> {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({"id": id, "method": method, "params": params});
        if let Some(s) = session {
            msg["sessionId"] = s.into();
        }
        self.ws
            .send(Message::text(msg.to_string()))
            .with_context(|| format!("sending {method}"))?;
        Ok(id)
    }

    /// Reads one protocol message if one arrives within the socket's short read
    /// timeout; events are recorded, replies returned.
    fn read_one(&mut self) -> Result<Option<Value>> {
        match self.ws.read() {
            Ok(Message::Text(t)) => {
                let v: Value = serde_json::from_str(t.as_str())
                    .context("a DevTools message that is not JSON")?;
                if v.get("id").is_some() {
                    Ok(Some(v))
                } else {
                    self.record_event(&v);
                    Ok(None)
                }
            }
            Ok(Message::Close(f)) => bail!("Chromium closed the DevTools connection: {f:?}"),
            Ok(_) => Ok(None),
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                Ok(None)
            }
            Err(e) => Err(anyhow!("reading from Chromium: {e}")),
        }
    }

    fn record_event(&mut self, v: &Value) {
        let p = &v["params"];
        match v["method"].as_str().unwrap_or("") {
            "Runtime.exceptionThrown" => {
                let d = &p["exceptionDetails"];
                let desc = d["exception"]["description"]
                    .as_str()
                    .or_else(|| d["text"].as_str())
                    .unwrap_or("?");
                self.errors.push(PageError {
                    kind: "uncaught exception",
                    text: format!(
                        "{desc} at {}:{}",
                        d["url"].as_str().unwrap_or("?"),
                        d["lineNumber"]
                    ),
                });
            }
            "Runtime.consoleAPICalled"
                if matches!(p["type"].as_str(), Some("error" | "assert")) =>
            {
                let args: Vec<String> = p["args"]
                    .as_array()
                    .map(|a| {
                        a.iter()
                            .map(|x| {
                                x["value"]
                                    .as_str()
                                    .map(str::to_string)
                                    .or_else(|| x["description"].as_str().map(str::to_string))
                                    .unwrap_or_else(|| x["value"].to_string())
                            })
                            .collect()
                    })
                    .unwrap_or_default();
                self.errors.push(PageError {
                    kind: "console.error",
                    text: args.join(" "),
                });
            }
            "Log.entryAdded" if p["entry"]["level"].as_str() == Some("error") => {
                let e = &p["entry"];
                self.errors.push(PageError {
                    kind: "browser log error",
                    text: format!(
                        "[{}] {} {}",
                        e["source"].as_str().unwrap_or("?"),
                        e["text"].as_str().unwrap_or("?"),
                        e["url"].as_str().unwrap_or("")
                    ),
                });
            }
            "Inspector.targetCrashed" => self.errors.push(PageError {
                kind: "crash",
                text: "the page's renderer crashed".into(),
            }),
            _ => {}
        }
    }

    fn wait_reply(&mut self, id: u64, method: &str) -> Result<Value> {
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline {
            if let Some(v) = self.read_one()?
                && v["id"].as_u64() == Some(id)
            {
                if let Some(err) = v.get("error") {
                    bail!("{method} failed: {err}");
                }
                return Ok(v["result"].clone());
            }
        }
        bail!("{method}: no reply from Chromium within 30 s")
    }

    fn call_browser(&mut self, method: &str, params: Value) -> Result<Value> {
        let id = self.send(method, params, None)?;
        self.wait_reply(id, method)
    }

    /// Sends a command to the page and waits for its result.
    pub fn call(&mut self, method: &str, params: Value) -> Result<Value> {
        let session = self.session.clone();
        let id = self.send(method, params, Some(&session))?;
        self.wait_reply(id, method)
    }

    /// Reads and records events for `d`.
    pub fn pump(&mut self, d: Duration) -> Result<()> {
        let end = Instant::now() + d;
        while Instant::now() < end {
            if let Some(v) = self.read_one()? {
                bail!("an unexpected DevTools reply: {v}");
            }
        }
        Ok(())
    }

    /// Evaluates `expr` in the page (awaiting a promise) and returns its JSON value.
    pub fn eval(&mut self, expr: &str) -> Result<Value> {
        let r = self.call(
            "Runtime.evaluate",
            json!({"expression": expr, "returnByValue": true, "awaitPromise": true}),
        )?;
        if let Some(ex) = r.get("exceptionDetails") {
            bail!(
                "evaluating `{expr}` threw: {}",
                ex["exception"]["description"]
                    .as_str()
                    .unwrap_or(&ex.to_string())
            );
        }
        Ok(r["result"]["value"].clone())
    }

    pub fn navigate(&mut self, url: &str) -> Result<()> {
        let r = self.call("Page.navigate", json!({"url": url}))?;
        if let Some(e) = r.get("errorText").and_then(Value::as_str) {
            bail!("loading {url}: {e}");
        }
        Ok(())
    }

    /// Polls `expr` every 50 ms until it is truthy; returns its value.
    pub fn wait_for(&mut self, what: &str, expr: &str, timeout: Duration) -> Result<Value> {
        let deadline = Instant::now() + timeout;
        loop {
            let v = self.eval(expr)?;
            if !(v.is_null() || v == json!(false) || v == json!("") || v == json!(0)) {
                return Ok(v);
            }
            if Instant::now() > deadline {
                bail!("timed out after {timeout:?} waiting for {what}");
            }
            self.pump(Duration::from_millis(50))?;
        }
    }

    /// The centre of the element `selector`, scrolled into view, in CSS pixels.
    /// The centre of `selector` after scrolling it into view, once the element under
    /// that point is `selector` itself (or inside it): a banner that appears or a table
    /// that re-renders shifts the layout, and a press at stale coordinates lands elsewhere.
    fn centre(&mut self, selector: &str) -> Result<(f64, f64)> {
        let sel = serde_json::to_string(selector)?;
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let v = self.eval(&format!(
                "(() => {{ const e = document.querySelector({sel}); if (!e) return null; \
                   e.scrollIntoView({{block: 'center', inline: 'center'}}); const r = e.getBoundingClientRect(); \
                   const x = r.left + r.width / 2, y = r.top + r.height / 2; \
                   const hit = document.elementFromPoint(x, y); \
                   return [x, y, r.width * r.height, !!hit && (hit === e || e.contains(hit))]; }})()"
            ))?;
            let a = v
                .as_array()
                .with_context(|| format!("no element matches {selector}"))?;
            let (x, y, area, on_target) = (
                a[0].as_f64().unwrap_or(0.0),
                a[1].as_f64().unwrap_or(0.0),
                a[2].as_f64().unwrap_or(0.0),
                a[3].as_bool().unwrap_or(false),
            );
            if area <= 0.0 {
                bail!("{selector} is not visible (zero size)");
            }
            if on_target {
                return Ok((x, y));
            }
            if Instant::now() > deadline {
                bail!("{selector} stayed covered by another element at its centre for 5 s");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Clicks the element with a real (trusted) mouse press and release.
    pub fn click(&mut self, selector: &str) -> Result<()> {
        let (x, y) = self.centre(selector)?;
        for kind in ["mouseMoved", "mousePressed", "mouseReleased"] {
            self.call(
                "Input.dispatchMouseEvent",
                json!({"type": kind, "x": x, "y": y, "button": "left", "buttons": if kind == "mousePressed" { 1 } else { 0 }, "clickCount": 1}),
            )?;
        }
        Ok(())
    }

    /// Replaces the text of the input `selector` as typing would (focus, select all,
    /// insert): the page sees trusted `input` events.
    pub fn type_into(&mut self, selector: &str, text: &str) -> Result<()> {
        self.click(selector)?;
        let sel = serde_json::to_string(selector)?;
        self.eval(&format!("(() => {{ const e = document.querySelector({sel}); e.focus(); try {{ e.select(); }} catch (_) {{}} return true; }})()"))?;
        // Select-all then Backspace clears even number inputs, whose selection API is off.
        self.call(
            "Input.dispatchKeyEvent",
            json!({"type": "keyDown", "key": "a", "code": "KeyA", "modifiers": 2, "windowsVirtualKeyCode": 65, "commands": ["selectAll"]}),
        )?;
        self.call("Input.dispatchKeyEvent", json!({"type": "keyUp", "key": "a", "code": "KeyA", "modifiers": 2, "windowsVirtualKeyCode": 65}))?;
        self.call("Input.insertText", json!({"text": text}))?;
        Ok(())
    }

    /// Focuses `selector` and presses a named key (`ArrowDown`, `Enter`, `Tab`…) as a
    /// keyboard would.
    pub fn press_key(&mut self, selector: &str, key: &str) -> Result<()> {
        let code = match key {
            "ArrowDown" => 40,
            "ArrowUp" => 38,
            "Enter" => 13,
            "Tab" => 9,
            "Escape" => 27,
            " " => 32,
            other => bail!("press_key: no key code for {other:?}"),
        };
        let sel = serde_json::to_string(selector)?;
        self.eval(&format!("(() => {{ const e = document.querySelector({sel}); if (!e) throw new Error('no ' + {sel}); e.focus(); return true; }})()"))?;
        let text = if key == "Enter" {
            "\r"
        } else if key == " " {
            " "
        } else {
            ""
        };
        let mut down =
            json!({"type": "keyDown", "key": key, "code": key, "windowsVirtualKeyCode": code});
        if !text.is_empty() {
            down["text"] = text.into();
        }
        self.call("Input.dispatchKeyEvent", down)?;
        self.call(
            "Input.dispatchKeyEvent",
            json!({"type": "keyUp", "key": key, "code": key, "windowsVirtualKeyCode": code}),
        )?;
        Ok(())
    }

    /// Waits (reading events) until an error `seen` accepts has been recorded: Chromium
    /// reports a refused request asynchronously, after the page has already shown it.
    pub fn wait_for_error(
        &mut self,
        what: &str,
        seen: impl Fn(&PageError) -> bool,
        timeout: Duration,
    ) -> Result<()> {
        let deadline = Instant::now() + timeout;
        while !self.errors.iter().any(&seen) {
            if Instant::now() > deadline {
                bail!("timed out after {timeout:?} waiting for the browser to report {what}");
            }
            self.pump(Duration::from_millis(20))?;
        }
        Ok(())
    }

    /// Fails unless `expr` stays truthy for the whole of `hold` (checked every 50 ms).
    pub fn holds_for(&mut self, what: &str, expr: &str, hold: Duration) -> Result<()> {
        let end = Instant::now() + hold;
        loop {
            let v = self.eval(expr)?;
            if v.is_null() || v == json!(false) || v == json!("") || v == json!(0) {
                bail!("{what} stopped holding ({expr} gave {v})");
            }
            if Instant::now() > end {
                return Ok(());
            }
            self.pump(Duration::from_millis(50))?;
        }
    }

    /// Forgets the recorded errors `expected` accepts (a 4xx the test provoked on purpose).
    pub fn forget_errors(&mut self, expected: impl Fn(&PageError) -> bool) -> usize {
        let before = self.errors.len();
        self.errors.retain(|e| !expected(e));
        before - self.errors.len()
    }

    /// A PNG of the whole page (beyond the viewport), written to `path`.
    pub fn screenshot(&mut self, path: &Path) -> Result<()> {
        let size = self.eval(
            "[document.documentElement.scrollWidth, document.documentElement.scrollHeight]",
        )?;
        let w = size[0].as_f64().unwrap_or(1366.0);
        let h = size[1].as_f64().unwrap_or(900.0).min(16_000.0);
        let r = self.call(
            "Page.captureScreenshot",
            json!({"format": "png", "captureBeyondViewport": true,
                   "clip": {"x": 0, "y": 0, "width": w, "height": h, "scale": 1}}),
        )?;
        let data = r["data"]
            .as_str()
            .context("Page.captureScreenshot: no data")?;
        let png = base64::engine::general_purpose::STANDARD.decode(data)?;
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        std::fs::write(path, png).with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }

    /// Chromium's own stderr so far (for a failure message).
    pub fn stderr_tail(&self) -> String {
        let lines: Vec<String> = self.stderr.try_iter().collect();
        lines[lines.len().saturating_sub(30)..].join("\n")
    }
}

impl Drop for Chromium {
    fn drop(&mut self) {
        // Ask the browser to close (its helper processes go with it), then kill it if it
        // has not exited within two seconds.
        if self.send("Browser.close", json!({}), None).is_ok() {
            let end = Instant::now() + Duration::from_secs(2);
            while Instant::now() < end && matches!(self.child.0.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        let _ = self.ws.close(None);
    }
}

/// The browser process, killed when dropped (also when `launch` fails half-way).
struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Fails naming every error the page has reported so far (`when`: what the test was
/// doing), so a test never passes over a broken page.
pub fn fail_on_page_errors(b: &Chromium, when: &str) -> Result<()> {
    if !b.errors.is_empty() {
        let list: Vec<String> = b
            .errors
            .iter()
            .map(|e| format!("  {}: {}", e.kind, e.text))
            .collect();
        bail!("the page reported errors {when}:\n{}", list.join("\n"));
    }
    Ok(())
}
