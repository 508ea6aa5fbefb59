//! The operator's display in a real browser (Debian's Chromium, headless, off the network),
//! against a running service: the page loads without console errors; a viewer without the token
//! sees no enabled control; with it, a LIFU OB run from the page's own buttons reaches guiding;
//! the banner, the strip chart's last point and the overlays agree with the API and the frame's
//! solution; the frame shows a star where the solution puts the guide star; pause and dither
//! clicked in the page change the state; a MOS OB shows its fibres; a failed OB shows failed;
//! the page recovers when the service restarts. Screenshots of each state go to
//! `target/screenshots/` (copied into `docs/display/` for the README). The same page is then
//! checked in Firefox (Debian's ESR, over Marionette).

mod common;

use std::path::PathBuf;
use std::time::Duration;

use ag_service::Service;
use ag_testkit::chromium::{Chromium, Page};
use ag_testkit::firefox::Firefox;
use common::call;
use serde_json::Value;

/// One browser test at a time: each starts browsers and a service at 60 x real time, and on
/// two cores three at once starve each other (a page once took over 30 s to load).
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner())
}

fn start(listen: &str, token: Option<&str>) -> Service {
    common::service_on(listen, token, 60.0, 9)
}

fn shots() -> PathBuf {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target/screenshots");
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn status(s: &Service) -> Value {
    call("GET", &format!("http://{}/api/v1/status", s.addr), None, None).1
}

fn state(p: &mut Page) -> String {
    p.eval("window.agDisplay.state").as_str().unwrap_or("").to_string()
}

fn set_token(p: &mut Page, t: &str) {
    p.eval(&format!(
        "(() => {{ const e = document.getElementById('token'); e.value = {t:?}; e.dispatchEvent(new Event('input')); return 1; }})()"
    ));
}

fn enabled(p: &mut Page) -> Vec<String> {
    let v =
        p.eval("[...document.querySelectorAll('#controls button')].filter(b => !b.disabled).map(b => b.dataset.cmd)");
    v.as_array().unwrap().iter().map(|x| x.as_str().unwrap().to_string()).collect()
}

#[test]
fn the_page_runs_an_ob_and_shows_what_the_api_says() {
    let _serial = serial();
    let s = start("127.0.0.1:0", Some("s3cret"));
    let base = format!("http://{}", s.addr);
    let browser = Chromium::start("display", 1280, 800);
    let mut p = browser.page();
    p.navigate(&format!("{base}/"));
    p.wait_for("the event stream", "window.agDisplay.connected", 30);
    // The banner follows once the status has been read after connecting.
    p.wait_for("the banner", "document.getElementById('state').textContent === 'idle'", 10);
    assert_eq!(state(&mut p), "idle");
    // Read-only without the token: every control disabled.
    assert!(enabled(&mut p).is_empty(), "a viewer without the token controls nothing: {:?}", enabled(&mut p));
    set_token(&mut p, "s3cret");
    assert!(enabled(&mut p).contains(&"ob-lifu".to_string()), "{:?}", enabled(&mut p));

    // The OB from the page's own buttons.
    p.click("button[data-cmd=\"ob-lifu\"]");
    p.wait_for("the OB loaded", "window.agDisplay.status && window.agDisplay.status.ob_id === 1001", 10);
    p.wait_for("acquire enabled", "!document.querySelector('button[data-cmd=\"acquire\"]').disabled", 10);
    p.click("button[data-cmd=\"acquire\"]");
    p.wait_for("acquiring", "['preparing','acquiring'].includes(window.agDisplay.state)", 20);
    p.wait_for("an acquisition frame shown", "window.agDisplay.frameShown != null", 30);
    p.screenshot(&shots().join("acquiring.png"));
    p.wait_for("guiding", "window.agDisplay.state === 'guiding'", 60);
    p.wait_for(
        "a guide frame shown with its guide star",
        "window.agDisplay.row.phase === 'guiding' && window.agDisplay.overlays.guide != null && window.agDisplay.frameShown === window.agDisplay.row.frame",
        60,
    );
    p.wait_for("settled", "window.agDisplay.settling === null", 60);
    p.screenshot(&shots().join("guiding-lifu.png"));

    // The banner says what the API says.
    let api_state = status(&s)["state"].as_str().unwrap().to_string();
    assert_eq!(state(&mut p), api_state);
    // The strip chart's last point is the last guide row's error, as the API has it. Read in one
    // evaluation once the chart has drawn the page's last row (a frame may come between two reads:
    // a fresh-clone CI run compared frame 6's row with frame 7's point).
    let newest = "(() => { const S = window.agDisplay; const r = S.rows.filter(r => r.phase === 'guiding').slice(-1)[0]; \
                  return r && S.chartLast.xy && S.chartLast.xy.E === r.dx_arcsec ? {last: r, chart: S.chartLast.xy} : null; })()";
    let both = p.wait_for("the chart drawn to the last row", newest, 20);
    let (last, chart) = (both["last"].clone(), both["chart"].clone());
    assert!(last.is_object() && chart.is_object(), "{both}");
    let rows = call("GET", &format!("{base}/api/v1/telemetry"), None, None).1;
    let api_row = rows["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["frame"] == last["frame"] && r["phase"] == "guiding")
        .unwrap()
        .clone();
    assert_eq!(chart["E"].as_f64(), api_row["dx_arcsec"].as_f64(), "chart {chart}, API row {api_row}");
    assert_eq!(chart["N"].as_f64(), api_row["dy_arcsec"].as_f64());
    // The overlays are the frame's solution: the guide star where its frame event (read from the
    // API's long poll, not the page) put it.
    // One snapshot of what is drawn: the overlays and the frame they belong to.
    let drawn = p.eval("JSON.parse(JSON.stringify(window.agDisplay.overlays))");
    let (frame_no, guide_overlay) = (drawn["frame"].clone(), drawn["guide"].clone());
    let events = call("GET", &format!("{base}/api/v1/events?since=0"), None, None).1;
    let ev = events["events"]
        .as_array()
        .unwrap()
        .iter()
        .rev()
        .find(|e| e["kind"] == "frame" && e["row"]["frame"] == frame_no && e["row"]["phase"] == "guiding")
        .unwrap()
        .clone();
    // Acquisition frames carry every detection and every expected catalogue star too.
    let acq = events["events"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["kind"] == "frame" && e["row"]["phase"] == "acquisition" && e["row"]["status"] == "matched")
        .unwrap();
    let (detected, stars) = (acq["detail"]["detected"].as_array().unwrap(), acq["detail"]["stars"].as_array().unwrap());
    let matched_acq = stars.iter().filter(|s| s["x_px"].is_number()).count();
    assert!(detected.len() >= matched_acq && matched_acq >= 5, "{} detected, {matched_acq} matched", detected.len());
    assert!(stars.len() > matched_acq, "expected but unmatched stars are listed: {}", stars.len());
    // The detector outline: the light-sensitive region, the overscan columns outside it.
    let valid = ev["detail"]["valid"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect::<Vec<_>>();
    assert!(valid.len() == 4 && valid[0] > 0.0 && valid[2] < 1072.0 && valid[3] == 977.0, "{valid:?}");
    let g = &ev["detail"]["guide"];
    assert_eq!(guide_overlay[0].as_f64(), g["x_px"].as_f64(), "overlay {guide_overlay}, solution {g}");
    assert_eq!(guide_overlay[1].as_f64(), g["y_px"].as_f64());
    let matched = drawn["matched"].as_array().unwrap().len();
    assert_eq!(matched, ev["detail"]["stars"].as_array().unwrap().len(), "one circle per measured star");
    // The frame is not blank, and the guide star is bright where the solution says.
    let (gx, gy) = (g["x_px"].as_f64().unwrap(), g["y_px"].as_f64().unwrap());
    let star = p.eval(&format!("window.agDisplay.pixelAt({gx}, {gy})")).as_f64().unwrap();
    let sky = p.eval("window.agDisplay.medianGrey()").as_f64().unwrap();
    assert!(star > sky + 60.0, "the guide star's pixel {star} against the median {sky} (0-255)");
    // Pause and dither from the page change the state.
    p.wait_for("pause enabled", "!document.querySelector('button[data-cmd=\"pause\"]').disabled", 10);
    p.click("button[data-cmd=\"pause\"]");
    p.wait_for("paused", "window.agDisplay.state === 'paused'", 30);
    assert_eq!(status(&s)["state"], "paused");
    p.click("button[data-cmd=\"resume\"]");
    p.wait_for("guiding again", "window.agDisplay.state === 'guiding'", 30);
    p.wait_for("dither enabled", "!document.querySelector('button[data-cmd=\"dither\"]').disabled", 10);
    p.click("button[data-cmd=\"dither\"]");
    p.wait_for(
        "dithered and settling",
        "window.agDisplay.settling !== null || window.agDisplay.state === 'dithering'",
        30,
    );
    let evs = call("GET", &format!("{base}/api/v1/events?since=0"), None, None).1;
    assert!(evs["events"].as_array().unwrap().iter().any(|e| e["kind"] == "state_changed" && e["to"] == "dithering"));
    p.click("button[data-cmd=\"abort\"]");
    p.wait_for("aborted", "window.agDisplay.state === 'aborted'", 30);
    assert!(p.console_errors.is_empty(), "console errors: {:?}", p.console_errors);
    assert_eq!(p.eval("window.agDisplay.errors.length"), 0, "{}", p.eval("window.agDisplay.errors"));

    // The service restarts on the same address: the page finds it again.
    let addr = s.addr.to_string();
    s.stop();
    p.wait_for("the outage seen", "!window.agDisplay.connected", 15);
    assert_eq!(p.eval("document.getElementById('state').textContent"), "disconnected");
    let s2 = start(&addr, Some("s3cret"));
    p.wait_for("reconnected", "window.agDisplay.connected && window.agDisplay.state === 'idle'", 30);
    assert_eq!(p.eval("document.getElementById('state').textContent"), "idle");
    assert!(p.eval("window.agDisplay.reconnects").as_u64().unwrap() >= 1);
    s2.stop();
}

#[test]
fn a_mos_ob_shows_its_fibres_and_a_failed_ob_shows_failed() {
    let _serial = serial();
    let s = start("127.0.0.1:0", None);
    let base = format!("http://{}", s.addr);
    let browser = Chromium::start("display-mos", 1280, 800);
    let mut p = browser.page();
    p.navigate(&format!("{base}/"));
    p.wait_for("the event stream", "window.agDisplay.connected", 30);
    // No token configured: the controls are on once the status has been read after connecting
    // (the stream opens first; asserting at that moment failed once in CI with every button off).
    p.wait_for("the banner", "document.getElementById('state').textContent === 'idle'", 10);
    assert!(enabled(&mut p).contains(&"ob-mos".to_string()), "{:?}", enabled(&mut p));
    p.click("button[data-cmd=\"ob-mos\"]");
    p.wait_for("acquire enabled", "!document.querySelector('button[data-cmd=\"acquire\"]').disabled", 10);
    p.click("button[data-cmd=\"acquire\"]");
    p.wait_for("guiding", "window.agDisplay.state === 'guiding'", 60);
    p.wait_for(
        "a guide frame shown with its fibres",
        "window.agDisplay.row.phase === 'guiding' && window.agDisplay.overlays.fibres.length > 0 && window.agDisplay.frameShown === window.agDisplay.row.frame",
        60,
    );
    let n = p.eval("window.agDisplay.detail.fibres.length").as_u64().unwrap();
    assert!(n >= 3, "{n} fibres");
    assert_eq!(p.eval("window.agDisplay.overlays.fibres.length").as_u64(), Some(n));
    assert_eq!(p.eval("window.agDisplay.status.mode"), "MOS");
    // The remapped image: one patch per fibre.
    assert_eq!(p.eval("window.agDisplay.shown.tiles.length").as_u64(), Some(n));
    p.screenshot(&shots().join("guiding-mos.png"));
    // Usable at 1280 x 800 and on a 4K screen: nothing wider than the window, and at 4K the
    // frame gets the room (its canvas over 2000 px wide).
    let overflow = "document.documentElement.scrollWidth <= window.innerWidth";
    assert_eq!(p.eval(overflow), Value::Bool(true), "no horizontal scrolling at 1280 x 800");
    // The 4K screen is the same viewer's window made 3840 x 2160 (DevTools' device metrics): a
    // second Chromium at 4K sometimes never finished loading the page in CI (readyState
    // "loading" for 120 s, twice in four runs on a fresh clone; cause not found, see the notes).
    p.call(
        "Emulation.setDeviceMetricsOverride",
        serde_json::json!({"width": 3840, "height": 2160, "deviceScaleFactor": 1, "mobile": false}),
    );
    p.wait_for("the frame laid out at 4K", "document.getElementById('frame').width > 2000", 30);
    assert_eq!(p.eval("window.innerWidth").as_u64(), Some(3840));
    assert_eq!(p.eval(overflow), Value::Bool(true), "no horizontal scrolling at 3840 x 2160");
    p.screenshot(&shots().join("guiding-mos-4k.png"));
    p.call("Emulation.clearDeviceMetricsOverride", serde_json::json!({}));
    assert!(p.console_errors.is_empty(), "{:?}", p.console_errors);
    call("POST", &format!("{base}/api/v1/abort"), Some("{}"), None);
    p.wait_for("aborted", "window.agDisplay.state === 'aborted'", 30);
    // A focus run's curves appear when it ends: one series per star of the result.
    assert_eq!(call("POST", &format!("{base}/api/v1/focus"), Some("{}"), None).0, 202);
    p.wait_for("focusing", "window.agDisplay.state === 'focusing'", 10);
    p.wait_for(
        "the focus curves",
        "window.agDisplay.focus != null && !document.getElementById('focuspanel').hidden",
        60,
    );
    let stars = p.eval("window.agDisplay.focus.result.per_star.length").as_u64().unwrap();
    assert!(stars >= 3);
    assert_eq!(p.eval("Object.keys(window.agDisplay.chartLast.focus).length").as_u64(), Some(stars));
    // The focal plane: every fibre with a fitted curve at its plate position.
    let fitted = p.eval("window.agDisplay.focus.result.per_star.filter(s => s.fit && s.plate_mm).length").as_u64();
    assert_eq!(p.eval("window.agDisplay.plane.points").as_u64(), fitted);
    assert!(fitted.unwrap() >= 3);
    p.wait_for("idle again", "window.agDisplay.state === 'idle'", 10);
    // An OB that cannot be guided (a guide star not in the catalogue) fails, and the page says so.
    let ob = r#"{"mode":"lifu","ob_id":77,"guide_star":12345,"field":{"ra_deg":165,"dec_deg":35},"exposures":1,"exposure_s":600}"#;
    assert_eq!(call("POST", &format!("{base}/api/v1/ob"), Some(ob), None).0, 201);
    call("POST", &format!("{base}/api/v1/acquire"), Some("{}"), None);
    p.wait_for("failed", "window.agDisplay.state === 'failed'", 30);
    // The banner says so too: within a few seconds, as it shows 'disconnected' while the page
    // reconnects its event stream (once seen with the machine loaded).
    p.wait_for("the banner says failed", "document.getElementById('banner').dataset.state === 'failed'", 10);
    assert!(p.eval("window.agDisplay.alerts.some(a => a.kind === 'error')") == Value::Bool(true));
    std::thread::sleep(Duration::from_millis(300));
    p.screenshot(&shots().join("failed.png"));
    assert!(p.console_errors.is_empty(), "console errors: {:?}", p.console_errors);
    assert_eq!(p.eval("window.agDisplay.errors.length"), 0, "{}", p.eval("window.agDisplay.errors"));
    s.stop();
}

#[test]
fn the_page_works_in_firefox_too() {
    let _serial = serial();
    let s = start("127.0.0.1:0", None);
    let base = format!("http://{}", s.addr);
    assert_eq!(call("POST", &format!("{base}/api/v1/ob"), Some(common::OB), None).0, 201);
    call("POST", &format!("{base}/api/v1/acquire"), Some("{}"), None);
    let mut f = Firefox::start("display", 1280, 800);
    f.navigate(&format!("{base}/"));
    f.wait_for("the event stream", "window.agDisplay && window.agDisplay.connected", 20);
    f.wait_for("guiding", "window.agDisplay.state === 'guiding'", 60);
    f.wait_for(
        "a guide frame shown with its guide star",
        "window.agDisplay.row && window.agDisplay.row.phase === 'guiding' && window.agDisplay.overlays.guide != null && window.agDisplay.frameShown === window.agDisplay.row.frame",
        60,
    );
    // The same checks as in Chromium: the banner is the API's state, the guide star is bright.
    let api_state = status(&s)["state"].as_str().unwrap().to_string();
    assert_eq!(f.eval("window.agDisplay.state"), Value::String(api_state));
    let g = f.eval("window.agDisplay.overlays.guide");
    let star = f.eval(&format!("window.agDisplay.pixelAt({}, {})", g[0], g[1])).as_f64().unwrap();
    let sky = f.eval("window.agDisplay.medianGrey()").as_f64().unwrap();
    assert!(star > sky + 60.0, "the guide star's pixel {star} against the median {sky}");
    f.eval("document.querySelector('button[data-cmd=\"pause\"]').click(), 1");
    f.wait_for("paused", "window.agDisplay.state === 'paused'", 30);
    assert_eq!(status(&s)["state"], "paused");
    f.screenshot(&shots().join("firefox-paused.png"));
    assert_eq!(f.eval("window.agDisplay.errors.length"), 0, "{}", f.eval("window.agDisplay.errors"));
    s.stop();
}

/// Several viewers at once, one of them a second browser with a real 3840 x 2160 window opened
/// while the OB guides: both pages load, show the same frames, and stay without errors. (A
/// second Chromium at 4K twice never finished loading in fresh-clone CI runs under the earlier
/// HTTP server, which gave every idle connection a thread; this test checks the case again.)
#[test]
fn two_viewers_at_once_one_on_a_4k_screen() {
    let _serial = serial();
    let s = start("127.0.0.1:0", None);
    let base = format!("http://{}", s.addr);
    assert_eq!(call("POST", &format!("{base}/api/v1/ob"), Some(common::OB), None).0, 201);
    call("POST", &format!("{base}/api/v1/acquire"), Some("{}"), None);
    let small = Chromium::start("display-viewer-a", 1280, 800);
    let mut a = small.page();
    a.navigate(&format!("{base}/"));
    a.wait_for("the first viewer's stream", "window.agDisplay.connected", 30);
    a.wait_for("guiding", "window.agDisplay.state === 'guiding'", 60);
    let big = Chromium::start("display-viewer-4k", 3840, 2160);
    let mut b = big.page();
    b.navigate(&format!("{base}/"));
    b.wait_for("the 4K viewer's stream", "window.agDisplay.connected", 30);
    assert_eq!(b.eval("window.innerWidth").as_u64(), Some(3840));
    b.wait_for("the frame laid out at 4K", "document.getElementById('frame').width > 2000", 30);
    let overflow = "document.documentElement.scrollWidth <= window.innerWidth";
    assert_eq!(b.eval(overflow), Value::Bool(true), "no horizontal scrolling at 3840 x 2160");
    // Both show the same guide frame: wait in the 4K viewer for a frame the first has shown.
    let shown = "window.agDisplay.frameShown";
    b.wait_for("a guide frame in the 4K viewer", &format!("{shown} != null && {shown} > 0"), 60);
    let target = b.eval(shown).as_u64().unwrap() + 1;
    let both = format!("{shown} >= {target}");
    a.wait_for("the next frame in the first viewer", &both, 60);
    b.wait_for("the next frame in the 4K viewer", &both, 60);
    assert_eq!(a.eval("window.agDisplay.state"), b.eval("window.agDisplay.state"));
    for p in [&mut a, &mut b] {
        assert!(p.console_errors.is_empty(), "console errors: {:?}", p.console_errors);
        assert_eq!(p.eval("window.agDisplay.errors.length"), 0, "{}", p.eval("window.agDisplay.errors"));
    }
    s.stop();
}
