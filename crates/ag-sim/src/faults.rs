//! A fault plan: what goes wrong, when, and for how long, between the AG and its simulated
//! devices. [`FaultyCamera`] and [`FaultyTcs`] wrap any `Camera` and `Tcs` and apply the plan
//! on the simulated clock, so the AG meets the faults through its ordinary device traits.
//!
//! A plan is written `KIND@START+DURATION[,...]` (seconds from the OB's start on the simulated
//! clock), e.g. `camera_timeout@300+60,cloud@900+240`, which a scenario carries and its replay
//! line repeats. The kinds:
//!
//! | kind | what the AG meets |
//! |---|---|
//! | `camera_timeout` | each exposure fails after its time plus a 10 s timeout ("camera timed out") |
//! | `camera_restart` | each exposure fails at once ("camera server restarting: connection refused") |
//! | `blank_frame` | frames of bias and read noise only (no sky, no stars) |
//! | `corrupt_frame` | frames a third short of their header's size, the last row NaN (a transfer cut short) |
//! | `tcs_refuses` | guide corrections and offsets refused ("TCS refused: not in a guiding state") |
//! | `tcs_drop` | every TCS command fails ("TCS connection lost"); reads still answer (the noticeboard) |
//! | `cloud` | the light above the bias scaled to 0.01 % (thick cloud: no star shows), then back |
//! | `trail` | a satellite trail: a streak 6 px wide across the frame through its brightest pixel (the guide star, as a rule) |
//! | `saturated` | the light above the bias times 200, clipped at the camera's saturation |
//! | `rotator_glitch` | the frame header's ROTANGLE off by 1.5 deg (an encoder fault) |
//! | `cosmic` | a cosmic ray on the guide star in every frame: three pixels 1-2 px from its brightest pixel raised by 30 000 ADU (clipped), a different place each frame |
//! | `aircraft` | an aircraft across the frame through its brightest pixel: a band 16 px wide raised by 3000 ADU with three navigation lights (7 x 7 px, saturated) along it, one near the star |

use std::sync::Arc;

use ag_astrometry::{EarthOrientation, Pointing, UtcTime, Weather};
use ag_devices::{Camera, CardValue, Clock, DeviceError, ExposeRequest, Frame, GuideCorrection, Plate, Tcs, TcsState};

/// One kind of fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// Exposures time out.
    CameraTimeout,
    /// The camera server is restarting: exposures are refused.
    CameraRestart,
    /// Bias-only frames.
    BlankFrame,
    /// Frames cut short (NaN rows).
    CorruptFrame,
    /// The TCS refuses corrections and offsets.
    TcsRefuses,
    /// The TCS connection is lost (commands fail).
    TcsDrop,
    /// Thick cloud.
    Cloud,
    /// A satellite trail.
    Trail,
    /// The stars saturate.
    Saturated,
    /// A rotator-encoder glitch in the header.
    RotatorGlitch,
    /// A cosmic ray on the guide star.
    Cosmic,
    /// An aircraft (a broad band and its lights).
    Aircraft,
}

const KINDS: [(&str, FaultKind); 12] = [
    ("camera_timeout", FaultKind::CameraTimeout),
    ("camera_restart", FaultKind::CameraRestart),
    ("blank_frame", FaultKind::BlankFrame),
    ("corrupt_frame", FaultKind::CorruptFrame),
    ("tcs_refuses", FaultKind::TcsRefuses),
    ("tcs_drop", FaultKind::TcsDrop),
    ("cloud", FaultKind::Cloud),
    ("trail", FaultKind::Trail),
    ("saturated", FaultKind::Saturated),
    ("rotator_glitch", FaultKind::RotatorGlitch),
    ("cosmic", FaultKind::Cosmic),
    ("aircraft", FaultKind::Aircraft),
];

impl FaultKind {
    /// Its name in a plan.
    pub fn name(self) -> &'static str {
        KINDS.iter().find(|(_, k)| *k == self).map_or("?", |(n, _)| n)
    }
}

/// One fault: a kind, from `at_s` for `duration_s` (seconds after the plan's start).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fault {
    /// What.
    pub kind: FaultKind,
    /// From (s after the start).
    pub at_s: f64,
    /// For (s).
    pub duration_s: f64,
}

/// A fault plan.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultPlan {
    /// The faults, in any order (they may overlap).
    pub faults: Vec<Fault>,
}

