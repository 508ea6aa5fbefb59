//! The service's events as PHD2's: a [`Translator`] follows the event log and says, for each
//! service event, which PHD2 events (names and fields as PHD2 2.6 writes them) the clients get.
//! It also keeps what the methods read back: the application state, the lock position, and the
//! settling that a `guide` or `dither` call asked for (PHD2's rules: it begins once guiding
//! runs, each guiding frame is a `Settling`, it is done when the distance has stayed within
//! `pixels` for `time` seconds, failed after `timeout` seconds).
//!
//! Pure: no sockets, no threads; times come from the frames (the AG's clock).

use ag_astrometry::UtcTime;
use serde_json::{json, Map, Value};

/// PHD2's application states (`get_app_state`, `AppState`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AppState {
    /// No exposures.
    Stopped,
    /// A star is selected (the AG has acquired, guiding not started).
    Selected,
    /// Calibrating the mount (never: the AG's astrometry is its calibration).
    Calibrating,
    /// Guiding.
    Guiding,
    /// Guiding, the star lost on the last frame.
    LostLock,
    /// Paused.
    Paused,
    /// Exposures without guiding (acquisition, a focus run, a fibre calibration).
    Looping,
}

impl AppState {
    /// PHD2's name.
    pub fn name(self) -> &'static str {
        match self {
            AppState::Stopped => "Stopped",
            AppState::Selected => "Selected",
            AppState::Calibrating => "Calibrating",
            AppState::Guiding => "Guiding",
            AppState::LostLock => "LostLock",
            AppState::Paused => "Paused",
            AppState::Looping => "Looping",
        }
    }

    /// The state for the service's (its name, as in `state_changed`) and whether the star is lost.
    pub fn of(service_state: &str, lost: bool) -> AppState {
        match service_state {
            "preparing" | "acquiring" | "focusing" | "calibrating" => AppState::Looping,
            "acquired" => AppState::Selected,
            "guiding" | "dithering" if lost => AppState::LostLock,
            "guiding" | "dithering" => AppState::Guiding,
            "paused" => AppState::Paused,
            _ => AppState::Stopped,
        }
    }
}

/// A settle request: PHD2's `{pixels, time, timeout}`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SettleRequest {
    /// The distance limit (pixels).
    pub pixels: f64,
    /// How long the distance must stay within it (s; PHD2 takes whole seconds).
    pub time_s: f64,
    /// Fail after this long (s, whole seconds).
    pub timeout_s: f64,
}

/// Which call asked for the settling.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SettleOp {
    /// `guide`.
    Guide,
    /// `dither` (or `set_lock_position`, which is one).
    Dither,
}

impl SettleOp {
    fn name(self) -> &'static str {
        match self {
            SettleOp::Guide => "guide",
            SettleOp::Dither => "dither",
        }
    }
}

#[derive(Debug, Clone)]
struct Settle {
    op: SettleOp,
    req: SettleRequest,
    /// When it began (none: waiting for guiding to begin or the dither to end).
    begun: Option<UtcTime>,
    in_range_since: Option<UtcTime>,
    frames: u32,
    dropped: u32,
}

/// How the AG's numbers become PHD2's.
#[derive(Debug, Clone)]
pub struct Units {
    /// Arcsec per "pixel": the LIFU AG detector's, or the MOS CCD's pixel through the fibre
    /// relay at the plate scale (the same 13 um at 56.7 um/arcsec).
    pub arcsec_per_px: f64,
    /// The mount's name in events.
    pub mount: String,
    /// The host name in events.
    pub host: String,
    /// A correction as a pulse would have it: the guide rate (arcsec/s) of the pulse-equivalent
    /// durations in `GuideStep` (`RADuration`, `DECDuration`).
    pub guide_rate_arcsec_s: f64,
}

