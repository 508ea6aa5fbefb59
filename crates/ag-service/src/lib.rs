//! `weave-ag serve`: the AG as one long-running application. The engine runs on a guide
//! thread, the (simulated) devices on a worker thread, and the control API for a sequencer and
//! operators on a few HTTP worker threads (see [`api::ROUTES`]). Events (state changes, frames,
//! corrections, warnings, command verdicts, the OB's end) are numbered and kept in a bounded log
//! ([`events::EventLog`]); a client that reconnects with its last number gets what it missed.
//!
//! The AG's state is also published on a noticeboard ([`noticeboard`]: Redis, or in-process),
//! under the key schema documented there.
//!
//! A PHD2-compatible event server ([`phd2`]) is a second front end over the same guide thread,
//! for sequencers written for PHD2.
#![deny(missing_docs)]

pub mod api;
pub mod devices;
pub mod events;
pub mod http;
pub mod indi;
pub mod noticeboard;
pub mod ob;
pub mod observatory;
pub mod operations;
pub mod phd2;
pub mod runner;
pub mod web;

use std::net::SocketAddr;
use std::sync::atomic::AtomicUsize;
use std::sync::{Arc, Mutex};

use ag_guide::engine::AgState;

pub use runner::SimSetup;

/// How to run the service.
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    /// Where to listen (loopback unless told otherwise).
    pub listen: String,
    /// The bearer token mutating endpoints need, if any.
    pub token: Option<String>,
    /// The simulated observatory.
    pub sim: SimSetup,
    /// Events kept for clients that reconnect.
    pub event_history: usize,
    /// Telemetry rows kept for `/api/v1/telemetry`.
    pub telemetry_history: usize,
    /// The noticeboard: `redis://HOST:PORT`, or none for the in-process one.
    pub redis: Option<String>,
    /// A PHD2-compatible event server's address (`serve --phd2`), if one is wanted.
    pub phd2: Option<String>,
}

/// A running service.
pub struct Service {
    /// Where it listens.
    pub addr: SocketAddr,
    server: Option<http::Server>,
    inbox: std::sync::mpsc::Sender<runner::Inbox>,
    guide: Option<std::thread::JoinHandle<()>>,
    /// The in-process noticeboard, when no Redis was given.
    pub memory_board: Option<noticeboard::MemoryBoard>,
    /// Where the PHD2-compatible server listens, when one runs.
    pub phd2_addr: Option<SocketAddr>,
    phd2: Option<phd2::Phd2Server>,
    api: Arc<api::Api>,
}

/// Asks a running service to end: the OB in flight is aborted at once (the frame being taken
/// finishes and is recorded, the loop is opened), then the guide thread ends.
#[derive(Clone)]
pub struct ShutdownHandle(std::sync::mpsc::Sender<runner::Inbox>);

impl ShutdownHandle {
    /// Ask.
    pub fn shutdown(&self) {
        let _ = self.0.send(runner::Inbox::Control(runner::Control::Shutdown));
    }
}

/// Why the service could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The address could not be bound.
    #[error("cannot listen on {addr}: {reason}")]
    Listen {
        /// The address asked for.
        addr: String,
        /// Why.
        reason: String,
    },
    /// The threads could not start.
    #[error("{0}")]
    Start(String),
}

