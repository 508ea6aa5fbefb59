//! The calibrated digital twin: the values that make the simulator behave like the WHT and WEAVE
//! on sky, each with the figure of the paper (Table 2 and section 5) it reproduces. What the paper
//! does not constrain is marked ILLUSTRATIVE.
//!
//! | value | reproduces |
//! |---|---|
//! | [`WHT_MOVES`]: offsets 9 s + size / 30 arcsec/s, rotator 4 s + angle / 0.05 deg/s | the acquisition cadence of Table 2: 25-30 s per LIFU iteration (10 s exposure, 3 s readout, an offset and a rotator move) and 20-25 s per MOS iteration (5 s exposure, 3 s readout, an offset and a rotator move) |
//! | [`OFFSET_ERROR`]: an acquisition offset lands off by 0.2 % of its size + 0.02 arcsec per axis (1 sigma) | ILLUSTRATIVE, bounded by Table 2: the paper gives no offset accuracy, but its LIFU median of 2 iterations allows little (0.5 % + 0.05 arcsec made it 3); a perfect telescope was kinder than any |
//! | [`MOS_POINTING_SIGMA_ARCSEC`], [`MOS_ROTATOR_SIGMA_DEG`]: the MOS pointing error after a slew, normal per axis; the rotator error, normal | section 5.2: no star visible in any guide fibre at the first frame in 41 of 149 MOS OBs (28 %) |
//! | [`FPI_MEDIAN_S`], [`FPI_SIGMA_LN`]: the operator's FPI acquisition, log-normal | section 3.5: "generally takes under three minutes"; Table 2: MOS acquisition with the FPI 309 (756) s |
//! | [`FPI_RESIDUAL_ARCSEC`], [`FPI_RESIDUAL_DEG`]: what the FPI leaves | ILLUSTRATIVE: a star or two put in their 4.8-arcsec fibres by eye |
//! | [`draw_clouds`]: a LIFU OB's transparency against time. Clear (78 %, 0.85-1, constant); thin cirrus (15 %, a level 0.1-0.85 log-uniform, varying by [`CIRRUS_SIGMA_LN`] every [`CIRRUS_STEP_S`]); thick cloud ([`THICK_CLOUD_FRACTION`], 0.001-0.1 log-uniform) from the start for [`THICK_CLOUD_DURATION_S`], then clearing to cirrus over [`CLOUD_CLEARING_S`] | section 5.2: 24 of 592 LIFU acquisitions (4 %) failed, "primarily in sparse fields or under cloudy conditions"; the fractions, levels and durations are ILLUSTRATIVE, the thick-cloud share CALIBRATED to the 96 % success. MOS OBs stay clear: the paper's MOS sample has no failures but empty fibres |
//! | [`IMAGE_MOTION_1S_ARCSEC`]: atmospheric image motion per axis over an exposure ([`crate::camera::image_motion_rms_arcsec`]), 0.11 arcsec for 1 s in 0.7 arcsec seeing, as seeing^(5/6) and exposure^(-1/6) (the tilt's f^(-2/3) spectrum below 0.3 v/D); each MOS fibre sees [`MOS_COMMON_TILT_FRACTION`] of its variance alike, the LIFU's stars all of it | CALIBRATED with the two below to Table 2's guiding rms in both modes at once: the paper's MOS rms is smaller than the LIFU's and has "far fewer outliers" because "using multiple centroids tends to cancel out centroiding errors and noise" (section 5.3.2), so the telescope's own motion must stay below the MOS's 0.21 (0.28) arcsec and the LIFU's excess be each star's. Below the 4.2-m tilt's 0.17 arcsec per axis at an instant, as an average over 1 s should be |
//! | [`TRACKING_JITTER`]: slow broadband pointing jitter, per axis 0.085 + 0.007 per m/s, x a log-normal (0.15) per OB, periods 15-300 s | CALIBRATED with the above: baseline, the paper's 592 LIFU OBs 0.251 (0.352) arcsec and 76.1 % met (Table 2: 0.24 (0.36), 75 %), its 149 MOS OBs 0.214 (0.273) and 95.3 % (0.21 (0.28), 96 %) (`campaign --mode paper --compare`); the cause ILLUSTRATIVE |
//! | [`LIFU_TILT_GRADIENT_SCALE`]: the differential image motion across the LIFU AG (Shao & Colavita 1992), 0 | NOT KEPT: with the published amplitude, 42 % of baseline LIFU acquisitions in 2 iterations against Table 2's 51 % (then with the larger drift); with the jitter 35 % |
//! | [`MOS_COMMON_TILT_FRACTION`]: the share of the atmosphere's image motion all MOS guide fibres see alike; the rest each fibre sees on its own (they lie 0.1-2 deg apart, the tilt is correlated over arcminutes) | CALIBRATED (a quarter) with the two above to Table 2's MOS guiding rms in rotation, 0.77 (1.71) mdeg: 0.76 (1.47) in the paper's 149 MOS OBs (half, with the image motion at 0.08 arcsec: 0.51 (0.75)); the cause ILLUSTRATIVE (the ground layer's share of the tilt) |
//! | [`draw_fibre_placement`]: where each MOS guide fibre lands on the plate against where it was sent: [`FIBRE_PLACEMENT_SIGMA_ARCSEC`] per axis, and [`FIBRE_MISPLACED_FRACTION`] of fibres misplaced by [`FIBRE_MISPLACED_ARCSEC`] | section 3.5: "misplacements of up to ~1 arcsec have been observed on rare occasions", which "explain occasional cases where the MOS AG does not reach the 0.3-arcsec rms"; the sigma, the share and the sizes are ILLUSTRATIVE |
//! | [`LIFU_SEEING`], [`MOS_SEEING`]: the seeing (DIMM) an OB starts in, log-normal per mode, then wandering within the OB as below | Table 2's DIMM seeing, median (range): LIFU 0.81 (0.35-4.56), MOS 0.76 (0.36-2.28) arcsec; the spreads ILLUSTRATIVE (section 5.3: MOS "almost exclusively" below 1.3 arcsec) |
//! | [`SEEING_WANDER_SIGMA_LN`], [`SEEING_WANDER_TAU_S`]: the seeing wandering within an OB or a focus run ([`crate::camera::SeeingWander`]) | Racine (1996, PASP 108, 372), Mauna Kea: the mean ratio of two seeing values (the larger over the smaller) taken dt apart grows with an e-folding time of 17 min and saturates at about 1.6. The twin gives 1.137, 1.373 and 1.595 at 5, 17 and 60 min against that law's 1.153, 1.379 and 1.582 (4000 seeds, the test below); the site differs from La Palma |
//! | [`MOS_OPTICS_FWHM_ARCSEC`]: the MOS AG relay's own blur, 0.4 arcsec FWHM in quadrature | the paper's "effective broadening of only ~0.4 arcsec" (section "Measuring the internal AG focus") |
//! | [`MOS_FIBRE_HEIGHT_SIGMA_MM`], [`draw_fibre_heights`]: each guide fibre's output-end height as a relay defocus, normal 0.11 mm (telescope beam), so that the PSF differs from fibre to fibre | CALIBRATED: the same section's MOS FWHM "exceeding ... DIMM ... seeing by ~20-25 per cent", blamed on "small variations in the heights of the MOS guide fibres": +23 % at 0.8 arcsec with the optics |
//!
//! Not constrained by the paper, elsewhere: the background galaxies ([`crate::extended`], counts
//! from Tyson & Jarvis 1979) and the asteroids ([`crate::moving`], counts from Ivezic et al. 2001),
//! which the paper's own simulator leaves out.
//!
//! The split between the fixed and the size-dependent parts, and between offset and rotator, is
//! ILLUSTRATIVE: the paper gives the cadence, not its parts.

