//! The device worker: it owns the devices (the simulated TCS and camera in-process, or the
//! `weave-ag sim tcs` / `sim camera` servers across the network, with the pty guide link) and
//! carries out one request at a time, so the guide thread never blocks on a device. After each
//! request the TCS's state and weather go to the noticeboard, as the observatory's TCS
//! publishes them.

use std::sync::mpsc::{Receiver, Sender};
use std::sync::Arc;
use std::time::Duration;

use ag_astrometry::{InstrumentProfile, Pointing};
use ag_devices::link::SerialGuideLink;
use ag_devices::net::{RemoteCamera, RemoteClock, RemoteTcs};
use ag_devices::{Camera, Clock, DeviceError, GuideCorrection, SimulatedClock, Tcs};
use ag_guide::engine::{perform, Event, Request};
use ag_guide::mos::FibreTarget;
use ag_sim::camera::{CameraConfig, Seeing};
use ag_sim::device::{CameraMode, SimCamera};
use ag_sim::sky::SyntheticSky;
use ag_sim::tcs::{SimTcs, SimTcsConfig};
use rand::{Rng, SeedableRng};
use serde_json::json;

use crate::runner::{Inbox, Operation, Shared};

/// Which devices the service drives.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Devices {
    /// The simulated TCS and camera in-process (a fresh telescope per OB, its errors drawn from
    /// the seed and the OB id).
    #[default]
    Sim,
    /// The line-protocol servers (`weave-ag sim tcs --listen`, `sim camera --listen`), and
    /// optionally the TCS's guide-packet link (a tty: `sim tcs --pty`) for guide corrections.
    Remote {
        /// The TCS server (host:port); also the clock.
        tcs: String,
        /// The camera server (host:port).
        camera: String,
        /// The guide link's tty, if corrections go that way.
        guide_link: Option<String>,
        /// The servers' shared secret, if they want one.
        token: Option<String>,
    },
    /// A CCD and a mount on an INDI server, guided as an imaging guider (LIFU OBs).
    Indi(crate::indi::IndiOptions),
}

/// A TCS the guide thread may read (`Sync`: its reads are shared with the engine's view).
pub type ReadTcs = Box<dyn Tcs + Sync>;

/// The fields of an OB in observing order, each with its MOS fibres (one field, except for a
/// WEAVE-Tumble-Less plate's three).
pub type Fields = Vec<(Pointing, Vec<FibreTarget>)>;

/// What a set-up found.
pub struct SetUp {
    /// A TCS handle for the guide thread's reads.
    pub tcs: ReadTcs,
    /// The fields with the MOS fibres in use.
    pub fields: Fields,
    /// Which of the instrument's profiles the frames match (an imaging guider's orientation
    /// solved on the first frame; 0 for WEAVE).
    pub profile: usize,
    /// What the set-up did that the operator should know (the orientation, the calibration).
    pub note: Option<String>,
}

/// A set-up, or why the field cannot be observed.
pub type SetupResult = Result<SetUp, String>;

/// What the device worker sets up for an OB.
pub struct SetupRequest {
    /// The field.
    pub field: Pointing,
    /// The OB.
    pub ob_id: u64,
    /// MOS fibres (none: LIFU; empty: allocate).
    pub fibres: Option<Vec<FibreTarget>>,
    /// A WEAVE-Tumble-Less plate planned around the field.
    pub wtl: bool,
    /// Faults for the simulated devices to inject (from the set-up on).
    pub faults: ag_sim::faults::FaultPlan,
}

/// What the guide thread asks of the device worker.
pub enum DeviceMsg {
    /// Set the devices up for an OB.
    Setup(SetupRequest, Sender<SetupResult>),
    /// A blind slew to the next field of a WTL plate.
    Slew(Pointing, Sender<Result<(), String>>),
    /// Carry out an engine request; the answer goes to the guide thread's inbox.
    Perform(Request),
    /// A focus run or calibration (simulated devices only).
    Operation(u64, Operation),
    /// End.
    Stop,
}

/// The devices of the OB in hand.
struct Rig {
    tcs: Box<dyn Tcs>,
    camera: Box<dyn Camera>,
    clock: Arc<dyn Clock>,
    /// The OB's fault plan against the clock (simulated devices).
    faults: Option<ag_sim::faults::Schedule>,
}

