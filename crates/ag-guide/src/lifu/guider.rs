//! The LIFU AG loop: acquisition (solve, offset, repeat until converged) and guiding (keep the
//! guide stars on their guide pixels, with rotation from all stars through a Kalman filter and a
//! conditioning monitor), against the device traits only.

use ag_astrometry::{FrameAstrometry, InstrumentProfile, ObservingConditions, PixelXY, Pointing};
use ag_catalog::{CatalogueSource, GaiaStar};
use ag_devices::{Camera, Clock, Tcs};
use serde::Serialize;

use super::solve::{prepare_reference_stars, reference_cone, RefStar, Solution, SolveConfig, Solver};
use crate::algorithms::GuideAlgorithmKind;
use crate::context::{frame_context, FrameContext};
use crate::engine::{drive, AcqInput, AcqStep, ConeQuery, Engine, GuideFrame, GuidePlan, ModeLogic};
use crate::error::{bail, invalid, Context, Result};
use crate::frame::header_of;
use crate::telemetry::{Mode, Phase, TelemetryRow};

/// A named set of guiding choices ([`LifuConfig::apply`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    /// The paper's WEAVE algorithm: `guide_star_xy` (one guide star, x and y only), guide
    /// positions per science exposure, no drift integral.
    Baseline,
    /// `multi_star_kalman` (all matched stars, rotation through a Kalman filter with a
    /// conditioning monitor), guide positions every frame, the drift integral at gain 0.05.
    Improved,
}

impl std::str::FromStr for Strategy {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.trim() {
            "baseline" => Ok(Strategy::Baseline),
            "improved" => Ok(Strategy::Improved),
            other => Err(format!("{other:?} is not a guiding preset (baseline, improved)")),
        }
    }
}

/// When the guide stars' expected positions are recomputed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GuidePositions {
    /// Once per science exposure, at its start (the paper's WEAVE AG).
    PerExposure,
    /// For every guide frame, at its mid-exposure (refraction and aberration followed).
    PerFrame,
}