use crate::clouds::Clouds;
use crate::tcs::MoveTimes;

/// How long the WHT takes to offset and to move the rotator during acquisition (see the table).
pub const WHT_MOVES: MoveTimes =
    MoveTimes { offset_settle_s: 9.0, offset_rate_arcsec_s: 30.0, rotator_settle_s: 4.0, rotator_rate_deg_s: 0.05 };

/// How far the WHT's acquisition offsets land from where they were sent, per axis (1 sigma):
/// 0.2 % of the offset plus 0.02 arcsec. ILLUSTRATIVE, bounded by Table 2: the paper's LIFU
/// acquisition converges in a median of 2 iterations with a median hand-over error of 0.19
/// arcsec, which a perfect telescope already gives in the twin; 0.5 % + 0.05 arcsec put the
/// baseline's median at 3 iterations (60 OBs). The AG's default assumption,
/// `ag_guide::lifu::OFFSET_SIGMA_FRACTION` and `OFFSET_SIGMA_ARCSEC`, is the larger, on the safe side.
pub const OFFSET_ERROR: crate::tcs::OffsetError = crate::tcs::OffsetError { fraction: 0.002, arcsec: 0.02 };

/// MOS pointing error after a slew: normal, this sigma per axis (arcsec). CALIBRATED to the 28 %
/// (300 baseline OBs: 29.0 %).
pub const MOS_POINTING_SIGMA_ARCSEC: f64 = 2.5;
/// MOS rotator error after a slew: normal, this sigma (deg). ILLUSTRATIVE (the paper: errors of
/// ~0.03 deg suffice to empty 4.8-arcsec fibres).
pub const MOS_ROTATOR_SIGMA_DEG: f64 = 0.015;

