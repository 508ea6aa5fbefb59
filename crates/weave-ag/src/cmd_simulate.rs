//! `weave-ag simulate`: a whole OB in simulated time. The AG (`ag-guide`) runs unmodified
//! against the simulated TCS and camera (`ag-sim`), on the synthetic sky; the simulator's truth
//! is recorded beside the AG's own measurements.
//!
//! Every drawn quantity of the observation is a field of [`Scenario`], written to
//! `DIR/replay.txt` as one line; `--replay LINE` runs the same observation again.

use std::io::Write;
use std::path::Path;
use std::sync::Arc;

use ag_astrometry::{FrameAstrometry, InstrumentProfile, Pointing, PreparedStar, UtcTime, Weather};
use ag_devices::{Clock, SimulatedClock, Tcs};
use ag_guide::lifu::{LifuConfig, LifuGuider, ObPlan, Strategy};
use ag_guide::telemetry::{fits_table, CsvWriter, TelemetryRow};
use ag_imaging::{write_fits, Image, Storage};
use ag_sim::camera::{CameraConfig, Seeing};
use ag_sim::device::{CameraMode, SimCamera};
use ag_sim::sky::{galactic_latitude_deg, SyntheticSky};
use ag_sim::tcs::{SimTcs, SimTcsConfig};
use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::output::AtomicFile;

/// Everything that defines a simulated OB.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// Seed (noise, windshake, the sky's realisation is fixed).
    pub seed: u64,
    /// Start (UTC).
    pub start: String,
    /// Field centre (deg) and sky PA (deg).
    pub field: (f64, f64, f64),
    /// Median seeing (arcsec).
    pub seeing: f64,
    /// Initial pointing error (arcsec East, North).
    pub pointing_error: (f64, f64),
    /// Initial rotator error (deg).
    pub rotation_error: f64,
    /// Tracking drift (arcsec/h East, North).
    pub drift: (f64, f64),
    /// Rotator drift (deg/h).
    pub rotator_drift: f64,
    /// Wind speed (m/s).
    pub wind: f64,
    /// Transparency (1 = clear).
    pub transparency: f64,
    /// Weather.
    pub weather: (f64, f64, f64),
    /// Guide star magnitude wanted (0 = the AG's choice).
    pub guide_mag: f64,
    /// Science exposures and their length (s).
    pub exposures: (u32, f64),
    /// The paper's algorithm.
    pub baseline: bool,
    /// Dither step (arcsec; 0: none).
    pub dither: f64,
    /// MOS (guide fibres) instead of LIFU.
    pub mos: bool,
    /// MOS: deployed guide fibres (1-8).
    pub fibres: u32,
    /// MOS: a WEAVE-Tumble-Less OB (three fields, blind offsets between them).
    pub wtl: bool,
}

/// The dither pattern of `n` exposures with step `d`: centre, East, North, West, South, ...
pub fn dither_pattern(d: f64, n: u32) -> Vec<(f64, f64)> {
    if d == 0.0 {
        return Vec::new();
    }
    let steps = [(0.0, 0.0), (d, 0.0), (0.0, d), (-d, 0.0), (0.0, -d)];
    (0..n as usize).map(|k| steps[k % steps.len()]).collect()
}

impl Scenario {
    /// The one-line form (key=value pairs; numbers in their shortest exact form, so that a
    /// replay is bit-identical).
    pub fn to_line(&self) -> String {
        format!(
            "weave-ag-replay v1 mode={} seed={} start={} field={},{},{} seeing={} pointing_error={},{} \
             rotation_error={} drift={},{} rotator_drift={} wind={} transparency={} weather={},{},{} \
             guide_mag={} exposures={},{} baseline={} dither={} fibres={} wtl={}",
            if self.mos { "mos" } else { "lifu" },
            self.seed,
            self.start,
            self.field.0,
            self.field.1,
            self.field.2,
            self.seeing,
            self.pointing_error.0,
            self.pointing_error.1,
            self.rotation_error,
            self.drift.0,
            self.drift.1,
            self.rotator_drift,
            self.wind,
            self.transparency,
            self.weather.0,
            self.weather.1,
            self.weather.2,
            self.guide_mag,
            self.exposures.0,
            self.exposures.1,
            self.baseline,
            self.dither,
            self.fibres,
            self.wtl
        )
    }