/// Follows the service's events; see the module docs.
#[derive(Debug, Clone)]
pub struct Translator {
    units: Units,
    state: String,
    lost: bool,
    app: AppState,
    settle: Option<Settle>,
    lock: Option<(f64, f64)>,
    /// The lock position last announced (`LockPositionSet`).
    announced_lock: Option<(f64, f64)>,
    /// When guiding began (GuideStep's `Time` counts from it).
    guiding_since: Option<UtcTime>,
    last_frame_utc: Option<UtcTime>,
    /// The last guide frame's pixels per arcsec (LIFU), for dithers and the lock position.
    jacobian: Option<[[f64; 2]; 2]>,
    avg_dist: f64,
    /// Guide as soon as acquired (a `guide` call on an OB that waits for a start).
    pub guide_when_acquired: bool,
    /// Frames were being taken (so their stop is news).
    looping: bool,
}

/// A PHD2 event: its name and the common fields (`Event`, `Timestamp`, `Host`, `Inst`).
pub fn envelope(name: &str, host: &str, fields: Value) -> Value {
    let mut m = Map::new();
    m.insert("Event".into(), json!(name));
    m.insert("Timestamp".into(), json!(round(wall_now(), 3)));
    m.insert("Host".into(), json!(host));
    m.insert("Inst".into(), json!(1));
    if let Value::Object(f) = fields {
        m.extend(f);
    }
    Value::Object(m)
}

fn wall_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

fn round(v: f64, places: i32) -> f64 {
    let k = 10f64.powi(places);
    (v * k).round() / k
}

