//! Debian's Firefox ESR, headless, driven over Marionette (Firefox's own remote protocol: JSON
//! messages `len:[0, id, command, params]` on one TCP socket), so the display is checked in a
//! second engine (Gecko) without geckodriver, which Debian does not package.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::{free_port, scratch_dir};

/// Where Debian puts it (`apt-get install firefox-esr`).
pub const FIREFOX: &str = "/usr/bin/firefox-esr";

/// A headless Firefox with its own profile (off the network: no updates, telemetry, safe
/// browsing or captive-portal checks); killed when dropped.
pub struct Firefox {
    child: Child,
    dir: PathBuf,
    conn: TcpStream,
    next: u64,
}

const PREFS: &[(&str, &str)] = &[
    ("browser.shell.checkDefaultBrowser", "false"),
    ("app.update.enabled", "false"),
    ("app.update.auto", "false"),
    ("datareporting.policy.dataSubmissionEnabled", "false"),
    ("datareporting.healthreport.uploadEnabled", "false"),
    ("toolkit.telemetry.enabled", "false"),
    ("network.captive-portal-service.enabled", "false"),
    ("network.connectivity-service.enabled", "false"),
    ("browser.safebrowsing.malware.enabled", "false"),
    ("browser.safebrowsing.phishing.enabled", "false"),
    ("extensions.update.enabled", "false"),
    ("browser.startup.homepage_override.mstone", "\"ignore\""),
];

impl Firefox {
    /// Start one and open a Marionette session.
    pub fn start(name: &str, width: u32, height: u32) -> Firefox {
        let port = free_port();
        let dir = scratch_dir(&format!("firefox-{name}"));
        let mut prefs = format!("user_pref(\"marionette.port\", {port});\n");
        for (k, v) in PREFS {
            prefs.push_str(&format!("user_pref(\"{k}\", {v});\n"));
        }
        std::fs::write(dir.join("user.js"), prefs).expect("the profile");
        let child = Command::new(FIREFOX)
            .args(["--headless", "--marionette", "--no-remote", "--profile"])
            .arg(&dir)
            .arg(format!("--window-size={width},{height}"))
            .arg("about:blank")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("{FIREFOX}: {e} (the test command installs Debian's firefox-esr)"));
        let t0 = Instant::now();
        let conn = loop {
            if let Ok(c) = TcpStream::connect(("127.0.0.1", port)) {
                break c;
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "firefox's Marionette did not answer on port {port}");
            std::thread::sleep(Duration::from_millis(200));
        };
        conn.set_read_timeout(Some(Duration::from_secs(60))).ok();
        let mut f = Firefox { child, dir, conn, next: 0 };
        let hello = f.read();
        assert_eq!(hello["applicationType"], "gecko", "{hello}");
        f.call("WebDriver:NewSession", json!({"capabilities": {}}));
        f
    }

    fn read(&mut self) -> Value {
        let mut len = Vec::new();
        let mut b = [0u8; 1];
        loop {
            self.conn.read_exact(&mut b).expect("marionette");
            if b[0] == b':' {
                break;
            }
            len.push(b[0]);
        }
        let n: usize = String::from_utf8_lossy(&len).parse().expect("a length");
        let mut body = vec![0u8; n];
        self.conn.read_exact(&mut body).expect("marionette");
        serde_json::from_slice(&body).expect("marionette JSON")
    }

    /// A command; its result (an error panics, naming it).
    pub fn call(&mut self, command: &str, params: Value) -> Value {
        self.next += 1;
        let id = self.next;
        let body = json!([0, id, command, params]).to_string();
        write!(self.conn, "{}:{}", body.len(), body).expect("marionette");
        loop {
            let v = self.read();
            if v[0] == 1 && v[1].as_u64() == Some(id) {
                if !v[2].is_null() {
                    panic!("{command}: {}", v[2]);
                }
                return v[3].clone();
            }
        }
    }

    /// Go to `url` (returns once loaded).
    pub fn navigate(&mut self, url: &str) {
        self.call("WebDriver:Navigate", json!({"url": url}));
    }

    /// The value of a JavaScript expression in the page.
    pub fn eval(&mut self, expr: &str) -> Value {
        self.call("WebDriver:ExecuteScript", json!({"script": format!("return ({expr});"), "args": []}))["value"]
            .clone()
    }

    /// Evaluate until truthy, within `secs`.
    pub fn wait_for(&mut self, what: &str, expr: &str, secs: u64) -> Value {
        let t0 = Instant::now();
        loop {
            let v = self.eval(expr);
            if !matches!(&v, Value::Null | Value::Bool(false)) && v != json!(0) && v != json!("") {
                return v;
            }
            assert!(t0.elapsed() < Duration::from_secs(secs), "{what}: not within {secs} s (last {v})");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// A PNG screenshot of the whole page.
    pub fn screenshot(&mut self, path: &Path) {
        use base64::Engine;
        let v = self.call("WebDriver:TakeScreenshot", json!({"full": true}));
        let bytes =
            base64::engine::general_purpose::STANDARD.decode(v["value"].as_str().expect("image data")).expect("base64");
        std::fs::write(path, bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }
}

impl Drop for Firefox {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
