//! PHD2's methods on the AG (the mapping is in the module docs of [`super`]): parameters read
//! as PHD2 reads them (by position or name; numbers may be integers; booleans may be 0 or 1),
//! PHD2's error codes and, where the AG cannot do what is asked, PHD2's answer for that case.

use ag_guide::engine::Command;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

use super::events::{SettleOp, SettleRequest};
use super::rpc::{self, code, Line, Request, RpcError};
use super::{Ctx, Job};
use crate::ob::ObRequest;

/// The front end's own settings.
pub(crate) struct Front {
    profile: i64,
    connected: bool,
    exposure_ms: i64,
    next_ob: u64,
    rng: rand_chacha::ChaCha8Rng,
    devices: String,
}

impl Front {
    pub(crate) fn new(devices: &str) -> Front {
        Front {
            profile: 1,
            connected: true,
            exposure_ms: 5000,
            next_ob: 440_001,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(4400),
            devices: devices.to_string(),
        }
    }
}

/// The profiles: the AG's two modes.
const PROFILES: [(i64, &str); 2] = [(1, "WEAVE LIFU"), (2, "WEAVE MOS")];

/// Exposure times offered (ms).
const EXPOSURES_MS: [i64; 8] = [1000, 2000, 3000, 5000, 10000, 15000, 20000, 30000];

/// Answer one line (a request or a batch) to client `id`.
pub(crate) fn handle_line(ctx: &Ctx, id: u64, line: &str) {
    let answer = match rpc::parse(line) {
        Err(e) => Some(e),
        Ok(Line::Single(r)) => one(ctx, r),
        Ok(Line::Batch(rs)) => {
            let answers: Vec<Value> = rs.into_iter().filter_map(|r| one(ctx, r)).collect();
            (!answers.is_empty()).then_some(Value::Array(answers))
        }
    };
    if let Some(a) = answer {
        ctx.hub().send_to(id, &a);
    }
}

fn one(ctx: &Ctx, r: Result<Request, Value>) -> Option<Value> {
    let req = match r {
        Ok(req) => req,
        Err(e) => return Some(e),
    };
    let result = call(ctx, &req);
    let id = req.id.as_ref()?;
    Some(match result {
        Some(r) => rpc::answer(id, r),
        None => rpc::error(code::METHOD_NOT_FOUND, "method not found", Some(id)),
    })
}

/// The service's state as the methods need it.
struct Snap {
    state: String,
    /// An OB is loaded and not yet begun.
    loaded: bool,
    /// An OB is in flight (begun, not over).
    in_flight: bool,
    /// The OB guides as soon as acquired.
    auto_guide: bool,
}

fn snap(ctx: &Ctx) -> Snap {
    let s = ctx.shared.status.lock().unwrap_or_else(|p| p.into_inner());
    let state = s.state.name();
    let loaded = state == "idle" && s.ob_id.is_some() && s.outcome.is_none();
    let in_flight = !matches!(state.as_str(), "idle" | "done" | "failed" | "aborted" | "focusing" | "calibrating");
    Snap { state, loaded, in_flight, auto_guide: s.auto_guide }
}

fn bad(msg: &str) -> RpcError {
    (code::INVALID_PARAMS, msg.to_string())
}

fn failed(msg: impl Into<String>) -> RpcError {
    (code::FAILED, msg.into())
}

/// A boolean as PHD2 takes it (true, false, or an integer).
fn boolean(v: &Value) -> Option<bool> {
    v.as_bool().or_else(|| v.as_i64().map(|i| i != 0))
}

/// PHD2's settle object: pixels, time and timeout, all numbers (times in whole seconds).
fn settle(v: Option<&Value>) -> Result<SettleRequest, RpcError> {
    let Some(Value::Object(o)) = v else { return Err(bad("expected settle object param")) };
    let n = |k: &str| o.get(k).and_then(Value::as_f64).filter(|x| x.is_finite());
    match (n("pixels"), n("time"), n("timeout")) {
        (Some(pixels), Some(t), Some(timeout)) if pixels >= 0.0 && t >= 0.0 && timeout >= 0.0 => {
            Ok(SettleRequest { pixels, time_s: t.floor(), timeout_s: timeout.floor() })
        }
        _ => Err(bad("invalid settle params")),
    }
}

