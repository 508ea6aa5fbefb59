//! The guide thread and the device worker.
//!
//! The guide thread owns the engine and nothing else that can block: it waits on one inbox for
//! control messages (from the API) and device answers (from the worker), steps the engine, and
//! hands its requests to the device worker. So a command is taken the moment it arrives, also
//! while an exposure is in flight (the engine then honours it at the next safe point), and no
//! client can slow the loop: the API only sends messages. The device worker owns the simulated
//! TCS and camera and carries out one request at a time on the shared simulated clock.

use std::path::PathBuf;
use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Mutex};

use ag_astrometry::{InstrumentProfile, Pointing, UtcTime};
use ag_devices::{SimulatedClock, Tcs};
use ag_guide::engine::{AgState, Command, Engine, Event, Notice, Output, Request};
use ag_guide::lifu::{LifuConfig, LifuGuider};
use ag_guide::mos::{FibreTarget, MosConfig, MosGuider};
use ag_telemetry::{CsvWriter, TelemetryRow};
use serde::Serialize;
use serde_json::json;

use crate::devices::{device_worker, DeviceMsg, ReadTcs, SetupRequest};
use crate::events::EventLog;
use crate::ob::ObRequest;

/// The guide thread's answer to a control message: an id (the OB's, or the operation's), or
/// why not with the state.
pub type Reply = Sender<Result<u64, (String, ServiceState)>>;

/// The service's state: the engine's, or an operation outside an OB.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServiceState {
    /// The engine's state (idle when no OB is loaded).
    Ob(AgState),
    /// A focus run.
    Focusing,
    /// A fibre calibration.
    Calibrating,
}

impl ServiceState {
    /// Its name, as in events and the status.
    pub fn name(self) -> String {
        match self {
            ServiceState::Ob(s) => serde_json::to_value(s).ok().and_then(|v| v.as_str().map(String::from)),
            ServiceState::Focusing => Some("focusing".into()),
            ServiceState::Calibrating => Some("calibrating".into()),
        }
        .unwrap_or_default()
    }
}

impl Serialize for ServiceState {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.name())
    }
}

/// An operation outside an OB, run on the service's simulated devices and clock.
#[derive(Debug, Clone)]
pub enum Operation {
    /// A focus run (the simulated telescope's best focus drawn from the seed).
    Focus(ag_harness::focus::FocusRunOptions),
    /// A MOS fibre calibration (the simulated fibres moved from the stored calibration).
    Calibrate(ag_harness::calibration::CalibrationKind),
}

/// What the API tells the guide thread.
pub enum Control {
    /// Load an OB; the answer is its id, or why not (with the state).
    Load(Box<ObRequest>, Reply),
    /// Begin the loaded OB (acquisition); the answer is the operation's id.
    Start(Reply),
    /// An engine command; the answer is the operation's id, or the reason it was refused.
    Command(Command, Reply),
    /// A focus run or a calibration (no OB in flight); the answer is the operation's id.
    Operation(Operation, Reply),
    /// End the service: an OB in flight is aborted (the frame being taken finishes and is
    /// recorded, the guide loop is opened), then the threads end.
    Shutdown,
}

/// The guide thread's inbox.
pub enum Inbox {
    /// From the API.
    Control(Control),
    /// A device answer.
    Device(Event),
    /// An operation's result (or why it failed), from the device worker.
    OperationResult(u64, Result<serde_json::Value, String>),
}

/// What the status endpoint shows.
#[derive(Debug, Clone, Serialize)]
pub struct Status {
    /// The engine's state (idle when no OB is loaded), or the operation running.
    pub state: ServiceState,
    /// The OB loaded, if any.
    pub ob_id: Option<u64>,
    /// LIFU or MOS (of the OB loaded).
    pub mode: &'static str,
    /// Whether the OB loaded guides as soon as it is acquired (else it waits for a start).
    pub auto_guide: bool,
    /// Frames recorded in this OB.
    pub frames: u64,
    /// The last frame's telemetry.
    pub last_frame: Option<TelemetryRow>,
    /// The simulated UTC.
    pub utc: String,
    /// The last event's sequence number.
    pub last_seq: u64,
    /// The last OB's outcome or error, once it is over.
    pub outcome: Option<serde_json::Value>,
    /// The guide thread's own time per guide frame (ms): the engine's processing of the frame
    /// plus its dispatch of the correction, without the camera's modelled readout wait.
    pub frame_latency_ms: Latency,
}

/// Percentiles of the frame latency over the service's life (the last 100 000 frames).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Latency {
    /// Frames measured.
    pub n: usize,
    /// Median (ms).
    pub p50: Option<f64>,
    /// 99th percentile (ms).
    pub p99: Option<f64>,
    /// Worst (ms).
    pub max: Option<f64>,
    #[serde(skip)]
    samples: std::collections::VecDeque<f64>,
}

impl Latency {
    fn add(&mut self, ms: f64) {
        self.samples.push_back(ms);
        if self.samples.len() > 100_000 {
            self.samples.pop_front();
        }
        self.n = self.samples.len();
    }

