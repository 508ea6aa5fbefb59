//! The noticeboard: the AG's state where the observatory's other subsystems read it, as the
//! WEAVE AG shares its state through Redis (paper section 1.1).
//!
//! Key schema (every value JSON unless said):
//!
//! | key / channel / stream | what | when |
//! |---|---|---|
//! | `weave:ag:state` | `{state, ob_id, utc}` | every state change |
//! | `weave:ag:ob` | the OB loaded `{ob_id, mode, field, exposures, exposure_s, readout_s, dithers, guide_star}` | on load |
//! | `weave:ag:solution` | the last frame's telemetry row | every frame |
//! | `weave:ag:correction` | the last correction sent `{kind, dx_arcsec, dy_arcsec, drot_deg}` | every correction |
//! | `weave:ag:guide_star` | `{source_id, ob_id}`: the guide star (MOS: the first fibre's) | when guiding begins |
//! | `weave:ag:fwhm` | `{value, frame, time_utc}`: the seeing measured (arcsec) | every frame that measures it |
//! | `weave:ag:transparency` | `{value, frame, time_utc}`: measured / expected flux | every frame that measures it |
//! | `weave:ag:heartbeat` | Unix time (text), with a 5 s time to live: a missing AG is visible | every second |
//! | channel `weave:ag:events` | every event, as the WebSocket carries it (`seq`, `wall_time`, `kind`, ...) | every event |
//! | stream `weave:ag:telemetry` | every telemetry row, one field per column; ids `N-0` increasing | every frame, trimmed to about 1 000 000 entries |
//!
//! A board thread owns the connection, so the guide loop only sends it messages. When the
//! board is unreachable (at start or mid-OB) the AG goes on; the rows not yet appended are kept
//! in order (bounded) and appended once it is back, each with its own id, so that a row whose
//! first append's answer was lost is not appended twice (Redis refuses an id not above the
//! stream's last). The latest keys are set again on reconnection.

use std::collections::{BTreeMap, VecDeque};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use ag_telemetry::{cells, Cell, TelemetryRow};
use serde_json::json;

use crate::events::EventLog;

/// The telemetry stream.
pub const STREAM: &str = "weave:ag:telemetry";
/// Rows kept in the stream (approximately).
pub const STREAM_MAXLEN: usize = 1_000_000;
/// The in-process board keeps fewer: its memory is the service's own (a frame's event is
/// kilobytes): the last 1000 messages published and 20 000 stream entries (about 55 hours of
/// guide frames).
pub const MEMORY_PUBLISHED: usize = 1000;
/// See [`MEMORY_PUBLISHED`].
pub const MEMORY_STREAM_MAXLEN: usize = 20_000;
/// Rows kept while the board is unreachable.
pub const MAX_PENDING: usize = 1_000_000;