/// A number of a JSON object (null, missing, or not a number: NaN).
fn num(v: &Value, key: &str) -> f64 {
    v.get(key).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

/// A finite value, else 0 (PHD2 writes 0 where it has nothing).
fn or0(v: f64) -> f64 {
    if v.is_finite() {
        v
    } else {
        0.0
    }
}

impl Translator {
    /// A translator that has seen nothing yet (the service idle).
    pub fn new(units: Units) -> Translator {
        Translator {
            units,
            state: "idle".into(),
            lost: false,
            app: AppState::Stopped,
            settle: None,
            lock: None,
            announced_lock: None,
            guiding_since: None,
            last_frame_utc: None,
            jacobian: None,
            avg_dist: 0.0,
            guide_when_acquired: false,
            looping: false,
        }
    }

    /// The units.
    pub fn units(&self) -> &Units {
        &self.units
    }

    /// The application state.
    pub fn app_state(&self) -> AppState {
        self.app
    }

    /// The service state last seen.
    pub fn service_state(&self) -> &str {
        &self.state
    }

    /// The lock position (detector pixels), if any.
    pub fn lock_position(&self) -> Option<(f64, f64)> {
        self.lock
    }

    /// A settling is asked for or under way.
    pub fn settling(&self) -> bool {
        self.settle.is_some()
    }

    /// The operation settling (for the reentrancy error).
    pub fn settling_op(&self) -> Option<&'static str> {
        self.settle.as_ref().map(|s| s.op.name())
    }

    /// Pixels per arcsec of pointing offset (LIFU, once a guide frame has given them).
    pub fn jacobian(&self) -> Option<[[f64; 2]; 2]> {
        self.jacobian
    }

    fn ev(&self, name: &str, fields: Value) -> Value {
        envelope(name, &self.units.host, fields)
    }

    /// What PHD2 sends a client on connection: `Version`, the lock position, the calibration
    /// (the AG's mount is always calibrated), the guiding or paused state, `AppState`.
    pub fn catch_up(&self) -> Vec<Value> {
        let mut out = vec![self.ev(
            "Version",
            json!({"PHDVersion": "2.6.11", "PHDSubver": concat!("weave-ag ", env!("CARGO_PKG_VERSION")),
                   "OverlapSupport": true, "MsgVersion": 1}),
        )];
        if let Some((x, y)) = self.lock {
            out.push(self.ev("LockPositionSet", json!({"X": round(x, 3), "Y": round(y, 3)})));
        }
        out.push(self.ev("CalibrationComplete", json!({"Mount": self.units.mount})));
        match self.app {
            AppState::Guiding => out.push(self.ev("StartGuiding", json!({}))),
            AppState::Paused => out.push(self.ev("Paused", json!({}))),
            _ => {}
        }
        out.push(self.app_state_event());
        out
    }

    fn app_state_event(&self) -> Value {
        self.ev("AppState", json!({"State": self.app.name()}))
    }

    /// Ask for a settling (`guide`, `dither`): it begins now when guiding already runs and
    /// nothing is to come first (a `guide` call while guiding), else when the service says
    /// settling begins. The events to send now.
    pub fn request_settle(&mut self, op: SettleOp, req: SettleRequest, begin_now: bool) -> Vec<Value> {
        let begun = if begin_now { self.last_frame_utc } else { None };
        let now = begin_now && begun.is_some();
        self.settle = Some(Settle { op, req, begun, in_range_since: None, frames: 0, dropped: 0 });
        if now {
            vec![self.ev("SettleBegin", json!({}))]
        } else {
            Vec::new()
        }
    }

    /// The settling asked for failed before it could begin (the command was refused, the OB
    /// could not be loaded): `SettleDone` with the reason, and an `Alert`.
    pub fn fail_settle(&mut self, why: &str) -> Vec<Value> {
        let mut out = vec![self.ev("Alert", json!({"Msg": why, "Type": "error"}))];
        if let Some(s) = self.settle.take() {
            out.push(self.ev(
                "SettleDone",
                json!({"Status": 1, "Error": why, "TotalFrames": s.frames, "DroppedFrames": s.dropped}),
            ));
        }
        self.guide_when_acquired = false;
        out
    }

    /// A service event (`kind` and its fields): the PHD2 events it makes.
    pub fn on_event(&mut self, body: &Value) -> Vec<Value> {
        let mut out = Vec::new();
        match body["kind"].as_str().unwrap_or("") {
            "state_changed" => self.state_changed(body, &mut out),
            "frame" => self.frame(body, &mut out),
            "star_lost" => self.lost = true,
            "star_found" => self.lost = false,
            "settle_begin" => {
                if let Some(s) = self.settle.as_mut().filter(|s| s.begun.is_none()) {
                    s.begun = body["utc"].as_str().and_then(|t| UtcTime::parse_iso(t).ok()).or(self.last_frame_utc);
                    out.push(self.ev("SettleBegin", json!({})));
                }
            }
            "warning" => {
                let msg = body["message"].as_str().unwrap_or("warning");
                out.push(self.ev("Alert", json!({"Msg": msg, "Type": "warning"})));
            }
            "ob_failed" => {
                let e = body["error"].as_str().unwrap_or("the OB failed");
                out.push(self.ev("Alert", json!({"Msg": format!("the OB failed: {e}"), "Type": "error"})));
            }
            _ => {}
        }
        let app = AppState::of(&self.state, self.lost);
        if app != self.app {
            self.app = app;
            out.push(self.app_state_event());
        }
        out
    }

    fn state_changed(&mut self, body: &Value, out: &mut Vec<Value>) {
        let from = std::mem::replace(&mut self.state, body["to"].as_str().unwrap_or("idle").to_string());
        let to = self.state.clone();
        let guiding = |s: &str| matches!(s, "guiding" | "dithering" | "paused");
        match (from.as_str(), to.as_str()) {
            (_, "guiding") if !guiding(&from) => {
                self.guiding_since = self.last_frame_utc;
                self.lost = false;
                self.avg_dist = 0.0;
                out.push(self.ev("StartGuiding", json!({})));
            }
            ("paused", t) if t != "paused" && guiding(t) => out.push(self.ev("Resumed", json!({}))),
            (_, "paused") => out.push(self.ev("Paused", json!({}))),
            _ => {}
        }
        if matches!(to.as_str(), "idle" | "done" | "failed" | "aborted") {
            if guiding(&from) {
                out.push(self.ev("GuidingStopped", json!({})));
            }
            if std::mem::take(&mut self.looping) {
                out.push(self.ev("LoopingExposuresStopped", json!({})));
            }
            self.announced_lock = None;
            self.jacobian = None;
            if self.lock.take().is_some() {
                out.push(self.ev("LockPositionLost", json!({})));
            }
            self.guiding_since = None;
            self.lost = false;
            self.guide_when_acquired = false;
            if let Some(s) = self.settle.take() {
                let why = match to.as_str() {
                    "failed" => format!("the OB failed: {}", body["reason"].as_str().unwrap_or("")),
                    _ => "Guiding stopped".into(),
                };
                out.push(self.ev(
                    "SettleDone",
                    json!({"Status": 1, "Error": why, "TotalFrames": s.frames, "DroppedFrames": s.dropped}),
                ));
            }
        }
    }

    /// A frame: `LoopingExposures` in acquisition, `GuideStep` (after `StarLost` when the star
    /// was not found) in guiding, the lock position when it moves, and the settling's step.
    fn frame(&mut self, body: &Value, out: &mut Vec<Value>) {
        let row = &body["row"];
        let detail = &body["detail"];
        let t = row["time_utc"].as_str().and_then(|t| UtcTime::parse_iso(t).ok());
        if t.is_some() {
            self.last_frame_utc = t;
        }
        self.looping = true;
        let frame = row["frame"].as_u64().unwrap_or(0);
        let s = self.units.arcsec_per_px;
        let hfd = num(row, "fwhm_arcsec") / s;
        let snr = num(row, "snr");
        let mass = star_mass(detail);
        if row["phase"] != "guiding" {
            let mut f = json!({"Frame": frame});
            if mass > 0.0 {
                f["StarMass"] = json!(mass.round() as i64);
                f["SNR"] = json!(round(or0(snr), 2));
                f["HFD"] = json!(round(or0(hfd), 2));
            }
            out.push(self.ev("LoopingExposures", f));
            return;
        }
        if let Some(j) = detail["px_per_arcsec"].as_array() {
            let get = |r: usize, c: usize| j.get(r).and_then(|v| v.get(c)).and_then(Value::as_f64);
            if let (Some(a), Some(b), Some(c), Some(d)) = (get(0, 0), get(0, 1), get(1, 0), get(1, 1)) {
                self.jacobian = Some([[a, b], [c, d]]);
            }
        }
        // The guide pixel follows the field slowly (refraction, about 0.001 px a frame) and
        // jumps with a dither: a move of more than LOCK_NEWS_PX from the one announced is news.
        if let Some((x, y)) = lock_of(detail) {
            let moved = self.announced_lock.is_none_or(|(lx, ly)| (lx - x).hypot(ly - y) > LOCK_NEWS_PX);
            self.lock = Some((x, y));
            if moved {
                self.announced_lock = Some((x, y));
                out.push(self.ev("LockPositionSet", json!({"X": round(x, 3), "Y": round(y, 3)})));
            }
        }
        let (ex, ey) = (num(row, "dx_arcsec"), num(row, "dy_arcsec"));
        let found = ex.is_finite() && ey.is_finite();
        let time = match (t, self.guiding_since) {
            (Some(t), Some(g)) => t.seconds_since(&g).unwrap_or(0.0),
            _ => 0.0,
        };
        let distance = if found { ex.hypot(ey) / s } else { f64::NAN };
        if found {
            self.avg_dist += 0.3 * (distance - self.avg_dist);
        }
        let error_code = (!found).then_some(if row["status"] == "no_stars" { 2 } else { 6 });
        if !found {
            out.push(self.ev(
                "StarLost",
                json!({"Frame": frame, "Time": round(time, 3), "StarMass": 0, "SNR": 0.0, "HFD": 0.0,
                       "AvgDist": round(self.avg_dist, 2), "ErrorCode": error_code.unwrap_or(2),
                       "Status": format!("guide star not found ({})", row["status"].as_str().unwrap_or("?"))}),
            ));
        }
        out.push(self.guide_step(row, detail, frame, time, error_code));
        self.settle_step(t, found, distance, out);
    }

    fn guide_step(&self, row: &Value, detail: &Value, frame: u64, time: f64, error_code: Option<i32>) -> Value {
        let s = self.units.arcsec_per_px;
        let (ex, ey) = (num(row, "dx_arcsec"), num(row, "dy_arcsec"));
        let (cx, cy) = (or0(num(row, "applied_dx_arcsec")), or0(num(row, "applied_dy_arcsec")));
        // The star's offset on the camera: measured minus the guide pixel (LIFU); MOS, the
        // East/North error in pixels (a fibre AG has no one camera position).
        let (dx, dy) = match (&detail["guide"]["x_px"], &detail["guide"]["guide_x_px"]) {
            (Value::Number(_), Value::Number(_)) => (
                num(&detail["guide"], "x_px") - num(&detail["guide"], "guide_x_px"),
                num(&detail["guide"], "y_px") - num(&detail["guide"], "guide_y_px"),
            ),
            _ => (or0(ex) / s, or0(ey) / s),
        };
        let mut f = json!({
            "Frame": frame, "Time": round(time, 3), "Mount": self.units.mount,
            "dx": round(dx, 3), "dy": round(dy, 3),
            "RADistanceRaw": round(or0(ex) / s, 3), "DECDistanceRaw": round(or0(ey) / s, 3),
            "RADistanceGuide": round(cx / s, 3), "DECDistanceGuide": round(cy / s, 3),
        });
        let pulse = |arcsec: f64| (arcsec.abs() / self.units.guide_rate_arcsec_s * 1000.0).round() as i64;
        if pulse(cx) > 0 {
            f["RADuration"] = json!(pulse(cx));
            f["RADirection"] = json!(if cx > 0.0 { "East" } else { "West" });
        }
        if pulse(cy) > 0 {
            f["DECDuration"] = json!(pulse(cy));
            f["DECDirection"] = json!(if cy > 0.0 { "North" } else { "South" });
        }
        f["StarMass"] = json!(star_mass(detail).round() as i64);
        f["SNR"] = json!(round(or0(num(row, "snr")), 2));
        f["HFD"] = json!(round(or0(num(row, "fwhm_arcsec") / s), 2));
        f["AvgDist"] = json!(round(self.avg_dist, 2));
        if let Some(c) = error_code {
            f["ErrorCode"] = json!(c);
        }
        self.ev("GuideStep", f)
    }

    /// PHD2's settling rule, on the AG's clock (the frames' times).
    fn settle_step(&mut self, t: Option<UtcTime>, found: bool, distance: f64, out: &mut Vec<Value>) {
        let Some(t) = t else { return };
        let Some(st) = self.settle.as_mut() else { return };
        let Some(begun) = st.begun else { return };
        st.frames += 1;
        if !found {
            st.dropped += 1;
        }
        let in_range = found && distance <= st.req.pixels;
        let mut done = None;
        let mut time_in_range = 0.0;
        if in_range {
            match st.in_range_since {
                None if st.req.time_s <= 0.0 => done = Some(None),
                None => st.in_range_since = Some(t),
                Some(since) => {
                    time_in_range = t.seconds_since(&since).unwrap_or(0.0);
                    if time_in_range + 1e-6 >= st.req.time_s {
                        done = Some(None);
                    }
                }
            }
        } else {
            st.in_range_since = None;
        }
        if done.is_none() && t.seconds_since(&begun).unwrap_or(0.0) + 1e-6 >= st.req.timeout_s {
            done = Some(Some("timed-out waiting for guider to settle"));
        }
        let fields = match done {
            Some(error) => {
                let mut f = json!({"Status": i32::from(error.is_some()), "TotalFrames": st.frames, "DroppedFrames": st.dropped});
                if let Some(e) = error {
                    f["Error"] = json!(e);
                }
                self.settle = None;
                ("SettleDone", f)
            }
            None => (
                "Settling",
                json!({"Distance": round(or0(distance), 2), "Time": round(time_in_range, 1),
                       "SettleTime": round(st.req.time_s, 1), "StarLocked": found}),
            ),
        };
        out.push(self.ev(fields.0, fields.1));
    }
}

