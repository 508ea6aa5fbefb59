//! One simulated OB end to end: the simulated TCS and camera set up from the scenario, the AG
//! run unmodified (through its engine), the simulator's truth added to every telemetry row.

use std::sync::Arc;

use ag_astrometry::{FrameAstrometry, InstrumentProfile, Pointing, PreparedStar, UtcTime, Weather};
use ag_catalog::GaiaStar;
use ag_devices::{Clock, SimulatedClock, Tcs};
use ag_guide::lifu::{AcquisitionResult, LifuConfig, LifuGuider, ObPlan, Strategy};
use ag_guide::mos::FibreTarget;
use ag_sim::camera::{CameraConfig, Seeing};
use ag_sim::device::{CameraMode, SimCamera};
use ag_sim::faults::{FaultyCamera, FaultyTcs, Schedule};
use ag_sim::sky::SyntheticSky;
use ag_sim::tcs::{SimTcs, SimTcsConfig};
use ag_telemetry::{Mode, TelemetryRow};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::{bail, dither_pattern, Context, HarnessError, ObSummary, Result, Scenario};

/// What one simulated OB gave.
pub struct Outcome {
    /// The summary.
    pub summary: ObSummary,
    /// Every telemetry row.
    pub rows: Vec<TelemetryRow>,
    /// The first acquisition frame's context and solution (LIFU: for the finding chart).
    pub first: Option<(ag_guide::context::FrameContext, ag_guide::lifu::Solution)>,
}

/// Run one OB of `scenario`, streaming telemetry rows to `sink`.
pub fn run_scenario(
    sc: &Scenario,
    ob_id: u64,
    sink: &mut dyn FnMut(&TelemetryRow) -> std::result::Result<(), String>,
) -> Result<Outcome> {
    let profile = InstrumentProfile::weave();
    let start = UtcTime::parse_iso(&sc.start).with_context(|| format!("start {:?}", sc.start))?;
    let clock: Arc<SimulatedClock> = Arc::new(SimulatedClock::new(start, None)?);
    let weather = Weather {
        temperature_c: sc.weather.0,
        pressure_hpa: sc.weather.1,
        relative_humidity: sc.weather.2,
        wavelength_um: profile.optics.wavelength_um,
    };
    let config = SimTcsConfig {
        weather,
        wind_speed_m_s: sc.wind,
        pointing_error_arcsec: sc.pointing_error,
        rotator_error_deg: sc.rotation_error,
        drift_arcsec_per_hour: sc.drift,
        rotator_drift_deg_per_hour: sc.rotator_drift,
        moves: ag_sim::twin::WHT_MOVES,
        offset_error: ag_sim::twin::OFFSET_ERROR,
        jitter: ag_sim::twin::TRACKING_JITTER,
        seed: sc.seed,
        ..SimTcsConfig::default()
    };
    let mut tcs = SimTcs::new(config, clock.clone());
    let field = Pointing { ra_deg: sc.field.0, dec_deg: sc.field.1, sky_pa_deg: sc.field.2 };
    tcs.slew(field).context("slewing")?;
    let sky = SyntheticSky::default();
    let camera_config = CameraConfig { transparency: sc.transparency, ..CameraConfig::default() };
    let sat = camera_config.saturation_adu;
    // The scenario's seeing is the DIMM's at the start; it wanders through the OB as the twin says.
    let t0 = ag_sim::camera::SeeingWander::time_s(&clock.now());
    let draw = if sc.mos { &ag_sim::twin::MOS_SEEING } else { &ag_sim::twin::LIFU_SEEING };
    let seeing = ag_sim::twin::ob_seeing(draw, sc.seeing, t0, sc.seed ^ 0x5EE1);
    if sc.mos && sc.wtl {
        return crate::wtl::run_wtl(sc, ob_id, sink, tcs, clock, camera_config, seeing);
    }
    if sc.mos {
        return run_mos(sc, ob_id, sink, tcs, clock, camera_config, seeing);
    }
    let truth = sky.frame_sources(field.ra_deg, field.dec_deg, 0.65, &clock.now())?;
    let mut camera =
        SimCamera::new(tcs.clone(), profile.clone(), camera_config, CameraMode::Lifu, truth, seeing, sc.seed);
    if let Some(clouds) = &sc.clouds {
        camera.set_clouds(clouds.clone(), clock.now());
    }
    let mut config = LifuConfig::new(&profile);
    config.apply(if sc.baseline { Strategy::Baseline } else { Strategy::Improved });
    // The AG is not told the seeing: its solver measures it on the first frame and follows it.
    let mut guider = LifuGuider::new(&profile, config);
    let guide_star = if sc.guide_mag > 0.0 { guider.star_near_magnitude(&tcs, &sky, sc.guide_mag)? } else { None };
    let plan = ObPlan {
        ob_id,
        field,
        guide_star,
        exposures: sc.exposures.0,
        exposure_s: sc.exposures.1,
        readout_s: 60.0,
        dithers: dither_pattern(sc.dither, sc.exposures.0),
        ephemeris: None,
    };
    let truth = LifuTruth { tcs: tcs.clone(), profile: profile.clone() };
    let mut rec = Recorder::new(sink);
    let t0 = clock.now();
    let schedule = Schedule::new(sc.faults.clone(), clock.clone());
    let mut ftcs = FaultyTcs::new(&mut tcs, schedule.clone());
    let mut fcam = FaultyCamera::new(&mut camera, schedule, sat);
    let (acq, guiding) = guider.run_ob(&mut ftcs, &mut fcam, clock.as_ref(), &sky, &plan, &mut |row, t| {
        rec.record(row, truth.target_error(&t.time()))
    })?;
    let rows = rec.finish()?;
    let summary = ObSummary::new(
        sc,
        Mode::Lifu,
        &acq,
        guiding.as_ref(),
        &rows,
        clock.now().seconds_since(&t0).unwrap_or(f64::NAN),
    );
    Ok(Outcome { summary, rows, first: acq.first })
}

