//! A PHD2-compatible guiding server (`serve --phd2 ADDR`): PHD2's event server protocol (TCP,
//! JSON-RPC 2.0, one JSON object per CRLF-terminated line, events and answers on one socket)
//! as a second front end over the same engine as the HTTP API, so that sequencers written for
//! PHD2 (N.I.N.A., Ekos, SGP, Voyager, scripts) drive the AG unchanged.
//!
//! Threads: one accepts connections (at most [`MAX_CLIENTS`]); each client has a reader (its
//! requests, answered through its own queue) and a writer (its queue to its socket, with a
//! write timeout); a pump follows the service's event log and turns each event into PHD2's
//! ([`events::Translator`]); a control thread hands commands to the guide thread and waits for
//! its verdict, so no client waits on the guide thread and none can slow it. A client that
//! stops reading fills its own queue ([`CLIENT_QUEUE`] lines) and is dropped; it never blocks
//! the others or the pump.
//!
//! # How PHD2's words map onto the AG
//! - **Pixels** are LIFU AG detector pixels (0.229 arcsec); for MOS, the MOS AG CCD's pixel
//!   through the 1:1 fibre relay at the plate scale (13 um at 56.7 um/arcsec, 0.229 arcsec).
//!   `get_pixel_scale` gives it.
//! - **States**: preparing and acquiring (and focus runs, fibre calibrations) are `Looping`;
//!   acquired, waiting to guide, is `Selected`; guiding and dithering are `Guiding`, or
//!   `LostLock` from the frame that lost the guide star until one finds it; paused is `Paused`;
//!   anything else `Stopped`. The AG never calibrates guide rates: its astrometry is its
//!   calibration, so it answers as PHD2 does for a calibrated mount (`get_calibrated` true,
//!   `CalibrationComplete` on connection; `clear_calibration` and `recalibrate` change nothing).
//! - **Profiles** are the two AG modes, each with a sample field: 1 "WEAVE LIFU" and 2
//!   "WEAVE MOS". `loop` and `guide` with no OB in flight load the profile's sample OB
//!   (4 x 7200 s; it runs until `stop_capture`) and start it; `loop` then acquires and waits
//!   (`Selected`), `guide` acquires and guides. An OB loaded through the HTTP API is started by
//!   them instead.
//! - **`guide`** answers at once. Settling (PHD2's: `SettleBegin`, a `Settling` per guiding
//!   frame, `SettleDone` with success once the distance has stayed within `pixels` for `time`
//!   seconds, failure after `timeout` seconds) begins when guiding begins (after the
//!   acquisition), or at once when already guiding. Seconds are the AG's clock's (the frames'
//!   times): wall-clock seconds on real devices and at `--speed 1`. An acquisition that fails
//!   ends it with `SettleDone` status 1 naming the failure. `roi` is checked and not used (the
//!   AG picks its guide star from the catalogue).
//! - **`dither`** moves the field as the AG's dither does (LIFU: FLDRA/FLDDEC move and the
//!   guide pixel follows): a random offset of up to `amount` pixels East and North (`raOnly`:
//!   East only), `GuidingDithered` with the shift on the detector in pixels (LIFU, from the
//!   frame's astrometry; MOS, East/North), and settling after the dither.
//! - **Lock position**: the LIFU guide pixel (the MOS lock position is the first guide fibre's
//!   expected centroid on the MOS CCD). `set_lock_position` (exact) while guiding a LIFU OB is a
//!   dither to the pixel asked for; otherwise refused as PHD2 refuses (-32600).
//! - **`GuideStep`**: `dx, dy` the guide star's offset from the guide pixel (LIFU; MOS, the
//!   East/North error); `RADistanceRaw`, `DECDistanceRaw` the AG's East and North error;
//!   `RADistanceGuide`, `DECDistanceGuide` the correction sent (East, North), all in pixels;
//!   `RADuration`, `DECDuration` the correction as a pulse at 7.5 arcsec/s (half sidereal),
//!   with its direction: the WHT takes offsets, not pulses, so these are equivalents;
//!   `StarMass` the guide star's flux (ADU; MOS, the fibres' sum), `SNR`, `HFD` (the FWHM in
//!   pixels: equal for a Gaussian star), `AvgDist` PHD2's running distance (weight 0.3).
//! - **`set_paused`**: with or without `"full"`, the AG takes no further exposure until resumed.
//! - **`set_exposure`** (ms) applies to the following frames of the current phase; a new OB
//!   starts on the AG's own exposure times.
//! - **`set_connected false`** stops the OB in flight and refuses `guide` and `loop` until
//!   `set_connected true`; the device links themselves stay up (the service owns them).
//! - `capture_single_frame` is refused (error 1): the AG takes frames only within an OB.
//! - `shutdown` ends the service, as SIGTERM does.
//!
//! Lines are limited to PHD2's 1024-byte read buffer: a longer one is answered "too big"
//! (-32603) and skipped to its newline (PHD2 drops what has arrived; skipping to the newline
//! resynchronises whatever the timing).

