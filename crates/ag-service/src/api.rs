//! The control API: HTTP + JSON under `/api/v1`, events as a WebSocket (or a long poll), an
//! OpenAPI document generated from the same route table the dispatcher uses.
//!
//! Requests are served by a few worker threads; each only parses, checks and sends a message to
//! the guide thread, so no client can slow the guide loop. Bodies are limited to 64 KiB,
//! WebSocket clients to 128 at once (each on its own thread, which blocks only itself when its client stops reading).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::time::Duration;

use crate::http::Request;
use ag_guide::engine::Command;
use serde_json::{json, Value};

use crate::ob::ObRequest;
use crate::runner::{Control, Inbox, Operation, ServiceState, Shared};

/// Largest request body (bytes).
pub const MAX_BODY: usize = 64 * 1024;
/// WebSocket clients at once.
pub const MAX_EVENT_CLIENTS: usize = 128;

/// The routes: method, path, whether it changes anything (token-protected), what it does.
pub const ROUTES: &[(&str, &str, bool, &str)] = &[
    ("GET", "/api/v1/status", false, "The AG's state, the OB loaded, the last frame, the last event's number, and the observatory's state as read from the noticeboard (weave:tcs:state, weave:tcs:weather)."),
    ("GET", "/api/v1/openapi.json", false, "This API described as OpenAPI 3.0."),
    ("GET", "/api/v1/telemetry", false, "Telemetry rows kept: after row `after` (query; 0 = all), and with `since` (query, ISO 8601 UTC) only frames at mid-exposure after that time."),
    ("GET", "/api/v1/frame.fits", false, "The latest AG frame as FITS, with its header (404 before the first)."),
    ("GET", "/api/v1/frame.png", false, "The latest AG frame as an 8-bit PNG, asinh stretch about the median (404 before the first)."),
    ("GET", "/api/v1/events", false, "Events after `since` (query): a WebSocket when asked to upgrade, else a long poll (JSON, up to 1 s)."),
    ("POST", "/api/v1/ob", true, "Load an OB: {mode (lifu, mos), ob_id, field {ra_deg, dec_deg, sky_pa_deg}, exposures, exposure_s, readout_s, auto_guide, settle {arcsec, time_s, timeout_s}; LIFU: guide_star, dithers; MOS: fibres (FIBRES.csv as a list, or \"auto\"), seeing_arcsec; simulated devices: faults (KIND@START+DURATION,..., seconds from the load: camera_timeout, camera_restart, blank_frame, corrupt_frame, tcs_refuses, tcs_drop, cloud, trail, saturated, rotator_glitch)}."),
    ("POST", "/api/v1/acquire", true, "Begin the loaded OB: preparation, then acquisition; returns at once."),
    ("POST", "/api/v1/guide/start", true, "Start guiding (an OB loaded with auto_guide false, once acquired)."),
    ("POST", "/api/v1/guide/stop", true, "Stop: the OB ends at the next frame boundary, the guide loop opened."),
    ("POST", "/api/v1/pause", true, "Take no further exposure until resumed."),
    ("POST", "/api/v1/resume", true, "Continue after a pause."),
    ("POST", "/api/v1/abort", true, "End the OB now (the action in flight finishes; the loop is opened)."),
    ("POST", "/api/v1/dither", true, "Move the field between guide frames: {dx_arcsec, dy_arcsec}."),
    ("POST", "/api/v1/exposure", true, "Exposure time of the following frames of the current phase: {seconds}."),
    ("POST", "/api/v1/guide-star", true, "Guide on another catalogue star: {source_id}."),
    ("POST", "/api/v1/focus", true, "A focus run, no OB in flight (state focusing): {mode (mos, lifu, internal), steps, step_mm, seeing_arcsec}; the result arrives as operation_result."),
    ("POST", "/api/v1/calibrate", true, "A MOS fibre calibration, no OB in flight (state calibrating): {kind (positions, orientations)}; the result arrives as operation_result."),
];