    /// Parse [`Self::to_line`]'s output.
    pub fn from_line(line: &str) -> Result<Self> {
        let mut words = line.split_whitespace();
        if words.next() != Some("weave-ag-replay") || words.next() != Some("v1") {
            bail!("--replay: the line must start with 'weave-ag-replay v1' (as DIR/replay.txt does)");
        }
        let mut map = std::collections::HashMap::new();
        for w in words {
            let (k, v) = w.split_once('=').with_context(|| format!("--replay: {w:?} is not key=value"))?;
            map.insert(k, v);
        }
        let get = |k: &str| map.get(k).copied().with_context(|| format!("--replay: no {k}="));
        let nums = |k: &str, n: usize| -> Result<Vec<f64>> {
            let v: Vec<f64> = get(k)?
                .split(',')
                .map(|x| x.parse::<f64>().with_context(|| format!("--replay: {k}={x:?} is not a number")))
                .collect::<Result<_>>()?;
            if v.len() != n {
                bail!("--replay: {k} needs {n} values");
            }
            Ok(v)
        };
        let mos = match get("mode")? {
            "lifu" => false,
            "mos" => true,
            other => bail!("--replay: mode={other:?}; expected lifu or mos"),
        };
        let f = nums("field", 3)?;
        let pe = nums("pointing_error", 2)?;
        let d = nums("drift", 2)?;
        let w = nums("weather", 3)?;
        let e = nums("exposures", 2)?;
        Ok(Scenario {
            seed: get("seed")?.parse().context("--replay: seed")?,
            start: get("start")?.to_string(),
            field: (f[0], f[1], f[2]),
            seeing: nums("seeing", 1)?[0],
            pointing_error: (pe[0], pe[1]),
            rotation_error: nums("rotation_error", 1)?[0],
            drift: (d[0], d[1]),
            rotator_drift: nums("rotator_drift", 1)?[0],
            wind: nums("wind", 1)?[0],
            transparency: nums("transparency", 1)?[0],
            weather: (w[0], w[1], w[2]),
            guide_mag: nums("guide_mag", 1)?[0],
            exposures: (e[0] as u32, e[1]),
            baseline: get("baseline")? == "true",
            mos,
            wtl: map.get("wtl") == Some(&"true"),
            fibres: match map.get("fibres") {
                Some(v) => v.parse().with_context(|| format!("--replay: fibres={v:?} is not a count"))?,
                None => 8,
            },
            dither: match map.get("dither") {
                Some(v) => v.parse().with_context(|| format!("--replay: dither={v:?} is not a number"))?,
                None => 0.0,
            },
        })
    }
}

/// How conditions are drawn.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Conditions {
    /// Good conditions: seeing 0.5-1.5 arcsec, altitude above 35 deg, the AG's own guide star.
    #[default]
    Nominal,
    /// Spread like the paper's dataset (section 5.1): seeing 0.35-4.5 arcsec (log-normal about
    /// the WHT's 0.69-arcsec median, sigma 0.45 in ln), airmass 1.0-2.1 for the whole OB
    /// (altitude above 28.6 deg), guide stars G 14.5-20 (LIFU) or 14.5-18 (MOS fibres).
    Paper,
}

/// `--mode lifu|mos`: true for MOS.
pub fn parse_mos_mode(s: &str) -> Result<bool> {
    match s.to_ascii_lowercase().as_str() {
        "lifu" => Ok(false),
        "mos" => Ok(true),
        other => bail!("--mode {other:?}: expected lifu or mos"),
    }
}

/// `--conditions nominal|paper`.
pub fn parse_conditions(s: &str) -> Result<Conditions> {
    match s.to_ascii_lowercase().as_str() {
        "nominal" => Ok(Conditions::Nominal),
        "paper" => Ok(Conditions::Paper),
        other => bail!("--conditions {other:?}: expected nominal or paper"),
    }
}

