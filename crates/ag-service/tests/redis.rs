//! The noticeboard on a real Redis server (Debian's redis-server, started here on a free
//! loopback port in a temporary directory), read back with `redis-cli`, an independent client:
//! every telemetry row in the stream exactly once, the state and heartbeat keys, and Redis
//! killed and restarted mid-OB without a row lost or duplicated. A test whose Redis cannot
//! start fails.

use std::time::{Duration, Instant};

use ag_astrometry::UtcTime;
use ag_service::{Service, ServiceConfig, SimSetup};

use ag_testkit::Redis;

/// The `frame` field of every stream entry, in stream order.
fn stream_frames(r: &Redis) -> Vec<u64> {
    r.stream("weave:ag:telemetry")
        .iter()
        .map(|(_, f)| f.iter().find(|(k, _)| k == "frame").map(|(_, v)| v.parse().unwrap()).unwrap())
        .collect()
}

fn service(redis: &str) -> Service {
    Service::start(ServiceConfig {
        listen: "127.0.0.1:0".into(),
        token: None,
        sim: SimSetup {
            start: UtcTime::parse_iso("2026-03-10T23:30:00Z").unwrap(),
            speed: Some(200.0),
            seed: 3,
            out: None,
            devices: Default::default(),
        },
        event_history: 100_000,
        telemetry_history: 100_000,
        redis: Some(redis.into()),
        phd2: None,
    })
    .unwrap()
}

fn post(s: &Service, path: &str, body: &str) {
    ureq::post(&format!("http://{}{path}", s.addr)).send_string(body).unwrap();
}

fn status(s: &Service) -> serde_json::Value {
    ureq::get(&format!("http://{}/api/v1/status", s.addr)).call().unwrap().into_json().unwrap()
}

fn wait_for(what: &str, secs: u64, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < Duration::from_secs(secs), "{what}: not within {secs} s");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn ob(id: u64, exposure_s: f64) -> String {
    format!(
        r#"{{"mode":"lifu","ob_id":{id},"field":{{"ra_deg":165,"dec_deg":35}},"exposures":1,"exposure_s":{exposure_s},"readout_s":0}}"#
    )
}

fn check_stream(r: &Redis, frames: u64) {
    let got = stream_frames(r);
    let want: Vec<u64> = (1..=frames).collect();
    assert_eq!(got, want, "every frame once, in order");
}

#[test]
fn every_row_reaches_the_stream_and_the_keys_say_the_state() {
    let r = Redis::start("plain");
    let s = service(&r.url());
    post(&s, "/api/v1/ob", &ob(21, 300.0));
    post(&s, "/api/v1/acquire", "{}");
    wait_for("the OB's end", 60, || status(&s)["outcome"].is_object());
    let frames = status(&s)["frames"].as_u64().unwrap();
    assert!(frames > 20, "{frames} frames");
    wait_for("the stream", 10, || r.cli(&["XLEN", "weave:ag:telemetry"]).trim() == frames.to_string());
    check_stream(&r, frames);
    let state: serde_json::Value = serde_json::from_str(&r.cli(&["GET", "weave:ag:state"])).unwrap();
    assert_eq!(state["state"], "done", "{state}");
    assert_eq!(state["ob_id"], 21);
    let solution: serde_json::Value = serde_json::from_str(&r.cli(&["GET", "weave:ag:solution"])).unwrap();
    assert_eq!(solution["frame"].as_u64(), Some(frames));
    let ob: serde_json::Value = serde_json::from_str(&r.cli(&["GET", "weave:ag:ob"])).unwrap();
    assert_eq!((ob["ob_id"].as_u64(), ob["field"]["dec_deg"].as_f64()), (Some(21), Some(35.0)), "{ob}");
    let guide: serde_json::Value = serde_json::from_str(&r.cli(&["GET", "weave:ag:guide_star"])).unwrap();
    assert!(guide["source_id"].as_i64().unwrap() > 0, "{guide}");
    for key in ["weave:ag:fwhm", "weave:ag:transparency"] {
        let v: serde_json::Value = serde_json::from_str(&r.cli(&["GET", key])).unwrap();
        assert!(v["value"].as_f64().unwrap() > 0.0, "{key}: {v}");
    }
    let correction: serde_json::Value = serde_json::from_str(&r.cli(&["GET", "weave:ag:correction"])).unwrap();
    assert!(correction["dx_arcsec"].is_number(), "{correction}");
    let ttl: i64 = r.cli(&["TTL", "weave:ag:heartbeat"]).trim().parse().unwrap();
    assert!((1..=5).contains(&ttl), "the heartbeat expires: TTL {ttl}");
    // The AG read the observatory's state from the noticeboard: its weather is what the TCS
    // put there (redis-cli's view), and it never had to fall back on the TCS's own.
    let published: serde_json::Value = serde_json::from_str(&r.cli(&["GET", "weave:tcs:weather"])).unwrap();
    let read = &status(&s)["observatory"]["weather"];
    for k in ["temperature_c", "pressure_hpa", "relative_humidity"] {
        assert_eq!(read[k].as_f64(), published[k].as_f64(), "{k}: read {read}, published {published}");
    }
    let tcs: serde_json::Value = serde_json::from_str(&r.cli(&["GET", "weave:tcs:state"])).unwrap();
    assert_eq!(tcs["field"]["dec_deg"].as_f64(), Some(35.0), "{tcs}");
    let events: serde_json::Value =
        ureq::get(&format!("http://{}/api/v1/events?since=0", s.addr)).call().unwrap().into_json().unwrap();
    let sources: Vec<&serde_json::Value> =
        events["events"].as_array().unwrap().iter().filter(|e| e.get("weather_source").is_some()).collect();
    assert!(!sources.is_empty() && sources.iter().all(|e| e["weather_source"] == "noticeboard"), "{sources:?}");
    // A row's fields are the telemetry columns.
    let out = r.cli(&["XRANGE", "weave:ag:telemetry", "-", "+", "COUNT", "1"]);
    for col in ["ob_id", "time_utc", "phase", "dx_arcsec", "status", "true_dx_arcsec"] {
        assert!(out.lines().any(|l| l == col), "column {col} in the stream entry: {out}");
    }
    s.stop();
}