    /// Compute the percentiles (by whoever reads them, not on the guide thread).
    pub fn refresh(&mut self) {
        let mut v: Vec<f64> = self.samples.iter().copied().collect();
        if v.is_empty() {
            return;
        }
        v.sort_by(f64::total_cmp);
        let q = |f: f64| v.get(((v.len() - 1) as f64 * f).round() as usize).copied();
        self.n = v.len();
        self.p50 = q(0.5);
        self.p99 = q(0.99);
        self.max = v.last().copied();
    }
}

/// The latest AG frame (image with its header) and, once a viewer has asked, its FITS bytes:
/// encoded on the first request for the frame, then shared by every viewer (no cost without one).
#[derive(Clone)]
pub struct LatestFrame {
    /// The frame.
    pub image: Arc<ag_imaging::Image>,
    /// Its FITS file, when made.
    pub fits: Option<Arc<[u8]>>,
}

/// What the threads share with the API.
pub struct Shared {
    /// The status.
    pub status: Mutex<Status>,
    /// The events.
    pub events: Arc<EventLog>,
    /// Telemetry rows of the current and past OBs, the last `telemetry_capacity` kept.
    pub telemetry: Mutex<std::collections::VecDeque<TelemetryRow>>,
    /// How many rows are kept.
    pub telemetry_capacity: usize,
    /// The noticeboard thread's inbox.
    pub board: Mutex<Sender<crate::noticeboard::BoardMsg>>,
    /// The latest AG frame, for `/api/v1/frame.fits` and `.png`.
    pub latest_frame: Mutex<Option<LatestFrame>>,
    /// The operations in flight.
    pub operations: Mutex<crate::operations::Operations>,
    /// The observatory's state as last read from the noticeboard.
    pub observatory: Arc<Mutex<crate::observatory::Observatory>>,
}

impl Shared {
    pub(crate) fn board(&self, msg: crate::noticeboard::BoardMsg) {
        // The board thread may be gone (it ends only when the service does): nothing to do then.
        let _ = self.board.lock().unwrap_or_else(|p| p.into_inner()).send(msg);
    }
}

/// How the simulated observatory behind the service is set up.
#[derive(Debug, Clone)]
pub struct SimSetup {
    /// The simulated UTC at start.
    pub start: UtcTime,
    /// Real-time multiple (none: as fast as the machine goes).
    pub speed: Option<f64>,
    /// Seed of every OB's pointing and rotator errors and noise (mixed with the OB id).
    pub seed: u64,
    /// Where per-OB telemetry is written (`DIR/ob_N/telemetry.csv`), if anywhere.
    pub out: Option<PathBuf>,
    /// The devices: simulated in-process, or remote servers.
    pub devices: crate::devices::Devices,
}

/// The API's way in (the guide thread's inbox), the guide thread, and the instrument's first
/// profile (its plate scale, for the PHD2 front end).
pub type Spawned = (Sender<Inbox>, std::thread::JoinHandle<()>, InstrumentProfile);

/// Start the two threads.
pub fn spawn(setup: SimSetup, shared: Arc<Shared>) -> Result<Spawned, String> {
    let clock = Arc::new(SimulatedClock::new(setup.start, setup.speed).map_err(|e| e.to_string())?);
    let (inbox_tx, inbox_rx) = std::sync::mpsc::channel::<Inbox>();
    let (dev_tx, dev_rx) = std::sync::mpsc::channel::<DeviceMsg>();
    let answers = inbox_tx.clone();
    let worker_clock = clock.clone();
    let seed = setup.seed;
    let worker_shared = shared.clone();
    let devices = setup.devices.clone();
    // INDI devices are connected now: the imaging guider's profiles come from the camera, and
    // a server that cannot be reached stops the start with the reason.
    let (instrument, indi) = match &devices {
        crate::devices::Devices::Indi(o) => {
            let catalogue = o.open_catalogue()?;
            let rig = crate::indi::IndiRig::connect(o)?;
            (Instrument::imaging(&rig)?, Some((rig, catalogue)))
        }
        _ => (Instrument::weave(), None),
    };
    let first_profile = instrument.profile(0).clone();
    std::thread::Builder::new()
        .name("ag-devices".into())
        .spawn(move || device_worker(dev_rx, answers, worker_clock, seed, worker_shared, devices, indi))
        .map_err(|e| e.to_string())?;
    let guide = std::thread::Builder::new()
        .name("ag-guide".into())
        .spawn(move || guide_thread(inbox_rx, dev_tx, shared, setup.out, instrument))
        .map_err(|e| e.to_string())?;
    Ok((inbox_tx, guide, first_profile))
}