/// Median time of an FPI acquisition (s). CALIBRATED to Table 2's 309 s with the FPI.
pub const FPI_MEDIAN_S: f64 = 250.0;
/// Its spread (sigma of ln seconds). ILLUSTRATIVE.
pub const FPI_SIGMA_LN: f64 = 0.7;
/// Pointing error left by the FPI, per axis (arcsec). ILLUSTRATIVE.
pub const FPI_RESIDUAL_ARCSEC: f64 = 1.0;
/// Rotator error left by the FPI (deg). ILLUSTRATIVE.
pub const FPI_RESIDUAL_DEG: f64 = 0.01;

/// The share of the atmospheric image motion's variance that the MOS guide fibres see alike;
/// each sees the rest on its own. CALIBRATED (see the table): the turbulence within a few
/// hundred metres of the telescope (whose footprints for fibres a degree apart still overlap on
/// the 4.2 m pupil) taken as a quarter of the tilt. With [`IMAGE_MOTION_1S_ARCSEC`] it gives
/// the MOS rotation rms while guiding 0.76 (1.47) mdeg (149 baseline OBs; Table 2: 0.77
/// (1.71)); half with 0.08 arcsec gave 0.51 (0.75), every fibre one tilt 0.19.
pub const MOS_COMMON_TILT_FRACTION: f64 = 0.25;

/// The atmospheric image motion per axis over a 1-s exposure in 0.7 arcsec seeing (arcsec; see
/// [`crate::camera::image_motion_rms_arcsec`] for its scaling). CALIBRATED with
/// [`TRACKING_JITTER`] and [`MOS_COMMON_TILT_FRACTION`] (see the table): 0.08, with the jitter
/// carrying the rest, gave the MOS guiding rms the LIFU's spread (84 % under 0.3 arcsec against
/// Table 2's 96 %); 0.11 leaves the LIFU's excess over the MOS to each star's own motion.
pub const IMAGE_MOTION_1S_ARCSEC: f64 = 0.11;

/// The telescope's tracking drift under the paper's conditions: log-uniform between these
/// (arcsec/h), in a uniform direction. Section 5.3: the cumulative sum of the measured guide
/// offsets over a 1-h OB reaches "up to a few tens of arcsec" in OBs "selected for having
/// particularly large drifts"; with the WHT's gain of 0.3 that sum is the drift over 0.3, so
/// the largest drifts are about 10 arcsec/h (500 twin OBs: sums of 10 (25) arcsec, at most 38).
/// The earlier 10-40 arcsec/h would sum to 30-130 arcsec an hour (computed; 2-40 arcsec/h gave
/// 25 (79), at most 118, 500 OBs) and made much of the guiding rms as the loop's lag (2-40
/// with the differential motion on took the LIFU baseline's from 0.234 to 0.152 arcsec), which the paper's residuals,
/// "centred around zero", do not show.
pub const TRACKING_DRIFT_ARCSEC_H: (f64, f64) = (1.0, 12.0);