/// A remote TCS whose guide corrections go through the guide-packet link, not its line
/// protocol (as the WHT's TCS takes them on a serial line).
struct LinkedTcs {
    tcs: RemoteTcs,
    link: SerialGuideLink,
}

impl Tcs for LinkedTcs {
    fn time(&self) -> ag_astrometry::UtcTime {
        self.tcs.time()
    }
    fn state(&self) -> Result<ag_devices::TcsState, DeviceError> {
        self.tcs.state()
    }
    fn weather(&self) -> ag_astrometry::Weather {
        self.tcs.weather()
    }
    fn earth_orientation(&self) -> ag_astrometry::EarthOrientation {
        self.tcs.earth_orientation()
    }
    fn slew(&mut self, field: Pointing) -> Result<(), DeviceError> {
        self.tcs.slew(field)
    }
    fn move_field(&mut self, field: Pointing) -> Result<(), DeviceError> {
        self.tcs.move_field(field)
    }
    fn offset(&mut self, dx: f64, dy: f64) -> Result<(), DeviceError> {
        self.tcs.offset(dx, dy)
    }
    fn rotator_offset(&mut self, d: f64) -> Result<(), DeviceError> {
        self.tcs.rotator_offset(d)
    }
    fn set_guiding(&mut self, on: bool) -> Result<(), DeviceError> {
        self.tcs.set_guiding(on)
    }
    fn guide(&mut self, c: GuideCorrection) -> Result<(), DeviceError> {
        self.link.send(&c)
    }
    fn set_focus(&mut self, mm: f64) -> Result<(), DeviceError> {
        self.tcs.set_focus(mm)
    }
    fn set_offset_rate(&mut self, dx: f64, dy: f64) -> Result<(), DeviceError> {
        self.tcs.set_offset_rate(dx, dy)
    }
    fn wind_m_s(&self) -> Option<f64> {
        self.tcs.wind_m_s()
    }
    fn header_cards(&self) -> Result<Vec<(String, ag_devices::CardValue, String)>, DeviceError> {
        self.tcs.header_cards()
    }
}

