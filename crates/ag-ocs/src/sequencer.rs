//! Running the queue. Per OB: load, acquire, wait until guiding has settled, open the science
//! shutter, follow the exposures (the shutter closed while a dither moves the field and opened
//! again once settled), to the OB's end; an OB that does not settle, or outlives its time
//! limit, is aborted. Focus runs and calibrations wait for their operation's result. Each step
//! ends with one line; a step that fails is reported and the night goes on.

use std::time::{Duration, Instant};

use ag_astrometry::UtcTime;
use serde::Serialize;
use serde_json::{json, Value};

use crate::client::Client;
use crate::queue::{Night, Step};
use crate::{OcsError, Result};

/// How a step ended.
#[derive(Debug, Clone, Serialize)]
pub struct StepReport {
    /// focus, calibrate or ob.
    pub kind: &'static str,
    /// The OB's id (OBs).
    pub ob_id: Option<u64>,
    /// Whether it did what it was for (an OB: acquired, settled, guided to its end).
    pub ok: bool,
    /// The line printed for it.
    pub line: String,
    /// What the AG reported (an OB's outcome, an operation's result).
    pub detail: Value,
}

/// Limits of the sequencer's patience.
#[derive(Debug, Clone, Copy)]
pub struct Patience {
    /// Wall seconds without any event from the AG before a step is given up.
    pub stall_s: f64,
}

impl Default for Patience {
    fn default() -> Self {
        Patience { stall_s: 120.0 }
    }
}

/// The event stream as the sequencer follows it, with the AG's simulated time from the frames.
struct Watch<'a> {
    client: &'a Client,
    since: u64,
    heard: Instant,
    stall: Duration,
    sim_now: Option<UtcTime>,
}

impl Watch<'_> {
    /// The next events (up to a second's wait); an error once the AG has been silent too long.
    fn next(&mut self) -> Result<Vec<Value>> {
        let events = self.client.events(self.since)?;
        if let Some(last) = events.last().and_then(|e| e["seq"].as_u64()) {
            self.since = last;
            self.heard = Instant::now();
        } else if self.heard.elapsed() > self.stall {
            return Err(OcsError::Api(format!("the AG sent no event for {:.0} s", self.stall.as_secs_f64())));
        }
        for e in &events {
            if let Some(t) = e["row"]["time_utc"].as_str().and_then(|t| UtcTime::parse_iso(t).ok()) {
                self.sim_now = Some(t);
            }
        }
        Ok(events)
    }
}

/// Run the night; `say` gets every line (progress and one per step). An error only when the AG
/// cannot be reached at all.
pub fn run_night(
    client: &Client,
    night: &Night,
    patience: Patience,
    say: &mut dyn FnMut(&str),
) -> Result<Vec<StepReport>> {
    let status = client.get("/api/v1/status")?;
    if status.code != 200 {
        return Err(OcsError::Api(format!("status: {}", status.why())));
    }
    let mut w = Watch {
        client,
        since: status.body["last_seq"].as_u64().unwrap_or(0),
        heard: Instant::now(),
        stall: Duration::from_secs_f64(patience.stall_s),
        sim_now: None,
    };
    say(&format!("night {:?}: {} steps", night.name, night.steps.len()));
    let mut reports = Vec::new();
    for (k, step) in night.steps.iter().enumerate() {
        w.heard = Instant::now();
        let r = match step {
            Step::Focus(body) => operation(&mut w, "focus", "/api/v1/focus", body),
            Step::Calibrate(what) => operation(&mut w, "calibrate", "/api/v1/calibrate", &json!({"kind": what})),
            Step::Ob { ob, timeout_s } => run_ob(&mut w, ob, *timeout_s, say),
        };
        let r = match r {
            Ok(r) => r,
            Err(e) => StepReport {
                kind: kind_of(step),
                ob_id: ob_id_of(step),
                ok: false,
                line: format!("failed: {e}"),
                detail: Value::Null,
            },
        };
        say(&format!("step {:>2} {:<9} {} {}", k + 1, r.kind, if r.ok { "done  " } else { "FAILED" }, r.line));
        reports.push(r);
    }
    let ok = reports.iter().filter(|r| r.ok).count();
    say(&format!("night {:?}: {ok} of {} steps done", night.name, reports.len()));
    Ok(reports)
}

fn kind_of(step: &Step) -> &'static str {
    match step {
        Step::Focus(_) => "focus",
        Step::Calibrate(_) => "calibrate",
        Step::Ob { .. } => "ob",
    }
}

fn ob_id_of(step: &Step) -> Option<u64> {
    match step {
        Step::Ob { ob, .. } => ob["ob_id"].as_u64(),
        _ => None,
    }
}

/// A focus run or calibration: its result, or why it failed.
fn operation(w: &mut Watch<'_>, kind: &'static str, path: &str, body: &Value) -> Result<StepReport> {
    let fail = |line: String| StepReport { kind, ob_id: None, ok: false, line, detail: Value::Null };
    let a = w.client.post(path, body)?;
    if a.code != 202 {
        return Ok(fail(format!("refused: {}", a.why())));
    }
    let id = a.body["operation"].as_u64().ok_or_else(|| OcsError::Api(format!("{path}: no operation id")))?;
    loop {
        for e in w.next()? {
            if e["kind"] == "operation_result" && e["operation"] == id {
                if let Some(err) = e["error"].as_str() {
                    return Ok(fail(err.to_string()));
                }
                let r = &e["result"];
                let line = if kind == "focus" {
                    let f = &r["result"];
                    format!(
                        "best focus {} +- {} mm (simulator {}), tilt {} deg, {} warnings",
                        num(&f["best_focus_mm"], 4),
                        num(&f["best_focus_err_mm"], 4),
                        num(&r["simulator_truth"]["best_focus_mm"], 4),
                        num(&f["tilt_deg"], 4),
                        f["warnings"].as_array().map_or(0, Vec::len)
                    )
                } else {
                    format!("{} of {} fibres measured, accepted: {}", r["measured"], r["of"], r["accepted"])
                };
                let ok = kind == "focus" && r["result"]["best_focus_mm"].is_number() || r["accepted"] == true;
                return Ok(StepReport { kind, ob_id: None, ok, line, detail: r.clone() });
            }
        }
    }
}