/// The telescope's slow pointing jitter ([`crate::tcs::Jitter`]): per axis 0.085 arcsec + 0.007
/// per m/s of wind, times a log-normal factor per OB (sigma 0.15), at periods of 15-300 s, in
/// every mode (the same telescope). CALIBRATED with [`IMAGE_MOTION_1S_ARCSEC`] to Table 2's
/// guiding rms in both modes (see the table), which section 5.3 finds "dominated by broadband
/// stochastic processes" over periods of 20-3000 s with residuals centred on zero, and to
/// section 5.4's R^2 of the rms against wind, 0.09 (which the re-split below no longer gives:
/// LIFU 0.06, MOS 0.37, the paper's seeds, `campaign --mode paper --compare`). Its cause (dome seeing, the mount's servo,
/// wind on the tube) and the split of its amplitude are ILLUSTRATIVE. It was 0.095 + 0.007 x
/// log-normal 0.4 with the image motion at 0.08 arcsec: the LIFU's 0.232 (0.360) and 77 %, but
/// the MOS's 0.222 (0.344) and 84 % met, the telescope carrying a spread that the paper puts in
/// the LIFU's single star. With Table 2's seeing per mode: sigma 0.25 (image motion 0.08, a
/// quarter of it common to the MOS fibres) gave MOS 90.6 %; sigma 0.15 with the image motion at
/// 0.11, 0.095 arcsec 91.3 % (0.226 median), 0.085 93.3 % (0.212 (0.282)) and the LIFU 76.5 %,
/// 0.251 (0.346) (the paper's 592 LIFU and 149 MOS OBs, baseline, each); with the seeing kept
/// within Table 2's range and the LIFU guider following it, kept: MOS 95.3 % (0.214 (0.273)),
/// LIFU 76.1 % (0.251 (0.352)).
pub const TRACKING_JITTER: crate::tcs::Jitter =
    crate::tcs::Jitter { arcsec: 0.085, arcsec_per_m_s: 0.007, sigma_ln: 0.15, periods_s: (15.0, 300.0) };

/// The LIFU AG's differential image motion as a multiple of Shao & Colavita's narrow-angle
/// limit ([`crate::camera::tilt_gradient_rms`]). Physics the twin lacks: the paper (section
/// 2.2.4) finds the LIFU AG's rotation "dominated by estimator noise", from "stochastic centroid
/// variations (dominated by atmospheric seeing fluctuations ...)", which a tilt shared by every
/// star cannot give. 0, NOT KEPT (2026-12-21, 500 baseline OBs): at 1 the tail of iterations
/// came out as the paper's (90th percentile 5), but only 42 % of acquisitions were done in 2
/// iterations (Table 2: 51 %), because the second frame's error is already held at the 0.25
/// arcsec limit by the tracking drift over one cycle (then 10-40 arcsec/h). With a drift of
/// 2-40 arcsec/h and no jitter it gave 54.8 % in 2 iterations, 90th percentile 5; with the
/// drift of [`TRACKING_DRIFT_ARCSEC_H`], a jitter (0.09 + 0.01 per m/s) and the limits 0.25
/// arcsec and 0.02 deg, 35.4 %: the jitter,
/// which Table 2's guiding rms needs, leaves it no room (500 baseline OBs each).
pub const LIFU_TILT_GRADIENT_SCALE: f64 = 0.0;

/// Share of LIFU OBs under thick cloud. CALIBRATED to Table 2's 96 % LIFU success (500
/// baseline OBs: 96.6 % with the clouds passing, 96.4 % when they stayed the whole OB).
pub const THICK_CLOUD_FRACTION: f64 = 0.07;

/// How long a thick cloud lasts from the OB's start: log-uniform between these (s). ILLUSTRATIVE:
/// the paper gives no durations; banks of cloud at La Palma pass in minutes to an hour.
pub const THICK_CLOUD_DURATION_S: (f64, f64) = (60.0, 3600.0);
/// A thick cloud clears to a cirrus level over this long (s). ILLUSTRATIVE.
pub const CLOUD_CLEARING_S: f64 = 120.0;
/// Cirrus varies: a new level every this many seconds (s)... ILLUSTRATIVE.
pub const CIRRUS_STEP_S: f64 = 600.0;
/// ... each the OB's level times exp(N(0, this)) (at most 1). ILLUSTRATIVE.
pub const CIRRUS_SIGMA_LN: f64 = 0.3;
/// How long a drawn series runs (s): beyond it the last value holds (an OB of three 1020 s
/// exposures with acquisition takes about an hour).
pub const CLOUD_SERIES_S: f64 = 14_400.0;

/// Rms of ln(seeing) in [`crate::camera::SeeingWander`]. CALIBRATED: with [`SEEING_WANDER_TAU_S`]
/// it reproduces Racine's (1996) mean seeing ratio against time, 1 + 0.6 (1 - exp(-dt / 17 min)),
/// whose limit 1.6 is the mean of exp(|z|) for z ~ N(0, 2 sigma^2) at sigma = 0.37.
pub const SEEING_WANDER_SIGMA_LN: f64 = 0.37;
/// Correlation time of the seeing's wander (s). CALIBRATED with [`SEEING_WANDER_SIGMA_LN`]: 14
/// min matches Racine's curve at 5, 17 and 60 min to 0.016.
pub const SEEING_WANDER_TAU_S: f64 = 840.0;