#[test]
fn redis_killed_and_restarted_mid_ob_loses_and_duplicates_nothing() {
    let mut r = Redis::start("restart");
    let s = service(&r.url());
    post(&s, "/api/v1/ob", &ob(22, 1500.0));
    post(&s, "/api/v1/acquire", "{}");
    wait_for("guide frames", 60, || status(&s)["frames"].as_u64().unwrap_or(0) >= 15);
    r.kill();
    let at_kill = status(&s)["frames"].as_u64().unwrap();
    // The AG goes on without its noticeboard.
    wait_for("frames while Redis is down", 60, || status(&s)["frames"].as_u64().unwrap() >= at_kill + 20);
    assert_ne!(status(&s)["state"], "failed");
    r.spawn();
    wait_for("the OB's end", 120, || status(&s)["outcome"].is_object());
    let frames = status(&s)["frames"].as_u64().unwrap();
    wait_for("the stream to catch up", 20, || r.cli(&["XLEN", "weave:ag:telemetry"]).trim() == frames.to_string());
    check_stream(&r, frames);
    let events: serde_json::Value =
        ureq::get(&format!("http://{}/api/v1/events?since=0", s.addr)).call().unwrap().into_json().unwrap();
    let kinds: Vec<&str> = events["events"].as_array().unwrap().iter().filter_map(|e| e["kind"].as_str()).collect();
    assert!(kinds.contains(&"noticeboard_lost") && kinds.contains(&"noticeboard_back"), "{kinds:?}");
    s.stop();
}

#[test]
fn an_ending_service_hands_its_last_rows_to_a_slow_noticeboard_before_it_returns() {
    // Redis holds every write for 3 s (CLIENT PAUSE) just as the service is told to end: the
    // last rows are still queued for the noticeboard when the guide thread stops. `wait` must
    // not return before they are in the stream (a process that exits then would lose them:
    // the night test once found 151 of 152 rows in the stream).
    let r = Redis::start("drain");
    let s = service(&r.url());
    let addr = s.addr;
    post(&s, "/api/v1/ob", &ob(31, 600.0));
    post(&s, "/api/v1/acquire", "{}");
    wait_for("guiding frames", 60, || status(&s)["frames"].as_u64().unwrap_or(0) > 12);
    assert_eq!(r.cli(&["CLIENT", "PAUSE", "3000", "WRITE"]).trim(), "OK");
    s.shutdown_handle().shutdown();
    let t0 = Instant::now();
    assert_eq!(s.wait(), ag_service::Undelivered::Nothing);
    let waited = t0.elapsed();
    // Read at once: everything the service recorded is there, in order, once.
    let rows: serde_json::Value =
        ureq::get(&format!("http://{addr}/api/v1/telemetry")).call().unwrap().into_json().unwrap();
    let frames: Vec<u64> = rows["rows"].as_array().unwrap().iter().map(|r| r["frame"].as_u64().unwrap()).collect();
    assert!(frames.len() > 12, "{} rows", frames.len());
    assert_eq!(stream_frames(&r), frames, "the stream holds every row when wait returns (it waited {waited:?})");
}
