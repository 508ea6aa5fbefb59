//! Devices across a network: clients for a TCS, a camera and a time server that speak
//! weave-ag's line protocol, so that separate processes share one (simulated or real) device.
//!
//! # Protocol
//! TCP, one request per line, one answer per line, JSON:
//! `{"cmd": "offset", "dx": 1.5, "dy": -0.2}` -> `{"ok": true}` or
//! `{"ok": false, "error": "offset of 4000 arcsec exceeds the 1 deg limit"}`.
//! Times travel as two-part Julian dates (`jd1`, `jd2`, UTC quasi-JD as SOFA), never as text.
//! The answer to `expose` is a JSON line with `nx`, `ny`, `header` and `bytes`, followed by that
//! many bytes of little-endian f32 pixels.
//!
//! TCS commands: `time`, `state`, `weather`, `eop`, `slew {ra, dec, pa}`, `move_field {ra, dec,
//! pa}`, `offset {dx, dy}`,
//! `rotator_offset {d}`, `set_guiding {on}`, `guide {dx, dy, drot}`, `set_focus {mm}`,
//! `set_offset_rate {rx, ry}`, `header`. Time server: `time`, `sleep {s}`. Camera: `expose {t,
//! window?}`, `lamp {on}`, `plate {p}`. Every call has a timeout; a dead or silent server is a
//! `DeviceError` naming the address.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::sync::Mutex;
use std::time::Duration;

use ag_astrometry::{EarthOrientation, Pointing, UtcTime, Weather};
use serde_json::{json, Value};

use crate::{
    Camera, CardValue, Clock, DeviceError, ExposeRequest, Frame, GuideCorrection, Plate, Tcs, TcsState, Window,
};

/// A connection speaking the line protocol.
pub struct Connection {
    device: &'static str,
    addr: String,
    reader: BufReader<TcpStream>,
    writer: TcpStream,
}

fn err(device: &'static str, reason: impl Into<String>) -> DeviceError {
    DeviceError { device, reason: reason.into() }
}

impl Connection {
    /// Connect to `addr` (host:port) with a timeout for every call.
    pub fn connect(device: &'static str, addr: &str, timeout: Duration) -> Result<Self, DeviceError> {
        let sock = addr
            .parse()
            .map_err(|e| err(device, format!("{addr:?} is not a host:port address ({e})")))
            .and_then(|a| TcpStream::connect_timeout(&a, timeout).map_err(|e| err(device, format!("{addr}: {e}"))))?;
        sock.set_read_timeout(Some(timeout)).and_then(|_| sock.set_write_timeout(Some(timeout))).ok();
        sock.set_nodelay(true).ok();
        let writer = sock.try_clone().map_err(|e| err(device, format!("{addr}: {e}")))?;
        Ok(Connection { device, addr: addr.to_string(), reader: BufReader::new(sock), writer })
    }

    /// Connect and authenticate with the server's shared secret (`{"cmd": "auth", "token": T}`
    /// first), when it has one.
    pub fn connect_auth(
        device: &'static str,
        addr: &str,
        timeout: Duration,
        token: Option<&str>,
    ) -> Result<Self, DeviceError> {
        let mut c = Connection::connect(device, addr, timeout)?;
        if let Some(t) = token {
            c.call(json!({"cmd": "auth", "token": t}))?;
        }
        Ok(c)
    }

    /// Send a request and read the answer line (an `ok: false` answer becomes an error).
    pub fn call(&mut self, request: Value) -> Result<Value, DeviceError> {
        let mut line = request.to_string();
        line.push('\n');
        self.writer.write_all(line.as_bytes()).map_err(|e| err(self.device, format!("{}: sending: {e}", self.addr)))?;
        let mut answer = String::new();
        let n = self
            .reader
            .read_line(&mut answer)
            .map_err(|e| err(self.device, format!("{}: no answer ({e})", self.addr)))?;
        if n == 0 {
            return Err(err(self.device, format!("{}: connection closed", self.addr)));
        }
        let v: Value = serde_json::from_str(&answer)
            .map_err(|e| err(self.device, format!("{}: malformed answer ({e}): {}", self.addr, answer.trim())))?;
        if v["ok"] == json!(true) {
            Ok(v)
        } else {
            Err(err(self.device, v["error"].as_str().unwrap_or("refused without a reason").to_string()))
        }
    }