/// LIFU AG settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LifuConfig {
    /// The frame solver.
    pub solve: SolveConfig,
    /// First acquisition exposure (s); a frame that matches nothing doubles it.
    pub acq_exposure_s: f64,
    /// A shorter first exposure (s) when the catalogue expects at least this many stars (no
    /// fainter than `sparse_mag_limit`) on the detector: (stars, seconds). `None`: always
    /// `acq_exposure_s` (the paper's AG).
    pub short_first_exposure: Option<(usize, f64)>,
    /// Longest acquisition exposure when stars are missing (clouds) (s).
    pub max_acq_exposure_s: f64,
    /// With no stars (or no match) even in the longest exposures, acquisition keeps exposing
    /// for this long (s) before it gives up, waiting for a cloud to pass; those frames do not
    /// count against `max_iterations`. 0: give up at once (the paper's AG).
    pub cloud_wait_s: f64,
    /// Once a frame matches this many stars, acquisition goes back to its first exposure time:
    /// a passing cloud's long exposures do not go on after it, when the tracking drift over
    /// their longer cycle would hold the error above the limit. 0: a lengthened exposure stays
    /// (the paper's AG).
    pub exposure_reset_stars: usize,
    /// A field still ambiguous on its second look (two solutions significant: too few stars
    /// seen, as under cloud) is treated as one without stars: longer exposures, then the cloud
    /// wait. Off: it fails there (the paper's AG).
    pub lengthen_when_ambiguous: bool,
    /// Whether frames without a match (lengthened exposures, cloud waits) count against
    /// `max_iterations` (the paper's AG); if not, only frames that move the telescope do.
    pub count_unmatched_frames: bool,
    /// Acquisition leads the tracking drift: from the second correction on, the drift rate is
    /// estimated from what each correction left (residual over time), and the next move adds
    /// the drift expected over one more cycle when that exceeds this (arcsec); 0: never (the
    /// paper's AG). It matters for long cycles (exposures lengthened by cloud), where the drift
    /// of one cycle exceeds the convergence limit.
    pub drift_lead_min_arcsec: f64,
    /// The lead is at most this per axis (arcsec).
    pub drift_lead_limit_arcsec: f64,
    /// Once the error is within 4 x the convergence limits, the next frame is this many times
    /// longer: photon noise and the differential image motion across the field average as
    /// T^(-1/2), the common tilt as T^(-1/6). 1: the same exposure throughout (the paper's AG,
    /// which lengthens its exposures only when stars are missing).
    pub final_exposure_factor: f64,
    /// Take the PA error where the telescope points, not at the field's centre: add the
    /// meridians' convergence over the measured East error (see
    /// `acquire::meridian_convergence_deg`); false: the PA against the field's prediction (the
    /// paper's AG as the twin models it).
    pub pa_at_actual_pointing: bool,
    /// Follow the PA error across acquisition frames with a Kalman filter and take each frame's
    /// pointing error at the filtered PA (see `acquire::PaFilter`); false: each frame's own (the
    /// paper's AG).
    pub filter_acquisition_pa: bool,
    /// Hand over to guiding right after a move, without a frame to confirm it, when the frame
    /// that asked for it predicts the error after the move below the convergence limits
    /// (see [`HandoverAfterMove`]); `None`: always confirm (the paper's AG).
    pub handover_after_move: Option<HandoverAfterMove>,
    /// Acquisition frames at most.
    pub max_iterations: usize,
    /// Acquisition is done when the pointing error is below this (arcsec)...
    pub converge_arcsec: f64,
    /// ... and the PA error below this (deg).
    pub converge_rot_deg: f64,
    /// Never offset the telescope by more than this (arcsec): a larger solution is refused.
    pub max_offset_arcsec: f64,
    /// A PA correction larger than this (deg) is reported as a possible rotator-encoder fault.
    pub encoder_fault_deg: f64,
    /// Whether the telescope has a rotator the AG may move. Without one (a camera fixed on an
    /// equatorial mount, as over INDI) rotation is still measured and reported, never sent.
    pub rotator: bool,
    /// Guide exposure (s).
    pub guide_exposure_s: f64,
    /// Camera readout and processing between guide frames (s).
    pub frame_overhead_s: f64,
    /// The guide algorithm, by name (see [`crate::algorithms`]).
    pub guide_algorithm: GuideAlgorithmKind,
    /// When the guide positions are recomputed.
    pub guide_positions: GuidePositions,
    /// Correction limit: the largest guide correction per second between frames (arcsec/s);
    /// none by default (the step gate alone).
    pub max_rate_arcsec_per_s: Option<f64>,
    /// Gain the TCS applies to guide corrections (for the rotation filter's prediction).
    pub tcs_gain: f64,
    /// Rotation filter: random-walk process noise (deg^2 per s).
    pub rotation_process_deg2_per_s: f64,
    /// Rotation measurements worse than this (1 sigma, deg) are not used.
    pub rotation_max_sigma_deg: f64,
    /// Rotation is corrected only once the filter's sigma is below this (deg).
    pub rotation_enable_sigma_deg: f64,
    /// Each star's position error common to every frame (arcsec, 1 sigma): a catalogue entry at
    /// an unresolved binary's photocentre, a blend, a galaxy listed as a star. It sets the prior
    /// of the guide stars' shared rotation error (`KalmanSettings::systematic_mm`) and is added
    /// to what acquisition hands guiding of its own fit (`acquire::PaFilter::shared`).
    /// ILLUSTRATIVE, 0.01 (the twin's catalogue positions are good to 0.2 mas at G 18; its
    /// binaries, blends and listed galaxies are the tail): in the twin, the two brightest guide
    /// stars of the paper's dataset's seed 294 (G 17.8 and 18.1, 51 arcsec apart) sit 0.045
    /// arcsec apart from their predicted places against each other, frame after frame, which a
    /// loop on the rotation alone took for 80 mdeg of rotation. 0.03 held more of the real
    /// rotation acquisition left in other OBs (13.2 % of 589 worse by more than 0.01 arcsec
    /// against 7.5 % at 0.01, both without acquisition's share) and did not keep seed 294
    /// better (0.51 against 0.30 arcsec true rms).
    pub rotation_systematic_arcsec: f64,
    /// Improved guiding: gain of the AG's own integral of the measured error (removes the
    /// fixed-gain TCS loop's lag behind steady drifts; 0 disables).
    pub drift_gain: f64,
    /// Largest correction the integral may add (arcsec).
    pub drift_integral_limit_arcsec: f64,
    /// Guide stars are searched this far (arcsec) from their expected place.
    pub guide_search_arcsec: f64,
    /// Consecutive frames without a guide star before guiding gives up.
    pub max_lost_frames: usize,
    /// A field with fewer catalogue stars than this on the detector is sparse.
    pub sparse_min_stars: usize,
    /// Only stars this bright count for the sparse-field test (G).
    pub sparse_mag_limit: f64,
    /// The sparse-field search looks this far for a richer field (arcsec).
    pub sparse_search_arcsec: f64,
    /// Stars measured per guide frame at most (the brightest unblended).
    pub max_guide_stars: usize,
    /// Faintest guide star (G).
    pub guide_mag_limit: f64,
    /// A guide star (and a star counted on the detector) is at least this far from its edges (px).
    pub guide_star_margin_px: f64,
    /// The AG's own choice of guide star: the brightest fainter than the first limit (brighter
    /// ones saturate in good seeing); failing that, fainter than the second (G).
    pub guide_bright_limits: (f64, f64),
    /// ... with no neighbour within this (arcsec) brighter than itself + 2.5 mag.
    pub guide_isolation_arcsec: f64,
    /// From this acquisition frame on, an error within `hold_factor` times the convergence
    /// limits is close enough for guiding (tracking drift can hold it at the limit).
    pub hold_after_frames: usize,
    /// See `hold_after_frames`.
    pub hold_factor: f64,
    /// Within this many times the convergence limits, the next acquisition frame is longer
    /// (`final_exposure_factor`).
    pub close_factor: f64,
    /// Grid step of the sparse-field search (arcsec).
    pub sparse_grid_arcsec: f64,
    /// Largest rotation the drift integral may add (deg).
    pub drift_integral_limit_rot_deg: f64,
    /// Correction gate: a measured error beyond `gate_search_factor` x `guide_search_arcsec` is
    /// not sent (a misidentification or a jump)...
    pub gate_search_factor: f64,
    /// ... nor a rotation beyond this (deg).
    pub gate_rot_deg: f64,
    /// Rotation is measured from this many stars on.
    pub rotation_min_stars: usize,
    /// Sigma clipping of the per-frame rigid fit.
    pub rotation_clip_sigma: f64,
    /// A guide region is at least this many FWHM in radius (a cut profile pulls the centroid).
    pub roi_min_fwhm: f64,
    /// A catalogue neighbour inside a star's region brighter than its magnitude + this blends it.
    pub blend_delta_mag: f64,
    /// A centroid within this many FWHM of its region's rim is a neighbour's wing: not used.
    pub rim_fwhm: f64,
    /// With this many stars or more, a star whose flux ratio to its catalogue magnitude is out
    /// of `flux_ratio_range` times the frame's median is not the star looked for.
    pub flux_check_min_stars: usize,
    /// See `flux_check_min_stars`.
    pub flux_ratio_range: (f64, f64),
}

