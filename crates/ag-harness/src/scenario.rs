//! What defines a simulated OB: a [`Scenario`], drawn from a seed ([`draw`]) or replayed from
//! its one-line form ([`Scenario::from_line`]).

use ag_astrometry::{InstrumentProfile, UtcTime};
use ag_sim::sky::galactic_latitude_deg;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{bail, Context, HarnessError, Result};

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
    /// Transparency (1 = clear); the value at the start when `clouds` is given.
    pub transparency: f64,
    /// Clouds that come and go (transparency against time since the OB's start); `None`: the
    /// transparency all along.
    pub clouds: Option<ag_sim::clouds::Clouds>,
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
    /// Faults between the AG and its devices, on the OB's clock (none: a healthy night).
    pub faults: ag_sim::faults::FaultPlan,
    /// MOS: where each guide fibre landed against where it was sent (fibre id, x, y; arcsec on
    /// the plate); none: exactly there.
    pub fibre_errors: Vec<(u32, f64, f64)>,
}

/// `id:x:y,id:x:y,...` (a replay line's `fibre_errors`).
fn parse_fibre_errors(v: &str) -> Result<Vec<(u32, f64, f64)>> {
    v.split(',')
        .map(|e| {
            let bad = || format!("--replay: fibre_errors entry {e:?} is not id:x:y (arcsec)");
            let p: Vec<&str> = e.split(':').collect();
            let [id, x, y] = p[..] else { bail!("{}", bad()) };
            Ok((
                id.parse().ok().with_context(bad)?,
                x.parse().ok().with_context(bad)?,
                y.parse().ok().with_context(bad)?,
            ))
        })
        .collect()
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
        ) + &if self.faults.faults.is_empty() { String::new() } else { format!(" faults={}", self.faults) }
            + &self.clouds.as_ref().map(|c| format!(" clouds={c}")).unwrap_or_default()
            + &if self.fibre_errors.is_empty() {
                String::new()
            } else {
                let e: Vec<String> = self.fibre_errors.iter().map(|(id, x, y)| format!("{id}:{x}:{y}")).collect();
                format!(" fibre_errors={}", e.join(","))
            }
    }

    /// Refuse a scenario the simulator cannot honestly run, naming the value at fault.
    pub fn validate(&self) -> Result<()> {
        let check = |name: &str, v: f64, lo: f64, hi: f64, unit: &str| -> Result<()> {
            if !(v.is_finite() && v >= lo && v <= hi) {
                bail!("{name} {v} is not in {lo}..{hi} {unit}");
            }
            Ok(())
        };
        UtcTime::parse_iso(&self.start).with_context(|| format!("start {:?}", self.start))?;
        check("field RA", self.field.0, -360.0, 720.0, "deg")?;
        check("field Dec", self.field.1, -90.0, 90.0, "deg")?;
        check("sky PA", self.field.2, -720.0, 720.0, "deg")?;
        check("seeing", self.seeing, 0.1, 10.0, "arcsec")?;
        check("pointing error East", self.pointing_error.0, -3600.0, 3600.0, "arcsec")?;
        check("pointing error North", self.pointing_error.1, -3600.0, 3600.0, "arcsec")?;
        check("rotation error", self.rotation_error, -10.0, 10.0, "deg")?;
        check("drift East", self.drift.0, -3600.0, 3600.0, "arcsec/h")?;
        check("drift North", self.drift.1, -3600.0, 3600.0, "arcsec/h")?;
        check("rotator drift", self.rotator_drift, -10.0, 10.0, "deg/h")?;
        check("wind", self.wind, 0.0, 50.0, "m/s")?;
        check("transparency", self.transparency, 1e-4, 1.0, "")?;
        check("temperature", self.weather.0, -40.0, 50.0, "C")?;
        check("pressure", self.weather.1, 400.0, 1100.0, "hPa")?;
        check("relative humidity", self.weather.2, 0.0, 1.0, "")?;
        if self.guide_mag != 0.0 {
            check("guide star magnitude", self.guide_mag, 5.0, 22.0, "(G; 0 for the AG's choice)")?;
        }
        if !(1..=1000).contains(&self.exposures.0) {
            bail!("exposures {} is not in 1..1000", self.exposures.0);
        }
        check("exposure time", self.exposures.1, 1.0, 36000.0, "s")?;
        check("dither step", self.dither, -600.0, 600.0, "arcsec")?;
        if !(1..=8).contains(&self.fibres) {
            bail!("fibres {} is not in 1..8", self.fibres);
        }
        let fibres = if self.fibre_errors.is_empty() { Vec::new() } else { InstrumentProfile::weave().mos.fibres };
        for (k, (id, x, y)) in self.fibre_errors.iter().enumerate() {
            if !fibres.iter().any(|f| f.id == *id) {
                bail!("fibre_errors names fibre {id}, which the instrument does not have");
            }
            if self.fibre_errors[..k].iter().any(|e| e.0 == *id) {
                bail!("fibre_errors names fibre {id} twice");
            }
            check(&format!("fibre {id}'s placement error x"), *x, -60.0, 60.0, "arcsec")?;
            check(&format!("fibre {id}'s placement error y"), *y, -60.0, 60.0, "arcsec")?;
        }
        Ok(())
    }

    /// Parse [`Self::to_line`]'s output (and validate it).
    pub fn from_line(line: &str) -> Result<Self> {
        let sc = Self::parse_line(line)?;
        sc.validate().context("--replay")?;
        Ok(sc)
    }

    fn parse_line(line: &str) -> Result<Self> {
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
                .map(|x| x.parse::<f64>().ok().with_context(|| format!("--replay: {k}={x:?} is not a number")))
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
            seed: get("seed")?.parse().ok().context("--replay: seed is not a non-negative integer")?,
            start: get("start")?.to_string(),
            field: (f[0], f[1], f[2]),
            seeing: nums("seeing", 1)?[0],
            pointing_error: (pe[0], pe[1]),
            rotation_error: nums("rotation_error", 1)?[0],
            drift: (d[0], d[1]),
            rotator_drift: nums("rotator_drift", 1)?[0],
            wind: nums("wind", 1)?[0],
            transparency: nums("transparency", 1)?[0],
            clouds: match map.get("clouds") {
                Some(v) => Some(v.parse().map_err(|e| HarnessError::Invalid(format!("--replay: {e}")))?),
                None => None,
            },
            weather: (w[0], w[1], w[2]),
            guide_mag: nums("guide_mag", 1)?[0],
            exposures: (e[0] as u32, e[1]),
            baseline: get("baseline")? == "true",
            mos,
            wtl: map.get("wtl") == Some(&"true"),
            faults: match map.get("faults") {
                Some(v) => v.parse().map_err(|e: String| HarnessError::Invalid(format!("--replay: {e}")))?,
                None => Default::default(),
            },
            fibres: match map.get("fibres") {
                Some(v) => v.parse().ok().with_context(|| format!("--replay: fibres={v:?} is not a count"))?,
                None => 8,
            },
            dither: match map.get("dither") {
                Some(v) => v.parse().ok().with_context(|| format!("--replay: dither={v:?} is not a number"))?,
                None => 0.0,
            },
            fibre_errors: match map.get("fibre_errors") {
                Some(v) => parse_fibre_errors(v)?,
                None => Vec::new(),
            },
        })
    }
}

