//! The PHD2 front end against a client nobody here wrote: the `phd2` crate (0.2, a PHD2 client
//! on tokio) drives a whole simulated OB through the PHD2 port alone, and our events are checked
//! field by field against event logs recorded from a real PHD2 2.6.11 (`tests/data/phd2`, from
//! the crate's repository). Bad input on raw sockets gets PHD2's answers while guiding goes on.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ag_astrometry::UtcTime;
use ag_service::{Service, ServiceConfig, SimSetup};
use common::*;
use phd2::serialization::{Event, ServerEvent, Settle, State};
use phd2::Phd2Connection;
use serde_json::{json, Value};

fn phd2_service(speed: f64) -> Service {
    Service::start(ServiceConfig {
        listen: "127.0.0.1:0".into(),
        token: None,
        sim: SimSetup {
            start: UtcTime::parse_iso("2026-03-10T23:30:00Z").unwrap(),
            speed: Some(speed),
            seed: 7,
            out: None,
            devices: Default::default(),
        },
        event_history: 100_000,
        telemetry_history: 100_000,
        redis: None,
        phd2: Some("127.0.0.1:0".into()),
    })
    .unwrap()
}

/// Every line a raw client reads, as JSON.
struct Raw {
    stream: TcpStream,
    lines: BufReader<TcpStream>,
}

impl Raw {
    fn connect(s: &Service) -> Raw {
        let stream = TcpStream::connect(s.phd2_addr.unwrap()).unwrap();
        stream.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        Raw { lines: BufReader::new(stream.try_clone().unwrap()), stream }
    }

    fn next(&mut self) -> Value {
        let mut l = String::new();
        self.lines.read_line(&mut l).unwrap();
        assert!(l.ends_with("\r\n"), "PHD2's lines end in CRLF: {l:?}");
        serde_json::from_str(&l).unwrap_or_else(|e| panic!("{e}: {l:?}"))
    }

    /// Send a line; the next line that is not an event.
    fn ask(&mut self, line: &str) -> Value {
        self.stream.write_all(line.as_bytes()).unwrap();
        self.stream.write_all(b"\r\n").unwrap();
        loop {
            let v = self.next();
            if v.get("Event").is_none() {
                return v;
            }
        }
    }
}

/// The JSON type of a value, numbers split into integers and reals as the text has them.
fn jtype(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "bool",
        Value::Number(n) if n.is_f64() => "real",
        Value::Number(_) => "integer",
        Value::String(_) => "string",
        Value::Array(_) => "array",
        Value::Object(_) => "object",
    }
}