/// The device worker's loop (until `Stop` or the guide thread is gone).
pub fn device_worker(
    rx: Receiver<DeviceMsg>,
    answers: Sender<Inbox>,
    clock: Arc<SimulatedClock>,
    seed: u64,
    shared: Arc<Shared>,
    devices: Devices,
    indi: Option<(crate::indi::IndiRig, Box<dyn ag_catalog::CatalogueSource + Send>)>,
) {
    let profile = InstrumentProfile::weave();
    let sky = SyntheticSky::default();
    // INDI devices: the connection and the catalogue their frames are solved against.
    let (mut indi, indi_catalogue) = match indi {
        Some((r, c)) => (Some(r), Some(c)),
        None => (None, None),
    };
    let catalogue: &dyn ag_catalog::CatalogueSource = match &indi_catalogue {
        Some(c) => c.as_ref(),
        None => &sky,
    };
    let mut rig: Option<Rig> = None;
    while let Ok(msg) = rx.recv() {
        match msg {
            DeviceMsg::Setup(request, reply) => {
                let r = match &devices {
                    Devices::Sim => {
                        let plan = request.faults.clone();
                        set_up_sim(&profile, &sky, &clock, seed, request).map(|(tcs, camera, fields)| {
                            let sim_clock: Arc<dyn Clock> = clock.clone();
                            let faults = (!plan.faults.is_empty())
                                .then(|| ag_sim::faults::Schedule::new(plan, sim_clock.clone()));
                            rig = Some(Rig {
                                tcs: Box::new(tcs.clone()),
                                camera: Box::new(camera),
                                clock: sim_clock,
                                faults,
                            });
                            SetUp { tcs: Box::new(tcs), fields, profile: 0, note: None }
                        })
                    }
                    Devices::Remote { .. } | Devices::Indi(_) if !request.faults.faults.is_empty() => {
                        Err("fault plans are for the simulated devices (--devices sim)".into())
                    }
                    Devices::Indi(options) => set_up_indi(&mut indi, options, catalogue, request).map(|(r, set_up)| {
                        rig = Some(r);
                        set_up
                    }),
                    Devices::Remote { tcs, camera, guide_link, token } => {
                        let servers = (tcs.as_str(), camera.as_str(), token.as_deref());
                        set_up_remote(servers, guide_link.as_deref(), request).map(|(r, reads, fields)| {
                            rig = Some(r);
                            SetUp { tcs: reads, fields, profile: 0, note: None }
                        })
                    }
                };
                // The simulated TCS and an INDI mount publish through the service; a remote TCS
                // publishes itself (`sim tcs --redis`), or the AG falls back on its answers and
                // says so.
                if let (Some(r), true) = (&rig, publishes(&devices)) {
                    publish_tcs(&shared, &*r.tcs);
                }
                let _ = reply.send(r);
            }
            DeviceMsg::Slew(field, reply) => {
                let r = match rig.as_mut() {
                    Some(r) => r.tcs.slew(field).map_err(|e| e.to_string()),
                    None => Err("no OB is set up on the devices".into()),
                };
                let _ = reply.send(r);
            }
            DeviceMsg::Perform(request) => {
                let event = match rig.as_mut() {
                    Some(r) => {
                        let e = match &r.faults {
                            Some(schedule) => {
                                let sat = CameraConfig::default().saturation_adu;
                                let mut tcs = ag_sim::faults::FaultyTcs::new(&mut *r.tcs, schedule.clone());
                                let mut cam = ag_sim::faults::FaultyCamera::new(&mut *r.camera, schedule.clone(), sat);
                                perform(request, &mut tcs, &mut cam, &*r.clock, Some(catalogue))
                            }
                            None => perform(request, &mut *r.tcs, &mut *r.camera, &*r.clock, Some(catalogue)),
                        };
                        if publishes(&devices) {
                            publish_tcs(&shared, &*r.tcs);
                        }
                        e
                    }
                    None => Event::DeviceError(DeviceError {
                        device: "service",
                        reason: "no OB is set up on the devices".into(),
                    }),
                };
                // A frame whose pixels do not fill its size (a transfer cut short) is the engine's to
                // refuse; the display and the PHD2 star image never see it.
                if let Event::Frame(f) = &event {
                    if f.data.len() != f.nx.saturating_mul(f.ny) {
                        if answers.send(Inbox::Device(event)).is_err() {
                            return;
                        }
                        continue;
                    }
                    // Kept for the display: a copy made here, off the guide thread (the engine
                    // takes the frame itself).
                    let image = Arc::new(ag_guide::frame::to_image(f));
                    let latest = crate::runner::LatestFrame { image, fits: None };
                    *shared.latest_frame.lock().unwrap_or_else(|p| p.into_inner()) = Some(latest);
                }
                if answers.send(Inbox::Device(event)).is_err() {
                    return;
                }
            }
            DeviceMsg::Operation(id, op) => {
                let result = match &devices {
                    Devices::Sim => run_operation(&op, &clock, seed ^ id.wrapping_mul(0x5851_F42D)),
                    Devices::Remote { .. } | Devices::Indi(_) => {
                        Err("focus runs and calibrations need the simulated devices (--devices sim)".into())
                    }
                };
                if answers.send(Inbox::OperationResult(id, result)).is_err() {
                    return;
                }
            }
            DeviceMsg::Stop => return,
        }
    }
}

/// Whether the service publishes the TCS's state (the TCS cannot itself).
fn publishes(devices: &Devices) -> bool {
    matches!(devices, Devices::Sim | Devices::Indi(_))
}

/// The INDI devices for an OB: connected again if the server's connection closed, slewed, the
/// camera's orientation solved and the pulses calibrated when due (`crate::indi`).
fn set_up_indi(
    indi: &mut Option<crate::indi::IndiRig>,
    options: &crate::indi::IndiOptions,
    catalogue: &dyn ag_catalog::CatalogueSource,
    request: SetupRequest,
) -> Result<(Rig, SetUp), String> {
    if request.fibres.is_some() {
        return Err("INDI devices guide as an imaging guider: LIFU OBs only".into());
    }
    if !indi.as_ref().is_some_and(|r| r.is_open()) {
        *indi = Some(crate::indi::IndiRig::connect(options)?);
    }
    let Some(r) = indi.as_mut() else { return Err("no INDI connection".into()) };
    let prepared = r.prepare(request.field, (0.0, 0.0), catalogue)?;
    let clock: Arc<dyn Clock> = Arc::new(ag_devices::SystemClock);
    let rig = Rig { tcs: Box::new(r.mount()), camera: Box::new(r.camera()?), clock, faults: None };
    let note = format!(
        "INDI: {}{}",
        prepared.calibration,
        if prepared.calibrated_now { " (calibrated now)" } else { " (kept from an earlier OB)" }
    );
    let set_up = SetUp {
        tcs: Box::new(r.mount()),
        fields: vec![(request.field, Vec::new())],
        profile: prepared.orientation,
        note: Some(note),
    };
    Ok((rig, set_up))
}