/// Step the engine with the TCS seen through the noticeboard; say when the weather's source
/// changes (the noticeboard's missing or stale: the TCS's own).
fn step_engine(shared: &Shared, o: &mut Ob<'_>, ev: Event) -> Vec<Output> {
    use crate::observatory::{BoardTcs, WeatherSource};
    let weather = shared.observatory.lock().unwrap_or_else(|p| p.into_inner()).weather;
    let view = BoardTcs { inner: &*o.tcs, weather, source: Default::default() };
    let outs = o.engine.step(ev, &view);
    if let Some(d) = o.engine.take_detail() {
        o.detail = Some(d);
    }
    if let Some(src) = view.source.get() {
        if o.weather_source != Some(src) {
            let why = match src {
                WeatherSource::Noticeboard => "the weather comes from the noticeboard (weave:tcs:weather)".to_string(),
                WeatherSource::Tcs => {
                    let e = shared.observatory.lock().unwrap_or_else(|p| p.into_inner()).weather_error.clone();
                    format!(
                        "the noticeboard's weather is missing or stale{}: the TCS's own is used",
                        e.map(|e| format!(" ({e})")).unwrap_or_default()
                    )
                }
            };
            let kind = if src == WeatherSource::Tcs { "warning" } else { "info" };
            emit(shared, json!({"kind": kind, "message": why, "weather_source": format!("{src:?}").to_lowercase()}));
            o.weather_source = Some(src);
        }
    }
    outs
}

/// The engine of either mode.
enum AnyEngine<'p> {
    Lifu(Box<Engine<LifuGuider<'p>>>),
    Mos(Box<Engine<MosGuider<'p>>>),
}

impl AnyEngine<'_> {
    fn step(&mut self, e: Event, tcs: &dyn Tcs) -> Vec<Output> {
        match self {
            AnyEngine::Lifu(x) => x.step(e, tcs),
            AnyEngine::Mos(x) => x.step(e, tcs),
        }
    }

    fn state(&self) -> AgState {
        match self {
            AnyEngine::Lifu(x) => x.state(),
            AnyEngine::Mos(x) => x.state(),
        }
    }

    /// The last frame's detail for the display, taken.
    fn take_detail(&mut self) -> Option<ag_guide::engine::FrameDetail> {
        use ag_guide::engine::ModeLogic;
        match self {
            AnyEngine::Lifu(x) => x.mode.take_detail(),
            AnyEngine::Mos(x) => x.mode.take_detail(),
        }
    }

    /// The guide star (LIFU) or the first fibre's star (MOS).
    fn guide_star_id(&self) -> i64 {
        use ag_guide::engine::ModeLogic;
        match self {
            AnyEngine::Lifu(x) => x.mode.guide_star_id(),
            AnyEngine::Mos(x) => x.mode.guide_star_id(),
        }
    }
}

/// One OB on the guide thread.
struct Ob<'p> {
    engine: AnyEngine<'p>,
    /// The instrument's profile the OB's frames match.
    profile: usize,
    /// The TCS for the engine's reads (commands go to the device worker).
    tcs: ReadTcs,
    csv: Option<CsvWriter<std::io::BufWriter<std::fs::File>>>,
    /// Where the OB's files go (`--out DIR/ob_N`), its AG log, and its rows for the FITS table.
    files: Option<(PathBuf, std::fs::File, Vec<TelemetryRow>)>,
    started: bool,
    settle: crate::ob::Settle,
    settling: Option<Settling>,
    /// The current guide frame's processing time (ms), until its correction is dispatched.
    frame_ms: Option<f64>,
    /// A WTL plate: the field being observed (from 1; its rows' `exposure`), the fields still to
    /// come, and the OB to make their engines from.
    wtl: Option<Wtl>,
    /// Where the engine last took the weather from.
    weather_source: Option<crate::observatory::WeatherSource>,
    /// Guide frames in a row without the guide star.
    lost_run: u32,
    /// The last frame's detail (stars, guide pixel, fibres), for its frame event.
    detail: Option<ag_guide::engine::FrameDetail>,
}

/// A guide frame's news: the star lost (the first frame without it) or found again.
fn star_news(lost_run: &mut u32, row: &TelemetryRow) -> Option<serde_json::Value> {
    use ag_telemetry::{FrameStatus, Phase};
    if row.phase != Phase::Guiding {
        return None;
    }
    if row.status == FrameStatus::Lost {
        *lost_run += 1;
        return (*lost_run == 1).then(|| json!({"kind": "star_lost", "frame": row.frame, "time_utc": row.time_utc}));
    }
    let was = std::mem::take(lost_run);
    (was > 0).then(|| json!({"kind": "star_found", "frame": row.frame, "time_utc": row.time_utc, "frames_lost": was}))
}

/// The rest of a WEAVE-Tumble-Less plate.
struct Wtl {
    field: u32,
    next: std::collections::VecDeque<(Pointing, Vec<FibreTarget>)>,
    request: Box<ObRequest>,
    /// The field just observed succeeded and the next is due.
    advance: bool,
}

/// What the AG guides: WEAVE (its profile), or an imaging guider on INDI devices (its eight
/// orientations, the one in use solved per OB by the device set-up, and its engine settings).
pub struct Instrument {
    profiles: Vec<InstrumentProfile>,
    imaging: Option<crate::indi::IndiOptions>,
}

impl Instrument {
    /// WEAVE.
    pub fn weave() -> Instrument {
        Instrument { profiles: vec![InstrumentProfile::weave()], imaging: None }
    }

    /// The imaging guider on the INDI devices `rig` found.
    pub fn imaging(rig: &crate::indi::IndiRig) -> Result<Instrument, String> {
        let profiles = rig.setup().orientations().iter().map(|s| s.profile()).collect::<Result<_, _>>();
        Ok(Instrument { profiles: profiles.map_err(|e| e.to_string())?, imaging: Some(rig.options().clone()) })
    }

