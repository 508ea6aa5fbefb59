//! Debian's `indiserver` (indi-bin 1.9.9) with INDI's own simulator drivers, on a free loopback
//! port, with a temporary HOME (drivers keep their configuration there) and, when asked, a
//! directory prepended to PATH (for the `gsc` the CCD simulator runs to draw its stars).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::{free_port, scratch_dir};

/// A running indiserver; killed with its drivers when dropped.
pub struct IndiServer {
    child: Option<Child>,
    /// Its port.
    pub port: u16,
    /// Its scratch directory (HOME, the server's log `indiserver.log`).
    pub dir: PathBuf,
    drivers: Vec<String>,
    path_dir: Option<PathBuf>,
}

impl IndiServer {
    /// Start `indiserver` with these drivers (`indi_simulator_ccd`, ...); `path_dir` is put first
    /// on the drivers' PATH.
    pub fn start(name: &str, drivers: &[&str], path_dir: Option<&Path>) -> IndiServer {
        let mut s = IndiServer {
            child: None,
            port: free_port(),
            dir: scratch_dir(&format!("indi-{name}")),
            drivers: drivers.iter().map(|d| d.to_string()).collect(),
            path_dir: path_dir.map(Path::to_path_buf),
        };
        s.spawn();
        s
    }

    /// The address to connect to.
    pub fn addr(&self) -> String {
        format!("127.0.0.1:{}", self.port)
    }

    /// (Re)start on the same port.
    pub fn spawn(&mut self) {
        use std::os::unix::process::CommandExt;
        let path = match &self.path_dir {
            Some(d) => format!("{}:{}", d.display(), std::env::var("PATH").unwrap_or_default()),
            None => std::env::var("PATH").unwrap_or_default(),
        };
        let log = std::fs::File::create(self.dir.join("indiserver.log")).expect("the server's log file");
        let child = Command::new("indiserver")
            // Its own local (abstract) socket: the default, /tmp/indiserver, is one per machine.
            .args(["-p", &self.port.to_string(), "-v", "-u"])
            .arg(format!("/tmp/weave-ag-indiserver-{}", self.port))
            .args(&self.drivers)
            .env("HOME", &self.dir)
            .env("PATH", path)
            .current_dir(&self.dir)
            .stdout(Stdio::null())
            .stderr(log)
            // Its own process group, so the drivers die with it.
            .process_group(0)
            .spawn()
            .expect("indiserver must be installed (the test command installs Debian's indi-bin)");
        self.child = Some(child);
        let t0 = Instant::now();
        while std::net::TcpStream::connect(self.addr()).is_err() {
            assert!(t0.elapsed() < Duration::from_secs(10), "indiserver did not listen on port {}", self.port);
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Kill the server and its drivers (SIGKILL to the process group).
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = Command::new("kill").args(["-KILL", "--", &format!("-{}", c.id())]).status();
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// What the server logged so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("indiserver.log")).unwrap_or_default()
    }
}

impl Drop for IndiServer {
    fn drop(&mut self) {
        self.kill();
    }
}