pub mod events;
mod methods;
pub mod rpc;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, Sender, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ag_guide::engine::Command;
use serde_json::Value;

use crate::ob::ObRequest;
use crate::runner::{Control, Inbox, Shared};
use events::{Translator, Units};

/// PHD2's port for its first instance.
pub const DEFAULT_ADDR: &str = "127.0.0.1:4400";
/// Clients at once; one more is closed at once.
pub const MAX_CLIENTS: usize = 128;
/// Lines waiting for one client; a client that lets them pile up is dropped.
pub const CLIENT_QUEUE: usize = 4096;
/// How long a client's socket may refuse to take a line before it is dropped.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(5);

/// A connected client, as the hub sees it.
struct Client {
    id: u64,
    tx: SyncSender<Arc<str>>,
    stream: TcpStream,
}

/// The clients and the translator, under one lock: an event reaches every client in the
/// order made, and a client that connects gets its catch-up events before any later one.
pub(crate) struct Hub {
    pub(crate) tr: Translator,
    clients: Vec<Client>,
    pub(crate) front: methods::Front,
}

impl Hub {
    /// Send events to every client; drop those whose queue is full.
    pub(crate) fn broadcast(&mut self, events: &[Value]) {
        for e in events {
            let line: Arc<str> = format!("{e}\r\n").into();
            self.clients.retain(|c| match c.tx.try_send(line.clone()) {
                Ok(()) => true,
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                    let _ = c.stream.shutdown(std::net::Shutdown::Both);
                    false
                }
            });
        }
    }

    fn send_to(&mut self, id: u64, v: &Value) {
        let line: Arc<str> = format!("{v}\r\n").into();
        if let Some(k) = self.clients.iter().position(|c| c.id == id) {
            if self.clients[k].tx.try_send(line).is_err() {
                let c = self.clients.remove(k);
                let _ = c.stream.shutdown(std::net::Shutdown::Both);
            }
        }
    }
}

/// A command for the guide thread, with what its refusal means.
pub(crate) enum Job {
    /// Load an OB, then start it.
    LoadAndStart(Box<ObRequest>),
    /// Start the OB loaded.
    Start,
    /// An engine command; `settles`: a settling waits on it (its refusal fails the settling).
    Command(Command, bool),
}

/// What the server's threads share.
pub(crate) struct Ctx {
    pub(crate) shared: Arc<Shared>,
    pub(crate) hub: Mutex<Hub>,
    pub(crate) jobs: Mutex<Sender<Job>>,
    pub(crate) inbox: Mutex<Sender<Inbox>>,
    closing: AtomicBool,
    clients: AtomicUsize,
    next_id: AtomicU64,
}

impl Ctx {
    pub(crate) fn hub(&self) -> std::sync::MutexGuard<'_, Hub> {
        self.hub.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub(crate) fn job(&self, j: Job) {
        let _ = self.jobs.lock().unwrap_or_else(|p| p.into_inner()).send(j);
    }
}

/// Why the PHD2 server could not start.
#[derive(Debug, thiserror::Error)]
#[error("PHD2 server: cannot listen on {addr}: {reason}")]
pub struct Phd2Error {
    /// The address asked for.
    pub addr: String,
    /// Why.
    pub reason: String,
}

