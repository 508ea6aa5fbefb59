//! Debian's Chromium, headless and off the network, driven over the DevTools protocol.
//!
//! A small client of our own (the protocol is JSON over one WebSocket; this needs `navigate`,
//! `evaluate`, screenshots and the console): `chromiumoxide` would bring an async runtime and
//! about eighty crates into the test build, for the same four calls.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::{free_port, scratch_dir};

/// Where Debian puts it (`apt-get install chromium`).
pub const CHROMIUM: &str = "/usr/bin/chromium";

/// A headless Chromium with its own empty profile; killed when dropped.
pub struct Chromium {
    child: Child,
    port: u16,
    dir: PathBuf,
}

fn http_get(port: u16, path: &str, method: &str) -> Result<String, String> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).map_err(|e| e.to_string())?;
    s.set_read_timeout(Some(Duration::from_secs(10))).ok();
    write!(s, "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n").map_err(|e| e.to_string())?;
    // Chromium keeps the connection open: read the head, then Content-Length bytes.
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i + 4;
        }
        let n = s.read(&mut chunk).map_err(|e| e.to_string())?;
        if n == 0 {
            return Err("closed before the head".into());
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).to_ascii_lowercase();
    let len: usize = head
        .lines()
        .find_map(|l| l.strip_prefix("content-length:").map(|v| v.trim().parse().unwrap_or(0)))
        .unwrap_or(0);
    while buf.len() < head_end + len {
        let n = s.read(&mut chunk).map_err(|e| e.to_string())?;
        if n == 0 {
            break;
        }
        buf.extend_from_slice(&chunk[..n]);
    }
    Ok(String::from_utf8_lossy(&buf[head_end..(head_end + len).min(buf.len())]).to_string())
}

impl Chromium {
    /// Start one (the flags keep it off the network: no background fetches, updates or sync).
    pub fn start(name: &str, width: u32, height: u32) -> Chromium {
        let port = free_port();
        let dir = scratch_dir(&format!("chromium-{name}"));
        let child = Command::new(CHROMIUM)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--disable-extensions",
                "--hide-scrollbars",
                "--remote-debugging-address=127.0.0.1",
            ])
            .arg(format!("--remote-debugging-port={port}"))
            .arg(format!("--user-data-dir={}", dir.display()))
            .arg(format!("--window-size={width},{height}"))
            .arg("about:blank")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("{CHROMIUM}: {e} (the test command installs Debian's chromium)"));
        let c = Chromium { child, port, dir };
        let t0 = Instant::now();
        while http_get(port, "/json/version", "GET").map_or(true, |b| !b.contains("webSocketDebuggerUrl")) {
            assert!(t0.elapsed() < Duration::from_secs(30), "chromium did not answer on port {port}");
            std::thread::sleep(Duration::from_millis(100));
        }
        c
    }

    /// A new tab.
    pub fn page(&self) -> Page {
        let body = http_get(self.port, "/json/new?about:blank", "PUT").expect("a new tab");
        let v: Value = serde_json::from_str(&body).unwrap_or_else(|e| panic!("/json/new: {e}: {body}"));
        let url = v["webSocketDebuggerUrl"].as_str().expect("a debugger URL").to_string();
        let stream = TcpStream::connect(("127.0.0.1", self.port)).expect("the debugger port");
        stream.set_read_timeout(Some(Duration::from_secs(60))).ok();
        let (ws, _) = tungstenite::client(url, stream).expect("the debugger WebSocket");
        let mut p = Page { ws, next: 0, console_errors: Vec::new(), events: Vec::new() };
        p.call("Runtime.enable", json!({}));
        p.call("Log.enable", json!({}));
        p.call("Page.enable", json!({}));
        p
    }
}