/// Command-line choices; `None` = drawn from the seed.
#[derive(Debug, Clone, Default)]
pub struct SimulateOptions {
    /// How the conditions the options leave open are drawn.
    pub conditions: Conditions,
    /// Seed.
    pub seed: u64,
    /// Field RA,DEC.
    pub field: Option<(f64, f64)>,
    /// Start.
    pub start: Option<String>,
    /// Seeing.
    pub seeing: Option<f64>,
    /// Guide star magnitude.
    pub guide_mag: Option<f64>,
    /// Pointing error size (arcsec).
    pub pointing_error: Option<f64>,
    /// Rotator error (deg).
    pub rotation_error: Option<f64>,
    /// Exposures.
    pub exposures: u32,
    /// Exposure time.
    pub exposure_time: f64,
    /// Baseline algorithm.
    pub baseline: bool,
    /// Dither step (arcsec).
    pub dither: f64,
    /// MOS instead of LIFU.
    pub mos: bool,
    /// MOS: deployed guide fibres.
    pub fibres: u32,
    /// MOS: WEAVE-Tumble-Less.
    pub wtl: bool,
}

/// Local sidereal time (deg) at La Palma, from the GMST polynomial (good to a second: only used
/// to choose fields that are up).
fn lst_deg(utc: &UtcTime, lon_deg: f64) -> f64 {
    let (a, b) = utc.jd();
    let d = a + b - 2_451_545.0;
    (280.460_618_37 + 360.985_647_366_29 * d + lon_deg).rem_euclid(360.0)
}

/// Draw a scenario (what the options leave open comes from the seed).
pub fn draw(o: &SimulateOptions) -> Result<Scenario> {
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed ^ 0x0B5E_55ED);
    let start = match &o.start {
        Some(s) => UtcTime::parse_iso(s).with_context(|| format!("--start {s:?}"))?,
        None => {
            let day = rng.gen_range(0..365);
            let hours = 21.5 + rng.gen_range(0.0..7.0);
            UtcTime::parse_iso("2026-01-01T00:00:00Z")?.plus_seconds(day as f64 * 86400.0 + hours * 3600.0)?
        }
    };
    let lst = lst_deg(&start, InstrumentProfile::weave().site().longitude_rad.to_degrees());
    let paper = o.conditions == Conditions::Paper;
    let altitude = |ha: f64, dec: f64| {
        let (lat, h, d) = (28.76f64.to_radians(), ha.to_radians(), dec.to_radians());
        (lat.sin() * d.sin() + lat.cos() * d.cos() * h.cos()).asin().to_degrees()
    };
    let (ra, dec) = match o.field {
        Some(f) => f,
        None => loop {
            // Up for the whole OB: hour angle -3..+1 h, declination -20..75; |b| >= 10. The
            // paper's spread: airmass below 2.09 (altitude 28.6 deg) from start to end (1 h).
            let (ha, dec): (f64, f64) = if paper {
                (rng.gen_range(-75.0..45.0), rng.gen_range(-30.0..80.0))
            } else {
                (rng.gen_range(-45.0..15.0), rng.gen_range(-20.0..75.0))
            };
            let ra = (lst - ha).rem_euclid(360.0);
            let up = if paper {
                altitude(ha, dec) > 28.6 && altitude(ha + 15.0, dec) > 28.6
            } else {
                altitude(ha, dec) > 35.0
            };
            if up && galactic_latitude_deg(ra, dec).abs() >= 10.0 {
                break (ra, dec);
            }
        },
    };
    let pa = rng.gen_range(0.0..360.0);
    // LIFU acquisition is blind over tens of arcsec; MOS fibres see 4.8 arcsec, after a pointing
    // model good to a few arcsec.
    let size =
        o.pointing_error.unwrap_or_else(|| if o.mos { rng.gen_range(0.5..5.0) } else { rng.gen_range(2.0..30.0) });
    let dir = rng.gen_range(0.0..std::f64::consts::TAU);
    // The rotator after a slew: within 0.3 deg for the LIFU's blind acquisition, 0.03 deg for
    // MOS (issue 7's range: the stars then sit partly or wholly outside their fibres).
    let rot =
        o.rotation_error.unwrap_or_else(|| if o.mos { rng.gen_range(-0.03..0.03) } else { rng.gen_range(-0.3..0.3) });
    let drift = rng.gen_range(10.0..40.0);
    let ddir = rng.gen_range(0.0..std::f64::consts::TAU);
    let seeing = if let Some(s) = o.seeing {
        s
    } else if paper {
        let ln = rand_distr::Normal::new(0.69f64.ln(), 0.45).map_err(|e| anyhow::anyhow!("{e}"))?;
        loop {
            let s = rand_distr::Distribution::sample(&ln, &mut rng).exp();
            if (0.35..=4.5).contains(&s) {
                break s;
            }
        }
    } else {
        rng.gen_range(0.5..1.5)
    };
    let guide_mag = match o.guide_mag {
        Some(g) => g,
        None if paper => rng.gen_range(14.5..if o.mos { 18.0 } else { 20.0 }),
        None => 0.0,
    };
    Ok(Scenario {
        seed: o.seed,
        start: start.to_iso(),
        field: (ra, dec, pa),
        seeing,
        pointing_error: (size * dir.cos(), size * dir.sin()),
        rotation_error: rot,
        drift: (drift * ddir.cos(), drift * ddir.sin()),
        rotator_drift: rng.gen_range(-0.05..0.05),
        wind: rng.gen_range(0.0..12.0),
        transparency: 1.0,
        weather: (rng.gen_range(0.0..15.0), rng.gen_range(765.0..780.0), rng.gen_range(0.1..0.8)),
        guide_mag,
        exposures: (o.exposures, o.exposure_time),
        baseline: o.baseline,
        dither: o.dither,
        mos: o.mos,
        fibres: if o.fibres == 0 { 8 } else { o.fibres },
        wtl: o.wtl,
    })
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