/// A running PHD2 server.
pub struct Phd2Server {
    /// Where it listens.
    pub addr: SocketAddr,
    ctx: Arc<Ctx>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Phd2Server {
    /// Bind and start the threads. `devices` names the devices in `get_current_equipment`.
    pub(crate) fn start(
        listen: &str,
        shared: Arc<Shared>,
        inbox: Sender<Inbox>,
        devices: &str,
        profile: &ag_astrometry::InstrumentProfile,
    ) -> Result<Phd2Server, Phd2Error> {
        let err = |e: std::io::Error| Phd2Error { addr: listen.to_string(), reason: e.to_string() };
        let listener = TcpListener::bind(listen).map_err(err)?;
        let addr = listener.local_addr().map_err(err)?;
        let units = Units {
            arcsec_per_px: profile.lifu.pixel_scale_arcsec,
            mount: format!("WHT TCS ({devices})"),
            host: hostname(),
            guide_rate_arcsec_s: 7.5,
        };
        let (jobs_tx, jobs_rx) = std::sync::mpsc::channel();
        let ctx = Arc::new(Ctx {
            shared,
            hub: Mutex::new(Hub {
                tr: Translator::new(units),
                clients: Vec::new(),
                front: methods::Front::new(devices),
            }),
            jobs: Mutex::new(jobs_tx),
            inbox: Mutex::new(inbox),
            closing: AtomicBool::new(false),
            clients: AtomicUsize::new(0),
            next_id: AtomicU64::new(1),
        });
        let spawn = |name: &str, f: Box<dyn FnOnce() + Send>| {
            std::thread::Builder::new().name(name.into()).spawn(f).map_err(err)
        };
        let c = ctx.clone();
        let pump = spawn("ag-phd2-pump", Box::new(move || pump(&c)))?;
        let c = ctx.clone();
        let control = spawn("ag-phd2-control", Box::new(move || control(&c, jobs_rx)))?;
        let c = ctx.clone();
        let accept = spawn("ag-phd2-accept", Box::new(move || accept(&c, listener)))?;
        Ok(Phd2Server { addr, ctx, threads: vec![pump, control, accept] })
    }

    /// Stop: no more connections, every client closed, the threads joined.
    pub fn stop(mut self) {
        self.ctx.closing.store(true, Ordering::SeqCst);
        // Wake the accept loop.
        let _ = TcpStream::connect_timeout(&self.addr, Duration::from_secs(1));
        for c in self.ctx.hub().clients.drain(..) {
            let _ = c.stream.shutdown(std::net::Shutdown::Both);
        }
        // The control thread ends when its queue's sender goes.
        let (tx, _) = std::sync::mpsc::channel();
        *self.ctx.jobs.lock().unwrap_or_else(|p| p.into_inner()) = tx;
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "weave-ag".into())
}

/// Follow the event log from now on; every event as PHD2's, to every client.
fn pump(ctx: &Ctx) {
    let mut last = ctx.shared.events.last_seq();
    while !ctx.closing.load(Ordering::SeqCst) {
        let (events, _lost) = ctx.shared.events.since(last, Duration::from_secs(1));
        for e in events {
            last = e.seq;
            let mut hub = ctx.hub();
            let out = hub.tr.on_event(&e.body);
            hub.broadcast(&out);
            if e.body["kind"] == "state_changed" && e.body["to"] == "acquired" && hub.tr.guide_when_acquired {
                hub.tr.guide_when_acquired = false;
                drop(hub);
                ctx.job(Job::Command(Command::StartGuiding, true));
            }
        }
    }
}

/// Hand commands to the guide thread one at a time; a refusal is news to the clients.
fn control(ctx: &Ctx, jobs: Receiver<Job>) {
    let ask = |make: &dyn Fn(crate::runner::Reply) -> Control| -> Result<(), String> {
        let (tx, rx) = std::sync::mpsc::channel();
        ctx.inbox
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .send(Inbox::Control(make(tx)))
            .map_err(|_| "the guide thread has stopped".to_string())?;
        match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(Ok(_)) => Ok(()),
            Ok(Err((why, _))) => Err(why),
            Err(_) => Err("the guide thread did not answer".into()),
        }
    };
    while let Ok(job) = jobs.recv() {
        if ctx.closing.load(Ordering::SeqCst) {
            break;
        }
        let (r, settles) = match job {
            Job::LoadAndStart(ob) => {
                let r = ask(&|tx| Control::Load(ob.clone(), tx)).and_then(|_| ask(&|tx| Control::Start(tx)));
                (r, true)
            }
            Job::Start => (ask(&|tx| Control::Start(tx)), true),
            Job::Command(c, settles) => (ask(&|tx| Control::Command(c.clone(), tx)), settles),
        };
        if let Err(why) = r {
            let mut hub = ctx.hub();
            let out = if settles {
                hub.tr.fail_settle(&why)
            } else {
                vec![events::envelope(
                    "Alert",
                    &hub.tr.units().host.clone(),
                    serde_json::json!({"Msg": why, "Type": "error"}),
                )]
            };
            hub.broadcast(&out);
        }
    }
}