/// The OpenAPI document, from [`ROUTES`].
pub fn openapi() -> Value {
    let mut paths = serde_json::Map::new();
    for (method, path, mutating, what) in ROUTES {
        let mut op = json!({
            "summary": what,
            "responses": {
                "200": {"description": "done; JSON body"},
                "400": {"description": "bad input: {error, field, reason}"},
                "409": {"description": "not in this state: {error, state}"},
            }
        });
        if *mutating {
            op["security"] = json!([{"bearer": []}]);
            op["responses"]["401"] = json!({"description": "a token is required"});
        }
        let entry = paths.entry(path.to_string()).or_insert_with(|| json!({}));
        entry[method.to_ascii_lowercase()] = op;
    }
    json!({
        "openapi": "3.0.3",
        "info": {"title": "weave-ag control API", "version": "1"},
        "paths": paths,
        "components": {"securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}}},
    })
}

/// The API's state.
pub struct Api {
    pub(crate) shared: Arc<Shared>,
    pub(crate) inbox: Mutex<Sender<Inbox>>,
    pub(crate) token: Option<String>,
    pub(crate) ws_clients: AtomicUsize,
    /// The service is stopping: event clients are closed.
    pub(crate) closing: std::sync::atomic::AtomicBool,
    /// How long loading an OB may take: it includes the slew (and on INDI devices the camera's
    /// orientation and the pulse calibration), which simulated devices do at once.
    pub(crate) load_timeout: Duration,
}

use std::sync::Mutex;

fn reply_json(req: Request, code: u16, body: &Value) {
    req.respond(code, &[("Content-Type", "application/json")], body.to_string().as_bytes());
}

fn error(req: Request, code: u16, msg: &str, extra: Value) {
    let mut body = json!({"error": msg});
    if let (Some(b), Some(e)) = (body.as_object_mut(), extra.as_object()) {
        b.extend(e.clone());
    }
    reply_json(req, code, &body);
}

fn query(url: &str, key: &str) -> Option<String> {
    let q = url.split_once('?')?.1;
    q.split('&').find_map(|kv| kv.split_once('=').filter(|(k, _)| *k == key).map(|(_, v)| v.to_string()))
}

impl Api {
    fn send(&self, msg: Control) -> bool {
        self.inbox.lock().unwrap_or_else(|p| p.into_inner()).send(Inbox::Control(msg)).is_ok()
    }

    /// Serve one request.
    pub fn handle(self: &Arc<Self>, req: Request) {
        let url = req.url.clone();
        let path = url.split('?').next().unwrap_or("").to_string();
        let method = req.method.clone();
        if method == "GET" {
            if let Some((body, kind)) = crate::web::asset(&path) {
                req.respond(200, &[("Content-Type", kind), ("Cache-Control", "no-cache")], body.as_bytes());
                return;
            }
        }
        let Some(&(_, _, mutating, _)) = ROUTES.iter().find(|(m, p, _, _)| *p == path && *m == method) else {
            if ROUTES.iter().any(|(_, p, _, _)| *p == path) {
                return error(req, 405, &format!("{method} is not allowed on {path}"), json!({}));
            }
            return error(req, 404, &format!("no route {path}"), json!({}));
        };
        if mutating {
            if let Some(t) = &self.token {
                if req.header("Authorization") != Some(&format!("Bearer {t}")) {
                    return error(req, 401, "this endpoint needs the bearer token", json!({}));
                }
            }
        }
        // The body's size is bounded by the HTTP layer (MAX_BODY).
        let body = match std::str::from_utf8(&req.body) {
            Ok(b) => b.to_string(),
            Err(_) => return error(req, 400, "the body is not UTF-8 text", json!({"field": "body"})),
        };
        match path.as_str() {
            "/api/v1/status" => {
                let mut s = self.shared.status.lock().unwrap_or_else(|p| p.into_inner()).clone();
                s.frame_latency_ms.refresh();
                let mut body = json!(s);
                body["auth_required"] = json!(self.token.is_some());
                let o = self.shared.observatory.lock().unwrap_or_else(|p| p.into_inner()).clone();
                body["observatory"] = json!({
                    "tcs_state": o.tcs_state,
                    "weather": o.weather.map(|w| json!({"utc": w.utc.to_iso(), "temperature_c": w.temperature_c,
                        "pressure_hpa": w.pressure_hpa, "relative_humidity": w.relative_humidity, "wind_m_s": w.wind_m_s})),
                    "weather_error": o.weather_error,
                    "source": "noticeboard",
                });
                reply_json(req, 200, &body)
            }
            "/api/v1/openapi.json" => reply_json(req, 200, &openapi()),
            "/api/v1/telemetry" => self.telemetry(req, &url),
            "/api/v1/events" => self.events(req, &url),
            "/api/v1/frame.fits" | "/api/v1/frame.png" => self.frame(req, &path),
            "/api/v1/ob" => match ObRequest::parse(&body) {
                Ok(ob) => {
                    let (tx, rx) = std::sync::mpsc::channel();
                    if !self.send(Control::Load(Box::new(ob), tx)) {
                        return error(req, 503, "the guide thread has stopped", json!({}));
                    }
                    match rx.recv_timeout(self.load_timeout) {
                        Ok(Ok(id)) => reply_json(req, 201, &json!({"ob_id": id})),
                        Ok(Err((why, state))) => error(req, 409, &why, json!({"state": state})),
                        Err(_) => error(req, 503, "the guide thread did not answer", json!({})),
                    }
                }
                Err(e) => error(req, 400, &e.to_string(), json!({"field": e.field, "reason": e.reason})),
            },
            "/api/v1/focus" | "/api/v1/calibrate" => {
                let op = if path.ends_with("focus") {
                    crate::ob::focus_request(&body).map(Operation::Focus)
                } else {
                    crate::ob::calibration_request(&body).map(Operation::Calibrate)
                };
                match op {
                    Ok(op) => {
                        let (tx, rx) = std::sync::mpsc::channel();
                        self.send(Control::Operation(op, tx));
                        self.verdict(req, rx, if path.ends_with("focus") { "focus" } else { "calibrate" })
                    }
                    Err(e) => error(req, 400, &e.to_string(), json!({"field": e.field, "reason": e.reason})),
                }
            }
            "/api/v1/acquire" => {
                let (tx, rx) = std::sync::mpsc::channel();
                self.send(Control::Start(tx));
                self.verdict(req, rx, "acquire")
            }
            other => match command_of(other, &body) {
                Ok(c) => {
                    let (tx, rx) = std::sync::mpsc::channel();
                    let name = c.name();
                    self.send(Control::Command(c, tx));
                    self.verdict(req, rx, name)
                }
                Err((field, reason)) => {
                    error(req, 400, &format!("{field}: {reason}"), json!({"field": field, "reason": reason}))
                }
            },
        }
    }

    /// `GET /api/v1/telemetry?after=N&since=ISO`.
    fn telemetry(&self, req: Request, url: &str) {
        let after: usize = match query(url, "after").map(|v| v.parse()) {
            None => 0,
            Some(Ok(n)) => n,
            Some(Err(_)) => {
                return error(req, 400, "after: not a row count", json!({"field": "after"}));
            }
        };
        let since = match query(url, "since").map(|v| ag_astrometry::UtcTime::parse_iso(&v)) {
            None => None,
            Some(Ok(t)) => Some(t),
            Some(Err(e)) => {
                return error(req, 400, &format!("since: {e}"), json!({"field": "since"}));
            }
        };
        let later = |r: &ag_telemetry::TelemetryRow| match &since {
            None => true,
            Some(t) => ag_astrometry::UtcTime::parse_iso(&r.time_utc)
                .ok()
                .and_then(|u| u.seconds_since(t).ok())
                .is_some_and(|d| d > 0.0),
        };
        let rows: Vec<_> = self
            .shared
            .telemetry
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .skip(after)
            .filter(|r| later(r))
            .cloned()
            .collect();
        reply_json(req, 200, &json!({"after": after, "rows": rows}))
    }

    /// `GET /api/v1/frame.fits` or `.png`.
    fn frame(&self, req: Request, path: &str) {
        let Some(latest) = self.shared.latest_frame.lock().unwrap_or_else(|p| p.into_inner()).clone() else {
            return error(req, 404, "no frame yet", json!({}));
        };
        if path.ends_with(".fits") {
            // Encoded once per frame, by the first viewer's request (outside the lock), and kept
            // for the others unless a newer frame has come meanwhile.
            let bytes = match latest.fits {
                Some(b) => b,
                None => {
                    let b: Arc<[u8]> = ag_imaging::write_fits(&latest.image, ag_imaging::Storage::Float32, &[]).into();
                    let mut slot = self.shared.latest_frame.lock().unwrap_or_else(|p| p.into_inner());
                    if let Some(l) = slot.as_mut().filter(|l| Arc::ptr_eq(&l.image, &latest.image)) {
                        l.fits = Some(b.clone());
                    }
                    b
                }
            };
            req.respond(200, &[("Content-Type", "application/fits")], &bytes);
            return;
        }
        let bytes = match png_of(&latest.image) {
            Ok(b) => b,
            Err(e) => return error(req, 500, &format!("PNG: {e}"), json!({})),
        };
        req.respond(200, &[("Content-Type", "image/png")], &bytes);
    }

    fn verdict(&self, req: Request, rx: std::sync::mpsc::Receiver<Result<u64, (String, ServiceState)>>, name: &str) {
        match rx.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(id)) => reply_json(req, 202, &json!({"accepted": name, "operation": id})),
            Ok(Err((why, state))) => error(req, 409, &why, json!({"state": state})),
            Err(_) => error(req, 503, "the guide thread did not answer", json!({})),
        }
    }

    fn events(self: &Arc<Self>, req: Request, url: &str) {
        let since: u64 = query(url, "since").and_then(|v| v.parse().ok()).unwrap_or(0);
        let key = req.header("Sec-WebSocket-Key").map(str::to_string);
        let Some(key) = key else {
            // A long poll: what came after `since`, waiting up to 1 s for something.
            let (events, lost) = self.shared.events.since(since, Duration::from_secs(1));
            return reply_json(req, 200, &json!({"events": events, "lost": lost}));
        };
        if self.ws_clients.fetch_add(1, Ordering::SeqCst) >= MAX_EVENT_CLIENTS {
            self.ws_clients.fetch_sub(1, Ordering::SeqCst);
            return error(req, 503, &format!("at most {MAX_EVENT_CLIENTS} event clients at once"), json!({}));
        }
        let accept = tungstenite::handshake::derive_accept_key(key.as_bytes());
        let headers = [("Upgrade", "websocket"), ("Connection", "Upgrade"), ("Sec-WebSocket-Accept", accept.as_str())];
        // A client that stops reading for 30 s is dropped, freeing its place.
        let upgraded =
            req.upgrade(&headers).and_then(|s| s.set_write_timeout(Some(Duration::from_secs(30))).map(|_| s));
        let Ok(stream) = upgraded else {
            self.ws_clients.fetch_sub(1, Ordering::SeqCst);
            return;
        };
        let api = self.clone();
        std::thread::spawn(move || {
            let mut ws = tungstenite::WebSocket::from_raw_socket(stream, tungstenite::protocol::Role::Server, None);
            let mut last = since;
            'serve: loop {
                if api.closing.load(Ordering::SeqCst) {
                    let _ = ws.close(None);
                    let _ = ws.flush();
                    break;
                }
                let (events, lost) = api.shared.events.since(last, Duration::from_secs(1));
                if lost {
                    let note = json!({"kind": "events_lost", "after": last}).to_string();
                    if ws.send(tungstenite::Message::text(note)).is_err() {
                        break;
                    }
                }
                for e in events {
                    last = e.seq;
                    let text = serde_json::to_string(&e).unwrap_or_default();
                    if ws.send(tungstenite::Message::text(text)).is_err() {
                        break 'serve;
                    }
                }
                if ws.flush().is_err() {
                    break;
                }
            }
            api.ws_clients.fetch_sub(1, Ordering::SeqCst);
        });
    }
}