impl Drop for Chromium {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// One tab.
pub struct Page {
    ws: tungstenite::WebSocket<TcpStream>,
    next: u64,
    /// Console errors and uncaught exceptions seen so far.
    pub console_errors: Vec<String>,
    /// Protocol events seen (method names), the last 1000.
    pub events: Vec<String>,
}

impl Page {
    fn note(&mut self, v: &Value) {
        let Some(m) = v["method"].as_str() else { return };
        self.events.push(m.to_string());
        if self.events.len() > 1000 {
            self.events.remove(0);
        }
        match m {
            "Runtime.exceptionThrown" => {
                self.console_errors.push(format!("exception: {}", v["params"]["exceptionDetails"]))
            }
            "Runtime.consoleAPICalled" if v["params"]["type"] == "error" => {
                self.console_errors.push(format!("console.error: {}", v["params"]["args"]))
            }
            "Log.entryAdded" if v["params"]["entry"]["level"] == "error" => {
                self.console_errors.push(format!("log: {}", v["params"]["entry"]["text"]))
            }
            _ => {}
        }
    }

    /// A protocol call; its result (a protocol error panics, naming it).
    pub fn call(&mut self, method: &str, params: Value) -> Value {
        self.next += 1;
        let id = self.next;
        self.ws
            .send(tungstenite::Message::text(json!({"id": id, "method": method, "params": params}).to_string()))
            .expect("sending to chromium");
        loop {
            let msg = self.ws.read().unwrap_or_else(|e| panic!("{method}: {e}"));
            let Ok(text) = msg.to_text() else { continue };
            let v: Value = serde_json::from_str(text).expect("protocol JSON");
            if v["id"].as_u64() == Some(id) {
                if let Some(e) = v.get("error") {
                    panic!("{method}: {e}");
                }
                return v["result"].clone();
            }
            self.note(&v);
        }
    }

    /// Go to `url` and wait until the document there has loaded (asked of the page itself, so
    /// an early or missed load event does not matter).
    pub fn navigate(&mut self, url: &str) {
        self.call("Page.navigate", json!({"url": url}));
        let t0 = Instant::now();
        loop {
            let v = self.eval("[location.href, document.readyState]");
            if v[0].as_str().is_some_and(|h| h.starts_with(url)) && v[1] == "complete" {
                return;
            }
            assert!(t0.elapsed() < Duration::from_secs(120), "{url} did not load within 120 s (last {v})");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Evaluate an expression in the page (promises awaited); its value.
    pub fn eval(&mut self, expr: &str) -> Value {
        let r = self.call("Runtime.evaluate", json!({"expression": expr, "returnByValue": true, "awaitPromise": true}));
        if let Some(e) = r.get("exceptionDetails") {
            panic!("{expr}: {e}");
        }
        r["result"]["value"].clone()
    }

    /// Evaluate until the value is truthy (JavaScript's sense), within `secs`; the value.
    pub fn wait_for(&mut self, what: &str, expr: &str, secs: u64) -> Value {
        let t0 = Instant::now();
        loop {
            let v = self.eval(expr);
            let truthy = !matches!(&v, Value::Null | Value::Bool(false)) && v != json!(0) && v != json!("");
            if truthy {
                return v;
            }
            assert!(t0.elapsed() < Duration::from_secs(secs), "{what}: not within {secs} s (last {v})");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Click the element `selector` (a real mouse event at its centre).
    pub fn click(&mut self, selector: &str) {
        let r = self.eval(&format!(
            "(() => {{ const e = document.querySelector({sel}); if (!e) return null; const b = e.getBoundingClientRect(); return [b.x + b.width / 2, b.y + b.height / 2]; }})()",
            sel = json!(selector)
        ));
        let (x, y) = (r[0].as_f64().unwrap_or_else(|| panic!("no element {selector}")), r[1].as_f64().unwrap());
        for t in ["mousePressed", "mouseReleased"] {
            self.call(
                "Input.dispatchMouseEvent",
                json!({"type": t, "x": x, "y": y, "button": "left", "clickCount": 1}),
            );
        }
    }

    /// A PNG screenshot of the page, written to `path`.
    pub fn screenshot(&mut self, path: &Path) {
        use base64::Engine;
        // The whole page, not only the viewport.
        let size = self.eval("[document.documentElement.scrollWidth, document.documentElement.scrollHeight]");
        let clip = json!({"x": 0, "y": 0, "width": size[0], "height": size[1], "scale": 1});
        let r =
            self.call("Page.captureScreenshot", json!({"format": "png", "captureBeyondViewport": true, "clip": clip}));
        let bytes =
            base64::engine::general_purpose::STANDARD.decode(r["data"].as_str().expect("image data")).expect("base64");
        std::fs::write(path, bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }
}