/// A MOS OB: guide fibres allocated for the planned time, the MOS AG against the simulated
/// MOS camera; the truth is the telescope's own pointing error.
fn run_mos(
    sc: &Scenario,
    ob_id: u64,
    sink: &mut dyn FnMut(&TelemetryRow) -> std::result::Result<(), String>,
    mut tcs: SimTcs,
    clock: Arc<SimulatedClock>,
    camera_config: CameraConfig,
    seeing: Seeing,
) -> Result<Outcome> {
    use ag_catalog::CatalogueSource;
    use ag_guide::mos::{MosConfig, MosGuider, MosPlan};
    let profile = InstrumentProfile::weave();
    let field = Pointing { ra_deg: sc.field.0, dec_deg: sc.field.1, sky_pa_deg: sc.field.2 };
    let sky = SyntheticSky::default();
    let catalogue = sky.cone(field.ra_deg, field.dec_deg, 1.0, None)?;
    let c = tcs.config();
    let start = clock.now();
    let planned = ag_astrometry::ObservingConditions {
        utc: start.plus_seconds(600.0)?,
        site: c.site,
        eop: c.eop,
        weather: c.weather,
    };
    // Guide stars of G 13-17, or within a magnitude of the scenario's guide_mag.
    let range = if sc.guide_mag > 0.0 { (sc.guide_mag - 1.0, sc.guide_mag + 1.0) } else { (13.0, 17.0) };
    let mut guides = ag_sim::setup::allocate_guide_fibres(&profile, &planned, &field, &catalogue, range, 0.9)?;
    guides.truncate(sc.fibres.clamp(1, 8) as usize);
    if guides.is_empty() {
        bail!("no guide star with {} <= G <= {} in the field", range.0, range.1);
    }
    let fibres = fibre_targets(&guides, &catalogue);
    let truth = sky.frame_sources(field.ra_deg, field.dec_deg, 1.05, &clock.now())?;
    let mut setups = ag_sim::setup::fibre_setups(&profile, &guides);
    ag_sim::setup::misplace(&mut setups, &sc.fibre_errors, profile.optics.focal_plane_scale_um_per_arcsec);
    // Each fibre's PSF its own: the heights of the fibre ends, from a stream of the seed's own.
    let mut heights_rng = ChaCha8Rng::seed_from_u64(sc.seed ^ 0xF1BE_4E16_4715);
    for (id, d) in ag_sim::twin::draw_fibre_heights(&mut heights_rng, setups.iter().map(|s| s.id)) {
        if let Some(s) = setups.iter_mut().find(|s| s.id == id) {
            s.relay_defocus_mm = d;
        }
    }
    let sat = camera_config.saturation_adu;
    let mut camera =
        SimCamera::new(tcs.clone(), profile.clone(), camera_config, CameraMode::Mos(setups), truth, seeing, sc.seed);
    if let Some(clouds) = &sc.clouds {
        camera.set_clouds(clouds.clone(), clock.now());
    }
    let mut config = MosConfig::new(&profile);
    if sc.baseline {
        // The paper's MOS loop: every measured error sent as it is, the TCS integrating at 0.3,
        // in acquisition too ("the algorithms for automatic acquisition and for guiding are
        // identical", section 3.5): errors within the TCS's guide limit go to its guide loop,
        // without an offset's settling. No spiral search (never used in operations: with no star
        // in any fibre the operator acquires with the FPI, below).
        config.drift_gain = 0.0;
        config.spiral_step_arcsec = 0.0;
        config.acquisition_trim_arcsec = ag_sim::tcs::GUIDE_LIMIT_ARCSEC;
        // Let it run on (Table 2: 13 iterations at the 90th percentile).
        config.max_iterations = 30;
        // Done when the rotation measured is below 2 mdeg (ILLUSTRATIVE: the paper gives no
        // threshold, but its rotation at hand-over, 0.53 (1.55) mdeg, rules out the AG's 10:
        // that gave 1.10 (3.49) mdeg in 150 OBs, 2 mdeg gives 1.05 (1.77)).
        config.converge_rot_deg = 0.002;
    }
    let mut guider = MosGuider::new(&profile, config.clone());
    // The MOS AG's filter starts from the site monitor's (DIMM) seeing, which the simulator knows
    // as the scenario's median seeing. (Measuring it from the first frames was tried: with the
    // stars outside their fibres, a wide filter takes a star's wing light at a fibre edge for a
    // broad star near the centre.)
    let plan = MosPlan {
        ob_id,
        field,
        fibres,
        exposures: sc.exposures.0,
        exposure_s: sc.exposures.1,
        readout_s: 60.0,
        seeing_arcsec: Some(sc.seeing),
    };
    let truth_tcs = tcs.clone();
    let mut rec = Recorder::new(sink);
    let t0 = clock.now();
    let schedule = Schedule::new(sc.faults.clone(), clock.clone());
    let (mut acq, mut guiding) = {
        let mut ftcs = FaultyTcs::new(&mut tcs, schedule.clone());
        let mut fcam = FaultyCamera::new(&mut camera, schedule.clone(), sat);
        guider.run_ob(&mut ftcs, &mut fcam, clock.as_ref(), &plan, &mut |row, t| {
            rec.record(row, truth_tcs.pointing_error_at(&t.time()))
        })?
    };
    let mut fpi_s = None;
    if sc.baseline && !acq.success && acq.failure.starts_with(ag_guide::mos::NO_STARS_IN_FIBRES) {
        // The operator deploys the FPI, puts a star or two in their fibres and hands back to the
        // automatic acquisition, which starts again (its frames numbered on from the first try's).
        let seconds = fpi_acquisition(&mut tcs, clock.as_ref(), sc.seed)?;
        fpi_s = Some(seconds);
        let first = acq.clone();
        let frames = rec.rows.last().map(|r| r.frame).unwrap_or(0);
        let mut again = MosGuider::new(&profile, config);
        let mut ftcs = FaultyTcs::new(&mut tcs, schedule.clone());
        let mut fcam = FaultyCamera::new(&mut camera, schedule.clone(), sat);
        let (a, g) = again.run_ob(&mut ftcs, &mut fcam, clock.as_ref(), &plan, &mut |mut row, t| {
            row.frame += frames;
            rec.record(row, truth_tcs.pointing_error_at(&t.time()))
        })?;
        acq = AcquisitionResult {
            iterations: first.iterations + a.iterations,
            duration_s: first.duration_s + seconds + a.duration_s,
            warnings: first
                .warnings
                .into_iter()
                .chain(std::iter::once(format!("FPI acquisition by the operator: {seconds:.0} s")))
                .chain(a.warnings.clone())
                .collect(),
            ..a
        };
        guiding = g;
    }
    let rows = rec.finish()?;
    let mut summary = ObSummary::new(
        sc,
        Mode::Mos,
        &acq,
        guiding.as_ref(),
        &rows,
        clock.now().seconds_since(&t0).unwrap_or(f64::NAN),
    );
    summary.acquisition.fpi_s = fpi_s;
    Ok(Outcome { summary, rows, first: None })
}

