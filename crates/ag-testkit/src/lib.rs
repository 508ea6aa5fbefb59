//! Real servers for tests, on free loopback ports in temporary directories, stopped when
//! dropped. A server that cannot start fails the test that asked for it (a panic naming why);
//! nothing is skipped. The test command (`scripts/test.sh`) installs the Debian packages.
#![deny(missing_docs)]

pub mod chromium;
pub mod firefox;
pub mod indi;

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A free TCP port on 127.0.0.1 (free when asked; the caller binds it soon after).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("a free port")
}

/// A scratch directory of its own, emptied first.
pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("weave-ag-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    dir
}

/// Debian's `redis-server`, read back with `redis-cli` (an independent client).
pub struct Redis {
    child: Option<Child>,
    /// Its port.
    pub port: u16,
    dir: PathBuf,
}

impl Redis {
    /// Start one (append-only file with fsync always, so a kill keeps what was written).
    pub fn start(name: &str) -> Redis {
        let mut r = Redis { child: None, port: free_port(), dir: scratch_dir(&format!("redis-{name}")) };
        r.spawn();
        r
    }

    /// (Re)start on the same port and directory.
    pub fn spawn(&mut self) {
        let child = Command::new("redis-server")
            .args(["--port", &self.port.to_string(), "--bind", "127.0.0.1", "--dir"])
            .arg(&self.dir)
            .args(["--save", "", "--appendonly", "yes", "--appendfsync", "always", "--daemonize", "no"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("redis-server must be installed (the test command installs Debian's redis-server)");
        self.child = Some(child);
        let t0 = Instant::now();
        while self.cli(&["PING"]).trim() != "PONG" {
            assert!(t0.elapsed() < Duration::from_secs(10), "redis-server did not start on port {}", self.port);
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Kill it (SIGKILL).
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// `redis-cli --raw ARGS...`: its standard output.
    pub fn cli(&self, args: &[&str]) -> String {
        let o = Command::new("redis-cli").args(["-p", &self.port.to_string(), "--raw"]).args(args).output();
        match o {
            Ok(o) => String::from_utf8_lossy(&o.stdout).to_string(),
            Err(e) => panic!("redis-cli: {e}"),
        }
    }

    /// Its URL.
    pub fn url(&self) -> String {
        format!("redis://127.0.0.1:{}/", self.port)
    }

    /// Every entry of a stream as (id, [(field, value)]), read with `redis-cli XRANGE`.
    pub fn stream(&self, key: &str) -> Vec<(String, Vec<(String, String)>)> {
        // --raw prints each entry's id, then its field and value lines. Fields come in pairs,
        // and a field name of the AG's stream (a column name) is never id-shaped (digits-digits),
        // so an id-shaped line where a field name would be begins the next entry.
        let is_id = |s: &str| {
            s.split_once('-').is_some_and(|(a, b)| {
                !a.is_empty() && !b.is_empty() && a.bytes().chain(b.bytes()).all(|c| c.is_ascii_digit())
            })
        };
        let out = self.cli(&["XRANGE", key, "-", "+"]);
        let mut entries: Vec<(String, Vec<(String, String)>)> = Vec::new();
        let mut lines = out.lines().peekable();
        while let Some(id) = lines.next() {
            assert!(is_id(id), "XRANGE {key}: expected an entry id, got {id:?}");
            let mut fields = Vec::new();
            while lines.peek().is_some_and(|l| !is_id(l)) {
                let f = lines.next().unwrap_or_default().to_string();
                let v = lines.next().unwrap_or_default().to_string();
                fields.push((f, v));
            }
            entries.push((id.to_string(), fields));
        }
        entries
    }
}

impl Drop for Redis {
    fn drop(&mut self) {
        self.kill();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
