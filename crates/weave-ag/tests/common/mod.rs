//! Helpers shared by the command-line tests.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Output, Stdio};

/// A fresh, empty temporary directory for one test.
pub fn tmpdir(name: &str) -> PathBuf {
    ag_testkit::scratch_dir(name)
}

/// The weave-ag binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_weave-ag"))
}

/// Run weave-ag with these arguments.
pub fn run(args: &[&str]) -> Output {
    bin().args(args).output().unwrap()
}

/// A server process, killed when dropped.
pub struct Server(pub Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Start weave-ag as a server and read the `lines` it prints before serving.
pub fn start(args: &[&str], lines: usize) -> (Server, Vec<String>) {
    let mut child = bin().args(args).stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn().unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let got = (0..lines)
        .map(|_| {
            let mut l = String::new();
            out.read_line(&mut l).unwrap();
            l.trim().to_string()
        })
        .collect();
    (Server(child), got)
}

/// POST `body` to the service at `base`: the status and the JSON answer.
pub fn post(base: &str, path: &str, body: &str) -> (u16, serde_json::Value) {
    match ureq::post(&format!("{base}{path}")).send_string(body) {
        Ok(r) => (r.status(), r.into_json::<serde_json::Value>().unwrap()),
        Err(ureq::Error::Status(c, r)) => (c, r.into_json::<serde_json::Value>().unwrap()),
        Err(e) => panic!("{path}: {e}"),
    }
}

/// Poll the service's status until the OB in hand has an outcome (within `secs`); that status.
pub fn wait_outcome(base: &str, secs: u64) -> serde_json::Value {
    let t0 = std::time::Instant::now();
    loop {
        let s: serde_json::Value = ureq::get(&format!("{base}/api/v1/status")).call().unwrap().into_json().unwrap();
        if s["outcome"].is_object() {
            return s;
        }
        assert!(t0.elapsed() < std::time::Duration::from_secs(secs), "the OB did not end: {s}");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}