    /// Profile `k`, or the first.
    fn profile(&self, k: usize) -> &InstrumentProfile {
        self.profiles.get(k).unwrap_or(&self.profiles[0])
    }

    fn lifu_config(&self, profile: &InstrumentProfile) -> LifuConfig {
        match &self.imaging {
            Some(o) => crate::indi::lifu_config(profile, o),
            None => LifuConfig::new(profile),
        }
    }
}

/// The engine of one field of an OB, on the instrument's profile `k`.
fn engine_for<'p>(
    instrument: &'p Instrument,
    k: usize,
    req: &ObRequest,
    field: Pointing,
    fibres: Vec<FibreTarget>,
    now: &UtcTime,
) -> AnyEngine<'p> {
    let profile = instrument.profile(k);
    if req.is_mos() {
        let guider = MosGuider::new(profile, MosConfig::new(profile));
        let plan = ag_guide::mos::MosPlan { field, ..req.mos_plan(fibres) };
        AnyEngine::Mos(Box::new(guider.into_engine(&plan, req.auto_guide)))
    } else {
        let guider = LifuGuider::new(profile, instrument.lifu_config(profile));
        AnyEngine::Lifu(Box::new(guider.into_engine(&req.plan(now), req.auto_guide)))
    }
}

/// Go on to a WTL plate's next field: a blind slew, a fresh engine on its fibres, started.
fn next_wtl_field<'p>(
    instrument: &'p Instrument,
    shared: &Shared,
    devices: &Sender<DeviceMsg>,
    o: &mut Ob<'p>,
) -> Vec<Output> {
    let Some(w) = o.wtl.as_mut() else { return Vec::new() };
    w.advance = false;
    let Some((field, fibres)) = w.next.pop_front() else { return Vec::new() };
    w.field += 1;
    let (tx, rx) = std::sync::mpsc::channel();
    let _ = devices.send(DeviceMsg::Slew(field, tx));
    let slewed = rx.recv().unwrap_or_else(|_| Err("the device worker is gone".into()));
    emit(
        shared,
        json!({"kind": "wtl_field", "field": w.field, "ra_deg": field.ra_deg, "dec_deg": field.dec_deg,
                        "slewed": slewed.is_ok()}),
    );
    if let Err(e) = slewed {
        emit(shared, json!({"kind": "warning", "message": format!("WTL field {}: slew failed: {e}", w.field)}));
    }
    o.engine = engine_for(instrument, o.profile, &w.request, field, fibres, &o.tcs.time());
    step_engine(shared, o, Event::Start)
}

/// A settling in progress: when it began, since when the error has stayed below the limit.
struct Settling {
    begun: UtcTime,
    below_since: Option<UtcTime>,
    frames: u32,
}

/// A settling's next step for a guiding frame: the event to emit and whether it ended.
fn settle_step(st: &mut Settling, settle: &crate::ob::Settle, row: &TelemetryRow) -> Option<(serde_json::Value, bool)> {
    let t = UtcTime::parse_iso(&row.time_utc).ok()?;
    st.frames += 1;
    let distance = row.dx_arcsec.hypot(row.dy_arcsec);
    if distance.is_finite() && distance <= settle.arcsec {
        st.below_since.get_or_insert(t);
    } else {
        st.below_since = None;
    }
    let settled_s = st.below_since.map_or(0.0, |b| t.seconds_since(&b).unwrap_or(0.0));
    let elapsed = t.seconds_since(&st.begun).unwrap_or(0.0);
    // A microsecond of slack: the times come from ISO strings through TT.
    if st.below_since.is_some() && settled_s + 1e-6 >= settle.time_s {
        return Some((
            json!({"kind": "settle_done", "status": 0, "total_frames": st.frames, "elapsed_s": elapsed}),
            true,
        ));
    }
    if elapsed > settle.timeout_s {
        return Some((
            json!({"kind": "settle_done", "status": 1, "total_frames": st.frames, "elapsed_s": elapsed,
                   "error": format!("not settled within {} s (error {distance:.3} arcsec, limit {})",
                                    settle.timeout_s, settle.arcsec)}),
            true,
        ));
    }
    Some((
        json!({"kind": "settling", "distance_arcsec": distance, "settled_s": settled_s, "elapsed_s": elapsed,
                 "limit_arcsec": settle.arcsec}),
        false,
    ))
}

/// Log an event (numbered), publish it on the noticeboard, and keep the state key current.
fn emit(shared: &Shared, body: serde_json::Value) {
    use crate::noticeboard::BoardMsg;
    if body["kind"] == "state_changed" {
        let s = shared.status.lock().unwrap_or_else(|p| p.into_inner());
        let v = json!({"state": body["to"], "ob_id": s.ob_id, "utc": s.utc});
        shared.board(BoardMsg::Set("weave:ag:state", v.to_string()));
    }
    let ended = shared.operations.lock().unwrap_or_else(|p| p.into_inner()).observe(&body);
    for body in std::iter::once(body).chain(ended) {
        let logged = shared.events.push_logged(body);
        shared.board(BoardMsg::Publish("weave:ag:events", serde_json::to_string(&logged).unwrap_or_default()));
        shared.status.lock().unwrap_or_else(|p| p.into_inner()).last_seq = logged.seq;
    }
}