/// How far the lock position moves (px) before it is announced again.
pub const LOCK_NEWS_PX: f64 = 0.1;

/// The lock position of a frame's detail: the LIFU guide pixel, or the first MOS fibre's
/// expected centroid on the MOS CCD.
fn lock_of(detail: &Value) -> Option<(f64, f64)> {
    let g = &detail["guide"];
    if let (Some(x), Some(y)) = (g["guide_x_px"].as_f64(), g["guide_y_px"].as_f64()) {
        return Some((x, y));
    }
    let f = detail["fibres"].as_array()?.first()?;
    Some((f["expected_x_px"].as_f64()?, f["expected_y_px"].as_f64()?))
}

/// The guide star's flux (ADU): LIFU's guide star, or the sum over the MOS fibres found.
fn star_mass(detail: &Value) -> f64 {
    if let Some(f) = detail["guide"]["flux_adu"].as_f64() {
        return f.max(0.0);
    }
    detail["fibres"]
        .as_array()
        .map(|fs| fs.iter().filter_map(|f| f["flux_adu"].as_f64()).filter(|f| f.is_finite()).sum::<f64>().max(0.0))
        .unwrap_or(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn units() -> Units {
        Units { arcsec_per_px: 0.25, mount: "WHT TCS".into(), host: "test".into(), guide_rate_arcsec_s: 7.5 }
    }

    fn state(to: &str) -> Value {
        json!({"kind": "state_changed", "from": "x", "to": to, "reason": "test"})
    }

    fn guide_frame(k: u64, t: &str, dx: Option<f64>) -> Value {
        json!({"kind": "frame", "row": {"frame": k, "time_utc": t, "phase": "guiding", "dx_arcsec": dx, "dy_arcsec": dx.map(|_| 0.0),
               "applied_dx_arcsec": 0.1, "applied_dy_arcsec": -0.2, "snr": 40.0, "fwhm_arcsec": 0.75, "status": if dx.is_some() {"guiding"} else {"lost"}},
               "detail": {"guide": {"x_px": 100.5, "y_px": 200.0, "guide_x_px": 100.0, "guide_y_px": 200.25, "flux_adu": 12345.6}}})
    }

    fn names(v: &[Value]) -> Vec<&str> {
        v.iter().map(|e| e["Event"].as_str().unwrap()).collect()
    }

    #[test]
    fn a_guide_settles_by_phd2s_rule_on_the_frames_clock() {
        let mut tr = Translator::new(units());
        assert_eq!(names(&tr.on_event(&state("acquiring"))), ["AppState"]);
        assert!(tr
            .request_settle(SettleOp::Guide, SettleRequest { pixels: 1.0, time_s: 10.0, timeout_s: 60.0 }, false)
            .is_empty());
        assert_eq!(names(&tr.on_event(&state("guiding"))), ["StartGuiding", "AppState"]);
        let begin = tr.on_event(&json!({"kind": "settle_begin", "utc": "2026-03-10T23:00:00Z"}));
        assert_eq!(names(&begin), ["SettleBegin"]);
        // 0.5 arcsec = 2 px: out of range; then 0.2 arcsec = 0.8 px, in range from 23:00:05.
        let e = tr.on_event(&guide_frame(1, "2026-03-10T23:00:00Z", Some(0.5)));
        assert_eq!(names(&e), ["LockPositionSet", "GuideStep", "Settling"]);
        let step = &e[1];
        assert_eq!(
            (step["dx"].as_f64(), step["dy"].as_f64()),
            (Some(0.5), Some(-0.25)),
            "camera offset from the guide pixel"
        );
        assert_eq!(step["RADistanceRaw"].as_f64(), Some(2.0));
        assert_eq!(step["RADuration"].as_i64(), Some(13), "0.1 arcsec at 7.5 arcsec/s");
        assert_eq!((step["RADirection"].as_str(), step["DECDirection"].as_str()), (Some("East"), Some("South")));
        assert_eq!(step["StarMass"].as_i64(), Some(12346));
        assert_eq!(step["HFD"].as_f64(), Some(3.0));
        assert_eq!(e[2]["StarLocked"], true);
        assert_eq!(e[2]["Distance"].as_f64(), Some(2.0));
        for (k, t) in [(2, "05"), (3, "10")] {
            let e = tr.on_event(&guide_frame(k, &format!("2026-03-10T23:00:{t}Z"), Some(0.2)));
            assert_eq!(names(&e), ["GuideStep", "Settling"]);
        }
        assert!(tr.settling());
        let e = tr.on_event(&guide_frame(4, "2026-03-10T23:00:15Z", Some(0.2)));
        assert_eq!(names(&e), ["GuideStep", "SettleDone"]);
        assert_eq!((e[1]["Status"].as_i64(), e[1]["TotalFrames"].as_i64()), (Some(0), Some(4)));
        assert!(!tr.settling());
    }

    #[test]
    fn a_lost_star_is_a_star_lost_a_dropped_frame_and_lost_lock_and_a_timeout_fails_the_settling() {
        let mut tr = Translator::new(units());
        tr.on_event(&state("guiding"));
        tr.on_event(&guide_frame(1, "2026-03-10T23:00:00Z", Some(0.1)));
        assert_eq!(
            names(&tr.request_settle(
                SettleOp::Dither,
                SettleRequest { pixels: 0.1, time_s: 5.0, timeout_s: 10.0 },
                true
            )),
            ["SettleBegin"]
        );
        let e = tr.on_event(&guide_frame(2, "2026-03-10T23:00:05Z", None));
        assert_eq!(names(&e), ["StarLost", "GuideStep", "Settling"]);
        assert_eq!(e[1]["ErrorCode"].as_i64(), Some(6));
        assert_eq!(e[2]["StarLocked"], false);
        let e = tr.on_event(&json!({"kind": "star_lost"}));
        assert_eq!(names(&e), ["AppState"]);
        assert_eq!(tr.app_state(), AppState::LostLock);
        let e = tr.on_event(&guide_frame(3, "2026-03-10T23:00:10Z", Some(1.0)));
        let done = e.iter().find(|v| v["Event"] == "SettleDone").unwrap();
        assert_eq!((done["Status"].as_i64(), done["DroppedFrames"].as_i64()), (Some(1), Some(1)), "{done}");
        assert_eq!(done["Error"], "timed-out waiting for guider to settle");
        // The OB ends: guiding stopped, exposures stopped, the lock lost, in PHD2's order.
        let e = tr.on_event(&state("done"));
        assert_eq!(names(&e), ["GuidingStopped", "LoopingExposuresStopped", "LockPositionLost", "AppState"]);
        assert_eq!(tr.app_state(), AppState::Stopped);
    }

    #[test]
    fn warnings_and_a_failed_ob_are_alerts() {
        let mut tr = Translator::new(units());
        let e = tr.on_event(&json!({"kind": "warning", "message": "camera: camera timed out: no correction sent"}));
        assert_eq!(names(&e), ["Alert"]);
        assert_eq!(
            (e[0]["Type"].as_str(), e[0]["Msg"].as_str()),
            (Some("warning"), Some("camera: camera timed out: no correction sent"))
        );
        let e = tr.on_event(&json!({"kind": "ob_failed", "error": "the simulated telescope cannot observe the field"}));
        assert_eq!((e[0]["Event"].as_str(), e[0]["Type"].as_str()), (Some("Alert"), Some("error")));
        assert!(e[0]["Msg"].as_str().unwrap().contains("cannot observe"));
        // Events the PHD2 side has no word for make none.
        assert!(tr.on_event(&json!({"kind": "correction", "dx_arcsec": 0.1})).is_empty());
    }

    #[test]
    fn a_settling_pending_when_the_ob_ends_fails_and_pause_and_resume_are_events() {
        let mut tr = Translator::new(units());
        tr.on_event(&state("guiding"));
        assert_eq!(names(&tr.on_event(&state("paused"))), ["Paused", "AppState"]);
        assert_eq!(names(&tr.on_event(&state("guiding"))), ["Resumed", "AppState"]);
        tr.request_settle(SettleOp::Guide, SettleRequest { pixels: 1.0, time_s: 1.0, timeout_s: 9.0 }, false);
        let e = tr.on_event(&state("aborted"));
        let done = e.iter().find(|v| v["Event"] == "SettleDone").unwrap();
        assert_eq!((done["Status"].as_i64(), done["Error"].as_str()), (Some(1), Some("Guiding stopped")));
        let c = tr.catch_up();
        assert_eq!(names(&c), ["Version", "CalibrationComplete", "AppState"]);
        assert_eq!(c[0]["MsgVersion"], 1);
    }
}