/// The TCS publishes its state and weather on the noticeboard, as the observatory's TCS does
/// (what the AG then reads back: [`crate::observatory`]).
fn publish_tcs(shared: &Shared, tcs: &dyn Tcs) {
    use crate::noticeboard::BoardMsg;
    use crate::observatory::{state_json, weather_json, TCS_STATE, TCS_WEATHER};
    if let Ok(s) = tcs.state() {
        shared.board(BoardMsg::Set(TCS_STATE, state_json(&s).to_string()));
    }
    shared.board(BoardMsg::Set(TCS_WEATHER, weather_json(&tcs.time(), &tcs.weather(), tcs.wind_m_s()).to_string()));
}

/// The remote devices for an OB: connected afresh (a server restarted between OBs is found
/// again), the telescope slewed to the field. LIFU only: the camera server renders LIFU frames.
fn set_up_remote(
    (tcs_addr, camera_addr, token): (&str, &str, Option<&str>),
    guide_link: Option<&str>,
    request: SetupRequest,
) -> Result<(Rig, ReadTcs, Fields), String> {
    if request.fibres.is_some() {
        return Err(
            "the remote camera (weave-ag sim camera) renders LIFU frames only: MOS OBs need --devices sim".into()
        );
    }
    let e = |d: DeviceError| d.to_string();
    let mut tcs = RemoteTcs::connect_auth(tcs_addr, token).map_err(e)?;
    tcs.slew(request.field).map_err(e)?;
    let reads: ReadTcs = Box::new(RemoteTcs::connect_auth(tcs_addr, token).map_err(e)?);
    let camera = Box::new(RemoteCamera::connect_auth(camera_addr, token).map_err(e)?);
    let clock: Arc<dyn Clock> = Arc::new(RemoteClock::connect_auth(tcs_addr, token).map_err(e)?);
    let tcs: Box<dyn Tcs> = match guide_link {
        Some(path) => {
            Box::new(LinkedTcs { tcs, link: SerialGuideLink::open(path, Duration::from_secs(2)).map_err(e)? })
        }
        None => Box::new(tcs),
    };
    Ok((Rig { tcs, camera, clock, faults: None }, reads, vec![(request.field, Vec::new())]))
}

/// A focus run or calibration on the service's clock, on a field near the zenith; its result as
/// JSON beside the simulator's truth.
fn run_operation(op: &Operation, clock: &Arc<SimulatedClock>, seed: u64) -> Result<serde_json::Value, String> {
    use ag_devices::Clock;
    let field = ag_harness::scenario::zenith_field(&clock.now());
    match op {
        Operation::Focus(o) => {
            let o = ag_harness::focus::FocusRunOptions { seed, ..*o };
            let run = ag_harness::focus::run_focus_at(&o, clock.clone(), field).map_err(|e| e.to_string())?;
            Ok(json!({"positions_mm": run.positions, "result": run.result, "field": [field.ra_deg, field.dec_deg],
                      "simulator_truth": {"best_focus_mm": run.truth.best_focus_mm, "tilt_deg": run.truth.tilt_deg,
                                          "tilt_direction_deg": run.truth.tilt_direction_deg}}))
        }
        Operation::Calibrate(kind) => {
            let run = ag_harness::calibration::run_calibration_at(*kind, seed, clock.clone(), field)
                .map_err(|e| e.to_string())?;
            let fibres: Vec<_> = run
                .fibres
                .iter()
                .map(|f| json!({"update": f.update, "simulator_truth_error": f.truth_error}))
                .collect();
            Ok(json!({"calibration": kind.as_str(), "accepted": run.accepted, "fibres": fibres,
                      "measured": run.fibres.len(), "of": run.new_calibration.len()}))
        }
    }
}