/// An 8-bit greyscale PNG of an image: asinh stretch about the median up to the 99.8th
/// percentile, so faint stars and the sky both show.
pub fn png_of(image: &ag_imaging::Image) -> Result<Vec<u8>, String> {
    let mut sorted: Vec<f32> = image.data.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let med = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0) as f64;
    let hi = sorted.get(sorted.len() * 998 / 1000).copied().unwrap_or(1.0) as f64;
    let soft = ((hi - med) / 50.0).max(1e-6);
    let norm = ((hi - med) / soft).asinh().max(1e-12);
    // FITS rows run bottom to top; a PNG's top to bottom.
    let mut pixels = Vec::with_capacity(image.nx * image.ny);
    for y in (0..image.ny).rev() {
        for x in 0..image.nx {
            let v = image.data[y * image.nx + x] as f64;
            let t = if v.is_finite() { (((v - med).max(0.0) / soft).asinh() / norm).clamp(0.0, 1.0) } else { 0.0 };
            pixels.push((255.0 * t) as u8);
        }
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, image.nx as u32, image.ny as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| e.to_string())?;
        w.write_image_data(&pixels).map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// An engine command from a route and its body: the JSON field at fault and why, when bad.
fn command_of(path: &str, body: &str) -> Result<Command, (String, String)> {
    let value = |body: &str| -> Result<Value, (String, String)> {
        serde_json::from_str(body).map_err(|e| ("body".to_string(), format!("not JSON: {e}")))
    };
    let number = |v: &Value, key: &str| -> Result<f64, (String, String)> {
        match v.get(key) {
            Some(Value::Number(n)) => n.as_f64().ok_or((key.into(), "not a number".into())),
            Some(other) => Err((key.into(), format!("{other} is not a number"))),
            None => Err((key.into(), "missing".into())),
        }
    };
    Ok(match path {
        "/api/v1/guide/start" => Command::StartGuiding,
        "/api/v1/guide/stop" => Command::Stop,
        "/api/v1/pause" => Command::Pause,
        "/api/v1/resume" => Command::Resume,
        "/api/v1/abort" => Command::Abort,
        "/api/v1/dither" => {
            let v = value(body)?;
            Command::Dither { dx_arcsec: number(&v, "dx_arcsec")?, dy_arcsec: number(&v, "dy_arcsec")? }
        }
        "/api/v1/exposure" => Command::SetExposure { seconds: number(&value(body)?, "seconds")? },
        "/api/v1/guide-star" => {
            let v = value(body)?;
            match v.get("source_id").and_then(Value::as_i64) {
                Some(id) => Command::SetGuideStar { source_id: id },
                None => return Err(("source_id".into(), "missing or not an integer".into())),
            }
        }
        other => return Err(("path".into(), format!("{other} is not a command"))),
    })
}