/// The operator's manual acquisition with the focal plane imager (paper section 3.5): time
/// passes ([`ag_sim::twin::FPI_MEDIAN_S`], log-normal), then the telescope is offset and the
/// rotator turned so that the errors left are those of placing a star or two by eye
/// ([`ag_sim::twin::FPI_RESIDUAL_ARCSEC`] per axis, [`ag_sim::twin::FPI_RESIDUAL_DEG`]). The
/// seconds it took.
fn fpi_acquisition(tcs: &mut SimTcs, clock: &dyn Clock, seed: u64) -> Result<f64> {
    use ag_sim::twin::{FPI_MEDIAN_S, FPI_RESIDUAL_ARCSEC, FPI_RESIDUAL_DEG, FPI_SIGMA_LN};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xF1_F1F1);
    let n = |s: f64| Normal::new(0.0, s).map_err(|e| HarnessError::Invalid(e.to_string()));
    let seconds = (FPI_MEDIAN_S.ln() + n(FPI_SIGMA_LN)?.sample(&mut rng)).exp();
    clock.sleep(seconds);
    let (dx, dy, drot) = tcs.pointing_error().context("FPI acquisition: the telescope has not slewed")?;
    let (ex, ey, er) = (n(FPI_RESIDUAL_ARCSEC)?, n(FPI_RESIDUAL_ARCSEC)?, n(FPI_RESIDUAL_DEG)?);
    tcs.offset(-dx + ex.sample(&mut rng), -dy + ey.sample(&mut rng)).context("FPI acquisition: offset")?;
    tcs.rotator_offset(-drot + er.sample(&mut rng)).context("FPI acquisition: rotator")?;
    Ok(seconds)
}