fn finite_or_null(v: f64) -> serde_json::Value {
    if v.is_finite() {
        json!(v)
    } else {
        serde_json::Value::Null
    }
}

/// What one simulated OB gave.
pub struct Outcome {
    /// summary.json's content.
    pub summary: serde_json::Value,
    /// Every telemetry row.
    pub rows: Vec<TelemetryRow>,
    /// The first acquisition frame's context and solution.
    pub first: Option<(ag_guide::context::FrameContext, ag_guide::lifu::Solution)>,
}

/// Run one OB of `scenario`, streaming telemetry rows to `sink`.
pub fn run_scenario(sc: &Scenario, ob_id: u64, sink: &mut dyn FnMut(&TelemetryRow) -> Result<()>) -> Result<Outcome> {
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
        seed: sc.seed,
        ..SimTcsConfig::default()
    };
    let mut tcs = SimTcs::new(config, clock.clone());
    let field = Pointing { ra_deg: sc.field.0, dec_deg: sc.field.1, sky_pa_deg: sc.field.2 };
    tcs.slew(field).context("slewing")?;
    let sky = SyntheticSky::default();
    let camera_config = CameraConfig { transparency: sc.transparency, ..CameraConfig::default() };
    let seeing = Seeing::Range(sc.seeing * 0.9, sc.seeing * 1.1);
    if sc.mos && sc.wtl {
        return run_wtl(sc, ob_id, sink, tcs, clock, camera_config, seeing);
    }
    if sc.mos {
        return run_mos(sc, ob_id, sink, tcs, clock, camera_config, seeing);
    }
    let truth = sky.truth_cone(field.ra_deg, field.dec_deg, 0.65, None)?;
    let mut camera =
        SimCamera::new(tcs.clone(), profile.clone(), camera_config, CameraMode::Lifu, truth, seeing, sc.seed);
    let mut config = LifuConfig::new(&profile);
    config.strategy = if sc.baseline { Strategy::Baseline } else { Strategy::Improved };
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
    // The truth: where the target falls relative to the central LIFU fibre, just after each
    // frame's correction, in the AG's East/North convention.
    let truth_tcs = tcs.clone();
    let geometry = profile.lifu.plate_geometry(&profile.optics);
    let target_error = |now: &UtcTime| -> Option<(f64, f64, f64)> {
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
    };
    let mut rows: Vec<TelemetryRow> = Vec::new();
    let mut sink_error = None;
    let mut record = |mut row: TelemetryRow, t: &dyn Tcs| {
        if let Some((x, y, r)) = target_error(&t.time()) {
            // Sign: the truth is the displacement of the axis (same convention as dx, dy).
            row.true_dx_arcsec = x;
            row.true_dy_arcsec = y;
            row.true_drot_mdeg = r * 1e3;
        }
        if let Err(e) = sink(&row) {
            sink_error.get_or_insert(e);
        }
        rows.push(row);
    };
    let t0 = clock.now();
    let (acq, guiding) = guider.run_ob(&mut tcs, &mut camera, clock.as_ref(), &sky, &plan, &mut record)?;
    if let Some(e) = sink_error {
        return Err(e.context("writing telemetry"));
    }
    let summary = summarise(sc, "LIFU", &acq, guiding.as_ref(), &rows, seconds_since(&clock.now(), &t0));
    Ok(Outcome { summary, rows, first: acq.first })
}