    /// Read `n` raw bytes following an answer.
    pub fn read_bytes(&mut self, n: usize) -> Result<Vec<u8>, DeviceError> {
        let mut buf = vec![0u8; n];
        self.reader
            .read_exact(&mut buf)
            .map_err(|e| err(self.device, format!("{}: reading {n} bytes: {e}", self.addr)))?;
        Ok(buf)
    }
}

/// A UTC instant on the wire.
pub fn time_json(t: &UtcTime) -> Value {
    let (a, b) = t.jd();
    json!({"jd1": a, "jd2": b})
}

/// A UTC instant from the wire.
pub fn time_from(v: &Value) -> Option<UtcTime> {
    Some(UtcTime::from_jd(v["jd1"].as_f64()?, v["jd2"].as_f64()?))
}

/// A TCS state on the wire.
pub fn state_json(s: &TcsState) -> Value {
    json!({
        "utc": time_json(&s.utc),
        "field": [s.field.ra_deg, s.field.dec_deg, s.field.sky_pa_deg],
        "offset": [s.offset_arcsec.0, s.offset_arcsec.1],
        "rotator_offset": s.rotator_offset_deg,
        "zd": s.zd_deg, "az": s.az_deg, "parallactic": s.parallactic_deg, "rotator": s.rotator_deg,
        "guiding": s.guiding, "focus": s.focus_mm,
    })
}

fn f(v: &Value, k: &str) -> Option<f64> {
    v[k].as_f64()
}

/// A TCS state from the wire.
pub fn state_from(v: &Value) -> Option<TcsState> {
    let fl = v["field"].as_array()?;
    let of = v["offset"].as_array()?;
    Some(TcsState {
        utc: time_from(&v["utc"])?,
        field: Pointing {
            ra_deg: fl.first()?.as_f64()?,
            dec_deg: fl.get(1)?.as_f64()?,
            sky_pa_deg: fl.get(2)?.as_f64()?,
        },
        offset_arcsec: (of.first()?.as_f64()?, of.get(1)?.as_f64()?),
        rotator_offset_deg: f(v, "rotator_offset")?,
        zd_deg: f(v, "zd")?,
        az_deg: f(v, "az")?,
        parallactic_deg: f(v, "parallactic")?,
        rotator_deg: f(v, "rotator")?,
        guiding: v["guiding"].as_bool()?,
        focus_mm: f(v, "focus")?,
    })
}

/// Header cards on the wire: `[key, {"r"|"i"|"t"|"b": value}, comment]`.
pub fn cards_json(cards: &[(String, CardValue, String)]) -> Value {
    Value::Array(
        cards
            .iter()
            .map(|(k, v, c)| {
                let v = match v {
                    CardValue::Real(x) => json!({"r": x}),
                    CardValue::Int(i) => json!({"i": i}),
                    CardValue::Text(s) => json!({"t": s}),
                    CardValue::Bool(b) => json!({"b": b}),
                };
                json!([k, v, c])
            })
            .collect(),
    )
}

/// Header cards from the wire.
pub fn cards_from(v: &Value) -> Option<Vec<(String, CardValue, String)>> {
    v.as_array()?
        .iter()
        .map(|c| {
            let k = c.get(0)?.as_str()?.to_string();
            let val = c.get(1)?;
            let value = if let Some(x) = val.get("r") {
                CardValue::Real(x.as_f64()?)
            } else if let Some(x) = val.get("i") {
                CardValue::Int(x.as_i64()?)
            } else if let Some(x) = val.get("t") {
                CardValue::Text(x.as_str()?.to_string())
            } else {
                CardValue::Bool(val.get("b")?.as_bool()?)
            };
            Some((k, value, c.get(2)?.as_str()?.to_string()))
        })
        .collect()
}

/// A TCS reached over the network.
pub struct RemoteTcs {
    conn: Mutex<Connection>,
}

const TCS: &str = "remote TCS";

impl RemoteTcs {
    /// Connect (10 s timeout per call).
    pub fn connect(addr: &str) -> Result<Self, DeviceError> {
        Self::connect_auth(addr, None)
    }

    /// Connect to a server that wants its shared secret.
    pub fn connect_auth(addr: &str, token: Option<&str>) -> Result<Self, DeviceError> {
        Ok(RemoteTcs { conn: Mutex::new(Connection::connect_auth(TCS, addr, Duration::from_secs(10), token)?) })
    }

    fn call(&self, v: Value) -> Result<Value, DeviceError> {
        self.conn.lock().unwrap_or_else(|p| p.into_inner()).call(v)
    }
}

fn bad(device: &'static str, what: &str) -> DeviceError {
    err(device, format!("malformed {what} in the answer"))
}