/// Per-frame scatter of the seeing in a 10-s focus frame, on top of its wander (fraction, uniform
/// within +-). ILLUSTRATIVE: a 10-s exposure averages some 25 independent turbulence patterns
/// (4.2 m pupil, wind 10 m/s), each some 20 % off in width, so about 4 % is left.
pub const FOCUS_FRAME_SEEING_JITTER: f64 = 0.05;

/// Per-frame scatter of the seeing in the 5-10 s frames of an acquisition or guiding, on top of
/// its wander (fraction, uniform within +-). ILLUSTRATIVE: as [`FOCUS_FRAME_SEEING_JITTER`]
/// for a 10-s frame, about 1.4 times more for a 5-s one.
pub const FRAME_SEEING_JITTER: f64 = 0.07;

/// How the seeing an OB starts in (the site monitor's, DIMM) is drawn: log-normal about
/// `median` with `sigma_ln`, drawn again until within `range` (arcsec).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeeingDraw {
    /// Median of the log-normal (arcsec).
    pub median: f64,
    /// Its sigma in ln.
    pub sigma_ln: f64,
    /// The values kept (arcsec).
    pub range: (f64, f64),
}

/// The LIFU OBs' seeing. CALIBRATED to Table 2's "DIMM seeing, median (range)" of the LIFU
/// dataset, 0.81 (0.35-4.56) arcsec; the sigma ILLUSTRATIVE (section 5.3.2: "a small fraction of
/// the LIFU OBs are observed under worse conditions (DIMM seeing above 2 arcsec ...)"; 0.45 puts
/// 8 % above 1.5 arcsec and 1 % above 2.3, computed from the log-normal).
pub const LIFU_SEEING: SeeingDraw = SeeingDraw { median: 0.81, sigma_ln: 0.45, range: (0.35, 4.56) };
/// The MOS OBs' seeing. CALIBRATED to Table 2's MOS dataset, 0.76 (0.36-2.28) arcsec; the sigma
/// ILLUSTRATIVE, from section 5.3's "MOS is almost exclusively used when the seeing is below 1.3
/// arcsec" (0.3: 4 % above, computed).
pub const MOS_SEEING: SeeingDraw = SeeingDraw { median: 0.76, sigma_ln: 0.30, range: (0.36, 2.28) };

impl SeeingDraw {
    /// One OB's starting seeing (arcsec).
    pub fn draw<R: rand::Rng>(&self, rng: &mut R) -> f64 {
        use rand_distr::Distribution;
        let ln = rand_distr::Normal::new(self.median.ln(), self.sigma_ln).expect("a positive sigma");
        loop {
            let s = ln.sample(rng).exp();
            if (self.range.0..=self.range.1).contains(&s) {
                return s;
            }
        }
    }
}

/// The twin's seeing: `start` arcsec at `t0_s`, then wandering as Racine found, with `jitter`
/// per frame on top.
pub fn seeing_wander(start: f64, t0_s: f64, jitter: f64, seed: u64) -> crate::camera::Seeing {
    wander(start, t0_s, jitter, seed, (0.0, f64::INFINITY))
}

/// An OB's seeing: `start` (the DIMM's) at `t0_s`, wandering as Racine found, each frame
/// scattered by [`FRAME_SEEING_JITTER`], and kept within the mode's range (widened to hold
/// `start`): Table 2's extremes are the site's (left alone, seed 37 of the paper's LIFU OBs, a
/// 0.44-arcsec start, had its stars measured at 0.28 arcsec FWHM eleven minutes into guiding).
pub fn ob_seeing(draw: &SeeingDraw, start: f64, t0_s: f64, seed: u64) -> crate::camera::Seeing {
    wander(start, t0_s, FRAME_SEEING_JITTER, seed, (draw.range.0.min(start), draw.range.1.max(start)))
}

fn wander(start: f64, t0_s: f64, jitter: f64, seed: u64, range: (f64, f64)) -> crate::camera::Seeing {
    crate::camera::Seeing::Wander(crate::camera::SeeingWander {
        start,
        t0_s,
        sigma_ln: SEEING_WANDER_SIGMA_LN,
        tau_s: SEEING_WANDER_TAU_S,
        jitter,
        seed,
        range,
    })
}

