//! Measurement harness (not a test) for the operator's display, in Debian's Chromium:
//! page load to first frame, frame event to paint (p50, p95), and the guide loop's latency over
//! a guided LIFU hour at `--speed 20` with and without 100 other WebSocket viewers.
//!
//! `cargo run --release -p ag-service --example display_latency [SECONDS] [VIEWERS]`
//! (defaults 3600 and 100). Prints one JSON line per run.

use std::net::TcpStream;
use std::time::{Duration, Instant};

use ag_astrometry::UtcTime;
use ag_service::{Service, ServiceConfig, SimSetup};
use ag_testkit::chromium::Chromium;
use serde_json::{json, Value};

fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn run(seconds: f64, viewers: usize) -> Value {
    let s = Service::start(ServiceConfig {
        listen: "127.0.0.1:0".into(),
        token: None,
        sim: SimSetup {
            start: UtcTime::parse_iso("2026-03-10T23:00:00Z").unwrap(),
            speed: Some(20.0),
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
    // The other viewers: WebSocket clients reading every event.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut threads = Vec::new();
    for _ in 0..viewers {
        let (addr, stop) = (s.addr, stop.clone());
        threads.push(std::thread::spawn(move || {
            let stream = TcpStream::connect(addr).unwrap();
            // A long handshake timeout (100 at once on 2 cores), then a short read timeout so
            // the viewer sees the stop flag.
            stream.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
            let (mut ws, _) = tungstenite::client(format!("ws://{addr}/api/v1/events?since=0"), stream).unwrap();
            ws.get_ref().set_read_timeout(Some(Duration::from_secs(2))).unwrap();
            let mut n = 0u64;
            while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                if ws.read().is_ok() {
                    n += 1;
                }
            }
            n
        }));
    }
    let ob = format!(
        r#"{{"mode":"lifu","ob_id":1,"field":{{"ra_deg":165,"dec_deg":35}},"exposures":1,"exposure_s":{seconds},"readout_s":0}}"#
    );
    ureq::post(&format!("{base}/api/v1/ob")).send_string(&ob).unwrap();
    ureq::post(&format!("{base}/api/v1/acquire")).send_string("{}").unwrap();
    // Guiding first, then the page opened: its first frame is a guide frame.
    let t0 = Instant::now();
    while ureq::get(&format!("{base}/api/v1/status")).call().unwrap().into_json::<Value>().unwrap()["state"]
        != "guiding"
    {
        assert!(t0.elapsed() < Duration::from_secs(120), "no guiding");
        std::thread::sleep(Duration::from_millis(100));
    }
    let browser = Chromium::start("latency", 1280, 800);
    let mut p = browser.page();
    p.navigate(&format!("{base}/"));
    p.wait_for("a frame", "window.agDisplay.firstFrameMs != null", 30);
    let first = p.eval("window.agDisplay.firstFrameMs").as_f64().unwrap();
    loop {
        let st: Value = ureq::get(&format!("{base}/api/v1/status")).call().unwrap().into_json().unwrap();
        if st["outcome"].is_object() {
            break;
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    let mut painted: Vec<f64> = p
        .eval("window.agDisplay.painted.map(x => x.ms)")
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    let st: Value = ureq::get(&format!("{base}/api/v1/status")).call().unwrap().into_json().unwrap();
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let read: Vec<u64> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    let errors = p.console_errors.len();
    s.stop();
    json!({"simulated_s": seconds, "speed": 20, "viewers": viewers,
           "events_read_per_viewer_min": read.iter().min(), "page_load_to_first_frame_ms": first,
           "frames_painted": painted.len(), "event_to_paint_ms": {"p50": pct(&mut painted, 0.5), "p95": pct(&mut painted, 0.95), "max": pct(&mut painted, 1.0)},
           "frame_latency_ms": st["frame_latency_ms"], "console_errors": errors})
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seconds: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(3600.0);
    let viewers: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(100);
    println!("{}", run(seconds, 0));
    println!("{}", run(seconds, viewers));
}