/// When a move may end acquisition unconfirmed: the frame matched at least `min_stars`, its
/// rotation is known to a tenth of the convergence limit, and the error it predicts after the
/// move, the fit's own uncertainty at the LIFU centre (the residual rms over root n, and the
/// rotation's sigma over the lever arm from the AG detector to the centre) combined with the
/// telescope's offset accuracy (per axis `offset_sigma_fraction` x size + `offset_sigma_arcsec`,
/// times root 2 for both axes), is below the convergence limit. The guide loop's first frames
/// then see what is left, as a confirmation frame would, and correct it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HandoverAfterMove {
    /// Matched stars at least.
    pub min_stars: usize,
    /// The telescope's offset accuracy per axis as a fraction of the offset.
    pub offset_sigma_fraction: f64,
    /// ... plus this (arcsec).
    pub offset_sigma_arcsec: f64,
}

impl HandoverAfterMove {
    /// The improved AG's: ten stars, the WHT's assumed offset accuracy.
    pub const WHT: HandoverAfterMove = HandoverAfterMove {
        min_stars: 10,
        offset_sigma_fraction: OFFSET_SIGMA_FRACTION,
        offset_sigma_arcsec: OFFSET_SIGMA_ARCSEC,
    };
}

/// The improved AG's first acquisition exposure: 5 s where the catalogue expects 25 stars or
/// more (G <= 20) on the detector, enough to match blind; sparser fields start at 10 s.
pub const SHORT_FIRST_EXPOSURE: (usize, f64) = (25, 5.0);

/// The WHT's offset accuracy the AG assumes by default, per axis: this fraction of the offset...
/// ILLUSTRATIVE (no measurement at hand), and on the safe side of the twin's telescope
/// (`ag_sim::twin::OFFSET_ERROR`, 0.2 % + 0.02 arcsec, bounded by Table 2).
pub const OFFSET_SIGMA_FRACTION: f64 = 0.005;
/// ... plus this (arcsec). ILLUSTRATIVE.
pub const OFFSET_SIGMA_ARCSEC: f64 = 0.05;

impl LifuConfig {
    /// Defaults for the profile.
    pub fn new(profile: &InstrumentProfile) -> Self {
        LifuConfig {
            solve: SolveConfig::lifu(profile),
            acq_exposure_s: 10.0,
            short_first_exposure: Some(SHORT_FIRST_EXPOSURE),
            max_acq_exposure_s: 120.0,
            cloud_wait_s: 900.0,
            exposure_reset_stars: 10,
            lengthen_when_ambiguous: true,
            count_unmatched_frames: false,
            drift_lead_min_arcsec: 0.3,
            drift_lead_limit_arcsec: 2.0,
            final_exposure_factor: 2.0,
            filter_acquisition_pa: true,
            pa_at_actual_pointing: true,
            handover_after_move: Some(HandoverAfterMove::WHT),
            max_iterations: 8,
            converge_arcsec: 0.25,
            converge_rot_deg: 0.02,
            max_offset_arcsec: 120.0,
            encoder_fault_deg: 1.0,
            rotator: true,
            guide_exposure_s: 5.0,
            frame_overhead_s: 0.5,
            guide_algorithm: GuideAlgorithmKind::MultiStarKalman,
            guide_positions: GuidePositions::PerFrame,
            max_rate_arcsec_per_s: None,
            tcs_gain: 0.3,
            rotation_process_deg2_per_s: 1e-8,
            rotation_max_sigma_deg: 0.1,
            rotation_enable_sigma_deg: 0.01,
            rotation_systematic_arcsec: 0.01,
            drift_gain: 0.05,
            drift_integral_limit_arcsec: 1.0,
            guide_search_arcsec: 2.5,
            max_lost_frames: 6,
            sparse_min_stars: 3,
            sparse_mag_limit: 20.0,
            sparse_search_arcsec: 180.0,
            max_guide_stars: 40,
            guide_mag_limit: 20.0,
            guide_star_margin_px: 40.0,
            guide_bright_limits: (12.5, 11.0),
            guide_isolation_arcsec: 5.0,
            hold_after_frames: 4,
            hold_factor: 2.0,
            close_factor: 4.0,
            sparse_grid_arcsec: 20.0,
            drift_integral_limit_rot_deg: 0.05,
            gate_search_factor: 4.0,
            gate_rot_deg: 0.2,
            rotation_min_stars: 3,
            rotation_clip_sigma: 3.0,
            roi_min_fwhm: 1.5,
            blend_delta_mag: 3.0,
            rim_fwhm: 0.5,
            flux_check_min_stars: 5,
            flux_ratio_range: (0.25, 4.0),
        }
    }
}

