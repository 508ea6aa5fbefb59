//! Helpers shared by the service's tests: a service on a free loopback port, a real HTTP
//! client (ureq) and a real WebSocket client (tungstenite) reading events in order.
#![allow(dead_code)]

use std::net::TcpStream;
use std::time::{Duration, Instant};

use ag_astrometry::UtcTime;
use ag_service::{Service, ServiceConfig, SimSetup};
use serde_json::Value;

pub fn service(token: Option<&str>, speed: f64) -> Service {
    service_on("127.0.0.1:0", token, speed, 7)
}

/// A service on a given address (to restart one where it was), speed and seed.
pub fn service_on(listen: &str, token: Option<&str>, speed: f64, seed: u64) -> Service {
    Service::start(ServiceConfig {
        listen: listen.into(),
        token: token.map(String::from),
        sim: SimSetup {
            start: UtcTime::parse_iso("2026-03-10T23:30:00Z").unwrap(),
            speed: Some(speed),
            seed,
            out: None,
            devices: Default::default(),
        },
        event_history: 100_000,
        telemetry_history: 100_000,
        redis: None,
        phd2: None,
    })
    .unwrap()
}

pub fn url(s: &Service, path: &str) -> String {
    format!("http://{}{path}", s.addr)
}

/// (status, JSON body) of a request, 4xx and 5xx included.
pub fn call(method: &str, url: &str, body: Option<&str>, token: Option<&str>) -> (u16, Value) {
    let mut req = ureq::request(method, url).timeout(Duration::from_secs(20));
    if let Some(t) = token {
        req = req.set("Authorization", &format!("Bearer {t}"));
    }
    let r = match body {
        Some(b) => req.set("Content-Type", "application/json").send_string(b),
        None => req.call(),
    };
    let resp = match r {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("{method} {url}: {e}"),
    };
    let code = resp.status();
    let text = resp.into_string().unwrap();
    (code, serde_json::from_str(&text).unwrap_or(Value::String(text)))
}

pub const OB: &str = r#"{"mode":"lifu","ob_id":11,"field":{"ra_deg":165,"dec_deg":35,"sky_pa_deg":40},"exposures":1,"exposure_s":900,"readout_s":0}"#;

pub struct Events {
    pub ws: tungstenite::WebSocket<TcpStream>,
    pub seen: Vec<Value>,
}

impl Events {
    pub fn connect(s: &Service, since: u64) -> Events {
        let stream = TcpStream::connect(s.addr).unwrap();
        stream.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        let (ws, _) = tungstenite::client(format!("ws://{}/api/v1/events?since={since}", s.addr), stream).unwrap();
        Events { ws, seen: Vec::new() }
    }

    /// Read events until one satisfies `want`; returns it.
    pub fn until(&mut self, what: &str, want: impl Fn(&Value) -> bool) -> Value {
        let t0 = Instant::now();
        loop {
            assert!(t0.elapsed() < Duration::from_secs(60), "no event {what} within 60 s");
            let msg = self.ws.read().unwrap_or_else(|e| panic!("waiting for {what}: {e}"));
            let Ok(text) = msg.to_text() else { continue };
            let v: Value = serde_json::from_str(text).unwrap();
            if let (Some(last), Some(seq)) = (self.seen.last().and_then(|e| e["seq"].as_u64()), v["seq"].as_u64()) {
                assert_eq!(seq, last + 1, "events arrive in order without gaps");
            }
            self.seen.push(v.clone());
            if want(&v) {
                return v;
            }
        }
    }
}

pub fn state_to(to: &'static str) -> impl Fn(&Value) -> bool {
    move |v| v["kind"] == "state_changed" && v["to"] == to
}