fn num(v: &Value, digits: usize) -> String {
    v.as_f64().map_or("-".into(), |x| format!("{x:.digits$}"))
}

/// What the sequencer saw of an OB.
#[derive(Default)]
struct ObWatch {
    acquired: Option<Result<(), String>>,
    shutter_open: bool,
    opened: u32,
    dithers: u32,
    guided: Vec<(f64, f64)>,
    failure: Option<String>,
    aborted: bool,
}

fn run_ob(w: &mut Watch<'_>, ob: &Value, timeout_s: f64, say: &mut dyn FnMut(&str)) -> Result<StepReport> {
    let ob_id = ob["ob_id"].as_u64();
    let name = format!(
        "OB {} {}",
        ob_id.map_or("?".into(), |i| i.to_string()),
        ob["mode"].as_str().unwrap_or("?").to_uppercase()
    );
    let fail = |line: String| StepReport { kind: "ob", ob_id, ok: false, line, detail: Value::Null };
    let a = w.client.post("/api/v1/ob", ob)?;
    if a.code != 201 {
        let field = a.body["field"].as_str().map(|f| format!(" [{f}]")).unwrap_or_default();
        return Ok(fail(format!("{name}: refused: {}{field}", a.why())));
    }
    let a = w.client.post("/api/v1/acquire", &json!({}))?;
    if a.code != 202 {
        return Ok(fail(format!("{name}: acquire refused: {}", a.why())));
    }
    let acquire = a.body["operation"].as_u64();
    let mut o = ObWatch::default();
    w.sim_now = None;
    let mut began: Option<UtcTime> = None;
    let end = loop {
        let events = w.next()?;
        if began.is_none() {
            began = w.sim_now;
        }
        let mut end = None;
        for e in &events {
            match e["kind"].as_str().unwrap_or("") {
                "frame" if e["row"]["phase"] == "guiding" => {
                    if let (Some(x), Some(y)) = (e["row"]["dx_arcsec"].as_f64(), e["row"]["dy_arcsec"].as_f64()) {
                        o.guided.push((x, y));
                    }
                }
                "operation_done" | "operation_failed" if e["operation"].as_u64() == acquire && acquire.is_some() => {
                    o.acquired = Some(match e["error"].as_str() {
                        None => Ok(()),
                        Some(err) => Err(err.to_string()),
                    });
                    if e["kind"] == "operation_done" {
                        say(&format!("{name}: acquired"));
                    }
                }
                "settle_begin" if e["after"] == "dithering" => {
                    o.shutter_open = false;
                    o.dithers += 1;
                }
                "settle_done" => {
                    if e["status"] == 0 {
                        if !o.shutter_open {
                            o.shutter_open = true;
                            o.opened += 1;
                            say(&format!("{name}: settled ({} frames), shutter open", e["total_frames"]));
                        }
                    } else if !o.aborted {
                        // Not settled: no science with a wandering star; the OB is ended.
                        o.failure = Some(format!("not settled: {}", e["error"].as_str().unwrap_or("?")));
                        o.aborted = true;
                        w.client.post("/api/v1/abort", &json!({}))?;
                    }
                }
                "ob_finished" | "ob_failed" => end = Some(e.clone()),
                _ => {}
            }
        }
        if let Some(e) = end {
            break e;
        }
        let elapsed = match (&began, &w.sim_now) {
            (Some(b), Some(n)) => n.seconds_since(b).unwrap_or(0.0),
            _ => 0.0,
        };
        if elapsed > timeout_s && !o.aborted {
            o.failure = Some(format!("not over after {elapsed:.0} s (limit {timeout_s:.0} s): aborted"));
            o.aborted = true;
            w.client.post("/api/v1/abort", &json!({}))?;
        }
    };
    let outcome = &end["outcome"];
    let acq = &outcome["acquisition"];
    let rms = if o.guided.is_empty() {
        f64::NAN
    } else {
        (o.guided.iter().map(|(x, y)| x * x + y * y).sum::<f64>() / o.guided.len() as f64).sqrt()
    };
    let state = outcome["state"].as_str().unwrap_or("failed");
    let failure = o
        .failure
        .clone()
        .or_else(|| end["error"].as_str().map(String::from))
        .or_else(|| acq["failure"].as_str().filter(|f| !f.is_empty()).map(String::from))
        .or_else(|| (state != "done").then(|| format!("ended {state}")));
    let ok = failure.is_none() && o.opened > 0 && matches!(o.acquired, Some(Ok(())));
    let line = format!(
        "{name}: {} | acquired in {} iterations, {} s | guided {} frames, rms {} arcsec, {} lost | shutter opened {}x, {} dithers{}",
        state,
        acq["iterations"],
        num(&acq["duration_s"], 0),
        o.guided.len(),
        if rms.is_finite() { format!("{rms:.3}") } else { "-".into() },
        outcome["guiding"]["n_lost"].as_u64().unwrap_or(0),
        o.opened,
        o.dithers,
        failure.as_ref().map(|f| format!(" | {f}")).unwrap_or_default()
    );
    Ok(StepReport { kind: "ob", ob_id, ok, line, detail: end })
}