/// A guide fibre's placement error on the plate: normal, this sigma per axis (arcsec).
/// ILLUSTRATIVE: the paper gives none; a fiftieth of the 4.8-arcsec fibre.
pub const FIBRE_PLACEMENT_SIGMA_ARCSEC: f64 = 0.1;
/// Share of guide fibres misplaced. ILLUSTRATIVE: "on rare occasions" (section 3.5); with eight
/// fibres one OB in seven has one.
pub const FIBRE_MISPLACED_FRACTION: f64 = 0.02;
/// A misplaced fibre's error: uniform between these (arcsec), in any direction. Bounded by the
/// paper's "up to ~1 arcsec"; the lower end ILLUSTRATIVE.
pub const FIBRE_MISPLACED_ARCSEC: (f64, f64) = (0.4, 1.0);

/// Each fibre's placement error (id, x, y; arcsec on the plate), as the table says.
pub fn draw_fibre_placement<R: rand::Rng>(rng: &mut R, ids: impl Iterator<Item = u32>) -> Vec<(u32, f64, f64)> {
    use rand_distr::Distribution;
    let normal = rand_distr::Normal::new(0.0, FIBRE_PLACEMENT_SIGMA_ARCSEC).expect("a positive sigma");
    ids.map(|id| {
        let (mut x, mut y): (f64, f64) = (normal.sample(rng), normal.sample(rng));
        if rng.gen_bool(FIBRE_MISPLACED_FRACTION) {
            let size = rng.gen_range(FIBRE_MISPLACED_ARCSEC.0..FIBRE_MISPLACED_ARCSEC.1);
            let dir = rng.gen_range(0.0..std::f64::consts::TAU);
            (x, y) = (x + size * dir.cos(), y + size * dir.sin());
        }
        (id, x, y)
    })
    .collect()
}

/// The MOS AG relay's own blur (FWHM arcsec, in quadrature): the paper's "independent
/// measurements show they contribute an effective broadening of only ~0.4 arcsec" (section
/// "Measuring the internal AG focus"), which explains at most 15 % of the MOS FWHM's excess
/// over the DIMM's seeing (0.8 arcsec seeing: 0.894, +12 %).
pub const MOS_OPTICS_FWHM_ARCSEC: f64 = 0.4;

/// The heights of the guide fibres' output ends in their alignment block, as the relay's
/// defocus of each fibre's image in telescope-beam mm: normal, this sigma (39 um at the relay,
/// whose depth of focus is 25 um). CALIBRATED to the paper's MOS FWHM, which "rarely falls
/// below ~0.9 arcsec, often exceeding ... DIMM ... seeing by ~20-25 per cent", the remainder
/// after the optics' 15 % "likely to originate from ... small variations in the heights of the
/// MOS guide fibres": at 0.8 arcsec seeing the fibres' mean FWHM^2 then gives 0.98 arcsec,
/// +23 % (with the optics; the test below). The telescope's focus cannot undo it, so the focal
/// plane's fit of the focus runs keeps its small residuals; not yet drawn in focus runs.
pub const MOS_FIBRE_HEIGHT_SIGMA_MM: f64 = 0.11;

/// Each fibre's relay defocus (id, mm), as [`MOS_FIBRE_HEIGHT_SIGMA_MM`] says.
pub fn draw_fibre_heights<R: rand::Rng>(rng: &mut R, ids: impl Iterator<Item = u32>) -> Vec<(u32, f64)> {
    use rand_distr::Distribution;
    let normal = rand_distr::Normal::new(0.0, MOS_FIBRE_HEIGHT_SIGMA_MM).expect("a positive sigma");
    ids.map(|id| (id, normal.sample(rng))).collect()
}

/// A value log-uniform between `lo` and `hi` (one draw of the generator).
fn log_uniform<R: rand::Rng>(rng: &mut R, lo: f64, hi: f64) -> f64 {
    (lo.ln() + rng.gen_range(0.0..1.0) * (hi / lo).ln()).exp()
}

/// An OB's tracking drift under the paper's conditions (arcsec/h), as
/// [`TRACKING_DRIFT_ARCSEC_H`] says (one draw of the generator).
pub fn draw_tracking_drift<R: rand::Rng>(rng: &mut R) -> f64 {
    log_uniform(rng, TRACKING_DRIFT_ARCSEC_H.0, TRACKING_DRIFT_ARCSEC_H.1)
}