impl std::fmt::Display for FaultPlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let parts: Vec<String> =
            self.faults.iter().map(|x| format!("{}@{}+{}", x.kind.name(), x.at_s, x.duration_s)).collect();
        write!(f, "{}", parts.join(","))
    }
}

impl std::str::FromStr for FaultPlan {
    type Err = String;

    /// `KIND@START+DURATION[,...]`; empty: no faults.
    fn from_str(s: &str) -> Result<Self, String> {
        let mut faults = Vec::new();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let bad = |why: &str| format!("fault {part:?}: {why} (KIND@START+DURATION, seconds)");
            let (name, rest) = part.split_once('@').ok_or_else(|| bad("no @"))?;
            let (at, dur) = rest.split_once('+').ok_or_else(|| bad("no +"))?;
            let kind = KINDS.iter().find(|(n, _)| *n == name).map(|(_, k)| *k).ok_or_else(|| {
                bad(&format!("unknown kind; one of {}", KINDS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")))
            })?;
            let num = |t: &str, what: &str| -> Result<f64, String> {
                t.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite() && (0.0..=86_400.0).contains(v))
                    .ok_or_else(|| bad(&format!("{what} {t:?} is not in 0..86400 s")))
            };
            faults.push(Fault { kind, at_s: num(at, "start")?, duration_s: num(dur, "duration")? });
        }
        Ok(FaultPlan { faults })
    }
}

impl FaultPlan {
    /// A seeded random plan over `span_s` seconds: `n` faults of any kind, each starting in the
    /// span's last four fifths (the acquisition has usually ended by then) and lasting 5-240 s
    /// (a trail one frame's worth, 8 s), so that each is one the AG should ride through.
    pub fn random(seed: u64, span_s: f64, n: usize) -> FaultPlan {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xFA17_FA17);
        let faults = (0..n)
            .map(|_| {
                let kind = KINDS[rng.gen_range(0..KINDS.len())].1;
                let at_s = (rng.gen_range(0.2..0.95) * span_s).round();
                let one_frame = [FaultKind::Trail, FaultKind::Aircraft].contains(&kind);
                let duration_s = if one_frame { 8.0 } else { rng.gen_range(5.0..240.0f64).round() };
                Fault { kind, at_s, duration_s }
            })
            .collect();
        FaultPlan { faults }
    }
}

/// The plan against a clock: which faults are on now.
#[derive(Clone)]
pub struct Schedule {
    plan: FaultPlan,
    clock: Arc<dyn Clock>,
    start: UtcTime,
}

impl Schedule {
    /// The plan, its seconds counted from now on `clock`.
    pub fn new(plan: FaultPlan, clock: Arc<dyn Clock>) -> Schedule {
        let start = clock.now();
        Schedule { plan, clock, start }
    }

    /// Whether a fault of `kind` is on now.
    pub fn on(&self, kind: FaultKind) -> bool {
        let t = self.clock.now().seconds_since(&self.start).unwrap_or(f64::NAN);
        // A microsecond of slack: the clock's seconds come through two-part Julian dates.
        self.plan.faults.iter().any(|f| f.kind == kind && t >= f.at_s - 1e-6 && t < f.at_s + f.duration_s - 1e-6)
    }
}

/// A camera with the plan's camera and frame faults.
pub struct FaultyCamera<'a> {
    inner: &'a mut dyn Camera,
    schedule: Schedule,
    saturation_adu: f32,
    frames: u64,
}

impl<'a> FaultyCamera<'a> {
    /// Wrap `inner`; `saturation_adu` is the camera's full well in ADU.
    pub fn new(inner: &'a mut dyn Camera, schedule: Schedule, saturation_adu: f64) -> Self {
        FaultyCamera { inner, schedule, saturation_adu: saturation_adu as f32, frames: 0 }
    }
}

fn fault(device: &'static str, reason: &str) -> DeviceError {
    DeviceError { device, reason: reason.to_string() }
}

/// The frame's floor: its 1st percentile (the bias and read noise; the overscan holds it).
fn floor_of(data: &[f32]) -> f32 {
    let mut v: Vec<f32> = data.iter().copied().filter(|x| x.is_finite()).step_by(7).collect();
    if v.is_empty() {
        return 0.0;
    }
    let k = v.len() / 100;
    *v.select_nth_unstable_by(k, f32::total_cmp).1
}

