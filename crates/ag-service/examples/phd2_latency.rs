//! Measurement harness (not a test): correction sent to `GuideStep` received by a PHD2 client,
//! over a guided hour per mode driven through the PHD2 port, with two more PHD2 clients
//! connected (one reading every event, one that never reads).
//!
//! `cargo run --release -p ag-service --example phd2_latency [SPEED] [SECONDS]`
//!
//! For each guide frame: (time the client read its `GuideStep`) - (the `wall_time` of the
//! service's `correction` event for that frame, stamped as the guide thread dispatched the
//! correction). Same machine, same clock. Prints one JSON line per mode.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use ag_astrometry::UtcTime;
use ag_service::{Service, ServiceConfig, SimSetup};
use serde_json::{json, Value};

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// The service's events after `since` (its long poll), until none are left.
fn service_events(base: &str, mut since: u64) -> Vec<Value> {
    let mut out = Vec::new();
    loop {
        let v: Value = ureq::get(&format!("{base}/api/v1/events?since={since}")).call().unwrap().into_json().unwrap();
        let evs = v["events"].as_array().cloned().unwrap_or_default();
        if evs.is_empty() {
            return out;
        }
        since = evs.last().unwrap()["seq"].as_u64().unwrap();
        out.extend(evs);
    }
}

fn guided(s: &Service, profile: u32, seconds: f64, speed: f64) -> Value {
    let base = format!("http://{}", s.addr);
    let since = ureq::get(&format!("{base}/api/v1/status")).call().unwrap().into_json::<Value>().unwrap()["last_seq"]
        .as_u64()
        .unwrap();
    let stream = TcpStream::connect(s.phd2_addr.unwrap()).unwrap();
    let mut w = stream.try_clone().unwrap();
    let mut r = BufReader::new(stream);
    let reader = TcpStream::connect(s.phd2_addr.unwrap()).unwrap();
    std::thread::spawn(move || {
        let mut r = BufReader::new(reader);
        let mut l = String::new();
        while r.read_line(&mut l).is_ok_and(|n| n > 0) {
            l.clear();
        }
    });
    let _never_reads = TcpStream::connect(s.phd2_addr.unwrap()).unwrap();
    write!(w, "{}\r\n", json!({"method": "set_profile", "params": [profile], "id": 1})).unwrap();
    write!(w, "{}\r\n", json!({"method": "guide", "params": [{"pixels": 2, "time": 10, "timeout": 600}], "id": 2}))
        .unwrap();
    let mut received: HashMap<u64, f64> = HashMap::new();
    let t0 = Instant::now();
    let wall = seconds / speed + 60.0;
    let mut l = String::new();
    let mut guiding_since = None;
    while t0.elapsed() < Duration::from_secs_f64(wall) {
        l.clear();
        if r.read_line(&mut l).unwrap_or(0) == 0 {
            break;
        }
        let t = now();
        let Ok(v) = serde_json::from_str::<Value>(&l) else { continue };
        if v["Event"] == "GuideStep" {
            received.insert(v["Frame"].as_u64().unwrap(), t);
            let g = *guiding_since.get_or_insert(t0.elapsed().as_secs_f64());
            if t0.elapsed().as_secs_f64() - g > seconds / speed {
                break;
            }
        }
    }
    write!(w, "{}\r\n", json!({"method": "stop_capture", "id": 3})).unwrap();
    std::thread::sleep(Duration::from_secs(2));
    // Pair each guiding frame with the correction event emitted just before it.
    let events = service_events(&base, since);
    let mut last_correction = None;
    let mut lat = Vec::new();
    for e in &events {
        match e["kind"].as_str() {
            Some("correction") => last_correction = e["wall_time"].as_f64(),
            Some("frame") if e["row"]["phase"] == "guiding" => {
                let frame = e["row"]["frame"].as_u64().unwrap();
                if let (Some(c), Some(got)) = (last_correction.take(), received.get(&frame)) {
                    lat.push((got - c) * 1000.0);
                }
            }
            _ => {}
        }
    }
    let n = lat.len();
    json!({"mode": if profile == 1 { "LIFU" } else { "MOS" }, "frames": n,
           "p50_ms": pct(&mut lat, 0.5), "p99_ms": pct(&mut lat, 0.99), "max_ms": pct(&mut lat, 1.0)})
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let speed: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(50.0);
    let seconds: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3600.0);
    let s = Service::start(ServiceConfig {
        listen: "127.0.0.1:0".into(),
        token: None,
        sim: SimSetup {
            start: UtcTime::parse_iso("2026-03-10T23:00:00Z").unwrap(),
            speed: Some(speed),
            seed: 5,
            out: None,
            devices: Default::default(),
        },
        event_history: 100_000,
        telemetry_history: 100_000,
        redis: None,
        phd2: Some("127.0.0.1:0".into()),
    })
    .unwrap();
    for profile in [1, 2] {
        println!("{}", guided(&s, profile, seconds, speed));
    }
    s.stop();
}