impl LifuConfig {
    /// Set the choices of a preset: the guide algorithm and positions, the drift integral, and
    /// how long acquisition persists through cloud (the rest of the configuration is kept).
    pub fn apply(&mut self, preset: Strategy) {
        match preset {
            Strategy::Baseline => {
                self.guide_algorithm = GuideAlgorithmKind::GuideStarXy;
                self.guide_positions = GuidePositions::PerExposure;
                self.drift_gain = 0.0;
                self.short_first_exposure = None;
                self.max_acq_exposure_s = 40.0;
                self.cloud_wait_s = 0.0;
                self.exposure_reset_stars = 0;
                self.lengthen_when_ambiguous = false;
                self.count_unmatched_frames = true;
                self.drift_lead_min_arcsec = 0.0;
                self.handover_after_move = None;
                self.filter_acquisition_pa = false;
                self.pa_at_actual_pointing = false;
                // The paper's AG exposes alike until done ("additional acquisition steps are
                // simply performed until all errors fall below their limits"); the hold, which
                // it does not describe, only from the fifth frame.
                self.final_exposure_factor = 1.0;
                self.hold_after_frames = 5;
                // Its limits are the paper's numbers for the target's placement (section 2.2.1):
                // "within 0.3 arcsec", for which "the error in rotation must not exceed ~0.01 deg".
                self.converge_arcsec = 0.3;
                self.converge_rot_deg = 0.01;
            }
            Strategy::Improved => {
                self.guide_algorithm = GuideAlgorithmKind::MultiStarKalman;
                self.guide_positions = GuidePositions::PerFrame;
                self.drift_gain = 0.05;
                self.short_first_exposure = Some(SHORT_FIRST_EXPOSURE);
                self.max_acq_exposure_s = 120.0;
                self.cloud_wait_s = 900.0;
                self.exposure_reset_stars = 10;
                self.lengthen_when_ambiguous = true;
                self.count_unmatched_frames = false;
                self.drift_lead_min_arcsec = 0.3;
                self.handover_after_move = Some(HandoverAfterMove::WHT);
                self.filter_acquisition_pa = true;
                self.pa_at_actual_pointing = true;
                self.final_exposure_factor = 2.0;
                self.hold_after_frames = 4;
                self.converge_arcsec = 0.25;
                self.converge_rot_deg = 0.02;
            }
        }
    }
}

/// What to observe.
#[derive(Debug, Clone, PartialEq)]
pub struct ObPlan {
    /// OB identifier (telemetry).
    pub ob_id: u64,
    /// Field (FLDRA, FLDDEC, sky PA): the target is at the field centre.
    pub field: Pointing,
    /// Guide star, or the AG's choice.
    pub guide_star: Option<i64>,
    /// Science exposures.
    pub exposures: u32,
    /// Science exposure time (s).
    pub exposure_s: f64,
    /// Readout gap between science exposures (s); guiding continues.
    pub readout_s: f64,
    /// Dither pattern: the field of exposure k is FLDRA/FLDDEC moved by `dithers[k - 1]`
    /// (arcsec East and North in the tangent plane); empty for no dithers.
    pub dithers: Vec<(f64, f64)>,
    /// A non-sidereal target's ephemeris (FLDRA/FLDDEC against time); `None` for a fixed one.
    pub ephemeris: Option<Ephemeris>,
}

/// An ephemeris table: (UTC, RA deg, Dec deg), in time order; linear interpolation between
/// rows, linear extrapolation from the two nearest rows outside them.
#[derive(Debug, Clone, PartialEq)]
pub struct Ephemeris {
    rows: Vec<(f64, f64, f64)>,
}

