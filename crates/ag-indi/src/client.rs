//! A client connection: a reader thread keeps every property the server defined, with each
//! update counted, so a caller can send a change and wait, with a timeout, for the property to
//! answer it (Ok, or Alert with the server's message).

use std::collections::{HashMap, VecDeque};
use std::io::{BufReader, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::protocol::{self, Kind, Message, PropState, Value, Vector};
use crate::IndiError;

/// The largest single message the client reads (a 16-bit 4096 x 4096 frame as base64 is 45 MB).
pub const MAX_MESSAGE: usize = 64 << 20;
/// Text messages kept.
const MESSAGES_KEPT: usize = 200;

/// A property as the client holds it, with how many updates it has had.
#[derive(Debug, Clone)]
pub struct Held {
    /// The vector, with every update applied.
    pub vector: Vector,
    /// Updates since it was defined (0 = only defined).
    pub updates: u64,
}

#[derive(Default)]
struct State {
    props: HashMap<(String, String), Held>,
    /// Per device, how many times its properties were all deleted (its driver stopped or
    /// restarted).
    losses: HashMap<String, u64>,
    messages: VecDeque<(Option<String>, String)>,
    closed: Option<IndiError>,
}

struct Inner {
    state: Mutex<State>,
    changed: Condvar,
}

impl Inner {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A connection to an INDI server.
pub struct Client {
    writer: Mutex<TcpStream>,
    inner: Arc<Inner>,
    stream: TcpStream,
}

fn key(device: &str, name: &str) -> (String, String) {
    (device.to_string(), name.to_string())
}

impl Client {
    /// Connect (within `timeout`) and ask for every property.
    pub fn connect(addr: &str, timeout: Duration) -> Result<Client, IndiError> {
        let sock = addr
            .to_socket_addrs()
            .map_err(|e| IndiError::Io(format!("{addr}: {e}")))?
            .next()
            .ok_or_else(|| IndiError::Io(format!("{addr}: no address")))?;
        let stream = TcpStream::connect_timeout(&sock, timeout).map_err(|e| IndiError::Io(format!("{addr}: {e}")))?;
        stream.set_write_timeout(Some(timeout)).map_err(|e| IndiError::Io(e.to_string()))?;
        let _ = stream.set_nodelay(true);
        let reader = stream.try_clone().map_err(|e| IndiError::Io(e.to_string()))?;
        let inner = Arc::new(Inner { state: Mutex::new(State::default()), changed: Condvar::new() });
        let i = inner.clone();
        std::thread::Builder::new()
            .name("ag-indi-reader".into())
            .spawn(move || read_loop(reader, &i))
            .map_err(|e| IndiError::Io(e.to_string()))?;
        let writer = Mutex::new(stream.try_clone().map_err(|e| IndiError::Io(e.to_string()))?);
        let client = Client { writer, inner, stream };
        client.send(&protocol::get_properties(None))?;
        Ok(client)
    }

    /// Send raw protocol text.
    pub fn send(&self, xml: &str) -> Result<(), IndiError> {
        let mut w = self.writer.lock().unwrap_or_else(|p| p.into_inner());
        w.write_all(xml.as_bytes()).and_then(|_| w.flush()).map_err(|e| IndiError::Io(format!("sending: {e}")))
    }

    /// Ask for a device's BLOBs too (`Also`).
    pub fn enable_blobs(&self, device: &str) -> Result<(), IndiError> {
        self.send(&protocol::enable_blob(device, "Also"))
    }

    /// The property as held now.
    pub fn get(&self, device: &str, name: &str) -> Option<Held> {
        self.inner.lock().props.get(&key(device, name)).cloned()
    }

    /// How many updates a property has had, without copying it (a BLOB property holds frames).
    pub fn updates(&self, device: &str, name: &str) -> Option<u64> {
        self.inner.lock().props.get(&key(device, name)).map(|h| h.updates)
    }

    /// The devices the server has defined properties for.
    pub fn devices(&self) -> Vec<String> {
        let mut d: Vec<String> = self.inner.lock().props.keys().map(|(d, _)| d.clone()).collect();
        d.sort();
        d.dedup();
        d
    }

    /// Text messages received (oldest first), at most the last 200.
    pub fn messages(&self) -> Vec<(Option<String>, String)> {
        self.inner.lock().messages.iter().cloned().collect()
    }

    /// How many times the device's driver has gone away (all its properties deleted) since the
    /// connection opened: a device whose count moved has lost whatever state was set on it.
    pub fn losses(&self, device: &str) -> u64 {
        self.inner.lock().losses.get(device).copied().unwrap_or(0)
    }

    /// Whether the device is on the server and connected (its CONNECTION switch on).
    pub fn is_connected(&self, device: &str) -> bool {
        self.get(device, "CONNECTION").and_then(|h| h.vector.switch("CONNECT")) == Some(true)
    }

    /// Wait until the property exists and `ready` holds for it; an Alert, a closed connection,
    /// the property deleted meanwhile (its driver gone) or the timeout is an error naming it.
    pub fn wait_for(
        &self,
        device: &str,
        name: &str,
        timeout: Duration,
        what: &str,
        ready: impl Fn(&Held) -> bool,
    ) -> Result<Held, IndiError> {
        let deadline = Instant::now() + timeout;
        let k = key(device, name);
        let mut st = self.inner.lock();
        let losses = st.losses.get(device).copied().unwrap_or(0);
        loop {
            if let Some(h) = st.props.get(&k) {
                if ready(h) {
                    return Ok(h.clone());
                }
            }
            if st.losses.get(device).copied().unwrap_or(0) != losses {
                return Err(IndiError::Gone(format!("{device}.{name}")));
            }
            if let Some(e) = &st.closed {
                return Err(e.clone());
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(IndiError::Timeout {
                    what: format!("{device}.{name} {what}"),
                    seconds: timeout.as_secs_f64(),
                });
            }
            st = self.inner.changed.wait_timeout(st, left).unwrap_or_else(|p| p.into_inner()).0;
        }
    }

    /// Set elements of a property and wait until the server has answered the change: an update
    /// after it whose state is not Busy. Alert is an error with the server's message.
    pub fn change(
        &self,
        device: &str,
        name: &str,
        elements: &[(&str, Value)],
        timeout: Duration,
    ) -> Result<Vector, IndiError> {
        let before = self.start_change(device, name, elements)?;
        self.finish_change(device, name, before, timeout)
    }

    /// Send a change; the update count to wait past with [`Client::finish_change`].
    pub fn start_change(&self, device: &str, name: &str, elements: &[(&str, Value)]) -> Result<u64, IndiError> {
        let held = self.get(device, name).ok_or_else(|| IndiError::Missing(format!("{device}.{name}")))?;
        for (el, _) in elements {
            if held.vector.get(el).is_none() {
                return Err(IndiError::Missing(format!("{device}.{name}.{el}")));
            }
        }
        self.send(&protocol::new_vector(held.vector.kind, device, name, elements))?;
        Ok(held.updates)
    }

    /// Wait for the answer to a change sent when the property had `before` updates.
    pub fn finish_change(&self, device: &str, name: &str, before: u64, timeout: Duration) -> Result<Vector, IndiError> {
        let h = self.wait_for(device, name, timeout, "to answer", |h| {
            h.updates > before && h.vector.state != Some(PropState::Busy)
        })?;
        if h.vector.state == Some(PropState::Alert) {
            return Err(IndiError::Alert {
                what: format!("{device}.{name}"),
                message: h.vector.message.clone().unwrap_or_default(),
            });
        }
        Ok(h.vector)
    }

    /// Set elements of a property that goes Busy while a motion runs (a slew, an exposure):
    /// wait until it is Busy (within `start_within`), then until it is not. Updates a driver
    /// sends on its own meanwhile (a mount's position every poll) are not taken as the answer.
    pub fn change_through_busy(
        &self,
        device: &str,
        name: &str,
        elements: &[(&str, Value)],
        start_within: Duration,
        timeout: Duration,
    ) -> Result<Vector, IndiError> {
        let before = self.start_change(device, name, elements)?;
        let busy = self.wait_for(device, name, start_within, "to start", |h| {
            h.updates > before && h.vector.state != Some(PropState::Ok) && h.vector.state != Some(PropState::Idle)
        })?;
        if busy.vector.state == Some(PropState::Alert) {
            return Err(IndiError::Alert {
                what: format!("{device}.{name}"),
                message: busy.vector.message.clone().unwrap_or_default(),
            });
        }
        self.finish_change(device, name, busy.updates, timeout)
    }

    /// Switch a device's CONNECTION on (waiting until it is), as a client does first.
    pub fn connect_device(&self, device: &str, timeout: Duration) -> Result<(), IndiError> {
        self.wait_for(device, "CONNECTION", timeout, "to be defined", |_| true)?;
        if self.get(device, "CONNECTION").and_then(|h| h.vector.switch("CONNECT")) == Some(true) {
            return Ok(());
        }
        self.change(
            device,
            "CONNECTION",
            &[("CONNECT", Value::Switch(true)), ("DISCONNECT", Value::Switch(false))],
            timeout,
        )?;
        Ok(())
    }

    /// Whether the server is still connected.
    pub fn is_open(&self) -> bool {
        self.inner.lock().closed.is_none()
    }

    /// The reason the connection closed, if it has.
    pub fn closed(&self) -> Option<IndiError> {
        self.inner.lock().closed.clone()
    }

    /// Take a kind's number element, for properties the caller knows.
    pub fn number(&self, device: &str, name: &str, element: &str) -> Option<f64> {
        self.get(device, name).and_then(|h| h.vector.number(element))
    }

    /// Whether the property is defined with this kind.
    pub fn has(&self, device: &str, name: &str, kind: Kind) -> bool {
        self.get(device, name).is_some_and(|h| h.vector.kind == kind)
    }
}

impl Drop for Client {
    fn drop(&mut self) {
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
    }
}

fn read_loop(stream: TcpStream, inner: &Inner) {
    let mut reader = protocol::Reader::new(BufReader::with_capacity(64 * 1024, stream), MAX_MESSAGE);
    let end = loop {
        match reader.next_message() {
            Ok(Some(m)) => apply(inner, m),
            Ok(None) => break IndiError::Io("the server closed the connection".into()),
            Err(e) => break e,
        }
    };
    inner.lock().closed = Some(end);
    inner.changed.notify_all();
}

fn apply(inner: &Inner, m: Message) {
    let mut st = inner.lock();
    match m {
        Message::Def(v) => {
            // A redefinition (a driver restarted) replaces the old, and counts as an update.
            let k = key(&v.device, &v.name);
            let updates = st.props.get(&k).map_or(0, |h| h.updates + 1);
            st.props.insert(k, Held { vector: v, updates });
        }
        Message::Set(v) => {
            if let Some(h) = st.props.get_mut(&key(&v.device, &v.name)) {
                h.vector.update(v);
                h.updates += 1;
            }
        }
        Message::Del { device, name } => match name {
            Some(n) => {
                st.props.remove(&key(&device, &n));
            }
            None => {
                st.props.retain(|(d, _), _| *d != device);
                *st.losses.entry(device).or_insert(0) += 1;
            }
        },
        Message::Text { device, text } => {
            if st.messages.len() >= MESSAGES_KEPT {
                st.messages.pop_front();
            }
            st.messages.push_back((device, text));
        }
        Message::Other(_) => {}
    }
    drop(st);
    inner.changed.notify_all();
}
