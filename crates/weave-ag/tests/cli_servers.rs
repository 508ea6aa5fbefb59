//! `weave-ag sim tcs --listen` and `sim camera --listen --tcs` as separate processes sharing one
//! simulated telescope; the guide-packet link on the TCS's pty.

mod common;
use common::*;

use std::time::Duration;

use ag_devices::link::SerialGuideLink;
use ag_devices::net::{RemoteCamera, RemoteTcs};
use ag_devices::{Camera, CardValue, ExposeRequest, GuideCorrection, Tcs};

/// Wait (up to a minute) until the service at `base` has recorded `n` frames.
fn wait_frames(base: &str, n: u64) {
    let t0 = std::time::Instant::now();
    loop {
        let st: serde_json::Value = ureq::get(&format!("{base}/api/v1/status")).call().unwrap().into_json().unwrap();
        if st["frames"].as_u64().unwrap_or(0) >= n {
            return;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "not {n} frames: {st}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn addr(line: &str) -> String {
    line.strip_prefix("listening on ").unwrap_or_else(|| panic!("unexpected first line {line:?}")).to_string()
}

#[test]
fn separate_processes_share_one_simulated_telescope() {
    let (_tcs, l) = start(&["sim", "tcs", "--listen", "127.0.0.1:0", "--pointing-error", "5,-3", "--pty"], 2);
    let tcs_addr = addr(&l[0]);
    let pty = l[1].strip_prefix("guide link on ").unwrap().to_string();
    let (_cam, l) = start(&["sim", "camera", "--listen", "127.0.0.1:0", "--tcs", &tcs_addr], 1);
    let cam_addr = addr(&l[0]);
    let mut tcs = RemoteTcs::connect(&tcs_addr).unwrap();
    tcs.slew(ag_astrometry::Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 }).unwrap();
    let t0 = tcs.time();
    let mut cam = RemoteCamera::connect(&cam_addr).unwrap();
    let frame = cam.expose(&ExposeRequest { exposure_s: 5.0, window: None }).unwrap();
    assert_eq!((frame.nx, frame.ny), (1072, 977));
    assert_eq!(frame.card("AGMODE"), Some(&CardValue::Text("LIFU".into())));
    assert_eq!(frame.card("FLDRA"), Some(&CardValue::Real(165.0)));
    // The exposure and its 3 s readout ran on the TCS's clock: the shared time moved on by 8 s.
    let dt = tcs.time().tt().unwrap().years_since(&t0.tt().unwrap()) * 365.25 * 86400.0;
    assert!((dt - 8.0).abs() < 0.01, "{dt}");
    // Stars are there.
    let bright = frame.data.iter().filter(|v| **v > 3000.0).count();
    assert!(bright > 20, "{bright} bright pixels");
    // The pty guide link: refused while the loop is open, accepted once closed.
    let mut link = SerialGuideLink::open(&pty, Duration::from_secs(2)).unwrap();
    let c = GuideCorrection { dx_arcsec: 0.5, dy_arcsec: -0.2, drot_deg: 0.0 };
    assert!(link.send(&c).unwrap_err().to_string().contains("Refused"));
    tcs.set_guiding(true).unwrap();
    link.send(&c).unwrap();
    // A malformed request to the TCS server is answered with a reason, not a crash.
    let e = tcs.rotator_offset(f64::NAN).unwrap_err().to_string();
    assert!(e.contains("rotator offset") || e.contains("number"), "{e}");
    assert!(tcs.state().is_ok(), "server still up");
}

#[test]
fn serve_prints_where_it_listens_runs_an_ob_and_refuses_bad_options() {
    let dir = tmpdir("serve");
    let token = dir.join("token");
    std::fs::write(&token, "t0ken\n").unwrap();
    let (_s, l) = start(
        &[
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--speed",
            "200",
            "--start",
            "2026-03-10T23:30:00Z",
            "--token-file",
            token.to_str().unwrap(),
            "--out",
            dir.to_str().unwrap(),
            "--phd2",
            "127.0.0.1:0",
        ],
        2,
    );
    let base = addr(&l[0]);
    assert!(base.starts_with("http://127.0.0.1:"), "loopback by default: {base}");
    // The PHD2 port greets a client as PHD2 does.
    let phd2 = l[1].strip_prefix("PHD2 event server on ").unwrap_or_else(|| panic!("{:?}", l[1]));
    let mut greeting = String::new();
    let c = std::net::TcpStream::connect(phd2).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(c), &mut greeting).unwrap();
    assert!(greeting.contains(r#""Event":"Version""#) && greeting.ends_with("\r\n"), "{greeting:?}");
    let status: serde_json::Value = ureq::get(&format!("{base}/api/v1/status")).call().unwrap().into_json().unwrap();
    assert_eq!(status["state"], "idle");
    let ob =
        r#"{"mode":"lifu","ob_id":5,"field":{"ra_deg":165,"dec_deg":35},"exposures":1,"exposure_s":120,"readout_s":0}"#;
    match ureq::post(&format!("{base}/api/v1/ob")).send_string(ob) {
        Err(ureq::Error::Status(401, _)) => {}
        other => panic!("without the token: {other:?}"),
    }
    let auth = "Bearer t0ken";
    ureq::post(&format!("{base}/api/v1/ob")).set("Authorization", auth).send_string(ob).unwrap();
    ureq::post(&format!("{base}/api/v1/acquire")).set("Authorization", auth).send_string("{}").unwrap();
    // The OB runs to its end (120 s of guiding at 200 x real time).
    let status = common::wait_outcome(&base, 60);
    assert_eq!(status["state"], "done", "{status}");
    let csv = std::fs::read_to_string(dir.join("ob_5").join("telemetry.csv")).unwrap();
    assert_eq!(csv.lines().count() as u64, status["frames"].as_u64().unwrap() + 1, "every frame on disk");
    let log = std::fs::read_to_string(dir.join("ob_5").join("ag.log")).unwrap();
    assert_eq!(
        log.lines().filter(|l| l.starts_with("weave-ag-frame v1")).count() as u64,
        status["frames"].as_u64().unwrap()
    );
    assert!(log.lines().last().unwrap().starts_with("weave-ag-ob v1"), "the AG log ends with the OB's end");
    let fits = std::fs::read(dir.join("ob_5").join("telemetry.fits")).unwrap();
    let tables = ag_imaging::read_tables(&fits).unwrap();
    assert_eq!(tables[0].name, "AGTELEM");
    assert_eq!(tables[0].n_rows() as u64, status["frames"].as_u64().unwrap());
    // Bad options are refused by name.
    let o = run(&["serve", "--speed", "0"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--speed"));
    let empty = dir.join("empty");
    std::fs::write(&empty, "  \n").unwrap();
    let o = run(&["serve", "--listen", "127.0.0.1:0", "--token-file", empty.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("empty"));
}

#[test]
fn sigterm_ends_serve_cleanly_with_whole_telemetry_rows() {
    let dir = tmpdir("serve-term");
    let (mut s, l) = start(
        &[
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--speed",
            "50",
            "--start",
            "2026-03-10T23:30:00Z",
            "--out",
            dir.to_str().unwrap(),
        ],
        1,
    );
    let base = addr(&l[0]);
    let ob = r#"{"mode":"lifu","ob_id":8,"field":{"ra_deg":165,"dec_deg":35},"exposures":1,"exposure_s":3600,"readout_s":0}"#;
    ureq::post(&format!("{base}/api/v1/ob")).send_string(ob).unwrap();
    ureq::post(&format!("{base}/api/v1/acquire")).send_string("{}").unwrap();
    wait_frames(&base, 10);
    let pid = s.0.id().to_string();
    assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(st) = s.0.try_wait().unwrap() {
            break st;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "serve did not end after SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit status {status}");
    let csv = std::fs::read_to_string(dir.join("ob_8").join("telemetry.csv")).unwrap();
    assert!(csv.ends_with('\n'), "the last row is whole");
    let width = csv.lines().next().unwrap().split(',').count();
    assert!(csv.lines().count() > 10);
    assert!(csv.lines().all(|l| l.split(',').count() == width), "every row whole");
}

/// The AG on remote devices: `serve --config` (devices remote: the `sim tcs` server with its pty
/// guide link, the `sim camera` server; a Redis noticeboard) runs a LIFU OB end to end; the
/// weather it uses is the one the TCS server publishes on Redis; MOS OBs are refused by name.
#[test]
fn serve_on_remote_devices_from_a_config_file_reads_the_tcs_from_the_noticeboard() {
    let redis = ag_testkit::Redis::start("remote");
    let dir = tmpdir("remote");
    // The device servers want a shared secret; the AG gives it.
    let secret = dir.join("devices.token");
    std::fs::write(&secret, "d3v1ce\n").unwrap();
    let secret = secret.to_str().unwrap().to_string();
    let (_tcs, l) = start(
        &[
            "sim",
            "tcs",
            "--listen",
            "127.0.0.1:0",
            "--pointing-error",
            "9,-6",
            "--pty",
            "--redis",
            &redis.url(),
            "--token-file",
            &secret,
        ],
        3,
    );
    let tcs_addr = addr(&l[0]);
    let pty = l[1].strip_prefix("guide link on ").unwrap().to_string();
    assert!(l[2].starts_with("publishing on redis://"), "{l:?}");
    let (_cam, l) =
        start(&["sim", "camera", "--listen", "127.0.0.1:0", "--tcs", &tcs_addr, "--token-file", &secret], 1);
    let cam_addr = addr(&l[0]);
    // Without the secret, nothing is served; with a wrong one, neither.
    let e = RemoteTcs::connect(&tcs_addr).and_then(|t| t.state()).unwrap_err().to_string();
    assert!(e.contains("authenticate first"), "{e}");
    assert!(RemoteTcs::connect_auth(&tcs_addr, Some("guess")).is_err());
    assert!(RemoteCamera::connect_auth(&cam_addr, Some("d3v1ce")).is_ok());
    // A server beyond loopback needs a secret.
    let o = run(&["sim", "tcs", "--listen", "0.0.0.0:0"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("not a loopback address"));
    let config = dir.join("serve.toml");
    std::fs::write(
        &config,
        format!(
            "devices = \"remote\"\ntcs = \"{tcs_addr}\"\ncamera = \"{cam_addr}\"\nguide_link = \"{pty}\"\nredis = \"{}\"\nlisten = \"127.0.0.1:9\"\ndevice_token_file = \"{secret}\"\n",
            redis.url()
        ),
    )
    .unwrap();
    // A bad key in the file is refused by name.
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "devices = \"remote\"\ncolour = 3\n").unwrap();
    let o = run(&["serve", "--config", bad.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("colour"));
    let o = run(&["serve", "--devices", "remote", "--tcs", &tcs_addr]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--camera"));
    // The command line wins over the file (its listen address would be refused).
    let (_s, l) = start(&["serve", "--config", config.to_str().unwrap(), "--listen", "127.0.0.1:0"], 1);
    let base = addr(&l[0]);
    let post = |path: &str, body: &str| common::post(&base, path, body);
    let mos = r#"{"mode":"mos","ob_id":8,"fibres":"auto","field":{"ra_deg":165,"dec_deg":35},"exposures":1,"exposure_s":120}"#;
    let (code, v) = post("/api/v1/ob", mos);
    assert_eq!(code, 409, "{v}");
    assert!(v["error"].as_str().unwrap().contains("LIFU frames only"), "{v}");
    let ob = r#"{"mode":"lifu","ob_id":7,"field":{"ra_deg":165,"dec_deg":35,"sky_pa_deg":40},"exposures":1,"exposure_s":200,"readout_s":0}"#;
    assert_eq!(post("/api/v1/ob", ob).0, 201);
    assert_eq!(post("/api/v1/acquire", "{}").0, 202);
    let status = common::wait_outcome(&base, 120);
    assert_eq!(status["state"], "done", "{status}");
    let outcome = &status["outcome"]["outcome"];
    assert_eq!(outcome["acquisition"]["success"], true, "blind acquisition from (9, -6) arcsec: {outcome}");
    assert!(outcome["guiding"]["n_frames"].as_u64().unwrap() >= 10, "{outcome}");
    assert_eq!(outcome["guiding"]["n_lost"], 0);
    let events: serde_json::Value =
        ureq::get(&format!("{base}/api/v1/events?since=0")).call().unwrap().into_json().unwrap();
    let events = events["events"].as_array().unwrap();
    // Every correction went over the pty link and was acknowledged (a NAK or a silent link is a
    // device error, which would fail the OB).
    assert!(events.iter().filter(|e| e["kind"] == "correction").count() >= 10);
    let sources: Vec<&serde_json::Value> = events.iter().filter(|e| e.get("weather_source").is_some()).collect();
    assert!(!sources.is_empty() && sources.iter().all(|e| e["weather_source"] == "noticeboard"), "{sources:?}");
    let published: serde_json::Value = serde_json::from_str(&redis.cli(&["GET", "weave:tcs:state"])).unwrap();
    assert_eq!(published["field"]["dec_deg"].as_f64(), Some(35.0), "the TCS server published where it points");
    let _ = std::fs::remove_dir_all(&dir);
}

/// SIGKILL mid-OB: no flush, no goodbye; every row on disk is whole (each is written and
/// flushed in one piece as its frame is done), and the file reads back.
#[test]
fn serve_killed_with_sigkill_leaves_whole_rows() {
    let dir = tmpdir("sigkill");
    let (mut s, l) = start(
        &["serve", "--listen", "127.0.0.1:0", "--speed", "200", "--start", "2026-03-10T23:30:00Z", "--out"]
            .into_iter()
            .chain([dir.to_str().unwrap()])
            .collect::<Vec<_>>(),
        1,
    );
    let base = addr(&l[0]);
    let ob = r#"{"mode":"lifu","ob_id":6,"field":{"ra_deg":165,"dec_deg":35},"exposures":1,"exposure_s":3600,"readout_s":0}"#;
    ureq::post(&format!("{base}/api/v1/ob")).send_string(ob).unwrap();
    ureq::post(&format!("{base}/api/v1/acquire")).send_string("{}").unwrap();
    wait_frames(&base, 15);
    s.0.kill().unwrap();
    s.0.wait().unwrap();
    let path = dir.join("ob_6").join("telemetry.csv");
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.ends_with('\n'), "the last row is whole");
    let read = ag_telemetry::read_csv(&path).unwrap();
    assert!(read.warnings.is_empty(), "{:?}", read.warnings);
    assert!(read.rows.len() >= 15, "{} rows", read.rows.len());
    assert_eq!(read.rows.len(), text.lines().count() - 1, "every line a row");
    let _ = std::fs::remove_dir_all(&dir);
}