impl Tcs for RemoteTcs {
    fn time(&self) -> UtcTime {
        // The trait's time cannot fail; a dead server shows up at the next state() or command.
        self.call(json!({"cmd": "time"})).ok().and_then(|v| time_from(&v)).unwrap_or(UtcTime::from_jd(2451545.0, 0.0))
    }

    fn state(&self) -> Result<TcsState, DeviceError> {
        let v = self.call(json!({"cmd": "state"}))?;
        state_from(&v["state"]).ok_or_else(|| bad(TCS, "state"))
    }

    fn weather(&self) -> Weather {
        let v = self.call(json!({"cmd": "weather"})).unwrap_or(Value::Null);
        Weather {
            temperature_c: f(&v, "temperature_c").unwrap_or(f64::NAN),
            pressure_hpa: f(&v, "pressure_hpa").unwrap_or(f64::NAN),
            relative_humidity: f(&v, "relative_humidity").unwrap_or(f64::NAN),
            wavelength_um: f(&v, "wavelength_um").unwrap_or(f64::NAN),
        }
    }

    fn earth_orientation(&self) -> EarthOrientation {
        let v = self.call(json!({"cmd": "eop"})).unwrap_or(Value::Null);
        EarthOrientation {
            dut1_s: f(&v, "dut1_s").unwrap_or(f64::NAN),
            xp_rad: f(&v, "xp_rad").unwrap_or(f64::NAN),
            yp_rad: f(&v, "yp_rad").unwrap_or(f64::NAN),
        }
    }

    fn slew(&mut self, p: Pointing) -> Result<(), DeviceError> {
        self.call(json!({"cmd": "slew", "ra": p.ra_deg, "dec": p.dec_deg, "pa": p.sky_pa_deg})).map(|_| ())
    }

    fn move_field(&mut self, p: Pointing) -> Result<(), DeviceError> {
        self.call(json!({"cmd": "move_field", "ra": p.ra_deg, "dec": p.dec_deg, "pa": p.sky_pa_deg})).map(|_| ())
    }

    fn offset(&mut self, dx: f64, dy: f64) -> Result<(), DeviceError> {
        self.call(json!({"cmd": "offset", "dx": dx, "dy": dy})).map(|_| ())
    }

    fn rotator_offset(&mut self, d: f64) -> Result<(), DeviceError> {
        self.call(json!({"cmd": "rotator_offset", "d": d})).map(|_| ())
    }

    fn set_guiding(&mut self, on: bool) -> Result<(), DeviceError> {
        self.call(json!({"cmd": "set_guiding", "on": on})).map(|_| ())
    }

    fn guide(&mut self, c: GuideCorrection) -> Result<(), DeviceError> {
        self.call(json!({"cmd": "guide", "dx": c.dx_arcsec, "dy": c.dy_arcsec, "drot": c.drot_deg})).map(|_| ())
    }

    fn set_focus(&mut self, mm: f64) -> Result<(), DeviceError> {
        self.call(json!({"cmd": "set_focus", "mm": mm})).map(|_| ())
    }

    fn set_offset_rate(&mut self, rx: f64, ry: f64) -> Result<(), DeviceError> {
        self.call(json!({"cmd": "set_offset_rate", "rx": rx, "ry": ry})).map(|_| ())
    }

    fn header_cards(&self) -> Result<Vec<(String, CardValue, String)>, DeviceError> {
        let v = self.call(json!({"cmd": "header"}))?;
        cards_from(&v["cards"]).ok_or_else(|| bad(TCS, "header cards"))
    }
}

/// The clock of a time server (the simulated TCS's): every process that shares one simulated
/// telescope keeps its time, and `sleep` advances it.
pub struct RemoteClock {
    conn: Mutex<Connection>,
}

impl RemoteClock {
    /// Connect (a sleep may take as long as the server's clock takes: 1 h timeout).
    pub fn connect(addr: &str) -> Result<Self, DeviceError> {
        Self::connect_auth(addr, None)
    }

    /// Connect to a server that wants its shared secret.
    pub fn connect_auth(addr: &str, token: Option<&str>) -> Result<Self, DeviceError> {
        let c = Connection::connect_auth("time server", addr, Duration::from_secs(3600), token)?;
        Ok(RemoteClock { conn: Mutex::new(c) })
    }
}

impl Clock for RemoteClock {
    fn now(&self) -> UtcTime {
        let v = self.conn.lock().unwrap_or_else(|p| p.into_inner()).call(json!({"cmd": "time"}));
        v.ok().and_then(|v| time_from(&v)).unwrap_or(UtcTime::from_jd(2451545.0, 0.0))
    }