impl Camera for FaultyCamera<'_> {
    fn expose(&mut self, request: &ExposeRequest) -> Result<Frame, DeviceError> {
        let s = &self.schedule;
        if s.on(FaultKind::CameraRestart) {
            s.clock.sleep(1.0);
            return Err(fault("camera", "camera server restarting: connection refused"));
        }
        if s.on(FaultKind::CameraTimeout) {
            s.clock.sleep(request.exposure_s.max(0.0) + 10.0);
            return Err(fault("camera", "camera timed out (no frame within the exposure time + 10 s)"));
        }
        let mut frame = self.inner.expose(request)?;
        self.frames += 1;
        let s = &self.schedule;
        let light = [FaultKind::BlankFrame, FaultKind::Cloud, FaultKind::Saturated];
        let floor = if light.iter().any(|k| s.on(*k)) { floor_of(&frame.data) } else { 0.0 };
        let scale_light = |frame: &mut Frame, k: f32, sat: f32| {
            for p in frame.data.iter_mut() {
                *p = (floor + (*p - floor) * k).min(sat);
            }
        };
        // Read noise for frames whose light is gone (about 5 ADU rms: a sum of uniforms).
        let mut seed = 0x9E37_79B9u32.wrapping_mul(self.frames as u32 + 1);
        let mut noise = move || {
            let mut sum = 0.0f32;
            for _ in 0..4 {
                seed ^= seed << 13;
                seed ^= seed >> 17;
                seed ^= seed << 5;
                sum += (seed % 1000) as f32 / 1000.0 - 0.5;
            }
            sum * 8.7
        };
        if s.on(FaultKind::BlankFrame) {
            for p in frame.data.iter_mut() {
                *p = floor + noise();
            }
        }
        if s.on(FaultKind::Cloud) {
            scale_light(&mut frame, 1e-4, f32::MAX);
            for p in frame.data.iter_mut() {
                *p += noise();
            }
        }
        if s.on(FaultKind::Saturated) {
            scale_light(&mut frame, 200.0, self.saturation_adu);
        }
        if s.on(FaultKind::Trail) {
            // A line through the brightest pixel at an angle that changes frame to frame.
            band(&mut frame, self.frames, 3.0, 20_000.0, self.saturation_adu);
        }
        if s.on(FaultKind::Aircraft) {
            // A broad band (the aircraft's lit body and glow) and three navigation lights.
            let (x0, y0, c, sn) = band(&mut frame, self.frames, 8.0, 3000.0, self.saturation_adu);
            let size = frame.nx.max(frame.ny) as f64;
            for t in [-0.3 * size, 0.05 * size, 0.3 * size] {
                let (lx, ly) = (x0 + t * c, y0 + t * sn);
                raise(&mut frame, (lx, ly), 3, self.saturation_adu, self.saturation_adu);
            }
        }
        if s.on(FaultKind::Cosmic) {
            // Three touching pixels on the star's core, 1-2 px from its peak.
            let (x0, y0) = brightest(&frame);
            let (dx, dy) = [(1.0, 0.0), (-2.0, 1.0), (0.0, -2.0), (1.0, 1.0)][(self.frames % 4) as usize];
            for (ex, ey) in [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)] {
                raise(&mut frame, (x0 + dx + ex, y0 + dy + ey), 0, 30_000.0, self.saturation_adu);
            }
        }
        if s.on(FaultKind::CorruptFrame) {
            // A transfer cut short: a third of the pixels missing, the last row received NaN.
            let keep = frame.data.len() * 2 / 3;
            frame.data.truncate(keep);
            for p in frame.data.iter_mut().rev().take(frame.nx) {
                *p = f32::NAN;
            }
        }
        if s.on(FaultKind::RotatorGlitch) {
            for card in frame.header.iter_mut().filter(|c| c.0 == "ROTANGLE") {
                if let CardValue::Real(v) = card.1 {
                    card.1 = CardValue::Real(v + 1.5);
                }
            }
        }
        Ok(frame)
    }

    fn set_lamp(&mut self, on: bool) -> Result<(), DeviceError> {
        self.inner.set_lamp(on)
    }

    fn select_plate(&mut self, plate: Plate) -> Result<(), DeviceError> {
        self.inner.select_plate(plate)
    }

    fn set_internal_focus(&mut self, mm: f64) -> Result<(), DeviceError> {
        self.inner.set_internal_focus(mm)
    }
}

