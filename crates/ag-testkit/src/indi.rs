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

    fn fifo(&self) -> PathBuf {
        self.dir.join("indififo")
    }

    /// Tell the server, through its FIFO, to stop a driver (`indi_simulator_ccd`): its devices'
    /// properties are deleted for every client, and it is not restarted.
    pub fn stop_driver(&self, driver: &str) {
        self.control(&format!("stop {driver}"));
    }

    /// Tell the server to start a driver again.
    pub fn start_driver(&self, driver: &str) {
        self.control(&format!("start {driver}"));
    }

    fn control(&self, line: &str) {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new().write(true).open(self.fifo()).expect("indiserver's FIFO");
        writeln!(f, "{line}").expect("writing to indiserver's FIFO");
    }

    /// SIGKILL a driver's process (its latest pid in the server's log), as a crash: the server
    /// deletes its devices' properties and restarts it at once. Whether a pid was found.
    pub fn kill_driver(&self, driver: &str) -> bool {
        let prefix = format!("Driver {driver}: pid=");
        let pid = self
            .log()
            .lines()
            .rev()
            .filter_map(|l| l.split_once(&prefix))
            .find_map(|(_, r)| r.split_whitespace().next().and_then(|p| p.parse::<u32>().ok()));
        match pid {
            Some(p) => Command::new("kill").args(["-KILL", &p.to_string()]).status().is_ok_and(|s| s.success()),
            None => false,
        }
    }

    /// (Re)start on the same port.
    pub fn spawn(&mut self) {
        use std::os::unix::process::CommandExt;
        if !self.fifo().exists() {
            let made = Command::new("mkfifo").arg(self.fifo()).status();
            assert!(made.is_ok_and(|s| s.success()), "mkfifo {}", self.fifo().display());
        }
        let path = match &self.path_dir {
            Some(d) => format!("{}:{}", d.display(), std::env::var("PATH").unwrap_or_default()),
            None => std::env::var("PATH").unwrap_or_default(),
        };
        let log = std::fs::File::create(self.dir.join("indiserver.log")).expect("the server's log file");
        let child = Command::new("indiserver")
            // Its own local (abstract) socket: the default, /tmp/indiserver, is one per machine.
            .args(["-p", &self.port.to_string(), "-v", "-u"])
            .arg(format!("/tmp/weave-ag-indiserver-{}", self.port))
            // Its control FIFO: drivers stopped and started by name (`stop_driver`).
            .arg("-f")
            .arg(self.fifo())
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