/// Per event type of the recorded PHD2 logs: each field's JSON type, and the fields every
/// instance has.
fn recorded() -> BTreeMap<String, (BTreeMap<String, &'static str>, BTreeSet<String>)> {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/phd2");
    let mut out: BTreeMap<String, (BTreeMap<String, &'static str>, BTreeSet<String>)> = BTreeMap::new();
    for f in ["session.log", "events-2023-05-21.log"] {
        for line in std::fs::read_to_string(format!("{dir}/{f}")).unwrap().lines() {
            let v: Value = serde_json::from_str(line).unwrap();
            let name = v["Event"].as_str().unwrap().to_string();
            let fields: BTreeSet<String> = v.as_object().unwrap().keys().cloned().collect();
            let entry = out.entry(name).or_insert_with(|| (BTreeMap::new(), fields.clone()));
            for (k, x) in v.as_object().unwrap() {
                let t = entry.0.entry(k.clone()).or_insert(jtype(x));
                assert_eq!(*t, jtype(x), "the recorded logs agree on {k}'s type");
            }
            entry.1 = entry.1.intersection(&fields).cloned().collect();
        }
    }
    out
}

/// Events received, with the time each was read.
type Seen = Arc<Mutex<Vec<(Instant, Value)>>>;

/// Wait for an event matching `want` after index `from` (wall time `secs` at most).
fn wait_for(seen: &Seen, from: usize, secs: u64, what: &str, want: impl Fn(&Value) -> bool) -> (usize, Value) {
    let t0 = Instant::now();
    loop {
        {
            let s = seen.lock().unwrap();
            if let Some(k) = (from..s.len()).find(|&k| want(&s[k].1)) {
                return (k, s[k].1.clone());
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(secs), "no {what} within {secs} s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn named(name: &'static str) -> impl Fn(&Value) -> bool {
    move |v| v["Event"] == name
}

#[test]
fn a_whole_ob_driven_by_the_phd2_crate_alone_with_phd2s_events_and_telemetry_that_agree() {
    let s = phd2_service(50.0);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let addr = s.phd2_addr.unwrap();
    let seen: Seen = Default::default();
    let (phd2, mut events) = rt.block_on(async {
        let stream = tokio::net::TcpStream::connect(addr).await.unwrap();
        Phd2Connection::from(stream)
    });
    // The crate parses each event into its types; we keep both (a raw client beside it reads
    // the same lines as JSON).
    let parsed: Arc<Mutex<Vec<ServerEvent>>> = Default::default();
    let p2 = parsed.clone();
    rt.spawn(async move {
        while let Some(e) = events.recv().await {
            p2.lock().unwrap().push(e);
        }
    });
    let raw = Raw::connect(&s);
    let raw_seen = seen.clone();
    let mut raw_lines = BufReader::new(raw.stream.try_clone().unwrap());
    raw.stream.set_read_timeout(None).unwrap();
    std::thread::spawn(move || {
        let mut l = String::new();
        while raw_lines.read_line(&mut l).is_ok_and(|n| n > 0) {
            if let Ok(v) = serde_json::from_str::<Value>(&l) {
                raw_seen.lock().unwrap().push((Instant::now(), v));
            }
            l.clear();
        }
    });
    let ok = |f: std::pin::Pin<Box<dyn std::future::Future<Output = Result<isize, phd2::ClientError>> + '_>>| {
        rt.block_on(f).unwrap_or_else(|e| panic!("{e:?}"))
    };

    // The state on connection, as PHD2 tells it.
    let (_, v) = wait_for(&seen, 0, 10, "Version", named("Version"));
    assert_eq!(v["MsgVersion"], 1);
    wait_for(&seen, 0, 10, "AppState", named("AppState"));
    assert_eq!(rt.block_on(phd2.get_app_state()).unwrap(), State::Stopped);
    assert!(rt.block_on(phd2.get_connected()).unwrap());
    assert!(rt.block_on(phd2.get_calibrated()).unwrap());
    let profiles = rt.block_on(phd2.get_profiles()).unwrap();
    assert_eq!(profiles.iter().map(|p| p.name.as_str()).collect::<Vec<_>>(), ["WEAVE LIFU", "WEAVE MOS"]);
    ok(Box::pin(phd2.set_profile(1)));
    assert_eq!(rt.block_on(phd2.get_profile()).unwrap().name, "WEAVE LIFU");
    let eq = rt.block_on(phd2.get_current_equipment()).unwrap();
    assert!(eq["camera"].connected && eq["mount"].connected, "{eq:?}");
    let scale = rt.block_on(phd2.get_pixel_scale()).unwrap();
    assert!((scale - 0.229).abs() < 1e-9, "the LIFU AG detector's 0.229 arcsec/px: {scale}");
    assert_eq!(rt.block_on(phd2.get_lock_position()).unwrap(), None);
    assert!(rt.block_on(phd2.get_exposure()).unwrap() > Duration::ZERO);

    // Guide: PHD2 answers at once, settling follows the acquisition.
    let t0 = Instant::now();
    ok(Box::pin(phd2.guide(Settle::new(1.5, Duration::from_secs(10), Duration::from_secs(300)), None, None)));
    assert!(t0.elapsed() < Duration::from_secs(1), "guide answers at once");
    // A second guide while settling is PHD2's error 1.
    let second =
        rt.block_on(phd2.guide(Settle::new(1.5, Duration::from_secs(10), Duration::from_secs(300)), None, None));
    assert!(matches!(&second, Err(phd2::ClientError::RpcError(e)) if e["code"] == 1), "{second:?}");
    let (k, _) = wait_for(&seen, 0, 120, "StartGuiding", named("StartGuiding"));
    let (k, _) = wait_for(&seen, k, 30, "SettleBegin", named("SettleBegin"));
    let (k, done) = wait_for(&seen, k, 120, "SettleDone", named("SettleDone"));
    assert_eq!(done["Status"], 0, "settled after the acquisition: {done}");
    assert_eq!(rt.block_on(phd2.get_app_state()).unwrap(), State::Guiding);
    let lock = rt.block_on(phd2.get_lock_position()).unwrap().expect("a lock position while guiding");
    assert!(lock[0] > 0.0 && lock[0] < 1072.0 && lock[1] > 0.0 && lock[1] < 977.0, "{lock:?}");

    // Three dithers, each settled.
    let mut k = k;
    for _ in 0..3 {
        let settle = Settle::new(1.5, Duration::from_secs(10), Duration::from_secs(200));
        ok(Box::pin(phd2.dither(3.0, false, settle)));
        let before = rt.block_on(phd2.get_lock_position()).unwrap().unwrap();
        let (k1, d) = wait_for(&seen, k, 10, "GuidingDithered", named("GuidingDithered"));
        let (dx, dy) = (d["dx"].as_f64().unwrap(), d["dy"].as_f64().unwrap());
        assert!(dx.hypot(dy) <= 3.0 * 1.5 && dx.hypot(dy) > 0.0, "{d}");
        // The lock moves by the shift announced (from the frame's astrometry), give or take the
        // guide pixel's own slow drift (refraction: about 0.001 px a frame).
        let (_, set) = wait_for(&seen, k1, 60, "LockPositionSet", named("LockPositionSet"));
        let (mx, my) = (set["X"].as_f64().unwrap() - before[0], set["Y"].as_f64().unwrap() - before[1]);
        assert!((mx - dx).hypot(my - dy) < 0.01, "lock moved ({mx}, {my}), dither said ({dx}, {dy})");
        let (k2, _) = wait_for(&seen, k1, 60, "SettleBegin", named("SettleBegin"));
        let (k3, done) = wait_for(&seen, k2, 200, "SettleDone", named("SettleDone"));
        assert_eq!(done["Status"], 0, "settled after the dither: {done}");
        k = k3;
    }
    // Moving the lock position is a dither to that pixel.
    let lock = rt.block_on(phd2.get_lock_position()).unwrap().unwrap();
    let (want_x, want_y) = (lock[0] + 2.0, lock[1] - 1.0);
    ok(Box::pin(phd2.set_lock_position(want_x, want_y, Some(true))));
    let (k1, set) = wait_for(&seen, k, 60, "LockPositionSet", named("LockPositionSet"));
    let (x, y) = (set["X"].as_f64().unwrap(), set["Y"].as_f64().unwrap());
    assert!((x - want_x).hypot(y - want_y) < 0.02, "lock at ({x}, {y}), asked ({want_x}, {want_y})");
    let (k, done) = wait_for(&seen, k1, 200, "SettleDone", named("SettleDone"));
    assert_eq!(done["Status"], 0, "{done}");
    // Pause, resume, stop.
    ok(Box::pin(phd2.set_paused(true, false)));
    let (k1, _) = wait_for(&seen, k, 30, "Paused", named("Paused"));
    assert_eq!(rt.block_on(phd2.get_app_state()).unwrap(), State::Paused);
    assert!(rt.block_on(phd2.get_paused()).unwrap());
    ok(Box::pin(phd2.set_paused(false, false)));
    let (k2, _) = wait_for(&seen, k1, 30, "Resumed", named("Resumed"));
    let (k3, _) = wait_for(&seen, k2, 60, "a GuideStep after resuming", named("GuideStep"));
    ok(Box::pin(phd2.stop_capture()));
    wait_for(&seen, k3, 60, "GuidingStopped", named("GuidingStopped"));
    wait_for(&seen, k3, 30, "AppState Stopped", |v| v["Event"] == "AppState" && v["State"] == "Stopped");
    assert_eq!(rt.block_on(phd2.get_app_state()).unwrap(), State::Stopped);

    let events: Vec<Value> = seen.lock().unwrap().iter().map(|(_, v)| v.clone()).collect();
    check_against_telemetry(&s, &events, scale);
    check_against_recorded_phd2(&events);
    // The crate understood every event we sent (it drops lines it cannot parse).
    std::thread::sleep(Duration::from_millis(300));
    let n_events = events.iter().filter(|v| v.get("Event").is_some()).count();
    let n_parsed = parsed.lock().unwrap().len();
    assert_eq!(n_parsed, n_events, "every event parsed by the phd2 crate");
    let steps = parsed.lock().unwrap().iter().filter(|e| matches!(e.event, Event::GuideStep(_))).count();
    assert!(steps > 10, "{steps} GuideSteps");
    drop(phd2);
    s.stop();
}

/// Every guiding row is one GuideStep with the row's numbers; every settling frame a Settling.
fn check_against_telemetry(s: &Service, events: &[Value], scale: f64) {
    let (_, t) = call("GET", &url(s, "/api/v1/telemetry"), None, None);
    let rows = t["rows"].as_array().unwrap();
    let guiding: Vec<&Value> = rows.iter().filter(|r| r["phase"] == "guiding").collect();
    let steps: Vec<&Value> = events.iter().filter(|v| v["Event"] == "GuideStep").collect();
    assert!(guiding.len() > 10, "{} guiding rows", guiding.len());
    assert_eq!(steps.len(), guiding.len(), "one GuideStep per guide frame");
    for (st, row) in steps.iter().zip(&guiding) {
        assert_eq!(st["Frame"], row["frame"]);
        // Rounded to 0.001 px, as PHD2 writes them: 0.0005 px x 0.229 arcsec.
        let tol = 0.0006 * scale;
        let close = |a: &Value, b: &Value| match (a.as_f64(), b.as_f64()) {
            (Some(a), Some(b)) => (a * scale - b).abs() <= tol,
            (Some(a), None) => a == 0.0,
            _ => false,
        };
        assert!(close(&st["RADistanceRaw"], &row["dx_arcsec"]), "{st} vs {row}");
        assert!(close(&st["DECDistanceRaw"], &row["dy_arcsec"]), "{st} vs {row}");
        assert!(close(&st["RADistanceGuide"], &row["applied_dx_arcsec"]), "{st} vs {row}");
        assert!(close(&st["DECDistanceGuide"], &row["applied_dy_arcsec"]), "{st} vs {row}");
        let snr = row["snr"].as_f64().unwrap_or(0.0);
        assert!((st["SNR"].as_f64().unwrap() - snr).abs() <= 0.006, "{st} vs {row}");
    }
    // Five settlings (the guide, three dithers, the lock move), each ending in SettleDone.
    assert_eq!(events.iter().filter(|v| v["Event"] == "SettleBegin").count(), 5);
    assert_eq!(events.iter().filter(|v| v["Event"] == "SettleDone").count(), 5);
    assert_eq!(events.iter().filter(|v| v["Event"] == "GuidingDithered").count(), 4);
    // The AG itself dithered four times (its own events, through the HTTP API).
    let (_, e) = call("GET", &url(s, "/api/v1/events?since=0"), None, None);
    let states: Vec<&str> = e["events"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|v| v["kind"] == "state_changed")
        .filter_map(|v| v["to"].as_str())
        .collect();
    assert_eq!(states.iter().filter(|s| **s == "dithering").count(), 4, "{states:?}");
}

/// Our events have PHD2's field names and JSON types, for every event type both produce.
fn check_against_recorded_phd2(events: &[Value]) {
    let rec = recorded();
    let mut compared = BTreeSet::new();
    for v in events.iter().filter(|v| v.get("Event").is_some()) {
        let name = v["Event"].as_str().unwrap();
        let Some((types, required)) = rec.get(name) else { continue };
        compared.insert(name.to_string());
        let ours: BTreeSet<String> = v.as_object().unwrap().keys().cloned().collect();
        for f in required {
            assert!(ours.contains(f), "{name} lacks {f}, which every recorded {name} has: {v}");
        }
        for (k, x) in v.as_object().unwrap() {
            let t = types.get(k).unwrap_or_else(|| panic!("{name}.{k} is not a field PHD2 writes: {v}"));
            assert_eq!(jtype(x), *t, "{name}.{k}: {v}");
        }
    }
    for must in [
        "Version",
        "AppState",
        "CalibrationComplete",
        "StartGuiding",
        "GuideStep",
        "LockPositionSet",
        "LoopingExposures",
        "SettleBegin",
        "Settling",
        "SettleDone",
        "GuidingDithered",
        "Paused",
        "Resumed",
        "GuidingStopped",
        "LoopingExposuresStopped",
        "LockPositionLost",
    ] {
        assert!(compared.contains(must), "{must} was compared ({compared:?})");
    }
}

fn unbase64(s: &str) -> Vec<u8> {
    const E: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = Vec::new();
    let (mut acc, mut bits) = (0u32, 0);
    for c in s.bytes().filter(|&c| c != b'=') {
        acc = (acc << 6) | E.iter().position(|&e| e == c).expect("base64") as u32;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
        }
    }
    out
}

#[test]
fn bad_input_gets_phd2s_answers_and_guiding_goes_on() {
    let s = phd2_service(50.0);
    let mut ev = Events::connect(&s, 0);
    assert_eq!(call("POST", &url(&s, "/api/v1/ob"), Some(OB), None).0, 201);
    assert_eq!(call("POST", &url(&s, "/api/v1/acquire"), Some("{}"), None).0, 202);
    ev.until("guiding", state_to("guiding"));
    let frames_before = call("GET", &url(&s, "/api/v1/status"), None, None).1["frames"].as_u64().unwrap();

    // A client that connects and sends nothing, and 100 more at once.
    let idle = TcpStream::connect(s.phd2_addr.unwrap()).unwrap();
    let mut crowd: Vec<Raw> = (0..100).map(|_| Raw::connect(&s)).collect();
    for c in crowd.iter_mut() {
        assert_eq!(c.next()["Event"], "Version", "every client gets PHD2's catch-up");
    }
    for (k, c) in crowd.iter_mut().enumerate() {
        let a = c.ask(&format!(r#"{{"method":"get_app_state","id":{k}}}"#));
        assert_eq!((a["result"].as_str(), a["id"].as_u64()), (Some("Guiding"), Some(k as u64)), "{a}");
    }
    drop(crowd);

    let mut c = Raw::connect(&s);
    let code = |a: &Value| a["error"]["code"].as_i64();
    let a = c.ask("{not json");
    assert_eq!((code(&a), &a["id"]), (Some(-32700), &Value::Null), "{a}");
    let a = c.ask(r#"{"method":"no_such_method","id":5}"#);
    assert_eq!((code(&a), a["id"].as_i64()), (Some(-32601), Some(5)), "{a}");
    let a = c.ask(r#"{"params":[],"id":6}"#);
    assert_eq!(code(&a), Some(-32600), "{a}");
    let a = c.ask(r#"{"method":"set_exposure","params":["long"],"id":7}"#);
    assert_eq!(code(&a), Some(-32602), "{a}");
    let a = c.ask(r#"{"method":"guide","params":{"settle":{"pixels":1.5,"time":10}},"id":8}"#);
    assert_eq!((code(&a), a["error"]["message"].as_str()), (Some(-32602), Some("invalid settle params")), "{a}");
    let a = c.ask(r#"{"method":"dither","params":{"amount":"big","settle":{"pixels":1,"time":1,"timeout":9}},"id":9}"#);
    assert_eq!(code(&a), Some(-32602), "{a}");
    let a = c.ask(r#"{"method":"set_paused","params":["yes"],"id":10}"#);
    assert_eq!(code(&a), Some(-32602), "{a}");
    let a = c.ask(r#"{"method":"set_lock_position","params":[1,2,false],"id":11}"#);
    assert_eq!(code(&a), Some(-32600), "{a}");
    let a = c.ask(r#"{"method":"capture_single_frame","params":{"exposure":1000},"id":12}"#);
    assert_eq!(code(&a), Some(1), "{a}");
    let a = c.ask(r#"{"method":"dither","params":{"amount":400,"settle":{"pixels":1,"time":1,"timeout":9}},"id":13}"#);
    assert_eq!(code(&a), Some(1), "a dither beyond the AG's 60 arcsec gate is refused at once: {a}");
    // The guide star's image, as PHD2 sends it: 16-bit pixels, little-endian, base64.
    let a = c.ask(r#"{"method":"get_star_image","params":{"size":21},"id":14}"#);
    let img = &a["result"];
    let (w, h) = (img["width"].as_u64().unwrap() as usize, img["height"].as_u64().unwrap() as usize);
    assert_eq!((w, h), (21, 21), "{a}");
    let px = unbase64(img["pixels"].as_str().unwrap());
    assert_eq!(px.len(), w * h * 2);
    let v: Vec<u16> = px.chunks(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect();
    let peak = (0..v.len()).max_by_key(|&k| v[k]).unwrap();
    let (sx, sy) = (img["star_pos"][0].as_f64().unwrap(), img["star_pos"][1].as_f64().unwrap());
    let (px_, py_) = ((peak % w) as f64, (peak / w) as f64);
    // The star sits on its guide pixel to within the guiding error and the PSF (about 3 px).
    assert!((px_ - sx).hypot(py_ - sy) < 4.0, "peak at ({px_}, {py_}), star at ({sx}, {sy})");
    let sky = {
        let mut s = v.clone();
        s.sort();
        s[s.len() / 2]
    };
    assert!(v[peak] > sky + 1000, "a star, not sky: peak {} over {sky}", v[peak]);
    let a = c.ask(r#"{"method":"find_star","id":15}"#);
    let lock = c.ask(r#"{"method":"get_lock_position","id":16}"#);
    // The same pixel, give or take the guide pixel's drift between the two calls (a frame may
    // come between them: about 0.001 px).
    let (f, l) = (&a["result"], &lock["result"]);
    let d = (f[0].as_f64().unwrap() - l[0].as_f64().unwrap()).hypot(f[1].as_f64().unwrap() - l[1].as_f64().unwrap());
    assert!(d < 0.01, "the star found is the lock position: {f} vs {l}");
    let a = c.ask(r#"{"method":"get_star_image","params":[7],"id":17}"#);
    assert_eq!(code(&a), Some(-32602), "PHD2's minimum size is 15: {a}");
    // A batch, with a notification in it (no answer for that one).
    let a = c.ask(r#"[{"method":"get_pixel_scale","id":20},{"method":"get_app_state"},{"method":"nope","id":21}]"#);
    let a = a.as_array().unwrap_or_else(|| panic!("{a}"));
    assert_eq!(a.len(), 2);
    assert_eq!((a[0]["id"].as_i64(), code(&a[1])), (Some(20), Some(-32601)));
    // An over-long line: PHD2's "too big", and the connection goes on.
    let long = format!(r#"{{"method":"get_app_state","id":1,"pad":"{}"}}"#, "x".repeat(5000));
    let a = c.ask(&long);
    assert_eq!((code(&a), a["error"]["message"].as_str()), (Some(-32603), Some("too big")), "{a}");
    let a = c.ask(r#"{"method":"get_app_state","id":30}"#);
    assert_eq!(a["result"], "Guiding", "{a}");

    // A client that sends and never reads fills its own queue and is dropped; others go on.
    let mut hog = TcpStream::connect(s.phd2_addr.unwrap()).unwrap();
    hog.set_write_timeout(Some(Duration::from_secs(5))).unwrap();
    let req = r#"{"method":"get_profiles","id":1}"#.to_string() + "\r\n";
    let burst = req.repeat(1000);
    let t0 = Instant::now();
    let mut dropped = false;
    while t0.elapsed() < Duration::from_secs(60) {
        if hog.write_all(burst.as_bytes()).is_err() {
            dropped = true;
            break;
        }
    }
    assert!(dropped, "a client that never reads is dropped");
    let a = c.ask(r#"{"method":"get_app_state","id":31}"#);
    assert_eq!(a["result"], "Guiding", "{a}");

    // Guiding was never affected: frames went on, one after the other.
    std::thread::sleep(Duration::from_secs(1));
    let (_, st) = call("GET", &url(&s, "/api/v1/status"), None, None);
    assert_eq!(st["state"], "guiding", "{st}");
    assert!(st["frames"].as_u64().unwrap() > frames_before, "{st}");
    let (_, t) = call("GET", &url(&s, "/api/v1/telemetry"), None, None);
    let frames: Vec<u64> = t["rows"].as_array().unwrap().iter().map(|r| r["frame"].as_u64().unwrap()).collect();
    assert!(frames.windows(2).all(|w| w[1] == w[0] + 1), "{frames:?}");
    drop(idle);
    s.stop();
}

#[test]
fn the_phd2_port_is_refused_when_taken_and_shutdown_ends_the_service() {
    let s = phd2_service(50.0);
    let taken = s.phd2_addr.unwrap().to_string();
    let e = Service::start(ServiceConfig {
        listen: "127.0.0.1:0".into(),
        token: None,
        sim: SimSetup {
            start: UtcTime::parse_iso("2026-03-10T23:30:00Z").unwrap(),
            speed: Some(1.0),
            seed: 1,
            out: None,
            devices: Default::default(),
        },
        event_history: 10,
        telemetry_history: 10,
        redis: None,
        phd2: Some(taken.clone()),
    });
    let Err(e) = e else { panic!("a taken PHD2 port must be refused") };
    assert!(e.to_string().contains(&taken), "{e}");
    let mut c = Raw::connect(&s);
    let a = c.ask(&json!({"method": "shutdown", "id": 1}).to_string());
    assert_eq!(a["result"], 0, "{a}");
    let t0 = Instant::now();
    let undelivered = s.wait();
    assert!(t0.elapsed() < Duration::from_secs(15));
    assert_eq!(undelivered, ag_service::Undelivered::Nothing);
}

#[test]
fn a_mos_ob_through_the_phd2_port_guides_on_its_fibres() {
    let s = phd2_service(50.0);
    let mut c = Raw::connect(&s);
    let a = c.ask(r#"{"method":"set_profile","params":[2],"id":1}"#);
    assert_eq!(a["result"], 0, "{a}");
    let a = c.ask(r#"{"method":"guide","params":[{"pixels":2,"time":10,"timeout":300}],"id":2}"#);
    assert_eq!(a["result"], 0, "{a}");
    let t0 = Instant::now();
    let mut steps = Vec::new();
    let done = loop {
        assert!(t0.elapsed() < Duration::from_secs(120), "no SettleDone");
        let v = c.next();
        if v["Event"] == "GuideStep" {
            steps.push(v.clone());
        }
        if v["Event"] == "SettleDone" {
            break v;
        }
    };
    assert_eq!(done["Status"], 0, "{done}");
    assert!(!steps.is_empty());
    for st in &steps {
        // A fibre AG: the star's offset is the East/North error itself, and the mass the
        // fibres' flux.
        assert_eq!((&st["dx"], &st["dy"]), (&st["RADistanceRaw"], &st["DECDistanceRaw"]), "{st}");
        assert!(st["StarMass"].as_i64().unwrap() > 0, "{st}");
    }
    // The lock position is the first fibre's place on the MOS CCD; it cannot be moved.
    let a = c.ask(r#"{"method":"get_lock_position","id":3}"#);
    let lock = a["result"].as_array().unwrap_or_else(|| panic!("{a}"));
    assert!(lock[0].as_f64().unwrap() > 0.0 && lock[1].as_f64().unwrap() > 0.0, "{a}");
    let a = c.ask(r#"{"method":"set_lock_position","params":[500,500],"id":4}"#);
    assert_eq!(a["error"]["code"], -32600, "{a}");
    let a = c.ask(r#"{"method":"set_profile","params":[1],"id":5}"#);
    assert_eq!(a["error"]["code"], 1, "no profile change while guiding: {a}");
    let a = c.ask(r#"{"method":"stop_capture","id":6}"#);
    assert_eq!(a["result"], 0, "{a}");
    s.stop();
}