impl Service {
    /// Start it: bind, spawn the guide thread, the device worker and the API workers.
    pub fn start(config: ServiceConfig) -> Result<Service, ServiceError> {
        let listen_error =
            |e: std::io::Error| ServiceError::Listen { addr: config.listen.clone(), reason: e.to_string() };
        let listener = std::net::TcpListener::bind(&config.listen).map_err(listen_error)?;
        let (board_tx, board_rx) = std::sync::mpsc::channel();
        let (board, memory_board): (Box<dyn noticeboard::Board>, _) = match &config.redis {
            Some(url) => (Box::new(noticeboard::RedisBoard::new(url).map_err(ServiceError::Start)?), None),
            None => {
                let m = noticeboard::MemoryBoard::default();
                (Box::new(m.clone()), Some(m))
            }
        };
        let events = Arc::new(events::EventLog::new(config.event_history));
        let board_events = events.clone();
        let observatory = Arc::new(Mutex::new(observatory::Observatory::default()));
        let board_observatory = observatory.clone();
        std::thread::Builder::new()
            .name("ag-noticeboard".into())
            .spawn(move || noticeboard::run_board(board, board_rx, board_events, board_observatory))
            .map_err(|e| ServiceError::Start(e.to_string()))?;
        let shared = Arc::new(runner::Shared {
            status: Mutex::new(runner::Status {
                state: runner::ServiceState::Ob(AgState::Idle),
                ob_id: None,
                mode: "LIFU",
                auto_guide: true,
                frames: 0,
                last_frame: None,
                utc: config.sim.start.to_iso(),
                last_seq: 0,
                outcome: None,
                frame_latency_ms: Default::default(),
            }),
            events,
            telemetry: Mutex::new(Default::default()),
            telemetry_capacity: config.telemetry_history,
            board: Mutex::new(board_tx),
            latest_frame: Mutex::new(None),
            operations: Mutex::new(Default::default()),
            observatory,
        });
        let (inbox, guide, profile) = runner::spawn(config.sim.clone(), shared.clone()).map_err(ServiceError::Start)?;
        let api = Arc::new(api::Api {
            shared,
            inbox: Mutex::new(inbox.clone()),
            token: config.token.clone(),
            ws_clients: AtomicUsize::new(0),
            closing: std::sync::atomic::AtomicBool::new(false),
            load_timeout: match config.sim.devices {
                devices::Devices::Indi(_) => crate::indi::LOAD_TIMEOUT,
                _ => std::time::Duration::from_secs(10),
            },
        });
        let phd2 = match &config.phd2 {
            Some(listen) => {
                let devices = match config.sim.devices {
                    devices::Devices::Sim => "simulated",
                    devices::Devices::Remote { .. } => "remote",
                    devices::Devices::Indi(_) => "INDI",
                };
                let started = phd2::Phd2Server::start(listen, api.shared.clone(), inbox.clone(), devices, &profile);
                match started {
                    Ok(p) => Some(p),
                    Err(e) => {
                        let _ = inbox.send(runner::Inbox::Control(runner::Control::Shutdown));
                        return Err(ServiceError::Listen { addr: listen.clone(), reason: e.reason });
                    }
                }
            }
            None => None,
        };
        let phd2_addr = phd2.as_ref().map(|p| p.addr);
        let handler = api.clone();
        let limits = http::Limits { body_bytes: api::MAX_BODY, ..http::Limits::default() };
        let server = match http::Server::serve(listener, limits, move |req| handler.handle(req)) {
            Ok(s) => s,
            Err(e) => {
                let _ = inbox.send(runner::Inbox::Control(runner::Control::Shutdown));
                if let Some(p) = phd2 {
                    p.stop();
                }
                return Err(listen_error(e));
            }
        };
        let addr = server.addr;
        Ok(Service { addr, server: Some(server), inbox, guide: Some(guide), memory_board, phd2_addr, phd2, api })
    }

    /// Stop: the guide thread ends (after the device answer in flight), the server closes, the
    /// noticeboard gets the rows queued for it.
    pub fn stop(mut self) {
        let _ = self.inbox.send(runner::Inbox::Control(runner::Control::Shutdown));
        // Event clients are closed too (within a second), as a process that ends closes them.
        self.api.closing.store(true, std::sync::atomic::Ordering::SeqCst);
        // The listening socket is closed when this returns (the address can be bound again).
        if let Some(s) = self.server.take() {
            s.stop();
        }
        if let Some(p) = self.phd2.take() {
            p.stop();
        }
        if let Some(g) = self.guide.take() {
            let _ = g.join();
        }
        let _ = self.drain_board();
    }

    /// A handle that asks the service to end (from a signal handler's thread, say).
    pub fn shutdown_handle(&self) -> ShutdownHandle {
        ShutdownHandle(self.inbox.clone())
    }

    /// Wait until the guide thread ends (it ends on `Shutdown`), then until the noticeboard has
    /// the telemetry rows queued for it (at most `DRAIN_WAIT`): what is left undelivered.
    pub fn wait(mut self) -> Undelivered {
        if let Some(g) = self.guide.take() {
            let _ = g.join();
        }
        if let Some(p) = self.phd2.take() {
            p.stop();
        }
        self.drain_board()
    }

    /// Ask the board thread to deliver what it holds, and wait for its answer.
    fn drain_board(&self) -> Undelivered {
        let (tx, rx) = std::sync::mpsc::channel();
        let sent =
            self.api.shared.board.lock().unwrap_or_else(|p| p.into_inner()).send(noticeboard::BoardMsg::Drain(tx));
        if sent.is_err() {
            return Undelivered::NoAnswer;
        }
        match rx.recv_timeout(DRAIN_WAIT) {
            Ok(0) => Undelivered::Nothing,
            Ok(n) => Undelivered::Rows(n),
            Err(_) => Undelivered::NoAnswer,
        }
    }
}

/// How long an ending service waits for the noticeboard to take its last rows.
pub const DRAIN_WAIT: std::time::Duration = std::time::Duration::from_secs(10);

/// What an ending service could not hand to the noticeboard (its rows are on disk with `--out`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Undelivered {
    /// Every row delivered.
    Nothing,
    /// These rows are not in the noticeboard's stream (it is down).
    Rows(usize),
    /// The noticeboard did not answer within [`DRAIN_WAIT`].
    NoAnswer,
}
