//! Measurement harness (not a test): event delivery to a WebSocket client, and the service's
//! memory with a client that never reads, over a guided hour per mode at `--speed 50`.
//!
//! `cargo run --release -p ag-service --example ws_latency [SPEED] [SECONDS]`
//!
//! For each correction event: (time the client read it) - (the event's `wall_time`, stamped
//! when the guide thread emitted it as it dispatched the correction). Same machine, same clock.
//! Prints one JSON line per mode.

use std::io::Write;
use std::net::TcpStream;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use ag_astrometry::UtcTime;
use ag_service::{Service, ServiceConfig, SimSetup};
use serde_json::{json, Value};

fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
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
        phd2: None,
    })
    .unwrap();
    let base = format!("http://{}", s.addr);
    // Clients that never read: a WebSocket that was opened and left, and a raw upgrade.
    let stuck = TcpStream::connect(s.addr).unwrap();
    let _stuck_ws = tungstenite::client(format!("ws://{}/api/v1/events?since=0", s.addr), stuck).unwrap();
    let mut raw = TcpStream::connect(s.addr).unwrap();
    write!(raw, "GET /api/v1/events?since=0 HTTP/1.1\r\nHost: x\r\nConnection: Upgrade\r\nUpgrade: websocket\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n").unwrap();
    for (k, mode) in ["lifu", "mos"].iter().enumerate() {
        let fibres = if *mode == "mos" { r#","fibres":"auto","seeing_arcsec":0.8"# } else { "" };
        let ob = format!(
            r#"{{"mode":"{mode}","ob_id":{},"field":{{"ra_deg":165,"dec_deg":35}},"exposures":1,"exposure_s":{seconds},"readout_s":0{fibres}}}"#,
            k + 1
        );
        ureq::post(&format!("{base}/api/v1/ob")).send_string(&ob).unwrap();
        let since: u64 = ureq::get(&format!("{base}/api/v1/status")).call().unwrap().into_json::<Value>().unwrap()
            ["last_seq"]
            .as_u64()
            .unwrap();
        let stream = TcpStream::connect(s.addr).unwrap();
        stream.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
        let (mut ws, _) = tungstenite::client(format!("ws://{}/api/v1/events?since={since}", s.addr), stream).unwrap();
        ureq::post(&format!("{base}/api/v1/acquire")).send_string("{}").unwrap();
        let rss0 = rss_kib();
        let t0 = Instant::now();
        let mut lat = Vec::new();
        loop {
            let msg = ws.read().unwrap();
            let Ok(text) = msg.to_text() else { continue };
            let v: Value = serde_json::from_str(text).unwrap();
            if v["kind"] == "correction" {
                lat.push((now() - v["wall_time"].as_f64().unwrap()) * 1e3);
            }
            if v["kind"] == "ob_finished" || v["kind"] == "ob_failed" {
                break;
            }
        }
        let st: Value = ureq::get(&format!("{base}/api/v1/status")).call().unwrap().into_json().unwrap();
        let n = lat.len();
        println!(
            "{}",
            json!({"mode": mode, "speed": speed, "simulated_s": seconds, "wall_s": t0.elapsed().as_secs_f64(),
                   "corrections": n, "delivery_ms": {"p50": pct(&mut lat, 0.5), "p99": pct(&mut lat, 0.99), "max": pct(&mut lat, 1.0)},
                   "rss_kib": {"at_acquire": rss0, "at_end": rss_kib()},
                   "frame_latency_ms_service_life": st["frame_latency_ms"]})
        );
    }
    s.stop();
}