fn accept(ctx: &Arc<Ctx>, listener: TcpListener) {
    for stream in listener.incoming() {
        if ctx.closing.load(Ordering::SeqCst) {
            break;
        }
        let Ok(stream) = stream else { continue };
        if ctx.clients.fetch_add(1, Ordering::SeqCst) >= MAX_CLIENTS {
            ctx.clients.fetch_sub(1, Ordering::SeqCst);
            let _ = stream.shutdown(std::net::Shutdown::Both);
            continue;
        }
        if serve_client(ctx, stream).is_err() {
            ctx.clients.fetch_sub(1, Ordering::SeqCst);
        }
    }
}

/// Register a client (its catch-up events first) and start its reader and writer.
fn serve_client(ctx: &Arc<Ctx>, stream: TcpStream) -> std::io::Result<()> {
    let _ = stream.set_nodelay(true);
    stream.set_write_timeout(Some(WRITE_TIMEOUT))?;
    stream.set_read_timeout(Some(Duration::from_secs(1)))?;
    let id = ctx.next_id.fetch_add(1, Ordering::SeqCst);
    let (tx, rx) = std::sync::mpsc::sync_channel::<Arc<str>>(CLIENT_QUEUE);
    let (write_half, read_half) = (stream.try_clone()?, stream.try_clone()?);
    {
        let mut hub = ctx.hub();
        for e in hub.tr.catch_up() {
            let _ = tx.try_send(format!("{e}\r\n").into());
        }
        hub.clients.push(Client { id, tx, stream });
    }
    let c = ctx.clone();
    std::thread::Builder::new().name(format!("ag-phd2-w{id}")).spawn(move || writer(&c, id, write_half, rx))?;
    let c = ctx.clone();
    std::thread::Builder::new().name(format!("ag-phd2-r{id}")).spawn(move || reader(&c, id, read_half))?;
    Ok(())
}

fn writer(ctx: &Ctx, id: u64, mut stream: TcpStream, rx: Receiver<Arc<str>>) {
    loop {
        match rx.recv_timeout(Duration::from_secs(1)) {
            Ok(line) => {
                if stream.write_all(line.as_bytes()).is_err() {
                    break;
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) if !ctx.closing.load(Ordering::SeqCst) => {}
            Err(_) => break,
        }
    }
    let _ = stream.shutdown(std::net::Shutdown::Both);
    ctx.hub().clients.retain(|c| c.id != id);
}

fn reader(ctx: &Ctx, id: u64, mut stream: TcpStream) {
    let mut lines = rpc::LineReader::default();
    let mut buf = [0u8; 4096];
    while !ctx.closing.load(Ordering::SeqCst) {
        let n = match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => continue,
            Err(_) => break,
        };
        for framed in lines.push(&buf[..n]) {
            match framed {
                rpc::Framed::TooBig => ctx.hub().send_to(id, &rpc::too_big()),
                rpc::Framed::Line(l) if l.trim().is_empty() => {}
                rpc::Framed::Line(l) => methods::handle_line(ctx, id, &l),
            }
        }
        if !ctx.hub().clients.iter().any(|c| c.id == id) {
            break;
        }
    }
    let _ = stream.shutdown(std::net::Shutdown::Both);
    ctx.hub().clients.retain(|c| c.id != id);
    ctx.clients.fetch_sub(1, Ordering::SeqCst);
}