/// Begin an operation: its id (an `operation_done` event at once when nothing is to wait for).
fn begin(shared: &Shared, name: &str, until: crate::operations::Until) -> u64 {
    let (id, now) = shared.operations.lock().unwrap_or_else(|p| p.into_inner()).begin(name, until);
    if let Some(body) = now {
        emit(shared, body);
    }
    id
}

/// Set up the devices for an OB and make its engine; the reason when the field cannot be
/// observed.
fn load<'p>(
    instrument: &'p Instrument,
    shared: &Shared,
    devices: &Sender<DeviceMsg>,
    out: Option<&std::path::Path>,
    req: &ObRequest,
) -> Result<Ob<'p>, String> {
    let event = |body: serde_json::Value| emit(shared, body);
    let (tx, rx) = std::sync::mpsc::channel();
    let fibres = req.is_mos().then(|| req.fibre_targets());
    let request =
        SetupRequest { field: req.pointing(), ob_id: req.ob_id, fibres, wtl: req.wtl, faults: req.fault_plan() };
    if instrument.imaging.is_some() {
        event(json!({"kind": "info", "message": format!(
            "OB {}: the INDI devices are being set up (the slew, the camera's orientation, the pulse calibration when due)",
            req.ob_id)}));
    }
    let _ = devices.send(DeviceMsg::Setup(request, tx));
    let set_up = rx
        .recv()
        .unwrap_or_else(|_| Err("the device worker is gone".into()))
        .map_err(|e| format!("the telescope cannot observe the field: {e}"))?;
    let crate::devices::SetUp { tcs, fields, profile, note } = set_up;
    if let Some(note) = note {
        event(json!({"kind": "info", "message": note}));
    }
    // The TCS has published its state and weather: let the board thread read them back before
    // the engine first looks (a board that is down does not hold the OB up for long).
    let (read_tx, read_rx) = std::sync::mpsc::channel();
    shared.board(crate::noticeboard::BoardMsg::ReadNow(read_tx));
    let _ = read_rx.recv_timeout(std::time::Duration::from_secs(1));
    {
        {
            let mut fields: std::collections::VecDeque<_> = fields.into();
            let (field, fibres) = fields.pop_front().ok_or("the set-up gave no field")?;
            let engine = engine_for(instrument, profile, req, field, fibres, &tcs.time());
            let wtl = req.wtl.then(|| Wtl { field: 1, next: fields, request: Box::new(req.clone()), advance: false });
            // The OB's files, as `simulate` writes them: telemetry.csv (flushed per row), ag.log
            // (a line per frame, then the OB's end) and telemetry.fits at the end.
            let (csv, files) = match out {
                Some(d) => {
                    let dir = d.join(format!("ob_{}", req.ob_id));
                    let opened = std::fs::create_dir_all(&dir).and_then(|_| {
                        let csv =
                            CsvWriter::new(std::io::BufWriter::new(std::fs::File::create(dir.join("telemetry.csv"))?))?;
                        let log = std::fs::File::create(dir.join("ag.log"))?;
                        Ok((csv, log))
                    });
                    match opened {
                        Ok((csv, log)) => (Some(csv), Some((dir, log, Vec::new()))),
                        Err(e) => return Err(format!("{}: {e}", dir.display())),
                    }
                }
                None => (None, None),
            };
            let ob = Ob {
                engine,
                profile,
                tcs,
                csv,
                files,
                started: false,
                settle: req.settle,
                settling: None,
                frame_ms: None,
                wtl,
                weather_source: None,
                lost_run: 0,
                detail: None,
            };
            {
                let mut s = shared.status.lock().unwrap_or_else(|p| p.into_inner());
                s.state = ServiceState::Ob(AgState::Idle);
                s.ob_id = Some(req.ob_id);
                s.mode = if req.is_mos() { "MOS" } else { "LIFU" };
                s.auto_guide = req.auto_guide;
                s.frames = 0;
                s.last_frame = None;
                s.outcome = None;
            }
            shared.board(crate::noticeboard::BoardMsg::Set(
                "weave:ag:ob",
                json!({"ob_id": req.ob_id, "mode": req.mode, "field": {"ra_deg": req.field.ra_deg,
                       "dec_deg": req.field.dec_deg, "sky_pa_deg": req.field.sky_pa_deg},
                       "exposures": req.exposures, "exposure_s": req.exposure_s, "readout_s": req.readout_s,
                       "dithers": req.dithers, "guide_star": req.guide_star})
                .to_string(),
            ));
            event(json!({"kind": "ob_loaded", "ob_id": req.ob_id}));
            Ok(ob)
        }
    }
}