/// PHD2's ROI: four integers.
fn roi(v: Option<&Value>) -> Result<(), RpcError> {
    match v {
        None => Ok(()),
        Some(Value::Array(a)) if a.len() == 4 && a.iter().all(|x| x.is_i64() || x.is_u64()) => Ok(()),
        Some(_) => Err(bad("invalid ROI param")),
    }
}

/// The sample OB of a profile, as the display's "load a sample OB" has them, long enough to
/// guide until stopped.
fn sample_ob(profile: i64, ob_id: u64, auto_guide: bool) -> Result<ObRequest, String> {
    let common = format!(r#""ob_id":{ob_id},"exposures":4,"exposure_s":7200,"readout_s":0,"auto_guide":{auto_guide}"#);
    let text = if profile == 2 {
        format!(
            r#"{{"mode":"mos","field":{{"ra_deg":165,"dec_deg":35,"sky_pa_deg":10}},"fibres":"auto","seeing_arcsec":0.8,{common}}}"#
        )
    } else {
        format!(r#"{{"mode":"lifu","field":{{"ra_deg":165,"dec_deg":35,"sky_pa_deg":40}},{common}}}"#)
    };
    ObRequest::parse(&text).map_err(|e| e.to_string())
}

/// Begin frames for `guide` or `loop`: start the OB loaded, or load the profile's sample and
/// start it. Whether frames were already being taken.
fn begin_frames(ctx: &Ctx, s: &Snap, auto_guide: bool) -> Result<bool, RpcError> {
    if s.in_flight {
        return Ok(true);
    }
    if matches!(s.state.as_str(), "focusing" | "calibrating") {
        return Err(failed(format!("the AG is {}: wait for it to end", s.state)));
    }
    if s.loaded {
        ctx.job(Job::Start);
        return Ok(false);
    }
    let ob = {
        let mut hub = ctx.hub();
        let f = &mut hub.front;
        let id = f.next_ob;
        f.next_ob += 1;
        sample_ob(f.profile, id, auto_guide).map_err(failed)?
    };
    ctx.job(Job::LoadAndStart(Box::new(ob)));
    Ok(false)
}

/// Call a method: its result, or none when there is no such method.
fn call(ctx: &Ctx, req: &Request) -> Option<Result<Value, RpcError>> {
    let p = |names: &[&str], k: usize| req.param(names, k);
    Some(match req.method.as_str() {
        "get_app_state" => Ok(json!(ctx.hub().tr.app_state().name())),
        "get_connected" => Ok(json!(ctx.hub().front.connected)),
        "set_connected" => match p(&["connected"], 0).and_then(Value::as_bool) {
            None => Err(bad("expected connected boolean param")),
            Some(on) => {
                if !on && snap(ctx).in_flight {
                    ctx.job(Job::Command(Command::Stop, false));
                }
                ctx.hub().front.connected = on;
                Ok(json!(0))
            }
        },
        "get_profiles" => {
            let sel = ctx.hub().front.profile;
            Ok(Value::Array(
                PROFILES
                    .iter()
                    .map(|(id, name)| {
                        let mut v = json!({"id": id, "name": name});
                        if *id == sel {
                            v["selected"] = json!(true);
                        }
                        v
                    })
                    .collect(),
            ))
        }
        "get_profile" => {
            let sel = ctx.hub().front.profile;
            let name = PROFILES.iter().find(|(id, _)| *id == sel).map_or("", |(_, n)| n);
            Ok(json!({"id": sel, "name": name}))
        }
        "set_profile" => match p(&["id"], 0).and_then(Value::as_i64) {
            None => Err(bad("expected profile id param")),
            Some(id) if !PROFILES.iter().any(|(k, _)| *k == id) => Err(failed(format!("invalid profile id {id}"))),
            Some(id) => {
                let s = snap(ctx);
                if s.in_flight {
                    Err(failed(format!("cannot change profile while the AG is {}", s.state)))
                } else {
                    ctx.hub().front.profile = id;
                    Ok(json!(0))
                }
            }
        },
        "get_current_equipment" => {
            let hub = ctx.hub();
            let (on, dev) = (hub.front.connected, hub.front.devices.clone());
            Ok(json!({
                "camera": {"name": format!("WEAVE AG camera ({dev})"), "connected": on},
                "mount": {"name": hub.tr.units().mount, "connected": on},
                "rotator": {"name": format!("WHT Cassegrain/PF rotator ({dev})"), "connected": on},
            }))
        }
        "get_calibrated" => Ok(json!(true)),
        "clear_calibration" => match p(&["which"], 0) {
            None => Ok(json!(0)),
            Some(Value::String(w)) if ["mount", "ao", "both"].contains(&w.to_ascii_lowercase().as_str()) => {
                Ok(json!(0))
            }
            Some(_) => Err(bad("expected param \"mount\", \"ao\", or \"both\"")),
        },
        "get_pixel_scale" => Ok(json!(ctx.hub().tr.units().arcsec_per_px)),
        "get_exposure" => Ok(json!(ctx.hub().front.exposure_ms)),
        "get_exposure_durations" => Ok(json!(EXPOSURES_MS)),
        "set_exposure" => set_exposure(ctx, p(&["exposure"], 0)),
        "get_settling" => Ok(json!(ctx.hub().tr.settling())),
        "get_paused" => Ok(json!(snap(ctx).state == "paused")),
        "set_paused" => set_paused(ctx, p(&["paused", "type"], 0), p(&["paused", "type"], 1)),
        "guide" => guide(ctx, req),
        "dither" => dither(ctx, req),
        "loop" => {
            if !ctx.hub().front.connected {
                Err(failed("could not start looping"))
            } else {
                begin_frames(ctx, &snap(ctx), false).map(|_| json!(0))
            }
        }
        "stop_capture" => {
            if snap(ctx).in_flight {
                ctx.job(Job::Command(Command::Stop, false));
            }
            Ok(json!(0))
        }
        "find_star" => roi(p(&["roi"], 0)).and_then(|_| match ctx.hub().tr.lock_position() {
            Some((x, y)) => Ok(json!([x, y])),
            None => Err(failed("could not find star")),
        }),
        "get_lock_position" => Ok(ctx.hub().tr.lock_position().map_or(Value::Null, |(x, y)| json!([x, y]))),
        "set_lock_position" => set_lock_position(ctx, req),
        "deselect_star" => Ok(json!(0)),
        "get_use_subframes" => Ok(json!(false)),
        "get_search_region" => Ok(json!(15)),
        "get_camera_binning" => Ok(json!(1)),
        "get_camera_frame_size" => {
            let ok = ctx.hub().front.connected;
            if ok {
                Ok(json!([1072, 977]))
            } else {
                Err(failed("camera not connected"))
            }
        }
        "get_guide_output_enabled" => Ok(json!(true)),
        "capture_single_frame" => Err(failed("cannot capture single frame: the AG takes frames only within an OB")),
        "get_star_image" => star_image(ctx, p(&["size"], 0)),
        "shutdown" => {
            let _ = ctx
                .inbox
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .send(crate::runner::Inbox::Control(crate::runner::Control::Shutdown));
            Ok(json!(0))
        }
        _ => return None,
    })
}

fn set_exposure(ctx: &Ctx, v: Option<&Value>) -> Result<Value, RpcError> {
    let Some(ms) = v.and_then(Value::as_i64) else { return Err(bad("expected exposure param")) };
    if !(1..=300_000).contains(&ms) {
        return Err(failed(format!("could not set exposure duration: {ms} ms is outside 1-300000")));
    }
    ctx.hub().front.exposure_ms = ms;
    if snap(ctx).in_flight {
        ctx.job(Job::Command(Command::SetExposure { seconds: ms as f64 / 1000.0 }, false));
    }
    Ok(json!(0))
}

fn set_paused(ctx: &Ctx, paused: Option<&Value>, kind: Option<&Value>) -> Result<Value, RpcError> {
    let Some(on) = paused.and_then(boolean) else { return Err(bad("expected bool param at index 0")) };
    if on && kind.is_some_and(|k| !k.is_string()) {
        return Err(bad("expected string param at index 1"));
    }
    let s = snap(ctx);
    if on && s.in_flight && s.state != "paused" {
        ctx.job(Job::Command(Command::Pause, false));
    } else if !on && s.state == "paused" {
        ctx.job(Job::Command(Command::Resume, false));
    }
    Ok(json!(0))
}

/// The reentrancy error, in PHD2's words.
fn busy(op: &str, settling: &str) -> RpcError {
    failed(format!("cannot initiate {op} while {settling} is in progress"))
}

/// Take the one settling slot (or say which call holds it), with the events to send first; all
/// under one lock, so two clients cannot both begin one.
fn claim(ctx: &Ctx, name: &str, op: SettleOp, st: SettleRequest, now: bool, first: Vec<Value>) -> Result<(), RpcError> {
    let mut hub = ctx.hub();
    if let Some(settling) = hub.tr.settling_op() {
        return Err(busy(name, settling));
    }
    let mut out = first;
    out.extend(hub.tr.request_settle(op, st, now));
    hub.broadcast(&out);
    Ok(())
}

fn guide(ctx: &Ctx, req: &Request) -> Result<Value, RpcError> {
    const N: [&str; 3] = ["settle", "recalibrate", "roi"];
    let st = settle(req.param(&N, 0))?;
    if req.param(&N, 1).is_some_and(|v| boolean(v).is_none()) {
        return Err(bad("expected bool value for recalibrate"));
    }
    roi(req.param(&N, 2))?;
    if !ctx.hub().front.connected {
        return Err(failed("all equipment must be connected first"));
    }
    let s = snap(ctx);
    match s.state.as_str() {
        "paused" => return Err(failed("guiding is paused: resume it first (set_paused false)")),
        "guiding" | "dithering" => {
            claim(ctx, "guide", SettleOp::Guide, st, true, Vec::new())?;
            return Ok(json!(0));
        }
        "acquired" => {
            claim(ctx, "guide", SettleOp::Guide, st, false, Vec::new())?;
            ctx.job(Job::Command(Command::StartGuiding, true));
            return Ok(json!(0));
        }
        _ => {}
    }
    claim(ctx, "guide", SettleOp::Guide, st, false, Vec::new())?;
    // An OB that waits for a start once acquired is started then (a sample OB guides by itself).
    ctx.hub().tr.guide_when_acquired = (s.loaded || s.in_flight) && !s.auto_guide;
    if let Err(e) = begin_frames(ctx, &s, true) {
        ctx.hub().tr.fail_settle(&e.1);
        return Err(e);
    }
    Ok(json!(0))
}

/// A dither of (east, north) pixels: the AG's dither command, `GuidingDithered` with the shift
/// on the detector, and the settling asked for.
fn dither_by(ctx: &Ctx, east_px: f64, north_px: f64, st: SettleRequest) -> Result<Value, RpcError> {
    let (s, j, host) = {
        let hub = ctx.hub();
        (hub.tr.units().arcsec_per_px, hub.tr.jacobian(), hub.tr.units().host.clone())
    };
    let (de, dn) = (east_px * s, north_px * s);
    // The shift of the lock position on the detector (LIFU, from the astrometry).
    let (dx, dy) = match j {
        Some(j) => (j[0][0] * de + j[0][1] * dn, j[1][0] * de + j[1][1] * dn),
        None => (east_px, north_px),
    };
    let r = |v: f64| (v * 1000.0).round() / 1000.0;
    let dithered = super::events::envelope("GuidingDithered", &host, json!({"dx": r(dx), "dy": r(dy)}));
    claim(ctx, "dither", SettleOp::Dither, st, false, vec![dithered])?;
    ctx.job(Job::Command(Command::Dither { dx_arcsec: de, dy_arcsec: dn }, true));
    Ok(json!(0))
}

fn may_dither(ctx: &Ctx, op: &str) -> Result<(), RpcError> {
    if let Some(settling) = ctx.hub().tr.settling_op() {
        return Err(busy(op, settling));
    }
    let s = snap(ctx);
    if s.state != "guiding" {
        return Err(failed(format!("cannot {op} when not guiding (the AG is {})", s.state)));
    }
    Ok(())
}

fn dither(ctx: &Ctx, req: &Request) -> Result<Value, RpcError> {
    const N: [&str; 3] = ["amount", "raOnly", "settle"];
    let Some(amount) = req.param(&N, 0).and_then(Value::as_f64).filter(|a| a.is_finite()) else {
        return Err(bad("expected dither amount param"));
    };
    let ra_only = match req.param(&N, 1) {
        None => false,
        Some(v) => boolean(v).ok_or_else(|| bad("expected dither raOnly param"))?,
    };
    let st = settle(req.param(&N, 2))?;
    // A dither beyond the AG's own gate on offsets would be refused by the engine: say so now.
    let amount = amount.abs();
    let reach = if ra_only { 1.0 } else { std::f64::consts::SQRT_2 };
    if amount * reach * ctx.hub().tr.units().arcsec_per_px > 60.0 {
        return Err(failed(format!("a dither of up to {amount} px per axis can exceed the AG's 60 arcsec limit")));
    }
    may_dither(ctx, "dither")?;
    let (e, n) = {
        let mut hub = ctx.hub();
        let rng = &mut hub.front.rng;
        let e = rng.gen_range(-1.0..=1.0) * amount;
        let n = if ra_only { 0.0 } else { rng.gen_range(-1.0..=1.0) * amount };
        (e, n)
    };
    dither_by(ctx, e, n, st)
}

/// Move the lock position to (x, y): a dither by the difference (LIFU, exact, while guiding).
fn set_lock_position(ctx: &Ctx, req: &Request) -> Result<Value, RpcError> {
    const N: [&str; 3] = ["x", "y", "exact"];
    let (Some(x), Some(y)) = (req.param(&N, 0).and_then(Value::as_f64), req.param(&N, 1).and_then(Value::as_f64))
    else {
        return Err(bad("expected lock position x, y params"));
    };
    let exact = match req.param(&N, 2) {
        None => true,
        Some(v) => boolean(v).ok_or_else(|| bad("expected boolean param at index 2"))?,
    };
    let refuse = |why: &str| Err((code::INVALID_REQUEST, format!("could not set lock position: {why}")));
    if !exact {
        return refuse("the AG guides on its catalogue star, not on the star nearest a pixel");
    }
    let (lock, j) = {
        let hub = ctx.hub();
        (hub.tr.lock_position(), hub.tr.jacobian())
    };
    let (Some((lx, ly)), Some(j)) = (lock, j) else {
        return refuse("no LIFU guide pixel yet (a LIFU OB must be guiding)");
    };
    if may_dither(ctx, "set_lock_position").is_err() {
        return refuse("the AG must be guiding and not settling");
    }
    // Solve J (east, north) = (dx, dy) for the pointing offset.
    let (dx, dy) = (x - lx, y - ly);
    let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
    if det.abs() < 1e-9 || !x.is_finite() || !y.is_finite() {
        return refuse("the detector's astrometry is degenerate");
    }
    let de = (j[1][1] * dx - j[0][1] * dy) / det;
    let dn = (-j[1][0] * dx + j[0][0] * dy) / det;
    let s = ctx.hub().tr.units().arcsec_per_px;
    if de.hypot(dn) > 60.0 {
        return refuse("the move is beyond the AG's 60 arcsec limit");
    }
    // A settling of PHD2's defaults for lock position moves: within 1.5 px for 10 s, 60 s at most.
    dither_by(ctx, de / s, dn / s, SettleRequest { pixels: 1.5, time_s: 10.0, timeout_s: 60.0 })
}

/// The guide star's neighbourhood on the latest frame: PHD2's 16-bit pixels, base64.
fn star_image(ctx: &Ctx, size: Option<&Value>) -> Result<Value, RpcError> {
    let want = match size {
        None => 15,
        Some(v) => match v.as_i64() {
            Some(n) if n >= 15 => n,
            _ => return Err(bad("invalid image size param")),
        },
    };
    let status = ctx.shared.status.lock().unwrap_or_else(|p| p.into_inner()).last_frame.clone();
    let latest = ctx.shared.latest_frame.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let (Some((sx, sy)), Some(latest), Some(row)) = (ctx.hub().tr.lock_position(), latest, status) else {
        return Err((2, "no star selected".into()));
    };
    let img = &latest.image;
    let half = ((want - 1) / 2).min(31) as f64;
    let (x0, y0) = ((sx.round() - half).max(0.0) as usize, (sy.round() - half).max(0.0) as usize);
    let (x1, y1) = (
        ((sx.round() + half) as usize).min(img.nx.saturating_sub(1)),
        ((sy.round() + half) as usize).min(img.ny.saturating_sub(1)),
    );
    if img.nx == 0 || x0 > x1 || y0 > y1 || img.data.len() < img.nx.saturating_mul(img.ny) {
        return Err((2, "no star selected".into()));
    }
    let mut bytes = Vec::with_capacity((x1 - x0 + 1) * (y1 - y0 + 1) * 2);
    for y in y0..=y1 {
        for x in x0..=x1 {
            let v = img.data[y * img.nx + x];
            let u = if v.is_finite() { v.round().clamp(0.0, 65535.0) as u16 } else { 0 };
            bytes.extend_from_slice(&u.to_le_bytes());
        }
    }
    Ok(json!({
        "frame": row.frame, "width": x1 - x0 + 1, "height": y1 - y0 + 1,
        "star_pos": [sx - x0 as f64, sy - y0 as f64], "pixels": base64(&bytes),
    }))
}

/// Standard base64 with padding, as PHD2 writes the star image.
fn base64(bytes: &[u8]) -> String {
    const E: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [chunk[0], *chunk.get(1).unwrap_or(&0), *chunk.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for k in 0..4 {
            if k <= chunk.len() {
                out.push(E[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_is_rfc_4648_with_padding() {
        // RFC 4648 section 10's test vectors.
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o);
        }
    }

    #[test]
    fn settle_params_as_phd2_reads_them() {
        let ok = settle(Some(&json!({"pixels": 1.5, "time": 8.7, "timeout": 30}))).unwrap();
        assert_eq!((ok.pixels, ok.time_s, ok.timeout_s), (1.5, 8.0, 30.0), "whole seconds");
        assert_eq!(settle(None).unwrap_err().1, "expected settle object param");
        assert_eq!(settle(Some(&json!({"pixels": 1.5, "time": 8}))).unwrap_err(), bad("invalid settle params"));
        assert_eq!(settle(Some(&json!({"pixels": "1", "time": 8, "timeout": 9}))).unwrap_err().0, -32602);
        assert!(roi(Some(&json!([1, 2, 3, 4]))).is_ok());
        assert!(roi(Some(&json!([1, 2, 3.5, 4]))).is_err());
        assert!(sample_ob(1, 5, true).is_ok() && sample_ob(2, 6, false).is_ok());
    }
}