/// The brightest finite pixel (x, y).
fn brightest(frame: &Frame) -> (f64, f64) {
    let k = (0..frame.data.len())
        .filter(|&k| frame.data[k].is_finite())
        .max_by(|&a, &b| frame.data[a].total_cmp(&frame.data[b]))
        .unwrap_or(0);
    ((k % frame.nx.max(1)) as f64, (k / frame.nx.max(1)) as f64)
}

/// Raise every pixel within `half` px (a square) of `at` by `add`, clipped at `sat`.
fn raise(frame: &mut Frame, at: (f64, f64), half: i64, add: f32, sat: f32) {
    let (cx, cy) = (at.0.round() as i64, at.1.round() as i64);
    for y in cy - half..=cy + half {
        for x in cx - half..=cx + half {
            if x >= 0 && y >= 0 && (x as usize) < frame.nx && (y as usize) < frame.ny {
                let p = &mut frame.data[y as usize * frame.nx + x as usize];
                *p = (*p + add).min(sat);
            }
        }
    }
}

/// A band `half_width` px either side of a line through the brightest pixel, at an angle that
/// changes frame to frame, raised by `add` (clipped at `sat`); the line's point and direction.
fn band(frame: &mut Frame, n: u64, half_width: f64, add: f32, sat: f32) -> (f64, f64, f64, f64) {
    let (x0, y0) = brightest(frame);
    let a = (n as f64 * 0.7).sin() * std::f64::consts::PI;
    let (c, sn) = (a.cos(), a.sin());
    for y in 0..frame.ny {
        for x in 0..frame.nx {
            let d = ((x as f64 - x0) * sn - (y as f64 - y0) * c).abs();
            if d < half_width {
                let p = &mut frame.data[y * frame.nx + x];
                *p = (*p + add).min(sat);
            }
        }
    }
    (x0, y0, c, sn)
}

/// A TCS with the plan's TCS faults.
pub struct FaultyTcs<'a> {
    inner: &'a mut dyn Tcs,
    schedule: Schedule,
}

impl<'a> FaultyTcs<'a> {
    /// Wrap `inner`.
    pub fn new(inner: &'a mut dyn Tcs, schedule: Schedule) -> Self {
        FaultyTcs { inner, schedule }
    }

    fn command(&self, correction: bool) -> Result<(), DeviceError> {
        if self.schedule.on(FaultKind::TcsDrop) {
            return Err(fault("TCS", "TCS connection lost"));
        }
        if correction && self.schedule.on(FaultKind::TcsRefuses) {
            return Err(fault("TCS", "TCS refused: not in a guiding state"));
        }
        Ok(())
    }
}

impl Tcs for FaultyTcs<'_> {
    fn time(&self) -> UtcTime {
        self.inner.time()
    }
    fn state(&self) -> Result<TcsState, DeviceError> {
        self.inner.state()
    }
    fn weather(&self) -> Weather {
        self.inner.weather()
    }
    fn earth_orientation(&self) -> EarthOrientation {
        self.inner.earth_orientation()
    }
    fn slew(&mut self, field: Pointing) -> Result<(), DeviceError> {
        self.command(false)?;
        self.inner.slew(field)
    }
    fn move_field(&mut self, field: Pointing) -> Result<(), DeviceError> {
        self.command(true)?;
        self.inner.move_field(field)
    }
    fn offset(&mut self, dx_arcsec: f64, dy_arcsec: f64) -> Result<(), DeviceError> {
        self.command(true)?;
        self.inner.offset(dx_arcsec, dy_arcsec)
    }
    fn rotator_offset(&mut self, ddeg: f64) -> Result<(), DeviceError> {
        self.command(true)?;
        self.inner.rotator_offset(ddeg)
    }
    fn set_guiding(&mut self, on: bool) -> Result<(), DeviceError> {
        self.command(false)?;
        self.inner.set_guiding(on)
    }
    fn guide(&mut self, correction: GuideCorrection) -> Result<(), DeviceError> {
        self.command(true)?;
        self.inner.guide(correction)
    }
    fn set_focus(&mut self, mm: f64) -> Result<(), DeviceError> {
        self.command(false)?;
        self.inner.set_focus(mm)
    }
    fn set_offset_rate(&mut self, dx_arcsec_per_s: f64, dy_arcsec_per_s: f64) -> Result<(), DeviceError> {
        self.command(false)?;
        self.inner.set_offset_rate(dx_arcsec_per_s, dy_arcsec_per_s)
    }
    fn wind_m_s(&self) -> Option<f64> {
        self.inner.wind_m_s()
    }
    fn header_cards(&self) -> Result<Vec<(String, CardValue, String)>, DeviceError> {
        self.inner.header_cards()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plans_are_read_and_written_and_bad_ones_named() {
        let p: FaultPlan = "camera_timeout@300+60, cloud@900+240".parse().unwrap();
        assert_eq!(p.faults.len(), 2);
        assert_eq!(p.faults[1], Fault { kind: FaultKind::Cloud, at_s: 900.0, duration_s: 240.0 });
        assert_eq!(p.to_string().parse::<FaultPlan>().unwrap(), p);
        assert!("".parse::<FaultPlan>().unwrap().faults.is_empty());
        for bad in ["fog@1+2", "cloud@1", "cloud+1@2", "cloud@-5+3", "cloud@1+nan", "cloud@1+1e9"] {
            let e = bad.parse::<FaultPlan>().unwrap_err();
            assert!(e.contains(bad.split(',').next().unwrap()), "{e}");
        }
    }

    #[test]
    fn a_schedule_is_on_in_its_window_only() {
        let start = UtcTime::parse_iso("2026-03-10T23:00:00Z").unwrap();
        let clock: Arc<dyn Clock> = Arc::new(ag_devices::SimulatedClock::new(start, None).unwrap());
        let s = Schedule::new("trail@10+5".parse().unwrap(), clock.clone());
        assert!(!s.on(FaultKind::Trail));
        clock.sleep(10.0);
        assert!(s.on(FaultKind::Trail) && !s.on(FaultKind::Cloud));
        clock.sleep(5.0);
        assert!(!s.on(FaultKind::Trail), "the window is half-open");
    }
}