/// A fresh simulated telescope and camera for an OB. Each OB meets the telescope after a slew:
/// pointing error 2-30 arcsec (LIFU) or 0.5-5 arcsec (MOS, after a pointing model) in a random
/// direction, rotator error up to 0.3 deg (LIFU) or 0.03 deg (MOS), drifts and wind, drawn from
/// the seed and the OB id. MOS fibres given as "auto" are allocated on the synthetic sky; a WTL
/// plate is planned around the field (three fields, `ag_harness::wtl::plan_wtl`).
fn set_up_sim(
    profile: &InstrumentProfile,
    sky: &SyntheticSky,
    clock: &Arc<SimulatedClock>,
    seed: u64,
    request: SetupRequest,
) -> Result<(SimTcs, SimCamera, Fields), String> {
    use ag_catalog::CatalogueSource;
    let SetupRequest { field, ob_id, fibres, wtl, faults: _ } = request;
    let mos = fibres.is_some();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ ob_id.wrapping_mul(0x9E37_79B9));
    let (pointing_error, rot) = ag_harness::scenario::slew_errors(&mut rng, mos, false, None, None);
    let config = SimTcsConfig {
        pointing_error_arcsec: pointing_error,
        rotator_error_deg: rot,
        drift_arcsec_per_hour: (rng.gen_range(-20.0..20.0), rng.gen_range(-20.0..20.0)),
        wind_speed_m_s: rng.gen_range(0.0..10.0),
        moves: ag_sim::twin::WHT_MOVES,
        seed: seed ^ ob_id,
        ..SimTcsConfig::default()
    };
    let mut tcs = SimTcs::new(config, clock.clone());
    tcs.slew(field).map_err(|e| e.to_string())?;
    let c = tcs.config();
    let conditions = |utc| ag_astrometry::ObservingConditions { utc, site: c.site, eop: c.eop, weather: c.weather };
    let (mode, fields) = match fibres {
        None => (CameraMode::Lifu, vec![(field, Vec::new())]),
        Some(_) if wtl => {
            // Planned for ten minutes ahead, as the harness's WTL OBs are.
            let planned = conditions(tcs.time().plus_seconds(600.0).map_err(|e| e.to_string())?);
            let plan = ag_harness::wtl::plan_wtl(profile, sky, &field, &planned).map_err(|e| e.to_string())?;
            tcs.slew(plan.fields[0]).map_err(|e| e.to_string())?;
            let mode = CameraMode::Mos(ag_sim::setup::fibre_setups(profile, &plan.setups));
            (mode, plan.fields.into_iter().zip(plan.sets).collect())
        }
        Some(mut targets) => {
            let catalogue = sky.cone(field.ra_deg, field.dec_deg, 1.0, None).map_err(|e| e.to_string())?;
            if targets.is_empty() {
                let guides = ag_sim::setup::allocate_guide_fibres(
                    profile,
                    &conditions(tcs.time()),
                    &field,
                    &catalogue,
                    (13.0, 17.0),
                    0.9,
                )
                .map_err(|e| e.to_string())?;
                targets = ag_harness::run::fibre_targets(&guides, &catalogue);
                if targets.is_empty() {
                    return Err("no guide star of G 13-17 can be allocated in this field".into());
                }
            }
            let guides: Vec<ag_sim::setup::GuideFibre> = targets
                .iter()
                .map(|t| ag_sim::setup::GuideFibre {
                    fibre_id: t.fibre_id,
                    source_id: t.source_id,
                    plate: t.plate,
                    g_mag: t.g_mag,
                })
                .collect();
            (CameraMode::Mos(ag_sim::setup::fibre_setups(profile, &guides)), vec![(field, targets)])
        }
    };
    let mut camera = SimCamera::new(
        tcs.clone(),
        profile.clone(),
        CameraConfig::default(),
        mode,
        Vec::new(),
        Seeing::Range(0.7, 0.9),
        seed ^ ob_id,
    );
    camera.follow_sky(*sky);
    Ok((tcs, camera, fields))
}