impl Ephemeris {
    /// A table from rows (time, RA, Dec). Needs two rows or more, in increasing time.
    pub fn new(rows: &[(ag_astrometry::UtcTime, f64, f64)]) -> Result<Self> {
        let mut out = Vec::with_capacity(rows.len());
        for (t, ra, dec) in rows {
            let (a, b) = t.jd();
            if !(ra.is_finite() && dec.is_finite() && (-90.0..=90.0).contains(dec)) {
                bail!("ephemeris row at {}: ({ra}, {dec}) is not a sky position", t.to_iso());
            }
            out.push(((a - 2_451_545.0) * 86400.0 + b * 86400.0, *ra, *dec));
        }
        if out.len() < 2 || out.windows(2).any(|w| w[1].0 <= w[0].0) {
            bail!("an ephemeris needs two or more rows in increasing time");
        }
        Ok(Ephemeris { rows: out })
    }

    /// A target moving uniformly from (ra, dec) at `t0` at the given rates (arcsec/s; RA rate
    /// on the sky, i.e. times cos Dec), over `hours`.
    pub fn uniform(
        t0: &ag_astrometry::UtcTime,
        ra: f64,
        dec: f64,
        rate_ra: f64,
        rate_dec: f64,
        hours: f64,
    ) -> Result<Self> {
        let n = (hours * 6.0).ceil().max(1.0) as usize;
        let mut rows = Vec::new();
        for k in 0..=n {
            let dt = k as f64 * 600.0;
            let d = dec + rate_dec * dt / 3600.0;
            rows.push((t0.plus_seconds(dt)?, ra + rate_ra * dt / 3600.0 / d.to_radians().cos(), d));
        }
        Ephemeris::new(&rows)
    }

    /// FLDRA/FLDDEC at `t`.
    pub fn at(&self, t: &ag_astrometry::UtcTime) -> Option<(f64, f64)> {
        let (a, b) = t.jd();
        let x = (a - 2_451_545.0) * 86400.0 + b * 86400.0;
        let k = self.rows.partition_point(|r| r.0 <= x).clamp(1, self.rows.len() - 1);
        let (p, q) = (self.rows[k - 1], self.rows[k]);
        let f = (x - p.0) / (q.0 - p.0);
        Some((p.1 + (q.1 - p.1) * f, p.2 + (q.2 - p.2) * f))
    }
}

/// `field` moved by (dx, dy) arcsec in its tangent plane (gnomonic): [`Pointing::offset_by`].
pub fn dithered(field: &Pointing, dx_arcsec: f64, dy_arcsec: f64) -> Pointing {
    field.offset_by(dx_arcsec, dy_arcsec)
}

/// How acquisition ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AcquisitionResult {
    /// Converged.
    pub success: bool,
    /// Acquisition frames taken; without `count_unmatched_frames`, only those that matched
    /// (moved the telescope).
    pub iterations: usize,
    /// From the first exposure to convergence (s).
    pub duration_s: f64,
    /// Why it failed ("" on success).
    pub failure: String,
    /// Warnings (encoder fault, clouds, sparse field).
    pub warnings: Vec<String>,
    /// Last measured pointing error (arcsec, East/North) and PA error (deg).
    pub last_error: Option<(f64, f64, f64)>,
    /// Whether the AG handed over after its last move without a frame to confirm it
    /// (`LifuConfig::handover_after_move`, or the blind return from a sparse field's offset):
    /// `last_error` is then the error that move corrected (for the return, the offset field's).
    #[serde(default)]
    pub handed_over_after_move: bool,
    /// The first frame's context and solution (for the finding chart).
    #[serde(skip)]
    pub first: Option<(FrameContext, Solution)>,
}

/// How guiding went.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GuidingResult {
    /// Guide frames.
    pub n_frames: usize,
    /// Frames without a usable measurement.
    pub n_lost: usize,
    /// Why guiding stopped early ("" if it completed).
    pub failure: String,
    /// The guide star.
    pub guide_star: i64,
    /// What went wrong and was ridden through (device faults, cloud, refused corrections).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

/// Everything the guider prepared for an OB.
#[derive(Debug, Clone, Default)]
pub(super) struct Prepared {
    pub(super) refs: Vec<RefStar>,
    pub(super) guide: usize,
}

/// The LIFU autoguider. It implements [`ModeLogic`], so an [`Engine`] runs its OBs; `run_ob`
/// does so to the end against devices.
pub struct LifuGuider<'a> {
    pub(super) profile: &'a InstrumentProfile,
    /// Settings.
    pub config: LifuConfig,
    pub(super) solver: Solver,
    pub(super) frame: u32,
    pub(super) plan: Option<ObPlan>,
    pub(super) prepared: Prepared,
    pub(super) acq: super::acquire::Acquisition,
    /// The field's astrometry when the catalogue was asked for.
    query_fa: Option<FrameAstrometry>,
    pub(super) guide: Option<super::guide::GuideState>,
    /// The last frame's detail, for a display.
    pub(super) detail: Option<crate::engine::FrameDetail>,
}