#[cfg(test)]
mod camera_tests {
    use super::*;

    struct Flat;
    impl Camera for Flat {
        fn expose(&mut self, _: &ExposeRequest) -> Result<Frame, DeviceError> {
            let mut data = vec![1000.0f32; 64 * 64];
            data[32 * 64 + 32] = 5000.0;
            Ok(Frame { nx: 64, ny: 64, data, header: vec![("ROTANGLE".into(), CardValue::Real(10.0), String::new())] })
        }
        fn set_lamp(&mut self, _: bool) -> Result<(), DeviceError> {
            Ok(())
        }
        fn select_plate(&mut self, _: Plate) -> Result<(), DeviceError> {
            Ok(())
        }
    }

    #[test]
    fn each_frame_fault_changes_the_frame_as_documented() {
        let start = UtcTime::parse_iso("2026-03-10T23:00:00Z").unwrap();
        let req = ExposeRequest { exposure_s: 5.0, window: None };
        for (kind, check) in [
            ("cloud", (|f: &Frame| f.data[32 * 64 + 32] < 1030.0) as fn(&Frame) -> bool),
            ("saturated", |f: &Frame| f.data[32 * 64 + 32] == 65535.0),
            ("trail", |f: &Frame| f.data.iter().filter(|v| **v > 20_000.0).count() > 64 * 5),
            ("corrupt_frame", |f: &Frame| f.data.len() < 64 * 64 && f.data.iter().any(|v| v.is_nan())),
            ("blank_frame", |f: &Frame| f.data.iter().all(|v| *v < 1030.0)),
            ("rotator_glitch", |f: &Frame| f.card("ROTANGLE") == Some(&CardValue::Real(11.5))),
            ("cosmic", |f: &Frame| f.data.iter().filter(|v| **v > 30_000.0).count() == 3),
            ("aircraft", |f: &Frame| {
                f.data.iter().filter(|v| **v > 3900.0 && **v < 4100.0).count() > 64 * 12 && f.data.contains(&65535.0)
            }),
        ] {
            let clock: Arc<dyn Clock> = Arc::new(ag_devices::SimulatedClock::new(start, None).unwrap());
            let plan: FaultPlan = format!("{kind}@0+100").parse().unwrap();
            let mut flat = Flat;
            let mut cam = FaultyCamera::new(&mut flat, Schedule::new(plan, clock.clone()), 65535.0);
            let f = cam.expose(&req).unwrap();
            assert!(check(&f), "{kind}: {:?}", &f.data[32 * 64 + 28..32 * 64 + 36]);
            clock.sleep(200.0);
            let f = cam.expose(&req).unwrap();
            assert_eq!(f.data[32 * 64 + 32], 5000.0, "{kind}: over after its window");
        }
    }
}