    fn sleep(&self, seconds: f64) {
        if seconds > 0.0 && seconds.is_finite() {
            let _ = self.conn.lock().unwrap_or_else(|p| p.into_inner()).call(json!({"cmd": "sleep", "s": seconds}));
        }
    }
}

/// A camera reached over the network.
pub struct RemoteCamera {
    conn: Connection,
}

const CAM: &str = "remote camera";

impl RemoteCamera {
    /// Connect (an exposure may take as long as it takes: 1 h timeout).
    pub fn connect(addr: &str) -> Result<Self, DeviceError> {
        Self::connect_auth(addr, None)
    }

    /// Connect to a server that wants its shared secret.
    pub fn connect_auth(addr: &str, token: Option<&str>) -> Result<Self, DeviceError> {
        Ok(RemoteCamera { conn: Connection::connect_auth(CAM, addr, Duration::from_secs(3600), token)? })
    }
}

impl Camera for RemoteCamera {
    fn expose(&mut self, r: &ExposeRequest) -> Result<Frame, DeviceError> {
        let window = r.window.map(|w| json!([w.x0, w.y0, w.nx, w.ny]));
        let v = self.conn.call(json!({"cmd": "expose", "t": r.exposure_s, "window": window}))?;
        let (nx, ny) =
            (v["nx"].as_u64().ok_or_else(|| bad(CAM, "nx"))?, v["ny"].as_u64().ok_or_else(|| bad(CAM, "ny"))?);
        let n = v["bytes"].as_u64().ok_or_else(|| bad(CAM, "bytes"))? as usize;
        if n != (nx * ny * 4) as usize || n > 64 << 20 {
            return Err(err(CAM, format!("frame of {nx} x {ny} px announced with {n} bytes")));
        }
        let raw = self.conn.read_bytes(n)?;
        let data = raw.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        let header = cards_from(&v["header"]).ok_or_else(|| bad(CAM, "header"))?;
        Ok(Frame { nx: nx as usize, ny: ny as usize, data, header })
    }

    fn set_lamp(&mut self, on: bool) -> Result<(), DeviceError> {
        self.conn.call(json!({"cmd": "lamp", "on": on})).map(|_| ())
    }

    fn select_plate(&mut self, plate: Plate) -> Result<(), DeviceError> {
        self.conn.call(json!({"cmd": "plate", "p": if plate == Plate::A { "A" } else { "B" }})).map(|_| ())
    }
}

/// Parse a window from the wire (`[x0, y0, nx, ny]`).
pub fn window_from(v: &Value) -> Option<Window> {
    window_checked(v).ok()
}

/// A window `[x0, y0, nx, ny]` as a request gives it; why not, when it is not four
/// non-negative integers below 2^31 (a window never silently becomes the full frame).
pub fn window_checked(v: &Value) -> Result<Window, String> {
    let bad = || format!("window {v}: expected [x0, y0, nx, ny], non-negative integers");
    let a = v.as_array().filter(|a| a.len() == 4).ok_or_else(bad)?;
    let n = |i: usize| a[i].as_u64().filter(|n| *n < 1 << 31).map(|n| n as usize).ok_or_else(bad);
    Ok(Window { x0: n(0)?, y0: n(1)?, nx: n(2)?, ny: n(3)? })
}

/// Longest request line a server takes (bytes, newline excluded).
pub const MAX_LINE: usize = 64 * 1024;

/// Read one line of at most `max` bytes: `Ok(None)` at the end of the stream, an error (naming
/// the limit) for a longer line, which is not buffered beyond the limit.
pub fn read_line_bounded<R: BufRead>(r: &mut R, max: usize) -> std::io::Result<Option<String>> {
    let mut line = Vec::new();
    loop {
        let buf = r.fill_buf()?;
        if buf.is_empty() {
            return Ok(if line.is_empty() { None } else { Some(String::from_utf8_lossy(&line).into_owned()) });
        }
        let (take, done) = match buf.iter().position(|&b| b == b'\n') {
            Some(i) => (i, true),
            None => (buf.len(), false),
        };
        if line.len() + take > max {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidData, format!("request line over {max} bytes")));
        }
        line.extend_from_slice(&buf[..take]);
        r.consume(take + usize::from(done));
        if done {
            return Ok(Some(String::from_utf8_lossy(&line).into_owned()));
        }
    }
}