/// A WEAVE-Tumble-Less OB: one plate configured for three fields up to about 11 deg apart. A
/// central guide fibre on the optical axis is shared (each field is centred on a star), and two
/// field-specific guide fibres serve each field. The telescope slews blind from field to field
/// and the AG reacquires at once on that field's set (the other fields' fibres see blank sky).
#[allow(clippy::too_many_arguments)]
fn run_wtl(
    sc: &Scenario,
    ob_id: u64,
    sink: &mut dyn FnMut(&TelemetryRow) -> Result<()>,
    mut tcs: SimTcs,
    clock: Arc<SimulatedClock>,
    camera_config: CameraConfig,
    seeing: Seeing,
) -> Result<Outcome> {
    use ag_catalog::CatalogueSource;
    use ag_guide::mos::{FibreTarget, MosConfig, MosGuider, MosPlan};
    let profile = InstrumentProfile::weave();
    let sky = SyntheticSky::default();
    let c = tcs.config();
    let start = clock.now();
    let planned = ag_astrometry::ObservingConditions {
        utc: start.plus_seconds(600.0)?,
        site: c.site,
        eop: c.eop,
        weather: c.weather,
    };
    let base = Pointing { ra_deg: sc.field.0, dec_deg: sc.field.1, sky_pa_deg: sc.field.2 };
    let mut fields = Vec::new();
    let mut sets: Vec<Vec<FibreTarget>> = Vec::new();
    let mut setups = Vec::new();
    for (k, (dx, dy)) in [(0.0, 0.0), (7.0, 4.0), (-5.0, 8.0)].iter().enumerate() {
        let guess = ag_guide::lifu::dithered(&base, dx * 3600.0, dy * 3600.0);
        let catalogue = sky.cone(guess.ra_deg, guess.dec_deg, 1.0, None)?;
        // The field is centred on a star of G 13-16 near the intended centre: the shared fibre.
        let centre_star = catalogue
            .iter()
            .filter(|s| (13.0..=16.0).contains(&s.g_mag))
            .min_by(|a, b| {
                let d = |s: &ag_catalog::GaiaStar| {
                    ag_catalog::separation_deg(guess.ra_deg, guess.dec_deg, s.star.ra_deg, s.star.dec_deg)
                };
                d(a).total_cmp(&d(b))
            })
            .copied()
            .with_context(|| format!("WTL field {}: no star of G 13-16 to centre on", k + 1))?;
        let field = Pointing {
            ra_deg: centre_star.star.ra_deg,
            dec_deg: centre_star.star.dec_deg,
            sky_pa_deg: base.sky_pa_deg,
        };
        let guides = ag_sim::setup::allocate_guide_fibres(&profile, &planned, &field, &catalogue, (13.0, 17.0), 0.9)?;
        let far: Vec<_> = guides.iter().filter(|g| g.plate.x_mm.hypot(g.plate.y_mm) > 60.0).take(2).collect();
        if far.len() < 2 {
            bail!("WTL field {}: fewer than two guide stars away from the centre", k + 1);
        }
        let ids = [2 + 2 * k as u32, 3 + 2 * k as u32];
        let mut set = vec![FibreTarget {
            fibre_id: 1,
            source_id: centre_star.source_id,
            star: centre_star.star,
            g_mag: centre_star.g_mag,
            plate: ag_astrometry::PlateXY { x_mm: 0.0, y_mm: 0.0 },
        }];
        for (g, id) in far.iter().zip(ids) {
            let s = catalogue.iter().find(|s| s.source_id == g.source_id).context("guide star")?;
            set.push(FibreTarget {
                fibre_id: id,
                source_id: g.source_id,
                star: s.star,
                g_mag: s.g_mag,
                plate: g.plate,
            });
            setups.push(ag_sim::setup::GuideFibre {
                fibre_id: id,
                source_id: g.source_id,
                plate: g.plate,
                g_mag: g.g_mag,
            });
        }
        fields.push(field);
        sets.push(set);
    }
    setups.push(ag_sim::setup::GuideFibre {
        fibre_id: 1,
        source_id: sets[0][0].source_id,
        plate: ag_astrometry::PlateXY { x_mm: 0.0, y_mm: 0.0 },
        g_mag: sets[0][0].g_mag,
    });
    let mut camera = SimCamera::new(
        tcs.clone(),
        profile.clone(),
        camera_config,
        CameraMode::Mos(ag_sim::setup::fibre_setups(&profile, &setups)),
        Vec::new(),
        seeing,
        sc.seed,
    );
    camera.follow_sky(sky);
    let config = MosConfig::new(&profile);
    let truth_tcs = tcs.clone();
    let mut rows: Vec<TelemetryRow> = Vec::new();
    let mut per_field = Vec::new();
    let t0 = clock.now();
    let mut last_acq = None;
    let mut last_guiding = None;
    for (k, (field, set)) in fields.iter().zip(&sets).enumerate() {
        // A blind slew to each field (the first from wherever the scenario put the telescope).
        let from = if k > 0 { fields[k - 1] } else { base };
        let sep = ag_catalog::separation_deg(from.ra_deg, from.dec_deg, field.ra_deg, field.dec_deg);
        tcs.slew(*field).with_context(|| format!("blind offset of {sep:.1} deg to WTL field {}", k + 1))?;
        let mut guider = MosGuider::new(&profile, config.clone());
        let plan = MosPlan {
            ob_id,
            field: *field,
            fibres: set.clone(),
            exposures: 1,
            exposure_s: sc.exposures.1,
            readout_s: 0.0,
            seeing_arcsec: Some(sc.seeing),
        };
        let mut sink_error = None;
        let mut record = |mut row: TelemetryRow, t: &dyn Tcs| {
            if let Some((x, y, r)) = truth_tcs.pointing_error_at(&t.time()) {
                row.true_dx_arcsec = x;
                row.true_dy_arcsec = y;
                row.true_drot_mdeg = r * 1e3;
            }
            row.exposure = k as u32 + 1;
            if let Err(e) = sink(&row) {
                sink_error.get_or_insert(e);
            }
            rows.push(row);
        };
        let (acq, guiding) = guider.run_ob(&mut tcs, &mut camera, clock.as_ref(), &plan, &mut record)?;
        if let Some(e) = sink_error {
            return Err(e.context("writing telemetry"));
        }
        per_field.push(json!({"field": k + 1, "ra_deg": field.ra_deg, "dec_deg": field.dec_deg, "offset_deg": sep,
            "acquisition_success": acq.success, "iterations": acq.iterations, "failure": acq.failure,
            "guide_frames": guiding.as_ref().map(|g| g.n_frames)}));
        let ok = acq.success;
        last_acq = Some(acq);
        last_guiding = guiding;
        if !ok {
            break;
        }
    }
    let acq = last_acq.context("no WTL field observed")?;
    let mut summary = summarise(sc, "MOS", &acq, last_guiding.as_ref(), &rows, seconds_since(&clock.now(), &t0));
    summary["wtl_fields"] = json!(per_field);
    Ok(Outcome { summary, rows, first: None })
}