/// How conditions are drawn.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Conditions {
    /// Good conditions: seeing 0.5-1.5 arcsec, altitude above 35 deg, the AG's own guide star.
    Nominal,
    /// Spread like the paper's dataset (section 5.1): seeing as Table 2's per mode
    /// (`ag_sim::twin::LIFU_SEEING`, `MOS_SEEING`), airmass 1.0-2.1 for the whole OB
    /// (altitude above 28.6 deg), guide stars G 14.5-20 (LIFU) or 14.5-18 (MOS fibres); the
    /// twin's calibrated MOS slew errors and LIFU clouds (`ag_sim::twin`). The default of
    /// `simulate` and `campaign`.
    #[default]
    Paper,
}

impl std::str::FromStr for Conditions {
    type Err = HarnessError;
    /// `nominal` or `paper`.
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "nominal" => Ok(Conditions::Nominal),
            "paper" => Ok(Conditions::Paper),
            other => bail!("--conditions {other:?}: expected nominal or paper"),
        }
    }
}

impl Conditions {
    /// The word for it.
    pub fn as_str(self) -> &'static str {
        match self {
            Conditions::Nominal => "nominal",
            Conditions::Paper => "paper",
        }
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
    /// Faults to inject.
    pub faults: ag_sim::faults::FaultPlan,
}

/// Local sidereal time (deg) at La Palma, from the GMST polynomial (good to a second: only used
/// to choose fields that are up).
fn lst_deg(utc: &UtcTime, lon_deg: f64) -> f64 {
    let (a, b) = utc.jd();
    let d = a + b - 2_451_545.0;
    (280.460_618_37 + 360.985_647_366_29 * d + lon_deg).rem_euclid(360.0)
}

/// A field near the zenith of La Palma at `utc` (RA = the local sidereal time, Dec 30 deg):
/// up for an hour or more either way, for runs that need any field (focus, calibrations).
pub fn zenith_field(utc: &UtcTime) -> ag_astrometry::Pointing {
    ag_astrometry::Pointing { ra_deg: lst_deg(utc, -17.8792), dec_deg: 30.0, sky_pa_deg: 20.0 }
}