impl<'a> LifuGuider<'a> {
    /// A guider for the profile's LIFU.
    pub fn new(profile: &'a InstrumentProfile, config: LifuConfig) -> Self {
        let solver = Solver::new(config.solve.clone());
        LifuGuider {
            profile,
            config,
            solver,
            frame: 0,
            plan: None,
            prepared: Prepared::default(),
            acq: Default::default(),
            query_fa: None,
            guide: None,
            detail: None,
        }
    }

    pub(super) fn conditions(&self, tcs: &dyn Tcs) -> Result<(ObservingConditions, Pointing)> {
        let s = tcs.state().context("reading the TCS state")?;
        let c = ObservingConditions {
            utc: s.utc,
            site: self.profile.site(),
            eop: tcs.earth_orientation(),
            weather: tcs.weather(),
        };
        Ok((c, s.field))
    }

    /// The field's expected astrometry now and the catalogue query that covers the detector.
    fn catalogue_query(&self, tcs: &dyn Tcs) -> Result<(FrameAstrometry, ConeQuery)> {
        let (cond, field) = self.conditions(tcs)?;
        let geometry = self.profile.lifu.plate_geometry(&self.profile.optics);
        let fa = FrameAstrometry::new(&cond, &field, &geometry).context("astrometry of the field")?;
        let q = reference_cone(
            self.profile,
            &fa,
            self.config.solve.mag_range.1,
            self.config.max_offset_arcsec + self.config.sparse_search_arcsec,
        );
        Ok((fa, q))
    }

    /// Catalogue stars around the detector, prepared for tonight, and the guide star.
    fn prepare_from(&self, fa: &FrameAstrometry, stars: &[GaiaStar], guide_star: Option<i64>) -> Result<Prepared> {
        let refs = prepare_reference_stars(fa, stars);
        let guide = match guide_star {
            Some(id) => refs
                .iter()
                .position(|r| r.source_id == id)
                .ok_or_else(|| invalid!("guide star {id} is not in the catalogue around the AG detector"))?,
            None => self.choose_guide_star(fa, &refs).ok_or_else(|| {
                invalid!(
                    "no guide star: no catalogue star with G <= {} falls on the AG detector",
                    self.config.guide_mag_limit
                )
            })?,
        };
        Ok(Prepared { refs, guide })
    }

    /// The detector's light-sensitive region [x0, y0, x1, y1) (the detection region), for a
    /// display.
    pub(super) fn valid_region(&self) -> Option<[f64; 4]> {
        self.config.solve.detect.region.map(|[x0, x1, y0, y1]| [x0 as f64, y0 as f64, x1 as f64, y1 as f64])
    }

    pub(super) fn on_detector(&self, p: PixelXY) -> bool {
        let det = &self.profile.lifu.detector;
        let m = self.config.guide_star_margin_px;
        p.x > m && p.y > m && p.x < det.nx as f64 - m && p.y < det.ny as f64 - m
    }

    /// The brightest star on the detector (`guide_star_margin_px` from the edges) fainter than
    /// `guide_bright_limits.0` (brighter ones saturate in good seeing), without a neighbour
    /// within `guide_isolation_arcsec` brighter than itself + 2.5 mag; failing that, the same
    /// down from `guide_bright_limits.1`.
    fn choose_guide_star(&self, fa: &FrameAstrometry, refs: &[RefStar]) -> Option<usize> {
        let (a, b) = self.config.guide_bright_limits;
        self.choose_guide_star_from(fa, refs, a).or_else(|| self.choose_guide_star_from(fa, refs, b))
    }

    fn choose_guide_star_from(&self, fa: &FrameAstrometry, refs: &[RefStar], g_min: f64) -> Option<usize> {
        let det = &self.profile.lifu.detector;
        let placed: Vec<(usize, PixelXY)> =
            refs.iter().enumerate().filter_map(|(i, r)| Some((i, det.pixel(fa.plate(&r.prepared)?)))).collect();
        placed
            .iter()
            .filter(|(i, p)| {
                let g = refs[*i].g_mag;
                g >= g_min
                    && g <= self.config.guide_mag_limit
                    && self.on_detector(*p)
                    && self.isolated((*i, *p), &placed, refs)
            })
            .min_by(|a, b| refs[a.0].g_mag.total_cmp(&refs[b.0].g_mag))
            .map(|(i, _)| *i)
    }

    /// Whether star `i` at detector pixel `p` has no neighbour among `placed` (reference index,
    /// detector pixel) within `guide_isolation_arcsec` brighter than itself + 2.5 mag: a guide
    /// star's box would take such a neighbour for it.
    fn isolated(&self, (i, p): (usize, PixelXY), placed: &[(usize, PixelXY)], refs: &[RefStar]) -> bool {
        let scale = self.profile.lifu.pixel_scale_arcsec;
        let g = refs[i].g_mag;
        !placed.iter().any(|(j, q)| {
            *j != i
                && refs[*j].g_mag < g + 2.5
                && (q.x - p.x).hypot(q.y - p.y) * scale < self.config.guide_isolation_arcsec
        })
    }