/// A MOS OB: guide fibres allocated for the planned time, the MOS AG against the simulated
/// MOS camera; the truth is the telescope's own pointing error.
fn run_mos(
    sc: &Scenario,
    ob_id: u64,
    sink: &mut dyn FnMut(&TelemetryRow) -> Result<()>,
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
    let fibres = crate::cmd_sim::fibre_targets(&guides, &catalogue);
    let truth = sky.truth_cone(field.ra_deg, field.dec_deg, 1.05, None)?;
    let mut camera = SimCamera::new(
        tcs.clone(),
        profile.clone(),
        camera_config,
        CameraMode::Mos(ag_sim::setup::fibre_setups(&profile, &guides)),
        truth,
        seeing,
        sc.seed,
    );
    let mut config = MosConfig::new(&profile);
    if sc.baseline {
        // The paper's MOS loop: every measured error sent as it is, the TCS integrating at 0.3.
        config.drift_gain = 0.0;
    }
    let mut guider = MosGuider::new(&profile, config);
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
    let mut rows: Vec<TelemetryRow> = Vec::new();
    let mut sink_error = None;
    let mut record = |mut row: TelemetryRow, t: &dyn Tcs| {
        if let Some((x, y, r)) = truth_tcs.pointing_error_at(&t.time()) {
            row.true_dx_arcsec = x;
            row.true_dy_arcsec = y;
            row.true_drot_mdeg = r * 1e3;
        }
        if let Err(e) = sink(&row) {
            sink_error.get_or_insert(e);
        }
        rows.push(row);
    };
    let t0 = clock.now();
    let (acq, guiding) = guider.run_ob(&mut tcs, &mut camera, clock.as_ref(), &plan, &mut record)?;
    if let Some(e) = sink_error {
        return Err(e.context("writing telemetry"));
    }
    let summary = summarise(sc, "MOS", &acq, guiding.as_ref(), &rows, seconds_since(&clock.now(), &t0));
    Ok(Outcome { summary, rows, first: None })
}