/// The telescope's errors after a slew, as drawn for a simulated OB: the pointing error (arcsec
/// East, North) of `size` arcsec (drawn when not given) in a random direction, and the rotator
/// error (deg, drawn when not given). LIFU acquisition is blind over tens of arcsec (2-30).
/// MOS, nominal: a pointing model good to a few arcsec (0.5-5) and the rotator within 0.03 deg
/// (issue 7's range: the stars then sit partly or wholly outside their 4.8-arcsec fibres). MOS,
/// `paper`: the twin's calibrated distributions ([`ag_sim::twin::MOS_POINTING_SIGMA_ARCSEC`]
/// per axis, [`ag_sim::twin::MOS_ROTATOR_SIGMA_DEG`]), which leave no star in any fibre at the
/// first frame in 28 % of OBs as on sky. Draws in the order size, direction, rotator.
pub fn slew_errors<R: Rng>(
    rng: &mut R,
    mos: bool,
    paper: bool,
    size: Option<f64>,
    rot: Option<f64>,
) -> ((f64, f64), f64) {
    use ag_sim::twin::{MOS_POINTING_SIGMA_ARCSEC, MOS_ROTATOR_SIGMA_DEG};
    let size = size.unwrap_or_else(|| match (mos, paper) {
        // Rayleigh: the size of a two-axis normal error.
        (true, true) => MOS_POINTING_SIGMA_ARCSEC * (-2.0 * rng.gen_range(f64::EPSILON..1.0f64).ln()).sqrt(),
        (true, false) => rng.gen_range(0.5..5.0),
        (false, _) => rng.gen_range(2.0..30.0),
    });
    let dir: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
    let rot = rot.unwrap_or_else(|| match (mos, paper) {
        (true, true) => {
            let n =
                rand_distr::Normal::new(0.0, MOS_ROTATOR_SIGMA_DEG).unwrap_or_else(|_| unreachable!("positive sigma"));
            rand_distr::Distribution::sample(&n, rng).clamp(-0.1, 0.1)
        }
        (true, false) => rng.gen_range(-0.03..0.03),
        (false, _) => rng.gen_range(-0.3..0.3),
    });
    ((size * dir.cos(), size * dir.sin()), rot)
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
    let site = InstrumentProfile::weave().site();
    let lst = lst_deg(&start, site.longitude_rad.to_degrees());
    let lat = site.latitude_rad;
    let paper = o.conditions == Conditions::Paper;
    let altitude = |ha: f64, dec: f64| {
        let (h, d) = (ha.to_radians(), dec.to_radians());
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
    let (pointing_error, rot) = slew_errors(&mut rng, o.mos, paper, o.pointing_error, o.rotation_error);
    // One draw either way, so that every later value of a seed stays what it was.
    let drift = if paper { ag_sim::twin::draw_tracking_drift(&mut rng) } else { rng.gen_range(10.0..40.0) };
    let ddir = rng.gen_range(0.0..std::f64::consts::TAU);
    let seeing = if let Some(s) = o.seeing {
        s
    } else if paper {
        if o.mos { ag_sim::twin::MOS_SEEING } else { ag_sim::twin::LIFU_SEEING }.draw(&mut rng)
    } else {
        rng.gen_range(0.5..1.5)
    };
    let guide_mag = match o.guide_mag {
        Some(g) => g,
        None if paper => rng.gen_range(14.5..if o.mos { 18.0 } else { 20.0 }),
        None => 0.0,
    };
    let mut sc = Scenario {
        seed: o.seed,
        start: start.to_iso(),
        field: (ra, dec, pa),
        seeing,
        pointing_error,
        rotation_error: rot,
        drift: (drift * ddir.cos(), drift * ddir.sin()),
        rotator_drift: rng.gen_range(-0.05..0.05),
        wind: rng.gen_range(0.0..12.0),
        transparency: 1.0,
        clouds: None,
        weather: (rng.gen_range(0.0..15.0), rng.gen_range(765.0..780.0), rng.gen_range(0.1..0.8)),
        guide_mag,
        exposures: (o.exposures, o.exposure_time),
        baseline: o.baseline,
        dither: o.dither,
        mos: o.mos,
        fibres: if o.fibres == 0 { 8 } else { o.fibres },
        wtl: o.wtl,
        faults: o.faults.clone(),
        fibre_errors: Vec::new(),
    };
    // Drawn last, so that every other value of a seed stays what it was before clouds came in.
    if paper && !o.mos {
        let clouds = ag_sim::twin::draw_clouds(&mut rng);
        sc.transparency = clouds.at(0.0);
        sc.clouds = (clouds.nodes().len() > 1).then_some(clouds);
    }
    if paper && o.mos {
        let ids = InstrumentProfile::weave().mos.fibres.iter().map(|f| f.id).collect::<Vec<_>>();
        sc.fibre_errors = ag_sim::twin::draw_fibre_placement(&mut rng, ids.into_iter());
    }
    sc.validate()?;
    Ok(sc)
}

/// The start of a simulated focus run.
pub const FOCUS_START: &str = "2026-03-10T22:30:00Z";

/// The field of a simulated focus run of seed `seed` (started at [`FOCUS_START`]): Dec +30,
/// RA 150-197 deg by the seed, at zenith distances of 19-59 deg at La Palma then. Seeds that
/// differ by 48 share a field (the noise and the true focus still differ). Until this was
/// bounded, RA ran to 249 deg and seeds 974-999 (mod 100) pointed below the 80-deg limit.
pub fn focus_field(seed: u64) -> ag_astrometry::Pointing {
    ag_astrometry::Pointing { ra_deg: 150.0 + (seed % 48) as f64, dec_deg: 30.0, sky_pa_deg: 20.0 }
}