    /// The catalogue star on the detector closest to magnitude `g` (for choosing a guide star
    /// of a given brightness), isolated as the AG's own choice is ([`Self::isolated`]), or `None`
    /// if none is within 1 mag. Without the isolation, 67 of the paper run's 592 LIFU OBs had
    /// a guide star that fails it; seed 77's was a binary's companion 2 arcsec from its primary,
    /// 1.5 mag brighter, which the baseline's box took for it: the star was lost in every frame.
    pub fn star_near_magnitude(&self, tcs: &dyn Tcs, catalogue: &dyn CatalogueSource, g: f64) -> Result<Option<i64>> {
        let (fa, q) = self.catalogue_query(tcs)?;
        let stars = catalogue
            .cone(q.ra_deg, q.dec_deg, q.radius_deg, Some(q.g_max))
            .with_context(|| format!("catalogue {}", catalogue.name()))?;
        let prepared = self.prepare_from(&fa, &stars, None)?;
        let (cond, field) = self.conditions(tcs)?;
        let fa = FrameAstrometry::new(&cond, &field, &self.profile.lifu.plate_geometry(&self.profile.optics))?;
        let det = &self.profile.lifu.detector;
        let refs = &prepared.refs;
        let placed: Vec<(usize, PixelXY)> =
            refs.iter().enumerate().filter_map(|(i, r)| Some((i, det.pixel(fa.plate(&r.prepared)?)))).collect();
        Ok(placed
            .iter()
            .filter(|&&(i, p)| {
                self.on_detector(p) && (refs[i].g_mag - g).abs() < 1.0 && self.isolated((i, p), &placed, refs)
            })
            .min_by(|a, b| (refs[a.0].g_mag - g).abs().total_cmp(&(refs[b.0].g_mag - g).abs()))
            .map(|&(i, _)| refs[i].source_id))
    }

    /// The frame's observing context from its header (and the frame counter moved on).
    pub(super) fn context_of(&mut self, frame: &ag_devices::Frame) -> Result<FrameContext> {
        self.frame += 1;
        frame_context(&header_of(frame), self.profile, &format!("AG frame {}", self.frame))
    }

    pub(super) fn plan(&self) -> &ObPlan {
        self.plan.as_ref().expect("an OB is loaded (LifuGuider::engine)")
    }

    /// Load an OB (forgetting the last one's state); the science exposures to guide through.
    fn load(&mut self, plan: &ObPlan) -> GuidePlan {
        self.plan = Some(plan.clone());
        self.prepared = Prepared::default();
        self.acq = Default::default();
        self.guide = None;
        GuidePlan {
            field: plan.field,
            exposures: plan.exposures,
            exposure_s: plan.exposure_s,
            readout_s: plan.readout_s,
            dithers: plan.dithers.clone(),
        }
    }

    /// An engine for this OB (guiding starts by itself once acquired when `auto_guide`).
    pub fn engine(&mut self, plan: &ObPlan, auto_guide: bool) -> Engine<&mut Self> {
        let guide_plan = self.load(plan);
        Engine::new(self, guide_plan, auto_guide)
    }

    /// An engine that owns the guider (for a service whose guide thread keeps it).
    pub fn into_engine(mut self, plan: &ObPlan, auto_guide: bool) -> Engine<Self> {
        let guide_plan = self.load(plan);
        Engine::new(self, guide_plan, auto_guide)
    }

    /// Run a whole OB: prepare, acquire, guide through the exposures. `record` receives every
    /// telemetry row (with the TCS, so a simulator can add its truth).
    pub fn run_ob(
        &mut self,
        tcs: &mut dyn Tcs,
        camera: &mut dyn Camera,
        clock: &dyn Clock,
        catalogue: &dyn CatalogueSource,
        plan: &ObPlan,
        record: &mut dyn FnMut(TelemetryRow, &dyn Tcs),
    ) -> Result<(AcquisitionResult, Option<GuidingResult>)> {
        let mut engine = self.engine(plan, true);
        let out = drive(&mut engine, tcs, camera, clock, Some(catalogue), record)?;
        Ok((out.acquisition, out.guiding))
    }

    pub(super) fn row(&self, exposure: u32, phase: Phase, ctx: &FrameContext, status: &str) -> TelemetryRow {
        let mut r = TelemetryRow::blank(self.plan().ob_id, Mode::Lifu, phase);
        r.exposure = exposure;
        r.frame = self.frame;
        r.time_utc = ctx.conditions.utc.to_iso();
        r.status = status.parse().unwrap_or_default();
        r.zd_deg = ctx.zd_deg;
        r.rotator_deg = ctx.rotator_deg;
        r.wind_m_s = ctx.wind_m_s;
        r
    }
}