/// Carry out what the engine answered: requests to the device worker, rows to the files, the
/// log and the noticeboard, notices and the end as events (settling followed on the way).
fn apply_outputs(shared: &Shared, devices: &Sender<DeviceMsg>, o: &mut Ob<'_>, outputs: Vec<Output>) {
    let event = |body: serde_json::Value| emit(shared, body);
    for out in outputs {
        match out {
            Output::Request(r) => {
                if let Request::Guide(c) = &r {
                    let v = json!({"kind": "correction", "dx_arcsec": c.dx_arcsec, "dy_arcsec": c.dy_arcsec,
                                   "drot_deg": c.drot_deg});
                    shared.board(crate::noticeboard::BoardMsg::Set("weave:ag:correction", v.to_string()));
                    event(v);
                }
                let _ = devices.send(DeviceMsg::Perform(r));
            }
            Output::Telemetry(mut row) => {
                if let Some(w) = &o.wtl {
                    row.exposure = w.field;
                }
                if let Some(w) = o.csv.as_mut() {
                    if let Err(e) = w.write(&row) {
                        event(json!({"kind": "warning", "message": format!("telemetry file: {e}")}));
                    }
                }
                if let Some((_, log, rows)) = o.files.as_mut() {
                    use std::io::Write;
                    if let Err(e) = writeln!(log, "{}", ag_telemetry::log_line(&row)) {
                        event(json!({"kind": "warning", "message": format!("AG log: {e}")}));
                    }
                    rows.push((*row).clone());
                }
                shared.board(crate::noticeboard::BoardMsg::Set(
                    "weave:ag:solution",
                    serde_json::to_string(&*row).unwrap_or_default(),
                ));
                // The seeing and transparency as other subsystems read them: the last frame's,
                // when it measured them.
                for (key, v) in [("weave:ag:fwhm", row.fwhm_arcsec), ("weave:ag:transparency", row.transparency)] {
                    if v.is_finite() {
                        let value = json!({"value": v, "frame": row.frame, "time_utc": row.time_utc});
                        shared.board(crate::noticeboard::BoardMsg::Set(key, value.to_string()));
                    }
                }
                shared.board(crate::noticeboard::BoardMsg::Row(row.clone()));
                // The frame's detail goes with it when it is this frame's.
                let detail = o.detail.take().filter(|d| d.frame == row.frame);
                event(json!({"kind": "frame", "row": *row, "detail": detail}));
                if let Some(news) = star_news(&mut o.lost_run, &row) {
                    event(news);
                }
                if row.phase == ag_telemetry::Phase::Guiding {
                    if let Some(st) = o.settling.as_mut() {
                        if let Some((body, done)) = settle_step(st, &o.settle, &row) {
                            event(body);
                            if done {
                                o.settling = None;
                            }
                        }
                    }
                }
                {
                    let mut t = shared.telemetry.lock().unwrap_or_else(|p| p.into_inner());
                    t.push_back((*row).clone());
                    while t.len() > shared.telemetry_capacity {
                        t.pop_front();
                    }
                }
                let mut s = shared.status.lock().unwrap_or_else(|p| p.into_inner());
                s.frames += 1;
                s.last_frame = Some(*row);
            }
            Output::Notice(n) => {
                // Settling begins when guiding begins, and again when a dither ends.
                let settle_after = match &n {
                    Notice::StateChanged { from, to: AgState::Guiding, .. }
                        if matches!(from, AgState::Acquired | AgState::Dithering) =>
                    {
                        Some(*from)
                    }
                    _ => None,
                };
                event(serde_json::to_value(&n).unwrap_or_else(|_| json!({"kind": "?"})));
                if matches!(n, Notice::StateChanged { to: AgState::Guiding, .. }) {
                    let ob_id = shared.status.lock().unwrap_or_else(|p| p.into_inner()).ob_id;
                    let value = json!({"source_id": o.engine.guide_star_id(), "ob_id": ob_id});
                    shared.board(crate::noticeboard::BoardMsg::Set("weave:ag:guide_star", value.to_string()));
                }
                if let Some(from) = settle_after {
                    let begun = o.tcs.time();
                    o.settling = Some(Settling { begun, below_since: None, frames: 0 });
                    event(
                        json!({"kind": "settle_begin", "after": from, "utc": begun.to_iso(), "limit_arcsec": o.settle.arcsec,
                                 "time_s": o.settle.time_s, "timeout_s": o.settle.timeout_s}),
                    );
                }
            }
            Output::Finished(r) => {
                if let (Some(w), Ok(outcome)) = (o.wtl.as_mut(), &r) {
                    if outcome.state == AgState::Done && !w.next.is_empty() {
                        event(json!({"kind": "wtl_field_done", "field": w.field, "outcome": outcome}));
                        w.advance = true;
                        continue;
                    }
                }
                let body = match &r {
                    Ok(outcome) => json!({"kind": "ob_finished", "outcome": outcome}),
                    Err(e) => json!({"kind": "ob_failed", "error": e.to_string()}),
                };
                shared.status.lock().unwrap_or_else(|p| p.into_inner()).outcome = Some(body.clone());
                if let Some((dir, mut log, rows)) = o.files.take() {
                    use std::io::Write;
                    let _ = writeln!(log, "weave-ag-ob v1 {}", body);
                    let table = ag_telemetry::fits_table(&rows);
                    let empty = ag_imaging::Image { nx: 0, ny: 0, data: vec![], header: Default::default() };
                    let bytes = ag_imaging::write_fits(&empty, ag_imaging::Storage::Float32, &[table]);
                    if let Err(e) = std::fs::write(dir.join("telemetry.fits"), bytes) {
                        event(json!({"kind": "warning", "message": format!("telemetry.fits: {e}")}));
                    }
                }
                event(body);
            }
        }
    }
}