/// Collects an OB's telemetry rows: the simulator's truth (East arcsec, North arcsec, rotation
/// deg) set on each, each passed to the sink as it comes; a sink's failure is kept for the end.
pub(crate) struct Recorder<'a> {
    sink: &'a mut dyn FnMut(&TelemetryRow) -> std::result::Result<(), String>,
    rows: Vec<TelemetryRow>,
    error: Option<String>,
}

impl<'a> Recorder<'a> {
    pub(crate) fn new(sink: &'a mut dyn FnMut(&TelemetryRow) -> std::result::Result<(), String>) -> Self {
        Recorder { sink, rows: Vec::new(), error: None }
    }

    /// Record a row with the truth of its moment (sign: the displacement of the axis, the
    /// convention of dx, dy).
    pub(crate) fn record(&mut self, mut row: TelemetryRow, truth: Option<(f64, f64, f64)>) {
        if let Some((x, y, r)) = truth {
            row.true_dx_arcsec = x;
            row.true_dy_arcsec = y;
            row.true_drot_mdeg = r * 1e3;
        }
        if let Err(e) = (self.sink)(&row) {
            self.error.get_or_insert(e);
        }
        self.rows.push(row);
    }

    /// The rows so far, or the sink's first failure.
    pub(crate) fn check(&mut self) -> Result<()> {
        match self.error.take() {
            Some(e) => Err(HarnessError::Sink(e)),
            None => Ok(()),
        }
    }

    /// The rows, or the sink's first failure.
    pub(crate) fn finish(mut self) -> Result<Vec<TelemetryRow>> {
        self.check()?;
        Ok(self.rows)
    }
}

/// The simulator's truth for a LIFU OB: where the target falls relative to the central LIFU
/// fibre, in the AG's East/North convention, at a moment (just after a frame's correction).
struct LifuTruth {
    tcs: SimTcs,
    profile: InstrumentProfile,
}

impl LifuTruth {
    /// (East arcsec, North arcsec, rotation deg); `None` when the simulator cannot say.
    fn target_error(&self, now: &UtcTime) -> Option<(f64, f64, f64)> {
        let (truth_tcs, profile) = (&self.tcs, &self.profile);
        let geometry = profile.lifu.plate_geometry(&profile.optics);
        let actual = truth_tcs.actual_pointing_at(now)?;
        let st = truth_tcs.state().ok()?;
        let c = ag_astrometry::ObservingConditions {
            utc: *now,
            site: profile.site(),
            eop: truth_tcs.earth_orientation(),
            weather: truth_tcs.weather(),
        };
        let fa = FrameAstrometry::new(&c, &actual, &geometry).ok()?;
        // The target of the moment: FLDRA/FLDDEC as the TCS now has them (dithers move it).
        let target = PreparedStar::fixed(st.field.ra_deg.to_radians(), st.field.dec_deg.to_radians(), fa.sky().tt());
        let p = fa.plate(&target)?;
        let a = profile.lifu.central_fibre_plate;
        // Express the plate displacement on the sky with the demanded frame's axes.
        let demanded = FrameAstrometry::new(&c, &st.field, &geometry).ok()?;
        let s = demanded.standard_of_plate(&p);
        let s0 = demanded.standard_of_plate(&a);
        let (_, _, drot) = truth_tcs.pointing_error_at(now)?;
        Some((-(s.xi - s0.xi) * ag_astrometry::ARCSEC_PER_RAD, -(s.eta - s0.eta) * ag_astrometry::ARCSEC_PER_RAD, drot))
    }
}

/// The AG's view of a simulated fibre set-up: each allocated fibre with its guide star's
/// astrometry from the catalogue.
pub fn fibre_targets(guides: &[ag_sim::setup::GuideFibre], catalogue: &[GaiaStar]) -> Vec<FibreTarget> {
    guides
        .iter()
        .filter_map(|g| {
            let s = catalogue.iter().find(|s| s.source_id == g.source_id)?;
            Some(FibreTarget {
                fibre_id: g.fibre_id,
                source_id: g.source_id,
                star: s.star,
                g_mag: s.g_mag,
                plate: g.plate,
            })
        })
        .collect()
}