impl ModeLogic for LifuGuider<'_> {
    fn warnings(&self) -> &[String] {
        &self.acq.log.warnings
    }
    fn take_detail(&mut self) -> Option<crate::engine::FrameDetail> {
        self.detail.take()
    }
    fn prepare(&mut self, tcs: &dyn Tcs) -> Result<Option<ConeQuery>> {
        let (fa, q) = self.catalogue_query(tcs)?;
        self.query_fa = Some(fa);
        Ok(Some(q))
    }

    fn catalogue(&mut self, stars: Vec<GaiaStar>, _tcs: &dyn Tcs) -> Result<()> {
        // The stars are prepared for the epoch of the field as it was when they were asked for.
        let fa = self.query_fa.take().ok_or_else(|| invalid!("a catalogue answer came before the query"))?;
        let guide_star = self.plan().guide_star;
        self.prepared = self.prepare_from(&fa, &stars, guide_star)?;
        Ok(())
    }

    fn acquisition(&mut self, input: AcqInput, tcs: &dyn Tcs) -> (Vec<TelemetryRow>, AcqStep) {
        match input {
            AcqInput::Start => (Vec::new(), self.acquisition_start(tcs)),
            AcqInput::Frame(Ok(f)) => self.acquisition_frame(f, tcs),
            AcqInput::Frame(Err(e)) => (Vec::new(), self.fail(format!("camera: {e}"), tcs)),
            AcqInput::Moved(r) => self.acquisition_moved(r, tcs),
            AcqInput::Cancelled(why) => self.acquisition_cancelled(why, tcs),
        }
    }

    fn guide_start(&mut self, tcs: &dyn Tcs) -> Result<()> {
        self.start_guiding(tcs);
        Ok(())
    }

    fn exposure_start(&mut self, tcs: &dyn Tcs) -> Result<()> {
        self.start_exposure(tcs)
    }

    fn field_for_next_frame(&mut self, tcs: &dyn Tcs, exposure_s: f64) -> Result<Option<Pointing>> {
        // A moving target: FLDRA/FLDDEC follow the ephemeris at the coming frame's
        // mid-exposure; the TCS moves with them (it tracks the target, not the sky).
        let Some(eph) = &self.plan().ephemeris else { return Ok(None) };
        let t_mid = tcs.time().plus_seconds(exposure_s / 2.0)?;
        let Some((ra, dec)) = eph.at(&t_mid) else { return Ok(None) };
        let here = tcs.state().context("reading the TCS state")?.field;
        Ok(Some(Pointing { ra_deg: ra, dec_deg: dec, sky_pa_deg: here.sky_pa_deg }))
    }

    fn guide_frame(&mut self, frame: ag_devices::Frame, exposure: u32) -> Result<GuideFrame> {
        self.measure_guide_frame(frame, exposure)
    }

    fn dithered(&mut self) {
        if let Some(g) = self.guide.as_mut() {
            g.dithered();
        }
    }

    fn guide_exposure_s(&self) -> f64 {
        self.guide.as_ref().map_or(self.config.guide_exposure_s, |g| g.c.guide_exposure_s)
    }

    fn set_exposure(&mut self, phase: Phase, seconds: f64) {
        match phase {
            Phase::Acquisition => {
                // The operator's choice holds for the coming frame too.
                self.config.acq_exposure_s = seconds;
                self.acq.exposure = seconds;
                self.acq.t_exp = seconds;
            }
            Phase::Guiding => {
                self.config.guide_exposure_s = seconds;
                if let Some(g) = self.guide.as_mut() {
                    g.c.guide_exposure_s = seconds;
                }
            }
        }
    }

    fn acquisition_exposure_s(&self) -> f64 {
        self.acq.t_exp
    }

    fn frame_overhead_s(&self) -> f64 {
        self.config.frame_overhead_s
    }

    fn max_lost_frames(&self) -> usize {
        self.config.max_lost_frames
    }

    fn lost_message(&self, n: usize) -> String {
        format!("guide star lost for {n} consecutive frames")
    }

    fn guide_star_id(&self) -> i64 {
        self.prepared.refs.get(self.prepared.guide).map_or(0, |r| r.source_id)
    }

    fn set_guide_star(&mut self, source_id: i64) -> std::result::Result<(), String> {
        if self.prepared.refs.is_empty() {
            return match self.plan.as_mut() {
                Some(p) => {
                    p.guide_star = Some(source_id);
                    Ok(())
                }
                None => Err("no OB loaded".into()),
            };
        }
        match self.prepared.refs.iter().position(|r| r.source_id == source_id) {
            Some(i) => {
                self.prepared.guide = i;
                Ok(())
            }
            None => Err(format!("star {source_id} is not in the catalogue around the AG detector")),
        }
    }

    fn exclude_fibres(&mut self, _fibres: &[u32]) -> std::result::Result<(), String> {
        Err("the LIFU AG has no fibres".into())
    }
}
