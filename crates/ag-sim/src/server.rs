//! The simulators as network servers (the line protocol of `ag_devices::net`), so that separate
//! processes share one simulated telescope: `weave-ag sim tcs --listen ADDR` serves a
//! [`SimTcs`] and its clock; `weave-ag sim camera --listen ADDR --tcs ADDR` serves a
//! [`SimCamera`] that asks the TCS server what the telescope did ([`RemoteTelescope`]).
//!
//! Beyond the TCS commands, the TCS server answers the simulator-only `site`, `config` and
//! `truth {t0, t1}` (what the camera needs) and `sleep {s}` (the shared clock).

use std::io::{BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ag_astrometry::{EarthOrientation, Pointing, Site, UtcTime, Weather};
use ag_devices::net::{
    cards_from, cards_json, read_line_bounded, state_from, state_json, time_from, time_json, window_checked,
    Connection, MAX_LINE,
};
use ag_devices::{Camera, CardValue, DeviceError, ExposeRequest, GuideCorrection, Plate, Tcs, TcsState};
use serde_json::{json, Value};

use crate::device::SimCamera;
use crate::tcs::{IntervalTruth, SimTcs};

/// What the camera simulator needs from the telescope: time, conditions, the TCS's header, and
/// the truth of what the telescope did. Implemented by [`SimTcs`] (same process) and
/// [`RemoteTelescope`] (a TCS server).
pub trait Telescope: Send {
    /// Now (the telescope's clock).
    fn now(&self) -> UtcTime;
    /// Let `seconds` of the telescope's time pass.
    fn sleep(&self, seconds: f64);
    /// Site and Earth orientation.
    fn site_eop(&self) -> Result<(Site, EarthOrientation), DeviceError>;
    /// Weather.
    fn weather(&self) -> Result<Weather, DeviceError>;
    /// The TCS's state.
    fn state(&self) -> Result<TcsState, DeviceError>;
    /// The TCS's header keywords.
    fn header_cards(&self) -> Result<Vec<(String, CardValue, String)>, DeviceError>;
    /// What the telescope did between two instants.
    fn truth_over(&self, t0: &UtcTime, t1: &UtcTime) -> Result<IntervalTruth, DeviceError>;
}

impl Telescope for SimTcs {
    fn now(&self) -> UtcTime {
        self.clock().now()
    }
    fn sleep(&self, seconds: f64) {
        self.clock().sleep(seconds)
    }
    fn site_eop(&self) -> Result<(Site, EarthOrientation), DeviceError> {
        let c = self.config();
        Ok((c.site, c.eop))
    }
    fn weather(&self) -> Result<Weather, DeviceError> {
        Ok(Tcs::weather(self))
    }
    fn state(&self) -> Result<TcsState, DeviceError> {
        Tcs::state(self)
    }
    fn header_cards(&self) -> Result<Vec<(String, CardValue, String)>, DeviceError> {
        Tcs::header_cards(self)
    }
    fn truth_over(&self, t0: &UtcTime, t1: &UtcTime) -> Result<IntervalTruth, DeviceError> {
        SimTcs::truth_over(self, t0, t1)
            .ok_or_else(|| DeviceError { device: "simulated TCS", reason: "the telescope has not slewed".into() })
    }
}

fn weather_json(w: &Weather) -> Value {
    json!({"temperature_c": w.temperature_c, "pressure_hpa": w.pressure_hpa,
           "relative_humidity": w.relative_humidity, "wavelength_um": w.wavelength_um})
}

fn num(v: &Value, k: &str) -> Result<f64, String> {
    v[k].as_f64().ok_or_else(|| format!("{k}: expected a number"))
}

/// Answer one TCS-server request line (a JSON object with its `cmd`): the answer, or why not.
pub fn tcs_line(tcs: &mut SimTcs, line: &str) -> Result<Value, String> {
    serde_json::from_str::<Value>(line)
        .map_err(|e| format!("malformed request ({e})"))
        .and_then(|req| tcs_request(tcs, &req))
}

/// Answer one TCS-server request.
fn tcs_request(tcs: &mut SimTcs, req: &Value) -> Result<Value, String> {
    let e = |d: DeviceError| d.reason;
    let ok = |v: Value| {
        let mut v = v;
        v["ok"] = json!(true);
        v
    };
    match req["cmd"].as_str().unwrap_or("") {
        "time" => Ok(ok(time_json(&tcs.clock().now()))),
        "sleep" => {
            let s = num(req, "s")?;
            if !(s.is_finite() && (0.0..=86400.0).contains(&s)) {
                return Err(format!("sleep of {s} s is not in 0..86400"));
            }
            tcs.clock().sleep(s);
            Ok(ok(time_json(&tcs.clock().now())))
        }
        "state" => Ok(ok(json!({"state": state_json(&Tcs::state(tcs).map_err(e)?)}))),
        "weather" => Ok(ok(weather_json(&Tcs::weather(tcs)))),
        "eop" => {
            let p = tcs.earth_orientation();
            Ok(ok(json!({"dut1_s": p.dut1_s, "xp_rad": p.xp_rad, "yp_rad": p.yp_rad})))
        }
        "site" => {
            let s = tcs.config().site;
            Ok(ok(
                json!({"lon_deg": s.longitude_rad.to_degrees(), "lat_deg": s.latitude_rad.to_degrees(), "height_m": s.height_m}),
            ))
        }
        "slew" => {
            let p = Pointing { ra_deg: num(req, "ra")?, dec_deg: num(req, "dec")?, sky_pa_deg: num(req, "pa")? };
            tcs.slew(p).map_err(e).map(|_| ok(json!({})))
        }
        "move_field" => {
            let p = Pointing { ra_deg: num(req, "ra")?, dec_deg: num(req, "dec")?, sky_pa_deg: num(req, "pa")? };
            tcs.move_field(p).map_err(e).map(|_| ok(json!({})))
        }
        "offset" => tcs.offset(num(req, "dx")?, num(req, "dy")?).map_err(e).map(|_| ok(json!({}))),
        "rotator_offset" => tcs.rotator_offset(num(req, "d")?).map_err(e).map(|_| ok(json!({}))),
        "set_guiding" => {
            let on = req["on"].as_bool().ok_or("on: expected true or false")?;
            tcs.set_guiding(on).map_err(e).map(|_| ok(json!({})))
        }
        "guide" => {
            let c =
                GuideCorrection { dx_arcsec: num(req, "dx")?, dy_arcsec: num(req, "dy")?, drot_deg: num(req, "drot")? };
            tcs.guide(c).map_err(e).map(|_| ok(json!({})))
        }
        "set_focus" => tcs.set_focus(num(req, "mm")?).map_err(e).map(|_| ok(json!({}))),
        "set_offset_rate" => tcs.set_offset_rate(num(req, "rx")?, num(req, "ry")?).map_err(e).map(|_| ok(json!({}))),
        "header" => Ok(ok(json!({"cards": cards_json(&Tcs::header_cards(tcs).map_err(e)?)}))),
        "truth" => {
            let (t0, t1) =
                (time_from(&req["t0"]).ok_or("t0: expected {jd1, jd2}")?, time_from(&req["t1"]).ok_or("t1")?);
            let t = SimTcs::truth_over(tcs, &t0, &t1).ok_or("the telescope has not slewed")?;
            Ok(ok(json!({
                "pointing": [t.pointing.ra_deg, t.pointing.dec_deg, t.pointing.sky_pa_deg],
                "motion": [t.motion_arcsec.0, t.motion_arcsec.1],
                "smear": t.smear_rms_arcsec, "defocus": t.defocus_mm,
            })))
        }
        "" => Err("request without a \"cmd\"".into()),
        other => Err(format!("unknown command {other:?}")),
    }
}

fn reply(w: &mut TcpStream, r: Result<Value, String>) -> std::io::Result<()> {
    let v = r.unwrap_or_else(|e| json!({"ok": false, "error": e}));
    let mut line = v.to_string();
    line.push('\n');
    w.write_all(line.as_bytes())
}

/// Clients a server takes at once; more are told so and closed.
pub const MAX_CLIENTS: usize = 32;
/// A client silent this long is dropped (s); a frame not read within this long is abandoned.
pub const CLIENT_TIMEOUT_S: u64 = 600;

/// Accept clients on `listener`, each on its own thread running `serve(reader, writer)`, at most
/// [`MAX_CLIENTS`] at once, with read and write timeouts: an idle client or one that never reads
/// holds only its own thread.
fn accept<F>(listener: TcpListener, token: Option<String>, serve: F)
where
    F: Fn(BufReader<TcpStream>, TcpStream) + Send + Sync + 'static,
{
    let token = Arc::new(token);
    use std::sync::atomic::{AtomicUsize, Ordering};
    let serve = Arc::new(serve);
    let clients = Arc::new(AtomicUsize::new(0));
    for stream in listener.incoming().flatten() {
        let timeout = Some(Duration::from_secs(CLIENT_TIMEOUT_S));
        let _ = stream.set_read_timeout(timeout);
        let _ = stream.set_write_timeout(timeout);
        let Ok(mut writer) = stream.try_clone() else { continue };
        if clients.fetch_add(1, Ordering::SeqCst) >= MAX_CLIENTS {
            clients.fetch_sub(1, Ordering::SeqCst);
            let _ = reply(&mut writer, Err(format!("at most {MAX_CLIENTS} clients at once")));
            continue;
        }
        let (serve, clients, token) = (serve.clone(), clients.clone(), token.clone());
        std::thread::spawn(move || {
            let mut reader = BufReader::new(stream);
            if authenticated(&mut reader, &mut writer, token.as_deref()) {
                serve(reader, writer);
            }
            clients.fetch_sub(1, Ordering::SeqCst);
        });
    }
}

/// A server with a shared secret takes commands only after `{"cmd": "auth", "token": T}`; three
/// wrong or missing tokens close the connection.
fn authenticated(reader: &mut BufReader<TcpStream>, writer: &mut TcpStream, token: Option<&str>) -> bool {
    let Some(token) = token else { return true };
    for _ in 0..3 {
        let Some(line) = next_request(reader, writer) else { return false };
        let req: Value = serde_json::from_str(&line).unwrap_or(Value::Null);
        let given = req["token"].as_str().unwrap_or("");
        // Compared in full whatever the first difference (no early exit to time).
        let same =
            given.len() == token.len() && given.bytes().zip(token.bytes()).fold(0u8, |a, (x, y)| a | (x ^ y)) == 0;
        if req["cmd"] == "auth" && same {
            return reply(writer, Ok(json!({"ok": true}))).is_ok();
        }
        let why = if req["cmd"] == "auth" {
            "wrong token"
        } else {
            "authenticate first: {\"cmd\": \"auth\", \"token\": ...}"
        };
        if reply(writer, Err(why.into())).is_err() {
            return false;
        }
    }
    false
}

/// The next request line; `None` when the client is gone, timed out, or sent a line over
/// [`MAX_LINE`] (it is told so first).
fn next_request(reader: &mut BufReader<TcpStream>, writer: &mut TcpStream) -> Option<String> {
    match read_line_bounded(reader, MAX_LINE) {
        Ok(Some(line)) => Some(line),
        Ok(None) => None,
        Err(e) => {
            if e.kind() == std::io::ErrorKind::InvalidData {
                let _ = reply(writer, Err(format!("{e}: closing the connection")));
            }
            None
        }
    }
}

/// Serve `tcs` on `listener` until the process ends: one thread per connection, all sharing the
/// telescope (a `SimTcs` clone shares its state).
pub fn serve_tcs(listener: TcpListener, tcs: SimTcs, token: Option<String>) {
    accept(listener, token, move |mut reader, mut writer| {
        let mut tcs = tcs.clone();
        while let Some(line) = next_request(&mut reader, &mut writer) {
            if reply(&mut writer, tcs_line(&mut tcs, &line)).is_err() {
                return;
            }
        }
    });
}

/// Serve `camera` on `listener`: clients on their own threads, one exposure at a time (the
/// camera is locked for the exposure only; a frame is written to its client after the lock is
/// released, so a client that does not read blocks nobody else).
pub fn serve_camera(listener: TcpListener, camera: SimCamera, token: Option<String>) {
    let camera = Arc::new(Mutex::new(camera));
    accept(listener, token, move |mut reader, mut writer| {
        while let Some(line) = next_request(&mut reader, &mut writer) {
            let req: Value = match serde_json::from_str(&line) {
                Ok(v) => v,
                Err(e) => {
                    if reply(&mut writer, Err(format!("malformed request ({e})"))).is_err() {
                        return;
                    }
                    continue;
                }
            };
            let r = match camera_request(&camera, &req) {
                Ok(CameraAnswer::Frame(bytes)) => {
                    if writer.write_all(&bytes).is_err() {
                        return;
                    }
                    continue;
                }
                Ok(CameraAnswer::Json(v)) => Ok(v),
                Err(e) => Err(e),
            };
            if reply(&mut writer, r).is_err() {
                return;
            }
        }
    });
}

enum CameraAnswer {
    /// The answer line and the pixels, ready to write.
    Frame(Vec<u8>),
    Json(Value),
}

/// One camera request, the camera locked only while it is carried out.
fn camera_request(camera: &Mutex<SimCamera>, req: &Value) -> Result<CameraAnswer, String> {
    let mut cam = camera.lock().unwrap_or_else(|p| p.into_inner());
    match req["cmd"].as_str().unwrap_or("") {
        "expose" => {
            let t = match req["t"].as_f64() {
                Some(t) => t,
                None => return Err(format!("expose: t = {} is not a number of seconds", req["t"])),
            };
            let window = if req["window"].is_null() { None } else { Some(window_checked(&req["window"])?) };
            let frame = cam.expose(&ExposeRequest { exposure_s: t, window }).map_err(|e| e.reason)?;
            drop(cam);
            let head = json!({"ok": true, "nx": frame.nx, "ny": frame.ny, "bytes": frame.data.len() * 4,
                              "header": cards_json(&frame.header)});
            let mut bytes = head.to_string().into_bytes();
            bytes.push(b'\n');
            bytes.extend(frame.data.iter().flat_map(|v| v.to_le_bytes()));
            Ok(CameraAnswer::Frame(bytes))
        }
        "lamp" => match req["on"].as_bool() {
            Some(on) => cam.set_lamp(on).map(|_| CameraAnswer::Json(json!({"ok": true}))).map_err(|e| e.reason),
            None => Err(format!("lamp: on = {} is not true or false", req["on"])),
        },
        "plate" => {
            let p = match req["p"].as_str() {
                Some("A") => Plate::A,
                Some("B") => Plate::B,
                _ => return Err(format!("plate: p = {} is not \"A\" or \"B\"", req["p"])),
            };
            cam.select_plate(p).map(|_| CameraAnswer::Json(json!({"ok": true}))).map_err(|e| e.reason)
        }
        other => Err(format!("unknown command {other:?}")),
    }
}

/// A TCS server seen by the camera simulator.
pub struct RemoteTelescope {
    conn: Mutex<Connection>,
}

impl RemoteTelescope {
    /// Connect to a TCS server.
    pub fn connect(addr: &str) -> Result<Self, DeviceError> {
        Self::connect_auth(addr, None)
    }

    /// Connect to a TCS server that wants its shared secret.
    pub fn connect_auth(addr: &str, token: Option<&str>) -> Result<Self, DeviceError> {
        let c = Connection::connect_auth("TCS server", addr, Duration::from_secs(3600), token)?;
        Ok(RemoteTelescope { conn: Mutex::new(c) })
    }

    fn call(&self, v: Value) -> Result<Value, DeviceError> {
        self.conn.lock().unwrap_or_else(|p| p.into_inner()).call(v)
    }
}

fn bad(what: &str) -> DeviceError {
    DeviceError { device: "TCS server", reason: format!("malformed {what} in the answer") }
}

impl Telescope for RemoteTelescope {
    fn now(&self) -> UtcTime {
        self.call(json!({"cmd": "time"})).ok().and_then(|v| time_from(&v)).unwrap_or(UtcTime::from_jd(2451545.0, 0.0))
    }
    fn sleep(&self, seconds: f64) {
        let _ = self.call(json!({"cmd": "sleep", "s": seconds}));
    }
    fn site_eop(&self) -> Result<(Site, EarthOrientation), DeviceError> {
        let s = self.call(json!({"cmd": "site"}))?;
        let e = self.call(json!({"cmd": "eop"}))?;
        let g = |v: &Value, k: &str| v[k].as_f64().ok_or_else(|| bad(k));
        Ok((
            Site::from_degrees(g(&s, "lon_deg")?, g(&s, "lat_deg")?, g(&s, "height_m")?),
            EarthOrientation { dut1_s: g(&e, "dut1_s")?, xp_rad: g(&e, "xp_rad")?, yp_rad: g(&e, "yp_rad")? },
        ))
    }
    fn weather(&self) -> Result<Weather, DeviceError> {
        let v = self.call(json!({"cmd": "weather"}))?;
        let g = |k: &str| v[k].as_f64().ok_or_else(|| bad(k));
        Ok(Weather {
            temperature_c: g("temperature_c")?,
            pressure_hpa: g("pressure_hpa")?,
            relative_humidity: g("relative_humidity")?,
            wavelength_um: g("wavelength_um")?,
        })
    }
    fn state(&self) -> Result<TcsState, DeviceError> {
        let v = self.call(json!({"cmd": "state"}))?;
        state_from(&v["state"]).ok_or_else(|| bad("state"))
    }
    fn header_cards(&self) -> Result<Vec<(String, CardValue, String)>, DeviceError> {
        let v = self.call(json!({"cmd": "header"}))?;
        cards_from(&v["cards"]).ok_or_else(|| bad("header"))
    }
    fn truth_over(&self, t0: &UtcTime, t1: &UtcTime) -> Result<IntervalTruth, DeviceError> {
        let v = self.call(json!({"cmd": "truth", "t0": time_json(t0), "t1": time_json(t1)}))?;
        let p = v["pointing"].as_array().ok_or_else(|| bad("pointing"))?;
        let m = v["motion"].as_array().ok_or_else(|| bad("motion"))?;
        let n = |x: Option<&Value>| x.and_then(|x| x.as_f64()).ok_or_else(|| bad("truth"));
        Ok(IntervalTruth {
            pointing: Pointing { ra_deg: n(p.first())?, dec_deg: n(p.get(1))?, sky_pa_deg: n(p.get(2))? },
            motion_arcsec: (n(m.first())?, n(m.get(1))?),
            smear_rms_arcsec: n(v.get("smear"))?,
            defocus_mm: n(v.get("defocus"))?,
        })
    }
}