/// What the guide thread tells the board thread.
pub enum BoardMsg {
    /// Set a key to the latest value.
    Set(&'static str, String),
    /// Publish on a channel.
    Publish(&'static str, String),
    /// Append a telemetry row.
    Row(Box<TelemetryRow>),
    /// Read the observatory's keys now (after the messages before this one), then answer.
    ReadNow(std::sync::mpsc::Sender<()>),
    /// Deliver every row queued before this one now (one try if the board is down), then answer
    /// with how many are still undelivered: a service that ends sends it last.
    Drain(std::sync::mpsc::Sender<usize>),
}

/// What an append found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Appended {
    /// Appended now.
    Added,
    /// The stream already holds this id (an earlier append did land).
    AlreadyThere,
}

/// A noticeboard back end.
pub trait Board: Send {
    /// Where it is (for messages).
    fn name(&self) -> String;
    /// Set `key` to `value`.
    fn set(&mut self, key: &str, value: &str) -> Result<(), String>;
    /// Set `key` with a time to live.
    fn set_ttl(&mut self, key: &str, value: &str, ttl_s: u64) -> Result<(), String>;
    /// Publish on `channel`.
    fn publish(&mut self, channel: &str, message: &str) -> Result<(), String>;
    /// The last id's first part in `stream` (0 when empty).
    fn last_id(&mut self, stream: &str) -> Result<u64, String>;
    /// Append to `stream` with id `id-0`.
    fn append(&mut self, stream: &str, id: u64, fields: &[(&'static str, String)]) -> Result<Appended, String>;
    /// The value of `key`, if set.
    fn get(&mut self, key: &str) -> Result<Option<String>, String>;
}

/// The in-process noticeboard (no Redis needed): the same interface, inspectable.
#[derive(Debug, Clone, Default)]
pub struct MemoryBoard {
    /// Everything it holds.
    pub state: Arc<Mutex<MemoryState>>,
}

/// What a [`MemoryBoard`] holds.
#[derive(Debug, Clone, Default)]
pub struct MemoryState {
    /// Keys.
    pub keys: BTreeMap<String, String>,
    /// Messages published, by channel (the last [`MEMORY_PUBLISHED`]).
    pub published: VecDeque<(String, String)>,
    /// Stream entries: (id, fields).
    pub stream: Vec<(u64, Vec<(&'static str, String)>)>,
}

impl Board for MemoryBoard {
    fn name(&self) -> String {
        "in-process".into()
    }
    fn set(&mut self, key: &str, value: &str) -> Result<(), String> {
        self.state.lock().unwrap_or_else(|p| p.into_inner()).keys.insert(key.into(), value.into());
        Ok(())
    }
    fn set_ttl(&mut self, key: &str, value: &str, _ttl_s: u64) -> Result<(), String> {
        self.set(key, value)
    }
    fn publish(&mut self, channel: &str, message: &str) -> Result<(), String> {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.published.push_back((channel.into(), message.into()));
        while s.published.len() > MEMORY_PUBLISHED {
            s.published.pop_front();
        }
        Ok(())
    }
    fn last_id(&mut self, _stream: &str) -> Result<u64, String> {
        Ok(self.state.lock().unwrap_or_else(|p| p.into_inner()).stream.last().map_or(0, |e| e.0))
    }
    fn append(&mut self, _stream: &str, id: u64, fields: &[(&'static str, String)]) -> Result<Appended, String> {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        if s.stream.last().is_some_and(|e| e.0 >= id) {
            return Ok(Appended::AlreadyThere);
        }
        s.stream.push((id, fields.to_vec()));
        if s.stream.len() > MEMORY_STREAM_MAXLEN {
            let extra = s.stream.len() - MEMORY_STREAM_MAXLEN;
            s.stream.drain(..extra);
        }
        Ok(Appended::Added)
    }
    fn get(&mut self, key: &str) -> Result<Option<String>, String> {
        Ok(self.state.lock().unwrap_or_else(|p| p.into_inner()).keys.get(key).cloned())
    }
}

/// A Redis noticeboard (`redis://HOST:PORT`), reconnecting as needed.
pub struct RedisBoard {
    url: String,
    client: redis::Client,
    conn: Option<redis::Connection>,
}

impl RedisBoard {
    /// A board for `url` (not connected yet: the first use connects).
    pub fn new(url: &str) -> Result<RedisBoard, String> {
        let client = redis::Client::open(url).map_err(|e| format!("{url}: {e}"))?;
        Ok(RedisBoard { url: url.into(), client, conn: None })
    }

    fn with<T>(&mut self, f: impl FnOnce(&mut redis::Connection) -> redis::RedisResult<T>) -> Result<T, String> {
        if self.conn.is_none() {
            let c = self
                .client
                .get_connection_with_timeout(Duration::from_millis(500))
                .map_err(|e| format!("{}: {e}", self.url))?;
            let _ = c.set_read_timeout(Some(Duration::from_secs(2)));
            let _ = c.set_write_timeout(Some(Duration::from_secs(2)));
            self.conn = Some(c);
        }
        let conn = self.conn.as_mut().expect("connected just above");
        f(conn).map_err(|e| {
            let text = e.to_string();
            if e.is_io_error() || e.is_connection_dropped() || e.is_timeout() || e.is_connection_refusal() {
                self.conn = None;
            }
            text
        })
    }
}

impl Board for RedisBoard {
    fn name(&self) -> String {
        self.url.clone()
    }
    fn set(&mut self, key: &str, value: &str) -> Result<(), String> {
        self.with(|c| redis::cmd("SET").arg(key).arg(value).query(c))
    }
    fn set_ttl(&mut self, key: &str, value: &str, ttl_s: u64) -> Result<(), String> {
        self.with(|c| redis::cmd("SET").arg(key).arg(value).arg("EX").arg(ttl_s).query(c))
    }
    fn publish(&mut self, channel: &str, message: &str) -> Result<(), String> {
        self.with(|c| redis::cmd("PUBLISH").arg(channel).arg(message).query::<i64>(c)).map(|_| ())
    }
    fn last_id(&mut self, stream: &str) -> Result<u64, String> {
        let v: redis::Value =
            self.with(|c| redis::cmd("XREVRANGE").arg(stream).arg("+").arg("-").arg("COUNT").arg(1).query(c))?;
        let id = match v {
            redis::Value::Array(entries) => match entries.first() {
                Some(redis::Value::Array(e)) => match e.first() {
                    Some(redis::Value::BulkString(b)) => String::from_utf8_lossy(b).to_string(),
                    _ => String::new(),
                },
                _ => String::new(),
            },
            _ => String::new(),
        };
        Ok(id.split('-').next().and_then(|m| m.parse().ok()).unwrap_or(0))
    }
    fn append(&mut self, stream: &str, id: u64, fields: &[(&'static str, String)]) -> Result<Appended, String> {
        let r = self.with(|c| {
            let mut cmd = redis::cmd("XADD");
            cmd.arg(stream).arg("MAXLEN").arg("~").arg(STREAM_MAXLEN).arg(format!("{id}-0"));
            for (k, v) in fields {
                cmd.arg(*k).arg(v);
            }
            cmd.query::<String>(c)
        });
        match r {
            Ok(_) => Ok(Appended::Added),
            Err(e) if e.contains("equal or smaller") => Ok(Appended::AlreadyThere),
            Err(e) => Err(e),
        }
    }
    fn get(&mut self, key: &str) -> Result<Option<String>, String> {
        self.with(|c| redis::cmd("GET").arg(key).query(c))
    }
}

/// The row as stream fields: every telemetry column, as the CSV writes it.
pub fn row_fields(row: &TelemetryRow) -> Vec<(&'static str, String)> {
    cells(row)
        .unwrap_or_default()
        .into_iter()
        .map(|(k, c)| {
            let v = match c {
                Cell::F64(v) if v.is_finite() => format!("{v:.6}"),
                Cell::F64(_) => String::new(),
                Cell::U64(v) => v.to_string(),
                Cell::I64(v) => v.to_string(),
                Cell::Str(s) => s,
            };
            (k, v)
        })
        .collect()
}

fn unix_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// The board thread: apply messages, keep what could not be applied, retry with backoff, beat
/// the heart every second, read the observatory's state (the TCS's keys) every 250 ms. Ends
/// when every sender is gone.
pub fn run_board(
    mut board: Box<dyn Board>,
    rx: Receiver<BoardMsg>,
    events: Arc<EventLog>,
    observatory: Arc<Mutex<crate::observatory::Observatory>>,
) {
    let mut read_at = Instant::now();
    let mut latest: BTreeMap<&'static str, String> = BTreeMap::new();
    let mut pending: VecDeque<(u64, Vec<(&'static str, String)>)> = VecDeque::new();
    let mut next_id = unix_ms();
    let mut based = false;
    let mut up = true;
    let mut backoff = Duration::from_millis(100);
    let mut retry_at = Instant::now();
    let mut beat_at = Instant::now();
    let mut dropped = 0u64;
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(BoardMsg::Set(k, v)) => {
                if k.starts_with("weave:tcs:") {
                    // The in-process TCS published: read it back now, not in 250 ms (at high
                    // simulation speeds that is minutes of simulated time).
                    read_at = Instant::now();
                }
                latest.insert(k, v.clone());
                if up && board.set(k, &v).is_err() {
                    up = lost(&events, &*board, pending.len(), dropped);
                    retry_at = Instant::now() + backoff;
                }
            }
            Ok(BoardMsg::Publish(ch, m)) => {
                if up && board.publish(ch, &m).is_err() {
                    up = lost(&events, &*board, pending.len(), dropped);
                    retry_at = Instant::now() + backoff;
                }
            }
            Ok(BoardMsg::Row(row)) => {
                if pending.len() >= MAX_PENDING {
                    pending.pop_front();
                    dropped += 1;
                }
                pending.push_back((next_id, row_fields(&row)));
                next_id += 1;
            }
            Ok(BoardMsg::ReadNow(done)) => {
                if up && !read_observatory(&mut *board, &observatory) {
                    up = lost(&events, &*board, pending.len(), dropped);
                    retry_at = Instant::now() + backoff;
                }
                let _ = done.send(());
            }
            Ok(BoardMsg::Drain(done)) => {
                let back = up || latest.iter().all(|(k, v)| board.set(k, v).is_ok());
                if !(back && flush(&mut *board, &mut pending, &mut based, &mut next_id)) {
                    up = false;
                }
                let _ = done.send(pending.len());
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => {
                flush(&mut *board, &mut pending, &mut based, &mut next_id);
                return;
            }
        }
        if !up && Instant::now() < retry_at {
            continue;
        }
        if !up {
            // Try again: the latest keys first, then the rows in order.
            let ok = latest.iter().all(|(k, v)| board.set(k, v).is_ok());
            if !ok {
                backoff = (backoff * 2).min(Duration::from_secs(5));
                retry_at = Instant::now() + backoff;
                continue;
            }
            up = true;
            backoff = Duration::from_millis(100);
            events.push(json!({"kind": "noticeboard_back", "board": board.name(), "rows_pending": pending.len()}));
        }
        if !flush(&mut *board, &mut pending, &mut based, &mut next_id) {
            up = lost(&events, &*board, pending.len(), dropped);
            retry_at = Instant::now() + backoff;
            continue;
        }
        if read_at <= Instant::now() {
            read_at = Instant::now() + Duration::from_millis(250);
            if !read_observatory(&mut *board, &observatory) {
                up = lost(&events, &*board, pending.len(), dropped);
                retry_at = Instant::now() + backoff;
                continue;
            }
        }
        if beat_at <= Instant::now() {
            beat_at = Instant::now() + Duration::from_secs(1);
            let now = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
            if board.set_ttl("weave:ag:heartbeat", &format!("{now:.3}"), 5).is_err() {
                up = lost(&events, &*board, pending.len(), dropped);
                retry_at = Instant::now() + backoff;
            }
        }
    }
}

/// Read the TCS's keys into the cache; false when the board failed.
fn read_observatory(board: &mut dyn Board, observatory: &Mutex<crate::observatory::Observatory>) -> bool {
    use crate::observatory::{BoardWeather, TCS_STATE, TCS_WEATHER};
    let (Ok(state), Ok(weather)) = (board.get(TCS_STATE), board.get(TCS_WEATHER)) else { return false };
    let mut o = observatory.lock().unwrap_or_else(|p| p.into_inner());
    o.tcs_state = state.and_then(|t| serde_json::from_str(&t).ok());
    match weather.map(|t| BoardWeather::parse(&t)) {
        Some(Ok(w)) => {
            o.weather = Some(w);
            o.weather_error = None;
        }
        Some(Err(e)) => {
            o.weather = None;
            o.weather_error = Some(e);
        }
        None => o.weather = None,
    }
    true
}

/// Say that the board was lost (an event and the AG log); the new "up" (false).
fn lost(events: &EventLog, board: &dyn Board, pending: usize, dropped: u64) -> bool {
    events.push(json!({"kind": "noticeboard_lost", "board": board.name(), "rows_pending": pending,
                       "rows_dropped": dropped,
                       "message": "the noticeboard is unreachable: guiding goes on, rows are kept and appended on reconnection"}));
    false
}

/// Append the pending rows in order; false when the board failed (the rest stays pending).
fn flush(
    board: &mut dyn Board,
    pending: &mut VecDeque<(u64, Vec<(&'static str, String)>)>,
    based: &mut bool,
    next_id: &mut u64,
) -> bool {
    if !*based && !pending.is_empty() {
        // Ids continue above whatever the stream holds (an earlier run's rows).
        match board.last_id(STREAM) {
            Ok(last) => {
                *based = true;
                if let Some(first) = pending.front().map(|p| p.0) {
                    if last >= first {
                        let shift = last + 1 - first;
                        for p in pending.iter_mut() {
                            p.0 += shift;
                        }
                        *next_id += shift;
                    }
                }
            }
            Err(_) => return false,
        }
    }
    while let Some((id, fields)) = pending.front() {
        match board.append(STREAM, *id, fields) {
            Ok(_) => {
                pending.pop_front();
            }
            Err(_) => return false,
        }
    }
    true
}