/// An OB's transparency against time (fraction of the clear-sky flux), as the table says.
pub fn draw_clouds<R: rand::Rng>(rng: &mut R) -> Clouds {
    let u: f64 = rng.gen_range(0.0..1.0);
    let series = |nodes: Vec<(f64, f64)>| Clouds::new(nodes).expect("the twin draws valid series");
    let cirrus = |rng: &mut R, from: f64, level: f64, nodes: &mut Vec<(f64, f64)>| {
        let mut t = from;
        while t <= CLOUD_SERIES_S {
            let z: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng);
            nodes.push((t, (level * (CIRRUS_SIGMA_LN * z).exp()).clamp(crate::clouds::MIN_TRANSPARENCY, 1.0)));
            t += CIRRUS_STEP_S;
        }
    };
    if u < THICK_CLOUD_FRACTION {
        let thick = log_uniform(rng, 0.001, 0.1);
        let until = log_uniform(rng, THICK_CLOUD_DURATION_S.0, THICK_CLOUD_DURATION_S.1);
        let after = log_uniform(rng, 0.1, 0.85);
        let mut nodes = vec![(0.0, thick), (until, thick)];
        cirrus(rng, until + CLOUD_CLEARING_S, after, &mut nodes);
        series(nodes)
    } else if u < THICK_CLOUD_FRACTION + 0.15 {
        let level = log_uniform(rng, 0.1, 0.85);
        let mut nodes = Vec::new();
        cirrus(rng, 0.0, level, &mut nodes);
        series(nodes)
    } else {
        series(vec![(0.0, rng.gen_range(0.85..1.0))])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Fibre placement: the share misplaced and their sizes as the table says, the rest within
    /// the normal sigma (10 000 fibres: the share's sampling error is 0.14 %).
    #[test]
    fn the_fibres_heights_and_the_optics_widen_the_mos_psf_as_the_paper_measured() {
        use rand::SeedableRng;
        let profile = ag_astrometry::InstrumentProfile::weave();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let heights = draw_fibre_heights(&mut rng, (0..20_000).map(|k| k as u32));
        let seeing: f64 = 0.8;
        let mean_sq = heights
            .iter()
            .map(|(_, d)| {
                seeing.powi(2)
                    + MOS_OPTICS_FWHM_ARCSEC.powi(2)
                    + crate::camera::defocus_fwhm_arcsec(&profile, 2.8, *d).powi(2)
            })
            .sum::<f64>()
            / heights.len() as f64;
        let excess = mean_sq.sqrt() / seeing - 1.0;
        assert!(
            (0.20..=0.25).contains(&excess),
            "MOS FWHM {:.3} arcsec, {:.1} % over the seeing",
            mean_sq.sqrt(),
            100.0 * excess
        );
        // The optics alone: at most the paper's 15 %.
        let optics = (seeing.powi(2) + MOS_OPTICS_FWHM_ARCSEC.powi(2)).sqrt() / seeing - 1.0;
        assert!(optics <= 0.15, "{optics}");
    }

    #[test]
    fn fibres_are_misplaced_rarely_and_by_up_to_an_arcsecond() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let e = draw_fibre_placement(&mut rng, 0..10_000);
        assert_eq!(e.len(), 10_000);
        let size = |(_, x, y): &(u32, f64, f64)| x.hypot(*y);
        let misplaced = e.iter().filter(|f| size(f) > 0.35).count() as f64 / 1e4;
        assert!((misplaced - FIBRE_MISPLACED_FRACTION).abs() < 0.005, "{misplaced}");
        assert!(e.iter().all(|f| size(f) < FIBRE_MISPLACED_ARCSEC.1 + 5.0 * FIBRE_PLACEMENT_SIGMA_ARCSEC));
        let placed: Vec<f64> = e.iter().filter(|f| size(f) < 0.35).map(|(_, x, _)| *x).collect();
        let rms = (placed.iter().map(|x| x * x).sum::<f64>() / placed.len() as f64).sqrt();
        assert!((rms - FIBRE_PLACEMENT_SIGMA_ARCSEC).abs() < 0.005, "{rms}");
    }

    /// The seeing's wander reproduces Racine's (1996) mean ratio of two seeing values dt apart,
    /// 1 + 0.6 (1 - exp(-dt / 17 min)), at 5, 17 and 60 min, over 4000 seeds (the mean's
    /// sampling error is about 0.005; the tolerance 0.03 is twice the model's own misfit to
    /// that law), and starts from the seeing it was given.
    /// The seeing OBs start in: Table 2's medians per mode to 0.03 arcsec (the LIFU's cut at
    /// 0.35 arcsec removes 3 % of the draws and raises its median by 0.014; a median of 20 000
    /// draws is within 0.01 of the distribution's), within Table 2's ranges, and MOS "almost exclusively" below
    /// 1.3 arcsec while a small fraction of LIFU OBs sees more than 2.
    #[test]
    fn obs_start_in_table_2s_seeing_per_mode() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for (draw, median, range, above_13, above_2) in [
            (LIFU_SEEING, 0.81, (0.35, 4.56), (0.05, 0.25), (0.01, 0.06)),
            (MOS_SEEING, 0.76, (0.36, 2.28), (0.0, 0.06), (0.0, 0.01)),
        ] {
            let mut v: Vec<f64> = (0..20_000).map(|_| draw.draw(&mut rng)).collect();
            v.sort_by(f64::total_cmp);
            let share = |x: f64| v.iter().filter(|s| **s > x).count() as f64 / v.len() as f64;
            assert!((v[v.len() / 2] - median).abs() < 0.03, "median {} against {median}", v[v.len() / 2]);
            assert!(v[0] >= range.0 && v[v.len() - 1] <= range.1);
            assert!((above_13.0..above_13.1).contains(&share(1.3)), "{} above 1.3 arcsec", share(1.3));
            assert!((above_2.0..above_2.1).contains(&share(2.0)), "{} above 2 arcsec", share(2.0));
        }
    }

    #[test]
    fn the_seeing_wanders_as_racine_measured() {
        let seeds = 4000;
        for (minutes, tol) in [(5.0f64, 0.03), (17.0, 0.03), (60.0, 0.03)] {
            let law = 1.0 + 0.6 * (1.0 - (-minutes / 17.0).exp());
            let mean = (0..seeds)
                .map(|k| {
                    let crate::camera::Seeing::Wander(w) = seeing_wander(0.8, 1.0e8, 0.0, k) else { unreachable!() };
                    w.ln_factor(1.0e8 + minutes * 60.0).abs().exp()
                })
                .sum::<f64>()
                / seeds as f64;
            assert!((mean - law).abs() < tol, "{minutes} min: mean ratio {mean:.3}, Racine's law {law:.3}");
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        assert_eq!(seeing_wander(0.8, 5.0e8, 0.0, 3).draw(&mut rng, 5.0e8), 0.8);
        let later = seeing_wander(0.8, 5.0e8, 0.0, 3).draw(&mut rng, 5.0e8 + 600.0);
        assert!(later != 0.8 && later > 0.2 && later < 3.0, "{later}");
    }

    /// The drawn skies come in the documented shares, and a thick cloud holds its level for its
    /// drawn duration, then clears above 0.1 (20 000 draws: shares known to 0.3 % at 1 sigma).
    #[test]
    fn clouds_are_drawn_in_the_documented_shares_and_thick_ones_clear() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let n = 20_000;
        let (mut clear, mut cirrus, mut thick) = (0, 0, 0);
        for _ in 0..n {
            let c = draw_clouds(&mut rng);
            let t0 = c.at(0.0);
            if c.nodes().len() == 1 {
                assert!((0.85..1.0).contains(&t0));
                clear += 1;
            } else if t0 <= 0.1 && c.nodes()[1].1 == t0 {
                let until = c.nodes()[1].0;
                assert!((THICK_CLOUD_DURATION_S.0..=THICK_CLOUD_DURATION_S.1).contains(&until));
                assert!(c.at(until + CLOUD_CLEARING_S) > 0.1 * (-4.0 * CIRRUS_SIGMA_LN).exp());
                thick += 1;
            } else {
                cirrus += 1;
            }
        }
        let share = |k: usize| k as f64 / n as f64;
        assert!((share(thick) - THICK_CLOUD_FRACTION).abs() < 0.01, "thick {}", share(thick));
        assert!((share(cirrus) - 0.15).abs() < 0.01, "cirrus {}", share(cirrus));
        assert!((share(clear) - (0.85 - THICK_CLOUD_FRACTION)).abs() < 0.01, "clear {}", share(clear));
    }
}