fn seconds_since(a: &UtcTime, b: &UtcTime) -> f64 {
    match (a.tt(), b.tt()) {
        (Ok(x), Ok(y)) => x.years_since(&y) * 365.25 * 86400.0,
        _ => f64::NAN,
    }
}

/// summary.json of an OB.
fn summarise(
    sc: &Scenario,
    mode: &str,
    acq: &ag_guide::lifu::AcquisitionResult,
    guiding: Option<&ag_guide::lifu::GuidingResult>,
    rows: &[TelemetryRow],
    simulated_s: f64,
) -> serde_json::Value {
    let final_truth = rows
        .iter()
        .rfind(|r| r.phase == ag_telemetry::Phase::Acquisition)
        .map(|r| (r.true_dx_arcsec, r.true_dy_arcsec, r.true_drot_mdeg));
    let g: Vec<&TelemetryRow> =
        rows.iter().filter(|r| r.phase == ag_telemetry::Phase::Guiding && r.dx_arcsec.is_finite()).collect();
    let (rx, ry) = (rms(g.iter().map(|r| r.dx_arcsec)), rms(g.iter().map(|r| r.dy_arcsec)));
    let true_rms = rms(g.iter().map(|r| r.true_dx_arcsec.hypot(r.true_dy_arcsec)));
    json!({
        "mode": mode,
        "strategy": if sc.baseline { "baseline" } else { "improved" },
        "seed": sc.seed,
        "field": {"ra_deg": sc.field.0, "dec_deg": sc.field.1, "sky_pa_deg": sc.field.2,
                  "galactic_latitude_deg": galactic_latitude_deg(sc.field.0, sc.field.1)},
        "start": sc.start,
        "seeing_arcsec": sc.seeing,
        "replay": sc.to_line(),
        "acquisition": {
            "success": acq.success,
            "iterations": acq.iterations,
            "duration_s": acq.duration_s,
            "final_error_arcsec": final_truth.map(|t| finite_or_null(t.0.hypot(t.1))),
            "final_rotation_error_deg": final_truth.map(|t| finite_or_null(t.2 / 1e3)),
            "failure": if acq.success { serde_json::Value::Null } else { json!(acq.failure) },
            "warnings": acq.warnings,
        },
        "guiding": guiding.map(|gr| json!({
            "n_frames": gr.n_frames,
            "n_lost": gr.n_lost,
            "guide_star": gr.guide_star,
            "failure": if gr.failure.is_empty() { serde_json::Value::Null } else { json!(gr.failure) },
            "rms_x_arcsec": finite_or_null(rx),
            "rms_y_arcsec": finite_or_null(ry),
            "rms_xy_arcsec": finite_or_null(rx.hypot(ry)),
            "rms_rot_mdeg": finite_or_null(rms(g.iter().map(|r| r.drot_mdeg))),
            "true_rms_xy_arcsec": finite_or_null(true_rms),
        })),
        "simulated_s": simulated_s,
    })
}

