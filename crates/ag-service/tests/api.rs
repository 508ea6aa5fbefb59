//! The service end to end through a real HTTP client (ureq) and a real WebSocket client
//! (tungstenite): load a LIFU OB, acquire, guide, dither, pause, resume and abort while it runs,
//! with the events and telemetry checked; bad input answered 4xx by name; the token honoured.

mod common;

use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::*;
use serde_json::Value;

#[test]
fn a_lifu_ob_is_driven_through_the_api_with_commands_while_it_runs() {
    let s = service(None, 50.0);
    let (code, st) = call("GET", &url(&s, "/api/v1/status"), None, None);
    assert_eq!(code, 200);
    assert_eq!(st["state"], "idle");
    // Nothing loaded yet.
    let (code, v) = call("POST", &url(&s, "/api/v1/acquire"), Some("{}"), None);
    assert_eq!(code, 409, "{v}");
    // Bad OBs are refused by field.
    let (code, v) =
        call("POST", &url(&s, "/api/v1/ob"), Some(&OB.replace("\"exposures\":1", "\"exposures\":-1")), None);
    assert_eq!((code, v["field"].as_str()), (400, Some("exposures")), "{v}");
    let (code, v) = call("POST", &url(&s, "/api/v1/ob"), Some(&OB.replace("\"dec_deg\":35", "\"dec_deg\":135")), None);
    assert_eq!((code, v["field"].as_str()), (400, Some("field.dec_deg")), "{v}");
    let (code, v) = call("POST", &url(&s, "/api/v1/ob"), Some("{\"mode\":"), None);
    assert_eq!(code, 400, "{v}");
    let (code, _) = call("GET", &url(&s, "/api/v1/nothing"), None, None);
    assert_eq!(code, 404);
    let (code, _) = call("GET", &url(&s, "/api/v1/ob"), None, None);
    assert_eq!(code, 405);
    let big = format!("{{\"pad\":\"{}\"}}", "x".repeat(100_000));
    let (code, _) = call("POST", &url(&s, "/api/v1/ob"), Some(&big), None);
    assert_eq!(code, 413);

    let (code, v) = call("POST", &url(&s, "/api/v1/ob"), Some(OB), None);
    assert_eq!((code, v["ob_id"].as_u64()), (201, Some(11)), "{v}");
    let mut ev = Events::connect(&s, 0);
    ev.until("ob_loaded", |v| v["kind"] == "ob_loaded");
    let (code, v) = call("POST", &url(&s, "/api/v1/dither"), Some(r#"{"dx_arcsec":3,"dy_arcsec":0}"#), None);
    assert_eq!(code, 409, "no dither before guiding: {v}");
    assert_eq!(v["state"], "idle");
    let (code, _) = call("POST", &url(&s, "/api/v1/acquire"), Some("{}"), None);
    assert_eq!(code, 202);
    ev.until("acquiring", state_to("acquiring"));
    ev.until("guiding", state_to("guiding"));
    let begin = ev.until("settling begins", |v| v["kind"] == "settle_begin");
    assert_eq!(begin["after"], "acquired");
    let done = ev.until("settled", |v| v["kind"] == "settle_done");
    assert_eq!(done["status"], 0, "settled after acquisition: {done}");
    // Settled means the error stayed below the limit for the time asked (10 s by default):
    // the settling events before it say so.
    let last_settling = ev.seen.iter().rev().find(|v| v["kind"] == "settling").unwrap();
    assert!(last_settling["distance_arcsec"].as_f64().unwrap() <= 0.3);

    // A dither while guiding: the loop opened, the field moved, guiding resumed.
    let (code, v) = call("POST", &url(&s, "/api/v1/dither"), Some(r#"{"dx_arcsec":4,"dy_arcsec":-2}"#), None);
    assert_eq!(code, 202, "{v}");
    ev.until("dithering", state_to("dithering"));
    ev.until("guiding again", state_to("guiding"));
    let begin = ev.until("settling after the dither", |v| v["kind"] == "settle_begin");
    assert_eq!(begin["after"], "dithering");
    let done = ev.until("settled after the dither", |v| v["kind"] == "settle_done");
    assert_eq!(done["status"], 0, "{done}");
    let (code, v) = call("POST", &url(&s, "/api/v1/dither"), Some(r#"{"dx_arcsec":"four"}"#), None);
    assert_eq!((code, v["field"].as_str()), (400, Some("dx_arcsec")), "{v}");

    // Pause and resume.
    let (code, _) = call("POST", &url(&s, "/api/v1/pause"), Some("{}"), None);
    assert_eq!(code, 202);
    ev.until("paused", state_to("paused"));
    let (code, v) = call("POST", &url(&s, "/api/v1/pause"), Some("{}"), None);
    assert_eq!((code, v["state"].as_str()), (409, Some("paused")), "{v}");
    let (code, _) = call("POST", &url(&s, "/api/v1/resume"), Some("{}"), None);
    assert_eq!(code, 202);
    ev.until("resumed", state_to("guiding"));
    ev.until("a frame after resuming", |v| v["kind"] == "frame");

    // Abort: the OB ends, the loop is opened.
    let (code, _) = call("POST", &url(&s, "/api/v1/abort"), Some("{}"), None);
    assert_eq!(code, 202);
    let end = ev.until("the end", |v| v["kind"] == "ob_finished");
    assert_eq!(end["outcome"]["state"], "aborted", "{end}");
    assert!(end["outcome"]["acquisition"]["success"].as_bool().unwrap());

    // The latest frame, as FITS (its header says what it is) and as PNG.
    let fits = ureq::get(&url(&s, "/api/v1/frame.fits")).call().unwrap();
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut fits.into_reader(), &mut bytes).unwrap();
    let image = ag_imaging::read_image(&bytes).unwrap();
    assert_eq!(image.header.get_str("AGMODE").map(str::trim), Some("LIFU"));
    assert!(image.nx > 500 && image.ny > 500);
    let png = ureq::get(&url(&s, "/api/v1/frame.png")).call().unwrap();
    assert_eq!(png.content_type(), "image/png");
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut png.into_reader(), &mut bytes).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    // Every frame event has its telemetry row, in order.
    let frames: Vec<&Value> = ev.seen.iter().filter(|v| v["kind"] == "frame").collect();
    let (code, t) = call("GET", &url(&s, "/api/v1/telemetry"), None, None);
    assert_eq!(code, 200);
    let rows = t["rows"].as_array().unwrap();
    assert_eq!(rows.len(), frames.len(), "one row per frame event");
    for (r, f) in rows.iter().zip(&frames) {
        assert_eq!(r, &f["row"]);
    }
    // Telemetry since a time: only the frames after it.
    let mid = rows[rows.len() / 2]["time_utc"].as_str().unwrap().to_string();
    let (code, t2) = call("GET", &url(&s, &format!("/api/v1/telemetry?since={mid}")), None, None);
    assert_eq!(code, 200);
    let later = t2["rows"].as_array().unwrap();
    assert_eq!(later.len(), rows.len() - rows.len() / 2 - 1, "rows after {mid}");
    assert!(later.iter().all(|r| r["time_utc"].as_str().unwrap() > mid.as_str()));
    let (code, v) = call("GET", &url(&s, "/api/v1/telemetry?since=yesterday"), None, None);
    assert_eq!((code, v["field"].as_str()), (400, Some("since")), "{v}");
    let (code, v) = call("GET", &url(&s, "/api/v1/telemetry?after=-1"), None, None);
    assert_eq!((code, v["field"].as_str()), (400, Some("after")), "{v}");
    let (_, st) = call("GET", &url(&s, "/api/v1/status"), None, None);
    assert_eq!(st["state"], "aborted");
    // The in-process noticeboard has every row too, and the latest state.
    let board = s.memory_board.clone().expect("no Redis given: the in-process board");
    let t0 = Instant::now();
    while board.state.lock().unwrap().stream.len() < rows.len() {
        assert!(t0.elapsed() < Duration::from_secs(10), "the board did not catch up");
        std::thread::sleep(Duration::from_millis(20));
    }
    {
        let b = board.state.lock().unwrap();
        assert_eq!(b.stream.len(), rows.len());
        assert!(b.stream.windows(2).all(|w| w[1].0 > w[0].0), "ids increase");
        let state: Value = serde_json::from_str(&b.keys["weave:ag:state"]).unwrap();
        assert_eq!(state["state"], "aborted");
    }
    assert_eq!(st["frames"].as_u64().unwrap() as usize, rows.len());
    // The abort's operation ends last.
    ev.until("abort done", |v| v["kind"] == "operation_done" && v["name"] == "abort");
    // A client that reconnects from a sequence number gets what it missed, and nothing else.
    let from = ev.seen[ev.seen.len() / 2]["seq"].as_u64().unwrap();
    let (_, poll) = call("GET", &url(&s, &format!("/api/v1/events?since={from}")), None, None);
    let got: Vec<u64> = poll["events"].as_array().unwrap().iter().map(|e| e["seq"].as_u64().unwrap()).collect();
    assert_eq!(got.first(), Some(&(from + 1)));
    assert_eq!(got.last(), ev.seen.last().and_then(|e| e["seq"].as_u64()).as_ref());
    // A new OB may be loaded now.
    let (code, _) = call("POST", &url(&s, "/api/v1/ob"), Some(&OB.replace("\"ob_id\":11", "\"ob_id\":12")), None);
    assert_eq!(code, 201);
    s.stop();
}

#[test]
fn the_token_guards_what_changes_and_the_openapi_document_lists_every_route() {
    let s = service(Some("s3cret"), 1.0);
    let (code, _) = call("GET", &url(&s, "/api/v1/frame.fits"), None, None);
    assert_eq!(code, 404, "no frame before an OB runs");
    let (code, _) = call("POST", &url(&s, "/api/v1/ob"), Some(OB), None);
    assert_eq!(code, 401);
    let (code, _) = call("POST", &url(&s, "/api/v1/ob"), Some(OB), Some("wrong"));
    assert_eq!(code, 401);
    let (code, _) = call("POST", &url(&s, "/api/v1/ob"), Some(OB), Some("s3cret"));
    assert_eq!(code, 201);
    let (code, _) = call("GET", &url(&s, "/api/v1/status"), None, None);
    assert_eq!(code, 200, "reading needs no token");
    let (code, doc) = call("GET", &url(&s, "/api/v1/openapi.json"), None, None);
    assert_eq!(code, 200);
    assert_eq!(doc["openapi"], "3.0.3");
    let paths = doc["paths"].as_object().unwrap();
    for (method, path, mutating, _) in ag_service::api::ROUTES {
        let op = &paths[*path][method.to_ascii_lowercase()];
        assert!(op.is_object(), "{method} {path} documented");
        assert_eq!(op.get("security").is_some(), *mutating, "{method} {path}: security as the server enforces it");
        // Every documented route exists: without a token a mutating one is 401, never 404.
        let (code, _) = if *method == "GET" {
            call("GET", &url(&s, path), None, None)
        } else {
            call("POST", &url(&s, path), Some("{}"), None)
        };
        if !path.starts_with("/api/v1/frame.") {
            assert_ne!(code, 404, "{method} {path}");
        }
        if *mutating {
            assert_eq!(code, 401, "{method} {path}");
        }
    }
    s.stop();
}

#[test]
fn a_thousand_malformed_requests_and_a_client_that_never_reads_do_not_disturb_guiding() {
    let s = service(None, 50.0);
    let (code, _) = call("POST", &url(&s, "/api/v1/ob"), Some(&OB.replace("900", "3600")), None);
    assert_eq!(code, 201);
    // A WebSocket client that never reads, connected from the start.
    let stuck = TcpStream::connect(s.addr).unwrap();
    let (_stuck_ws, _) = tungstenite::client(format!("ws://{}/api/v1/events?since=0", s.addr), stuck).unwrap();
    let mut ev = Events::connect(&s, 0);
    call("POST", &url(&s, "/api/v1/acquire"), Some("{}"), None);
    ev.until("guiding", state_to("guiding"));
    let frames_before = call("GET", &url(&s, "/api/v1/status"), None, None).1["frames"].as_u64().unwrap();
    let bad: Vec<(&str, &str, String)> = vec![
        ("POST", "/api/v1/ob", "{\"mode\":\"lifu\",\"ob_id\":-3}".into()),
        ("POST", "/api/v1/ob", "[1,2,3]".into()),
        ("POST", "/api/v1/ob", "\u{0}\u{1}garbage".into()),
        ("POST", "/api/v1/dither", "{\"dx_arcsec\":1e999,\"dy_arcsec\":0}".into()),
        ("POST", "/api/v1/dither", "{\"dx_arcsec\":null}".into()),
        ("POST", "/api/v1/exposure", "{\"seconds\":-1}".into()),
        ("POST", "/api/v1/exposure", "{\"seconds\":\"long\"}".into()),
        ("POST", "/api/v1/guide-star", "{\"source_id\":1.5}".into()),
        ("POST", "/api/v1/ob", "x".repeat(70_000)),
        ("GET", "/api/v1/../../etc/passwd", String::new()),
        ("DELETE", "/api/v1/status", String::new()),
        ("POST", "/api/v1/resume", "{}".into()),
    ];
    let answered: Vec<u16> = std::thread::scope(|scope| {
        let hs: Vec<_> = (0..2)
            .map(|k| {
                let bad = &bad;
                let s = &s;
                scope.spawn(move || {
                    // At least 500 requests from each of two clients, and for at least 1.5 s
                    // (about eight guide frames at 50 x real time).
                    let t0 = Instant::now();
                    let mut codes = Vec::new();
                    let mut i = 0;
                    while codes.len() < 500 || t0.elapsed() < Duration::from_millis(1500) {
                        let (m, p, b) = &bad[(i + k) % bad.len()];
                        let body = (!b.is_empty() || *m == "POST").then_some(b.as_str());
                        codes.push(call(m, &url(s, p), body, None).0);
                        i += 1;
                    }
                    codes
                })
            })
            .collect();
        hs.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    assert!(answered.len() >= 1000);
    assert!(answered.iter().all(|c| (400..500).contains(c)), "every malformed request answered 4xx: {answered:?}");
    // Guiding went on meanwhile and is still on.
    let st = call("GET", &url(&s, "/api/v1/status"), None, None).1;
    assert_eq!(st["state"], "guiding", "{st}");
    let frames_after = st["frames"].as_u64().unwrap();
    assert!(frames_after >= frames_before + 3, "frames kept coming: {frames_before} -> {frames_after}");
    // The reading client still gets every event in order (Events checks the sequence).
    ev.until("another guide frame", |v| v["kind"] == "frame");
    call("POST", &url(&s, "/api/v1/abort"), Some("{}"), None);
    ev.until("the end", |v| v["kind"] == "ob_finished");
    s.stop();
}

#[test]
fn a_mos_ob_with_allocated_fibres_acquires_guides_settles_and_stops() {
    let s = service(None, 100.0);
    let ob = r#"{"mode":"mos","ob_id":31,"field":{"ra_deg":165,"dec_deg":35,"sky_pa_deg":10},"fibres":"auto","seeing_arcsec":0.8,"exposures":1,"exposure_s":1800,"readout_s":0}"#;
    let (code, v) = call("POST", &url(&s, "/api/v1/ob"), Some(ob), None);
    assert_eq!(code, 201, "{v}");
    let (code, v) = call("POST", &url(&s, "/api/v1/guide-star"), Some(r#"{"source_id":5}"#), None);
    assert_eq!(code, 409, "a MOS OB guides on its fibres: {v}");
    let mut ev = Events::connect(&s, 0);
    call("POST", &url(&s, "/api/v1/acquire"), Some("{}"), None);
    ev.until("guiding", state_to("guiding"));
    let done = ev.until("settled", |v| v["kind"] == "settle_done");
    assert_eq!(done["status"], 0, "{done}");
    let frame = ev.until("a guide frame", |v| v["kind"] == "frame" && v["row"]["phase"] == "guiding");
    assert_eq!(frame["row"]["mode"], "MOS");
    assert!(frame["row"]["n_stars"].as_u64().unwrap() >= 2, "{frame}");
    let (_, st) = call("GET", &url(&s, "/api/v1/status"), None, None);
    assert_eq!(st["mode"], "MOS");
    let (code, _) = call("POST", &url(&s, "/api/v1/guide/stop"), Some("{}"), None);
    assert_eq!(code, 202);
    let end = ev.until("the end", |v| v["kind"] == "ob_finished");
    assert_eq!(end["outcome"]["state"], "done", "a stopped OB is done: {end}");
    assert!(end["outcome"]["guiding"]["failure"].as_str().unwrap().contains("stopped"));
    s.stop();
}