/// Whether a focus run or calibration may begin: not while an OB is in flight or another runs.
fn may_operate(ob: Option<&Ob<'_>>, busy: Option<ServiceState>) -> Result<(), (String, ServiceState)> {
    if let Some(b) = busy {
        return Err((format!("the AG is {}: wait for it to end", b.name()), b));
    }
    match ob.map(|o| o.engine.state()) {
        Some(s) if !s.is_final() && ob.is_some_and(|o| o.started) => {
            Err((format!("an OB is {}: stop or abort it first", ServiceState::Ob(s).name()), ServiceState::Ob(s)))
        }
        _ => Ok(()),
    }
}

fn set_state(shared: &Shared, to: ServiceState, reason: String) {
    let from = {
        let mut s = shared.status.lock().unwrap_or_else(|p| p.into_inner());
        std::mem::replace(&mut s.state, to)
    };
    emit(shared, json!({"kind": "state_changed", "from": from, "to": to, "reason": reason}));
}

fn guide_thread(
    inbox: Receiver<Inbox>,
    devices: Sender<DeviceMsg>,
    shared: Arc<Shared>,
    out: Option<PathBuf>,
    instrument: Instrument,
) {
    use crate::operations::Until;
    let mut ob: Option<Ob<'_>> = None;
    let mut busy: Option<ServiceState> = None;
    let mut shutting_down = false;
    while let Ok(msg) = inbox.recv() {
        let state = busy.unwrap_or(ServiceState::Ob(ob.as_ref().map_or(AgState::Idle, |o| o.engine.state())));
        let outputs = match msg {
            Inbox::Control(Control::Shutdown) => match ob.as_mut() {
                Some(o) if o.started && !o.engine.state().is_final() => {
                    shutting_down = true;
                    step_engine(&shared, o, Event::Command(Command::Abort))
                }
                _ => {
                    let _ = devices.send(DeviceMsg::Stop);
                    return;
                }
            },
            Inbox::Control(Control::Load(req, reply)) => {
                if busy.is_some() || ob.as_ref().is_some_and(|o| !o.engine.state().is_final()) {
                    let _ = reply.send(Err((format!("the AG is {}: stop or abort it first", state.name()), state)));
                    continue;
                }
                match load(&instrument, &shared, &devices, out.as_deref(), &req) {
                    Ok(new) => {
                        ob = Some(new);
                        let _ = reply.send(Ok(req.ob_id));
                    }
                    Err(why) => {
                        let _ = reply.send(Err((why, state)));
                    }
                }
                continue;
            }
            Inbox::Control(Control::Operation(op, reply)) => {
                if let Err(e) = may_operate(ob.as_ref(), busy) {
                    let _ = reply.send(Err(e));
                    continue;
                }
                let (name, to) = match &op {
                    Operation::Focus(_) => ("focus", ServiceState::Focusing),
                    Operation::Calibrate(_) => ("calibrate", ServiceState::Calibrating),
                };
                let id = begin(&shared, name, Until::Result);
                let _ = reply.send(Ok(id));
                set_state(&shared, to, format!("{name} (operation {id})"));
                busy = Some(to);
                let _ = devices.send(DeviceMsg::Operation(id, op));
                continue;
            }
            Inbox::OperationResult(id, result) => {
                let body = match result {
                    Ok(r) => json!({"kind": "operation_result", "operation": id, "result": r}),
                    Err(e) => json!({"kind": "operation_result", "operation": id, "error": e}),
                };
                let reason = if body.get("error").is_some() { "operation failed" } else { "operation done" };
                emit(&shared, body);
                busy = None;
                set_state(&shared, ServiceState::Ob(AgState::Idle), format!("{reason} (operation {id})"));
                continue;
            }
            Inbox::Control(Control::Start(reply)) => match ob.as_mut() {
                Some(o) if !o.started => {
                    o.started = true;
                    let _ = reply.send(Ok(begin(&shared, "acquire", Until::Acquired)));
                    step_engine(&shared, o, Event::Start)
                }
                Some(o) => {
                    let s = ServiceState::Ob(o.engine.state());
                    let _ = reply.send(Err((format!("the OB has begun ({})", s.name()), s)));
                    continue;
                }
                None => {
                    let _ = reply.send(Err(("no OB is loaded".into(), state)));
                    continue;
                }
            },
            Inbox::Control(Control::Command(c, reply)) => match ob.as_mut() {
                Some(o) => {
                    let name = c.name();
                    let outs = step_engine(&shared, o, Event::Command(c));
                    let verdict = outs.iter().find_map(|x| match x {
                        Output::Notice(Notice::CommandAccepted { .. }) => Some(Ok(())),
                        Output::Notice(Notice::CommandRefused { reason, .. }) => {
                            Some(Err((reason.clone(), ServiceState::Ob(o.engine.state()))))
                        }
                        _ => None,
                    });
                    let _ =
                        reply.send(verdict.unwrap_or(Ok(())).map(|()| begin(&shared, name, Until::of_command(name))));
                    outs
                }
                None => {
                    let _ = reply.send(Err(("no OB is loaded".into(), state)));
                    continue;
                }
            },
            Inbox::Device(ev) => match ob.as_mut() {
                Some(o) => {
                    // Frame latency: the guide frame's processing, then (after the modelled
                    // readout) the step that dispatches its correction.
                    let (is_frame, is_timer) = (matches!(ev, Event::Frame(_)), matches!(ev, Event::Timer));
                    let t = std::time::Instant::now();
                    let outs = step_engine(&shared, o, ev);
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    let guiding = o.engine.state() == AgState::Guiding;
                    if is_frame && guiding {
                        o.frame_ms = Some(ms);
                    } else if is_timer {
                        if let Some(f) = o.frame_ms.take() {
                            if outs.iter().any(|x| matches!(x, Output::Request(Request::Guide(_)))) {
                                let mut s = shared.status.lock().unwrap_or_else(|p| p.into_inner());
                                s.frame_latency_ms.add(f + ms);
                            }
                        }
                    }
                    outs
                }
                None => continue,
            },
        };
        let Some(o) = ob.as_mut() else { continue };
        apply_outputs(&shared, &devices, o, outputs);
        if o.wtl.as_ref().is_some_and(|w| w.advance) && !shutting_down {
            let outputs = next_wtl_field(&instrument, &shared, &devices, o);
            apply_outputs(&shared, &devices, o, outputs);
        }
        {
            let mut s = shared.status.lock().unwrap_or_else(|p| p.into_inner());
            s.state = ServiceState::Ob(o.engine.state());
            s.utc = o.tcs.time().to_iso();
        }
        if shutting_down && o.engine.state().is_final() {
            if let Some(w) = o.csv.take() {
                drop(w);
            }
            let _ = devices.send(DeviceMsg::Stop);
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ag_telemetry::{Mode, Phase};

    fn row(t: &UtcTime, s: f64, err: f64) -> TelemetryRow {
        let mut r = TelemetryRow::blank(1, Mode::Lifu, Phase::Guiding);
        r.time_utc = t.plus_seconds(s).unwrap().to_iso();
        r.dx_arcsec = err;
        r.dy_arcsec = 0.0;
        r
    }

    #[test]
    fn the_star_is_lost_once_and_found_once() {
        use ag_telemetry::FrameStatus;
        let t0 = UtcTime::parse_iso("2026-03-10T23:30:00Z").unwrap();
        let mut run = 0;
        let mut news = Vec::new();
        let statuses =
            [FrameStatus::Guiding, FrameStatus::Lost, FrameStatus::Lost, FrameStatus::Guiding, FrameStatus::Guiding];
        for (k, st) in statuses.into_iter().enumerate() {
            let mut r = row(&t0, k as f64 * 10.0, 0.1);
            r.frame = k as u32 + 1;
            r.status = st;
            news.extend(star_news(&mut run, &r));
        }
        assert_eq!(news.len(), 2, "{news:?}");
        assert_eq!((news[0]["kind"].as_str(), news[0]["frame"].as_u64()), (Some("star_lost"), Some(2)));
        assert_eq!((news[1]["kind"].as_str(), news[1]["frames_lost"].as_u64()), (Some("star_found"), Some(2)));
        // Acquisition frames say nothing.
        let mut a = row(&t0, 0.0, 0.1);
        a.phase = ag_telemetry::Phase::Acquisition;
        a.status = FrameStatus::Lost;
        assert!(star_news(&mut run, &a).is_none());
    }

    #[test]
    fn settling_needs_the_time_below_the_limit_and_times_out_otherwise() {
        let t0 = UtcTime::parse_iso("2026-03-10T23:30:00Z").unwrap();
        let limits = crate::ob::Settle { arcsec: 0.3, time_s: 10.0, timeout_s: 60.0 };
        let mut st = Settling { begun: t0, below_since: None, frames: 0 };
        // Below, then above (the clock restarts), then below for 10 s.
        for (s, e, done) in
            [(5.0, 0.1, false), (10.0, 0.5, false), (15.0, 0.2, false), (20.0, 0.1, false), (25.0, 0.2, true)]
        {
            let (ev, d) = settle_step(&mut st, &limits, &row(&t0, s, e)).unwrap();
            assert_eq!(d, done, "at {s} s: {ev}");
            if d {
                assert_eq!(ev["status"], 0);
                assert_eq!(ev["total_frames"], 5);
            }
        }
        let mut st = Settling { begun: t0, below_since: None, frames: 0 };
        let (ev, d) = settle_step(&mut st, &limits, &row(&t0, 30.0, 2.0)).unwrap();
        assert!(!d && ev["kind"] == "settling");
        let (ev, d) = settle_step(&mut st, &limits, &row(&t0, 61.0, 2.0)).unwrap();
        assert!(d && ev["status"] == 1, "{ev}");
        assert!(ev["error"].as_str().unwrap().contains("not settled within 60 s"));
        // A frame without a measurement is not below the limit.
        let mut st = Settling { begun: t0, below_since: None, frames: 0 };
        let (ev, _) = settle_step(&mut st, &limits, &row(&t0, 5.0, f64::NAN)).unwrap();
        assert_eq!(ev["settled_s"], 0.0);
    }
}