/// The finding chart of an OB's first acquisition frame.
fn finding_chart(
    summary: &serde_json::Value,
    first: Option<&(ag_guide::context::FrameContext, ag_guide::lifu::Solution)>,
    survey: Option<&str>,
    out: &Path,
) -> Result<serde_json::Value> {
    let Some((ctx, sol)) = first else { return Ok(serde_json::Value::Null) };
    let profile = InstrumentProfile::weave();
    let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &profile.lifu.plate_geometry(&profile.optics))?;
    let refs = ag_guide::lifu::reference_stars(&profile, &fa, &SyntheticSky::default(), 20.5, 150.0)?;
    let hips = survey.map(|url| ag_catalog::Hips2Fits {
        timeout: std::time::Duration::from_secs(3),
        ..ag_catalog::Hips2Fits::new(url)
    });
    let guide = summary["guiding"]["guide_star"].as_i64();
    let bg = crate::chart::write_atomic(
        &out.join("finding_chart.png"),
        &profile,
        &fa,
        &refs,
        Some(sol),
        guide,
        hips.as_ref(),
    )?;
    Ok(match bg {
        crate::chart::Background::Hips(s) => json!({"file": "finding_chart.png", "background": s}),
        crate::chart::Background::Catalogue(why) => {
            json!({"file": "finding_chart.png", "background": "catalogue", "survey_unavailable": why})
        }
    })
}

/// The AG log's line for a whole OB, from its summary: `weave-ag-ob v1 ob=.. mode=.. strategy=..
/// seed=.. acquired=.. iterations=.. acq_s=.. final_error=.. guide_frames=.. lost=.. rms_xy=..
/// true_rms_xy=.. failure=..` (`-` for none).
pub fn ob_line(ob_id: u64, s: &serde_json::Value) -> String {
    let v = |x: &serde_json::Value| match x {
        serde_json::Value::Null => "-".to_string(),
        serde_json::Value::String(t) => t.replace(char::is_whitespace, "_"),
        serde_json::Value::Number(n) => match n.as_f64() {
            Some(f) if f.fract() != 0.0 => format!("{f:.4}"),
            _ => n.to_string(),
        },
        other => other.to_string(),
    };
    let (a, g) = (&s["acquisition"], &s["guiding"]);
    format!(
        "weave-ag-ob v1 ob={ob_id} mode={} strategy={} seed={} acquired={} iterations={} acq_s={} final_error={} \
         guide_frames={} lost={} rms_xy={} true_rms_xy={} failure={}",
        v(&s["mode"]),
        v(&s["strategy"]),
        v(&s["seed"]),
        v(&a["success"]),
        v(&a["iterations"]),
        v(&a["duration_s"]),
        v(&a["final_error_arcsec"]),
        v(&g["n_frames"]),
        v(&g["n_lost"]),
        v(&g["rms_xy_arcsec"]),
        v(&g["true_rms_xy_arcsec"]),
        if a["success"] == json!(true) { v(&g["failure"]) } else { v(&a["failure"]) },
    )
}

/// Run `simulate` into `out`; `survey` is the hips2fits service for the chart background
/// (`None`: render it from the catalogue).
pub fn run(scenario: &Scenario, out: &Path, survey: Option<&str>) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("replay.txt"), scenario.to_line() + "\n")
        .with_context(|| format!("writing {}", out.join("replay.txt").display()))?;
    let path = out.join("telemetry.csv");
    let file = std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    let mut csv = CsvWriter::new(std::io::BufWriter::new(file))?;
    // The AG log: the OB's replay line, a line per frame (flushed as it comes), the OB's result.
    let log_path = out.join("ag.log");
    let mut log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
    writeln!(log, "{}", scenario.to_line())?;
    let wall = std::time::Instant::now();
    let outcome = run_scenario(scenario, 1, &mut |row| {
        csv.write(row)?;
        writeln!(log, "{}", ag_guide::telemetry::log_line(row))?;
        Ok(())
    })?;
    writeln!(log, "{}", ob_line(1, &outcome.summary))?;
    let mut summary = outcome.summary;
    summary["wall_s"] = json!(wall.elapsed().as_secs_f64());
    summary["finding_chart"] = finding_chart(&summary, outcome.first.as_ref(), survey, out)?;
    // The telemetry as a FITS binary table too (an empty primary image, then AGTELEM).
    let table = fits_table(&outcome.rows);
    let empty = Image { nx: 0, ny: 0, data: vec![], header: Default::default() };
    let mut f = AtomicFile::create(&out.join("telemetry.fits"))?;
    std::io::Write::write_all(f.writer(), &write_fits(&empty, Storage::Float32, &[table]))?;
    f.commit()?;
    let mut f = AtomicFile::create(&out.join("summary.json"))?;
    serde_json::to_writer_pretty(&mut *f.writer(), &summary)?;
    f.commit()?;
    crate::output::print_line(&serde_json::to_string_pretty(&summary)?)?;
    Ok(())
}
