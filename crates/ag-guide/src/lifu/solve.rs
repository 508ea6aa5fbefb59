//! One LIFU AG frame: detect, convert to plate coordinates, match against the expected plate
//! positions of the catalogue stars, solve (x, y, rotation), and express the result both as the
//! contract's plate transform and as a telescope correction.
//!
//! Conventions (issue 6 contract): measured plate position = R(drot) expected plate position +
//! (tx, ty), rotation counter-clockwise about the plate origin; dx/dy are tx/ty in arcsec at the
//! focal-plane scale. The telescope correction is derived at the target: the central LIFU fibre
//! (on the optical axis) is where the target should be; the fitted transform says where it is;
//! the standard coordinates of that place (expected astrometry) give the pointing error on the
//! sky, East and North. Because the sky-PA direction on the plate depends on the optics' flips,
//! the sign between plate rotation and PA is measured from the astrometry, not assumed.

use std::time::Instant;

use ag_astrometry::{FrameAstrometry, InstrumentProfile, PixelXY, PlateXY, Pointing, PreparedStar, ARCSEC_PER_RAD};
use ag_catalog::CatalogueSource;
use ag_imaging::{DetectConfig, Detection, Detector, Source};
use ag_match::{fit_rigid, MatchConfig, MatchStatus, Matcher, Point, PointPair, RigidConfig, RigidFit};
use serde::Serialize;

use crate::context::FrameContext;
use crate::seeing::seeing_estimate;

/// A reference star, prepared (space motion applied) for the night.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefStar {
    /// Gaia source id.
    pub source_id: i64,
    /// G magnitude.
    pub g_mag: f64,
    /// Astrometric place at the epoch of the observation.
    pub prepared: PreparedStar,
}

/// Settings of the frame solver.
#[derive(Debug, Clone, PartialEq)]
pub struct SolveConfig {
    /// Detection settings (the FWHM is the expected seeing in pixels).
    pub detect: DetectConfig,
    /// Matcher settings, in arcsec.
    pub matching: MatchConfig,
    /// Reference stars used: G range.
    pub mag_range: (f64, f64),
    /// At most this many reference stars (the brightest).
    pub max_reference: usize,
    /// Reference stars predicted up to this far outside the detector are kept (px).
    pub margin_px: f64,
    /// G magnitude giving 1 e- per second on the AG detector (for the transparency estimate).
    /// ILLUSTRATIVE until calibrated on sky.
    pub zero_point_g: f64,
    /// Gain (e-/ADU) of the camera.
    pub gain: f64,
    /// The edge margin (px) for sharp images; it grows to 1.5 FWHM (see `set_fwhm_px`).
    pub base_edge_px: f64,
    /// Re-detect with the measured FWHM when it differs from the expected one by more than
    /// this fraction (0 disables): the AG follows the seeing instead of being told it.
    pub adapt_fwhm: f64,
    /// A matched solution whose free-scale fit (measured against expected pixels, rotation and
    /// scale free) departs from scale 1 by more than this fraction is refused: the catalogue,
    /// the plate scale or the identification is wrong, however small the rigid fit's rms.
    pub max_scale_error: f64,
    /// A matched solution whose chi-square per degree of freedom exceeds this is refused: its
    /// residuals are far above the errors expected (see `chi2_dof`).
    pub max_chi2_dof: f64,
    /// What the chi-square adds (in quadrature) to each star's centroid error, in arcsec: what
    /// no centroid error knows (the atmosphere's differential image motion over the field in
    /// one exposure, a few hundredths of an arcsec; catalogue and distortion errors). 0.1
    /// arcsec or 0.4 px, whichever is larger: WEAVE's 0.229 arcsec pixels give 0.1; a coarse
    /// camera whose profile models no distortion gets more (the generic imaging guider on
    /// INDI's CCD simulator, 1.07 arcsec pixels: 0.43; with 0.1, one field in twenty of its
    /// frames gave 10.6 and was refused: residuals of about 0.35 arcsec per axis, inferred from it).
    pub chi2_floor_arcsec: f64,
    /// A matched solution whose stars' fluxes scatter about their catalogue magnitudes by more
    /// than this (robust sigma, mag; six stars or more) is refused: the positions fit, but the
    /// stars are not the ones the catalogue names there (ids shuffled, another epoch's or
    /// band's catalogue).
    pub max_photometric_scatter_mag: f64,
}

impl SolveConfig {
    /// Defaults for the profile's LIFU camera (overscan excluded from the detection region).
    pub fn lifu(profile: &InstrumentProfile) -> Self {
        let det = &profile.lifu.detector;
        let os = &profile.lifu.overscan_columns;
        let x0 = os.iter().filter(|r| r[0] == 0).map(|r| r[1]).max().unwrap_or(0);
        let x1 = os.iter().filter(|r| r[1] == det.nx).map(|r| r[0]).min().unwrap_or(det.nx);
        SolveConfig {
            detect: DetectConfig {
                fwhm_px: 0.8 / profile.lifu.pixel_scale_arcsec,
                region: Some([x0, x1, 0, det.ny]),
                overscan_columns: os.clone(),
                ..DetectConfig::default()
            },
            matching: {
                // Asterisms as wide as the detector's longest side (never under the default,
                // 250 arcsec, about WEAVE's 245): a wide imaging camera's brightest stars are
                // far apart.
                let mut m = MatchConfig { tolerance: 1.0, max_shift: 40.0, ..MatchConfig::default() };
                let side = det.nx.max(det.ny) as f64 * profile.lifu.pixel_scale_arcsec;
                m.hash.max_separation = m.hash.max_separation.max(side);
                m
            },
            mag_range: (8.0, 20.5),
            max_reference: 150,
            margin_px: 20.0,
            zero_point_g: 25.0,
            gain: 1.0,
            base_edge_px: DetectConfig::default().edge_px,
            adapt_fwhm: 0.3,
            // 0.2 %: 20 times what centroids of 0.1 px allow over the detector for 6 stars,
            // 20 times the field's differential refraction; a 1 % wrong catalogue is 5 times it.
            max_scale_error: 0.002,
            max_chi2_dof: MAX_CHI2_DOF,
            chi2_floor_arcsec: (0.4 * profile.lifu.pixel_scale_arcsec).max(0.1),
            max_photometric_scatter_mag: MAX_PHOTOMETRIC_SCATTER_MAG,
        }
    }
}

impl SolveConfig {
    /// Match the detection filter to the expected seeing.
    pub fn set_fwhm_arcsec(&mut self, seeing_arcsec: f64, profile: &InstrumentProfile) {
        if seeing_arcsec.is_finite() && seeing_arcsec > 0.1 {
            self.set_fwhm_px(seeing_arcsec / profile.lifu.pixel_scale_arcsec);
        }
    }

    /// The expected FWHM in pixels; the edge margin grows with it (a star within 1.5 FWHM of
    /// the edge loses part of its profile, and its centroid moves inwards).
    pub fn set_fwhm_px(&mut self, fwhm_px: f64) {
        if fwhm_px.is_finite() && fwhm_px > 1.0 && fwhm_px < 40.0 {
            self.detect.fwhm_px = fwhm_px;
            self.detect.edge_px = self.base_edge_px.max(1.5 * fwhm_px);
        }
    }
}

/// A matched star, in the contract's JSON.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MatchRow {
    /// Gaia source id.
    pub source_id: i64,
    /// Measured pixel.
    pub x_px: f64,
    /// See `x_px`.
    pub y_px: f64,
    /// Expected pixel (telescope exactly at FLDRA/FLDDEC).
    pub expected_x_px: f64,
    /// See `expected_x_px`.
    pub expected_y_px: f64,
    /// Centroid errors (px).
    #[serde(skip)]
    pub err_px: (f64, f64),
    /// Flux (e-).
    #[serde(skip)]
    pub flux: f64,
    /// G magnitude.
    #[serde(skip)]
    pub g_mag: f64,
    /// FWHM (px).
    #[serde(skip)]
    pub fwhm_px: f64,
    /// SNR.
    #[serde(skip)]
    pub snr: f64,
}

/// The pointing error the frame shows: where the telescope points relative to FLDRA/FLDDEC.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PointingError {
    /// Displacement of the optical axis towards East (arcsec).
    pub east_arcsec: f64,
    /// Towards North (arcsec).
    pub north_arcsec: f64,
    /// Sky PA error (deg): the field is turned by this much.
    pub pa_deg: f64,
    /// 1-sigma of the PA error (deg), from the fit.
    pub pa_sigma_deg: f64,
    /// How the error's translation follows its PA when the PA is taken elsewhere (East, North
    /// arcsec per deg of PA): the fit's translation moves with its rotation as the fit's
    /// covariance says, and the target is 94 mm from the LIFU AG. (0, 0) where not computed.
    #[serde(skip)]
    pub translation_per_pa: (f64, f64),
}

impl PointingError {
    /// The error at PA `pa_deg` (known to `pa_sigma_deg`) instead of the frame's own: the
    /// translation moved along [`Self::translation_per_pa`].
    pub fn at_pa(&self, pa_deg: f64, pa_sigma_deg: f64) -> PointingError {
        let d = pa_deg - self.pa_deg;
        PointingError {
            east_arcsec: self.east_arcsec + self.translation_per_pa.0 * d,
            north_arcsec: self.north_arcsec + self.translation_per_pa.1 * d,
            pa_deg,
            pa_sigma_deg,
            ..*self
        }
    }
}

/// The result of solving one frame (the contract's JSON, plus the correction for the loop).
/// LIFU and MOS share it: `M` is the row of a matched star (`MatchRow` for LIFU, a fibre's
/// `FibreMatch` for MOS).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Solution<M = MatchRow> {
    /// "matched", "no_match", "sparse", "ambiguous", "no_stars" or "error".
    pub status: &'static str,
    /// "LIFU" or "MOS".
    pub mode: &'static str,
    /// Stars detected.
    pub n_detected: usize,
    /// Reference stars expected on the detector.
    pub n_reference: usize,
    /// Stars matched.
    pub n_matched: usize,
    /// Transform (plate mm).
    pub tx_mm: f64,
    /// See `tx_mm`.
    pub ty_mm: f64,
    /// tx in arcsec at the focal-plane scale.
    pub dx_arcsec: f64,
    /// ty in arcsec.
    pub dy_arcsec: f64,
    /// Rotation (deg, counter-clockwise about the plate origin).
    pub drot_deg: f64,
    /// Rms of the fit residuals (arcsec).
    pub rms_arcsec: f64,
    /// Matching method ("vote", "hash", "wide_vote") or "".
    pub method: &'static str,
    /// Processing time (ms).
    pub elapsed_ms: f64,
    /// What happened, in words.
    pub message: String,
    /// Matched stars.
    pub matches: Vec<M>,
    /// The pointing error on the sky (matched frames only).
    pub pointing_error: Option<PointingError>,
    /// Median FWHM of the matched stars (arcsec).
    pub fwhm_arcsec: Option<f64>,
    /// Median measured / expected flux of the matched stars.
    pub transparency: Option<f64>,
    /// Rotation variance inflation factor of the fit (large: rotation poorly determined).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rotation_vif: Option<f64>,
    /// The fit's chi-square per degree of freedom: the residuals against the centroid errors
    /// the detection states (with the floors of `centroid_sigma_px`; about 1 when the model
    /// fits; LIFU).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub chi2_dof: Option<f64>,
}

impl<M> Solution<M> {
    /// A frame that could not be solved, with the reason.
    pub fn failed_in(
        mode: &'static str,
        status: &'static str,
        message: String,
        n_detected: usize,
        n_reference: usize,
        t0: Instant,
    ) -> Self {
        Solution {
            status,
            mode,
            n_detected,
            n_reference,
            n_matched: 0,
            tx_mm: 0.0,
            ty_mm: 0.0,
            dx_arcsec: 0.0,
            dy_arcsec: 0.0,
            drot_deg: 0.0,
            rms_arcsec: 0.0,
            method: "",
            elapsed_ms: t0.elapsed().as_secs_f64() * 1e3,
            message,
            matches: Vec::new(),
            pointing_error: None,
            fwhm_arcsec: None,
            transparency: None,
            rotation_vif: None,
            chi2_dof: None,
        }
    }
}

impl Solution {
    fn failed(status: &'static str, message: String, n_detected: usize, n_reference: usize, t0: Instant) -> Self {
        Solution::failed_in("LIFU", status, message, n_detected, n_reference, t0)
    }
}

/// The pixels of a frame and its exposure time.
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    /// Pixels, row-major.
    pub data: &'a [f32],
    /// Columns.
    pub nx: usize,
    /// Rows.
    pub ny: usize,
    /// Exposure time (s).
    pub exposure_s: f64,
}

/// A reference star expected on (or near) the detector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Expected {
    /// Index into the reference list.
    pub index: usize,
    /// Expected plate position.
    pub plate: PlateXY,
    /// Expected pixel.
    pub pixel: PixelXY,
}

/// Expected positions of `refs` for a frame, brightest first, limited as `config` says.
pub fn expected_positions(
    profile: &InstrumentProfile,
    fa: &FrameAstrometry,
    refs: &[RefStar],
    config: &SolveConfig,
) -> Vec<Expected> {
    let det = &profile.lifu.detector;
    let m = config.margin_px;
    let mut out: Vec<Expected> = refs
        .iter()
        .enumerate()
        .filter(|(_, r)| r.g_mag >= config.mag_range.0 && r.g_mag <= config.mag_range.1)
        .filter_map(|(index, r)| {
            let plate = fa.plate(&r.prepared)?;
            let pixel = det.pixel(plate);
            (pixel.x > -m && pixel.y > -m && pixel.x < det.nx as f64 + m && pixel.y < det.ny as f64 + m)
                .then_some(Expected { index, plate, pixel })
        })
        .collect();
    out.sort_by(|a, b| refs[a.index].g_mag.total_cmp(&refs[b.index].g_mag));
    out.truncate(config.max_reference);
    out
}

/// Why nothing can be matched when no catalogue star falls on the detector: where the
/// off-axis LIFU AG detector looks and how far the catalogue must reach, so that a user whose
/// catalogue covers only the field centre knows what to fetch.
fn no_reference_message(profile: &InstrumentProfile, fa: &FrameAstrometry, field: &Pointing) -> String {
    let q = reference_cone(profile, fa, 0.0, 0.0);
    let off = ag_catalog::separation_deg(field.ra_deg, field.dec_deg, q.ra_deg, q.dec_deg);
    format!(
        "no catalogue star is expected on the detector: nothing to match. The LIFU AG detector looks at \
         RA {:.4}, Dec {:+.4} deg, {off:.2} deg from the field centre; the catalogue must cover {:.3} deg \
         about that point ({:.2} deg about the field centre) to the solver's magnitude limit",
        q.ra_deg,
        q.dec_deg,
        q.radius_deg,
        off + q.radius_deg
    )
}

/// The cone that holds the catalogue stars that can fall on the LIFU AG detector: about the
/// detector's sky position (expected astrometry `fa`) reaching `margin_arcsec` beyond its
/// corners, brighter than `g_max`.
pub fn reference_cone(
    profile: &InstrumentProfile,
    fa: &FrameAstrometry,
    g_max: f64,
    margin_arcsec: f64,
) -> crate::engine::ConeQuery {
    let det = &profile.lifu.detector;
    let centre = det.plate(PixelXY { x: (det.nx as f64 - 1.0) / 2.0, y: (det.ny as f64 - 1.0) / 2.0 });
    let (ra, dec) = fa.icrs_of_plate(&centre);
    let half_diag = (det.nx as f64).hypot(det.ny as f64) / 2.0 * profile.lifu.pixel_scale_arcsec;
    let radius = (half_diag + margin_arcsec) / 3600.0;
    crate::engine::ConeQuery { ra_deg: ra.to_degrees(), dec_deg: dec.to_degrees(), radius_deg: radius, g_max }
}

/// Catalogue stars prepared (space motion) for the epoch of `fa`.
pub fn prepare_reference_stars(fa: &FrameAstrometry, stars: &[ag_catalog::GaiaStar]) -> Vec<RefStar> {
    let tt = fa.sky().tt();
    stars
        .iter()
        .filter_map(|s| {
            Some(RefStar {
                source_id: s.source_id,
                g_mag: s.g_mag,
                prepared: PreparedStar::propagate(&s.star, tt).ok()?,
            })
        })
        .collect()
}

/// Catalogue stars that can fall on the LIFU AG detector ([`reference_cone`]), prepared for
/// the epoch of `fa`.
pub fn reference_stars(
    profile: &InstrumentProfile,
    fa: &FrameAstrometry,
    catalogue: &dyn CatalogueSource,
    g_max: f64,
    margin_arcsec: f64,
) -> crate::Result<Vec<RefStar>> {
    use crate::error::Context;
    let q = reference_cone(profile, fa, g_max, margin_arcsec);
    let stars = catalogue
        .cone(q.ra_deg, q.dec_deg, q.radius_deg, Some(q.g_max))
        .with_context(|| format!("catalogue {}", catalogue.name()))?;
    Ok(prepare_reference_stars(fa, &stars))
}

/// The sign s with which a sky-PA change of +d turns the plate image by s x d (counter-clockwise
/// positive), measured from the astrometry.
pub fn pa_rotation_sign(fa: &FrameAstrometry, pointing: &Pointing, geometry: &ag_astrometry::PlateGeometry) -> f64 {
    let turned = Pointing { sky_pa_deg: pointing.sky_pa_deg + 0.01, ..*pointing };
    let Ok(fb) = FrameAstrometry::with_sky(fa.sky().clone(), &turned, geometry) else { return 1.0 };
    // A point 0.1 deg North of the centre, on both plates, seen from the axis.
    let s = ag_astrometry::Standard { xi: 0.0, eta: 0.1f64.to_radians() };
    let axis = fa.plate_of_standard(&ag_astrometry::Standard { xi: 0.0, eta: 0.0 });
    let (a, b) = (fa.plate_of_standard(&s), fb.plate_of_standard(&s));
    let ang = |p: PlateXY| (p.y_mm - axis.y_mm).atan2(p.x_mm - axis.x_mm);
    let d = ang(b) - ang(a);
    if d.sin() >= 0.0 {
        1.0
    } else {
        -1.0
    }
}

/// The frame solver (keeps the detector's buffers between frames).
#[derive(Debug, Clone)]
pub struct Solver {
    /// Settings.
    pub config: SolveConfig,
    detector: Detector,
    /// What the last frame showed: every detection (px) and every catalogue star expected on
    /// the detector (source id, px), for a display.
    pub seen: Option<Seen>,
}

/// What a solved frame showed, beyond its matches.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Seen {
    /// Detections (x, y px).
    pub detected: Vec<(f64, f64)>,
    /// Catalogue stars expected on the detector (source id, x, y px).
    pub expected: Vec<(i64, f64, f64)>,
}

/// Usable for matching: not saturated, not on a bad column, not a hot pixel, fit converged.
pub fn usable(s: &Source) -> bool {
    star_like(s) && s.flags & 32 == 0
}

/// A detection that may be a star whatever its profile fit gave: not saturated, not on bad
/// pixels, not sharp (a hot pixel or a cosmic ray).
fn star_like(s: &Source) -> bool {
    s.flags & (1 | 4 | 16) == 0
}

impl Solver {
    /// A solver with these settings.
    pub fn new(config: SolveConfig) -> Self {
        let detector = Detector::new(config.detect.clone());
        Solver { config, detector, seen: None }
    }

    /// Set the expected FWHM (px) of the matched filter (and the edge margin with it).
    pub fn set_fwhm_px(&mut self, fwhm: f64) {
        if fwhm.is_finite() && fwhm > 1.0 && fwhm < 40.0 {
            self.config.set_fwhm_px(fwhm);
            self.detector = Detector::new(self.config.detect.clone());
        }
    }

    /// The FWHM (px) the detection filter now expects.
    pub fn fwhm_px(&self) -> f64 {
        self.config.detect.fwhm_px
    }

    /// Detect the stars of a frame.
    pub fn detect(&mut self, data: &[f32], nx: usize, ny: usize) -> Detection {
        self.detector.detect(data, nx, ny, None)
    }

    /// Detect, following the seeing: a filter much narrower or wider than the stars finds them
    /// worse, and the edge margin must grow with the images; when the stars' median FWHM differs
    /// from the filter's by more than `adapt_fwhm`, the frame is detected again with theirs.
    fn detect_following_seeing(&mut self, data: &[f32], nx: usize, ny: usize) -> Detection {
        let mut detection = self.detect(data, nx, ny);
        if self.config.adapt_fwhm > 0.0 {
            let bright = |s: &&Source| s.snr >= 10.0 && s.flags & 2 == 0 && s.fwhm.is_finite();
            let mut widths: Vec<f64> =
                detection.sources.iter().filter(|s| usable(s)).filter(bright).map(|s| s.fwhm).collect();
            // A filter far from the stars' width fails their fits, and then no usable star is
            // left to say so (seen in a campaign after cloud in 2-arcsec seeing: 90 sources, 1
            // usable; a rendered frame in that seeing: 1-3 usable at a 3.5 px filter, 17-26 at
            // 8.7). Then the widths of the failed fits that are not hot pixels, saturated or on
            // bad pixels decide (tests/lifu.rs: a_filter_far_narrower_than_the_stars_...).
            if widths.len() < 3 {
                widths = detection.sources.iter().filter(|s| star_like(s)).filter(bright).map(|s| s.fwhm).collect();
            }
            let measured = median(widths.into_iter());
            if let Some(m) = measured.filter(|m| (m / self.config.detect.fwhm_px - 1.0).abs() > self.config.adapt_fwhm)
            {
                self.set_fwhm_px(m);
                detection = self.detect(data, nx, ny);
            }
        }
        detection
    }

    /// Refine the matcher's fit on the identified pairs with inverse-variance weights (the
    /// matcher's fit weighs every star alike; bright stars know the rotation far better), with
    /// a floor of 0.02 px for what the centroid error does not know, and 3-sigma clipping. The
    /// matcher's fit stands when the refinement fails or turns by more than 0.01 rad.
    #[allow(clippy::too_many_arguments)]
    fn refine(
        &self,
        profile: &InstrumentProfile,
        f: &RigidFit,
        pairs: &[(usize, usize)],
        sources: &[&Source],
        expected: &[Expected],
        refs: &[RefStar],
        (measured, reference): (&[Point], &[Point]),
    ) -> (RigidFit, Vec<f64>) {
        let px_arcsec = profile.lifu.pixel_scale_arcsec;
        let fwhm = self.config.detect.fwhm_px;
        let all: Vec<(PixelXY, f64)> = expected.iter().map(|e| (e.pixel, refs[e.index].g_mag)).collect();
        let mut sigmas = Vec::with_capacity(pairs.len());
        let pairs: Vec<PointPair> = pairs
            .iter()
            .map(|&(mi, ri)| {
                let s = sources[mi];
                let e = &expected[ri];
                let blend = blend_shift_px(e.pixel, refs[e.index].g_mag, &all, fwhm);
                let sig = centroid_sigma_px(s).hypot(blend) * px_arcsec;
                sigmas.push(sig);
                let w = 1.0 / (sig * sig);
                PointPair {
                    rx: reference[ri].x,
                    ry: reference[ri].y,
                    mx: measured[mi].x,
                    my: measured[mi].y,
                    wx: w,
                    wy: w,
                }
            })
            .collect();
        let rc = RigidConfig { weights_are_inverse_variances: true, clip_sigma: Some(3.0), ..RigidConfig::default() };
        let fit = match fit_rigid(&pairs, &rc) {
            Ok(refined) if refined.rotation_rad.is_finite() && (refined.rotation_rad - f.rotation_rad).abs() < 0.01 => {
                refined
            }
            _ => f.clone(),
        };
        (fit, sigmas)
    }

    /// Why a matched solution cannot be believed, if it cannot: residuals far above the errors
    /// expected (`chi2`), fluxes that do not follow the catalogue's magnitudes, a free-scale fit
    /// away from 1 (each with its bound in the config).
    fn doubt(&self, matches: &[MatchRow], chi2: Option<f64>) -> Option<String> {
        let c = &self.config;
        let n = matches.len();
        if let Some(x) = chi2.filter(|x| *x > c.max_chi2_dof) {
            return Some(format!(
                "{n} stars matched, but the residuals are {:.1} times the errors expected (chi-square per degree \
                 of freedom {x:.1}, at most {}, the centroid errors with {} arcsec added): the catalogue, the plate \
                 model or the identification does not fit the frame",
                x.sqrt(),
                c.max_chi2_dof,
                c.chi2_floor_arcsec
            ));
        }
        if let Some(m) = photometric_scatter(matches).filter(|m| *m > c.max_photometric_scatter_mag) {
            return Some(format!(
                "{n} stars matched in position, but their fluxes scatter about the catalogue's magnitudes by \
                 {m:.2} mag (at most {}): they are not the stars the catalogue names there",
                c.max_photometric_scatter_mag
            ));
        }
        if let Some(s) = free_scale(matches).filter(|s| (s - 1.0).abs() > c.max_scale_error) {
            return Some(format!(
                "{n} stars matched, but a free-scale fit gives scale {s:.4} (1 within {} %): the catalogue, the \
                 plate scale or the identification does not fit the frame",
                c.max_scale_error * 100.0
            ));
        }
        None
    }

    /// Solve one frame taken in `ctx`, against `refs`.
    pub fn solve(
        &mut self,
        profile: &InstrumentProfile,
        frame: FrameView,
        ctx: &FrameContext,
        refs: &[RefStar],
    ) -> Solution {
        let FrameView { data, nx, ny, exposure_s: exptime_s } = frame;
        let t0 = Instant::now();
        let det = &profile.lifu.detector;
        if (nx, ny) != (det.nx, det.ny) {
            return Solution::failed(
                "error",
                format!("frame is {nx} x {ny} px; the LIFU AG detector is {} x {}", det.nx, det.ny),
                0,
                0,
                t0,
            );
        }
        let geometry = profile.lifu.plate_geometry(&profile.optics);
        let fa = match FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &geometry) {
            Ok(fa) => fa,
            Err(e) => return Solution::failed("error", format!("astrometry: {e}"), 0, 0, t0),
        };
        let detection = self.detect_following_seeing(data, nx, ny);
        let expected = expected_positions(profile, &fa, refs, &self.config);
        let n_ref = expected.iter().filter(|e| det.contains(e.pixel)).count();
        self.seen = Some(Seen {
            detected: detection.sources.iter().map(|s| (s.x, s.y)).collect(),
            expected: expected
                .iter()
                .filter(|e| det.contains(e.pixel))
                .map(|e| (refs[e.index].source_id, e.pixel.x, e.pixel.y))
                .collect(),
        });
        if let Some(reason) = detection.empty {
            return Solution::failed("no_stars", format!("no stars: {}", reason.describe()), 0, n_ref, t0);
        }
        let sparse = expected.len() < 4;
        let mut sources: Vec<&Source> =
            detection.sources.iter().filter(|s| usable(s) || (sparse && s.flags & 1 == 0)).collect();
        if sources.len() < 3 {
            // Stars trailed by the tracking drift over a long exposure (1.3 arcsec in 120 s at
            // 40 arcsec/h) fail their round profile fits but keep their centroids, the
            // mid-exposure places: with fewer than three usable, those count too when at least
            // three look like stars (SNR 10 or more, at least 0.7 times the filter's width; not
            // hot pixels, saturated stars or stars on bad pixels), so that an empty frame's
            // noise peaks still say "no stars". The match's false-alarm test still decides.
            let width = self.config.detect.fwhm_px;
            let trailed: Vec<&Source> = detection
                .sources
                .iter()
                .filter(|s| star_like(s) && s.snr >= 10.0 && s.fwhm.is_finite() && s.fwhm >= 0.7 * width)
                .collect();
            if trailed.len() >= 3 {
                sources = trailed;
            }
        }
        // Match against the brightest detections only, as many as the catalogue could explain
        // (the camera sees deeper than the catalogue; faint detections only dilute the
        // significance of a match).
        sources.sort_by(|a, b| b.flux.total_cmp(&a.flux));
        sources.truncate((4 * expected.len()).max(15));
        let n_det = detection.sources.len();
        if sources.is_empty() {
            let msg = format!(
                "no usable stars detected ({} sources, background sigma {:.1} ADU); {} expected",
                n_det, detection.background_sigma, n_ref
            );
            return Solution::failed("no_stars", msg, n_det, n_ref, t0);
        }
        if let Some(msg) = light_missing(sources.len(), n_ref, n_det) {
            return Solution::failed("no_stars", msg, n_det, n_ref, t0);
        }
        if expected.is_empty() {
            return Solution::failed("sparse", no_reference_message(profile, &fa, &ctx.pointing), n_det, 0, t0);
        }
        // Match in arcsec about the detector centre (keeps the rotation prior meaningful for an
        // off-axis camera).
        let scale = profile.optics.focal_plane_scale_um_per_arcsec * 1e-3; // mm per arcsec
        let centre = det.plate(PixelXY { x: (det.nx as f64 - 1.0) / 2.0, y: (det.ny as f64 - 1.0) / 2.0 });
        let to_arc = |p: PlateXY| ((p.x_mm - centre.x_mm) / scale, (p.y_mm - centre.y_mm) / scale);
        let measured: Vec<Point> = sources
            .iter()
            .map(|s| {
                let (x, y) = to_arc(det.plate(PixelXY { x: s.x, y: s.y }));
                Point { x, y, mag: Some(s.instrumental_mag()) }
            })
            .collect();
        let reference: Vec<Point> = expected
            .iter()
            .map(|e| {
                let (x, y) = to_arc(e.plate);
                Point { x, y, mag: Some(refs[e.index].g_mag) }
            })
            .collect();
        let result = match Matcher::new(self.config.matching.clone()).auto(&measured, &reference, None) {
            Ok(r) => r,
            Err(e) => return Solution::failed("error", format!("matching: {e}"), n_det, n_ref, t0),
        };
        let (fit, sigmas) = match (result.status, &result.fit) {
            // Refine on the identified pairs with inverse-variance weights (the matcher's fit
            // weighs every star alike; bright stars know the rotation far better), with a floor
            // of 0.02 px for what the centroid error does not know, and 3-sigma clipping.
            (MatchStatus::Matched, Some(f)) => {
                self.refine(profile, f, &result.pairs, &sources, &expected, refs, (&measured, &reference))
            }
            (MatchStatus::Ambiguous, _) => {
                return Solution::failed("ambiguous", result.message, n_det, n_ref, t0);
            }
            _ => {
                let status = if sparse { "sparse" } else { "no_match" };
                let msg = format!("{} ({} detected, {} expected)", result.message, n_det, expected.len());
                return Solution::failed(status, msg, n_det, n_ref, t0);
            }
        };
        // Back to plate mm about the plate origin: m = R r + (c - R c + t).
        let to_plate = |rot: f64, t: (f64, f64)| {
            let (sn, cs) = rot.sin_cos();
            let rc = (cs * centre.x_mm - sn * centre.y_mm, sn * centre.x_mm + cs * centre.y_mm);
            (centre.x_mm - rc.0 + t.0 * scale, centre.y_mm - rc.1 + t.1 * scale)
        };
        let (tx_mm, ty_mm) = to_plate(fit.rotation_rad, (fit.tx, fit.ty));
        let matches: Vec<MatchRow> = result
            .pairs
            .iter()
            .map(|&(mi, ri)| {
                let s = sources[mi];
                let e = &expected[ri];
                MatchRow {
                    source_id: refs[e.index].source_id,
                    x_px: s.x,
                    y_px: s.y,
                    expected_x_px: e.pixel.x,
                    expected_y_px: e.pixel.y,
                    err_px: (s.x_err, s.y_err),
                    flux: s.flux * self.config.gain,
                    g_mag: refs[e.index].g_mag,
                    fwhm_px: s.fwhm,
                    snr: s.snr,
                }
            })
            .collect();
        let chi2 = chi2_dof(&fit, &sigmas, self.config.chi2_floor_arcsec);
        if let Some(msg) = self.doubt(&matches, chi2) {
            return Solution::failed("no_match", msg, n_det, n_ref, t0);
        }
        let sign = pa_rotation_sign(&fa, &ctx.pointing, &geometry);
        let at =
            |rot: f64, t_mm: (f64, f64)| pointing_error_at_target(profile, &fa, rot, t_mm, sign, fit.covariance[0][0]);
        let mut pe = at(fit.rotation_rad, (tx_mm, ty_mm));
        if let Some(slope) = translation_per_pa(&fit, &at, &to_plate, sign) {
            pe.translation_per_pa = slope;
        }
        let pixel_scale = profile.lifu.pixel_scale_arcsec;
        Solution {
            status: "matched",
            mode: "LIFU",
            n_detected: n_det,
            n_reference: n_ref,
            n_matched: matches.len(),
            tx_mm,
            ty_mm,
            dx_arcsec: tx_mm / scale,
            dy_arcsec: ty_mm / scale,
            drot_deg: fit.rotation_rad.to_degrees(),
            rms_arcsec: fit.rms,
            method: result.method.map(|m| m.name()).unwrap_or(""),
            elapsed_ms: t0.elapsed().as_secs_f64() * 1e3,
            message: result.message,
            fwhm_arcsec: seeing_estimate(matches.iter().map(|m| (m.snr, m.fwhm_px * pixel_scale))),
            transparency: transparency(&matches, self.config.zero_point_g, exptime_s),
            matches,
            pointing_error: Some(pe),
            rotation_vif: Some(fit.rotation_vif),
            chi2_dof: chi2,
        }
    }
}

/// How the pointing error's translation follows its PA (East, North arcsec per deg), the
/// fit's translation moving with its rotation by its covariance's regression, by central
/// difference over +/-1e-5 rad (0.017 arcsec at the LIFU centre): `at` gives the error of a
/// plate transform, `to_plate` the plate translation of the fit's (rotation, translation).
fn translation_per_pa(
    fit: &RigidFit,
    at: &dyn Fn(f64, (f64, f64)) -> PointingError,
    to_plate: &dyn Fn(f64, (f64, f64)) -> (f64, f64),
    sign: f64,
) -> Option<(f64, f64)> {
    let c = &fit.covariance;
    if !(c[0][0] > 0.0 && c[0][0].is_finite()) {
        return None;
    }
    let k = (c[1][0] / c[0][0], c[2][0] / c[0][0]);
    let moved = |d: f64| {
        let rot = fit.rotation_rad + d;
        at(rot, to_plate(rot, (fit.tx + k.0 * d, fit.ty + k.1 * d)))
    };
    let h = 1e-5_f64;
    let (p, m) = (moved(h), moved(-h));
    let dpa = 2.0 * sign * h.to_degrees();
    let slope = ((p.east_arcsec - m.east_arcsec) / dpa, (p.north_arcsec - m.north_arcsec) / dpa);
    (slope.0.is_finite() && slope.1.is_finite()).then_some(slope)
}

/// The default of `SolveConfig::max_chi2_dof`. See BENCHMARKS ("chi-square of the LIFU fit").
pub const MAX_CHI2_DOF: f64 = 9.0;
/// The default of `SolveConfig::max_photometric_scatter_mag`.
pub const MAX_PHOTOMETRIC_SCATTER_MAG: f64 = 0.75;

/// A fit's chi-square per degree of freedom: the stars it kept, each residual (arcsec, both
/// axes) against its sigma (per axis, with `floor_arcsec` added in quadrature), over 2 per
/// star less the fit's 3 parameters; none with fewer than three stars kept.
pub fn chi2_dof(fit: &RigidFit, sigmas: &[f64], floor_arcsec: f64) -> Option<f64> {
    let kept: Vec<f64> = (0..fit.residuals.len().min(sigmas.len()))
        .filter(|&i| fit.used.get(i).copied().unwrap_or(false))
        .map(|i| (fit.residuals[i] / sigmas[i].hypot(floor_arcsec)).powi(2))
        .filter(|v| v.is_finite())
        .collect();
    let dof = 2 * kept.len() as i64 - 3;
    (kept.len() >= 3 && dof > 0).then(|| kept.iter().sum::<f64>() / dof as f64)
}

/// The robust scatter (1.4826 x the median absolute deviation, mag) of the matched stars'
/// zero points (catalogue G plus 2.5 log10 of the measured flux); none with fewer than six
/// stars of positive flux.
pub fn photometric_scatter(matches: &[MatchRow]) -> Option<f64> {
    let mut zp: Vec<f64> = matches
        .iter()
        .filter(|m| m.flux.is_finite() && m.flux > 0.0 && m.g_mag.is_finite())
        .map(|m| m.g_mag + 2.5 * m.flux.log10())
        .collect();
    if zp.len() < 6 {
        return None;
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        }
    };
    let m = median(&mut zp);
    let mut dev: Vec<f64> = zp.iter().map(|z| (z - m).abs()).collect();
    Some(1.4826 * median(&mut dev))
}

/// The centroid error to weigh a star by (px): its measured error, with a floor of 0.02 px for
/// what that does not know (PSF asymmetry, flat field). A floor growing with the FWHM (1 %) was
/// tried: it moved weight from bright stars to faint ones, whose unresolved neighbours then set
/// the rotation (nominal OB 5060: 0.35 arcsec true rms with it, 0.094 without).
pub fn centroid_sigma_px(s: &Source) -> f64 {
    (s.x_err.hypot(s.y_err) / std::f64::consts::SQRT_2).max(0.02)
}

/// How far catalogue neighbours are expected to pull a star's centroid (px): for each neighbour
/// of flux ratio f = 10^(-0.4 (g_j - g)) at distance d, f d w / (1 + f w) with w = exp(-d^2 /
/// (4 s^2)) (a centroid weighted by a Gaussian of the PSF's sigma s over two Gaussian images),
/// summed in quadrature. In bad seeing a G = 18 neighbour 1.4 arcsec from a G = 16.5 star moves
/// it by a pixel; weighing the pair by its photon noise alone let one such star set a field's
/// rotation 0.05 deg wrong. `others` may include the star itself (distance 0 adds nothing).
pub fn blend_shift_px(at: PixelXY, g: f64, others: &[(PixelXY, f64)], fwhm_px: f64) -> f64 {
    let s2 = (fwhm_px / 2.354_820_045).powi(2);
    let reach = 4.0 * fwhm_px;
    others
        .iter()
        .filter_map(|&(p, gj)| {
            let d = (p.x - at.x).hypot(p.y - at.y);
            (d > 1e-6 && d < reach).then(|| {
                let f = 10f64.powf(-0.4 * (gj - g));
                let w = (-d * d / (4.0 * s2)).exp();
                f * d * w / (1.0 + f * w)
            })
        })
        .map(|v| v * v)
        .sum::<f64>()
        .sqrt()
}

/// The pointing error implied by a plate transform (rotation `rot_rad` about the plate origin,
/// translation `t_mm`): where the target (the central LIFU fibre's expected place) has gone.
pub fn pointing_error_at_target(
    profile: &InstrumentProfile,
    fa: &FrameAstrometry,
    rot_rad: f64,
    t_mm: (f64, f64),
    pa_sign: f64,
    rot_variance: f64,
) -> PointingError {
    pointing_error_at(fa, profile.lifu.central_fibre_plate, rot_rad, t_mm, pa_sign, rot_variance)
}

/// The pointing error implied by a plate transform (rotation `rot_rad` about the plate origin,
/// translation `t_mm`) at the plate point `a` (the LIFU target, the MOS optical axis): the
/// point appears displaced on the sky by the transform, the axis is displaced the other way.
pub fn pointing_error_at(
    fa: &FrameAstrometry,
    a: PlateXY,
    rot_rad: f64,
    t_mm: (f64, f64),
    pa_sign: f64,
    rot_variance: f64,
) -> PointingError {
    let (sn, cs) = rot_rad.sin_cos();
    let moved = PlateXY { x_mm: cs * a.x_mm - sn * a.y_mm + t_mm.0, y_mm: sn * a.x_mm + cs * a.y_mm + t_mm.1 };
    let s = fa.standard_of_plate(&moved);
    let s0 = fa.standard_of_plate(&a);
    // The target appears displaced by s - s0 on the sky: the axis is displaced the other way.
    PointingError {
        east_arcsec: -(s.xi - s0.xi) * ARCSEC_PER_RAD,
        north_arcsec: -(s.eta - s0.eta) * ARCSEC_PER_RAD,
        pa_deg: pa_sign * rot_rad.to_degrees(),
        pa_sigma_deg: rot_variance.max(0.0).sqrt().to_degrees(),
        translation_per_pa: (0.0, 0.0),
    }
}

/// A star or two where the catalogue promises eight or more: most of the light is missing
/// (cloud; a bright star can shine through thick cloud), not a field a match could confirm.
fn light_missing(usable: usize, n_ref: usize, n_det: usize) -> Option<String> {
    (usable < 3 && n_ref >= 8).then(|| {
        format!(
            "only {usable} usable star{} detected where {n_ref} were expected ({n_det} sources in all)",
            if usable == 1 { "" } else { "s" }
        )
    })
}

/// The scale of the similarity (rotation, scale, shift) that best maps the expected pixels on
/// the measured ones (`ag_match::fit_similarity`, unit weights); none for fewer than six stars or
/// stars within 100 px of their centre (the scale is then poorly known).
pub fn free_scale(matches: &[MatchRow]) -> Option<f64> {
    if matches.len() < 6 {
        return None;
    }
    let n = matches.len() as f64;
    let (ex, ey) = (
        matches.iter().map(|m| m.expected_x_px).sum::<f64>() / n,
        matches.iter().map(|m| m.expected_y_px).sum::<f64>() / n,
    );
    let spread =
        matches.iter().map(|m| (m.expected_x_px - ex).powi(2) + (m.expected_y_px - ey).powi(2)).sum::<f64>() / n;
    if spread < 100.0 * 100.0 {
        return None;
    }
    let pairs: Vec<ag_match::PointPair> = matches
        .iter()
        .map(|m| ag_match::PointPair {
            rx: m.expected_x_px,
            ry: m.expected_y_px,
            mx: m.x_px,
            my: m.y_px,
            wx: 1.0,
            wy: 1.0,
        })
        .collect();
    ag_match::fit_similarity(&pairs).ok().map(|f| f.scale)
}

/// Median of an iterator (None if empty).
pub fn median(values: impl Iterator<Item = f64>) -> Option<f64> {
    let mut v: Vec<f64> = values.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 })
}

/// Median ratio of measured to catalogue-predicted flux.
pub fn transparency(matches: &[MatchRow], zero_point_g: f64, exptime_s: f64) -> Option<f64> {
    if exptime_s <= 0.0 {
        return None;
    }
    median(matches.iter().map(|m| m.flux / (10f64.powf(-0.4 * (m.g_mag - zero_point_g)) * exptime_s)))
}

/// Solve one LIFU frame (its header gives the context) against a catalogue, as `weave-ag solve`
/// does: for a calibration that needs a frame's pointing error, outside any OB.
pub fn solve_image(
    profile: &InstrumentProfile,
    image: &ag_imaging::Image,
    catalogue: &dyn CatalogueSource,
    origin: &str,
) -> crate::Result<Solution> {
    use crate::error::Context;
    let ctx = crate::context::frame_context(&image.header, profile, origin)?;
    let exposure_s = image.header.get_f64("EXPTIME").unwrap_or(f64::NAN);
    let geometry = profile.lifu.plate_geometry(&profile.optics);
    let fa =
        FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &geometry).context(format!("{origin}: astrometry"))?;
    let config = SolveConfig::lifu(profile);
    let refs = reference_stars(profile, &fa, catalogue, config.mag_range.1, 150.0)?;
    let view = FrameView { data: &image.data, nx: image.nx, ny: image.ny, exposure_s };
    Ok(Solver::new(config).solve(profile, view, &ctx, &refs))
}

/// Which of several candidate profiles (the same camera at different orientations or parities)
/// fits a frame: each frame solved blind against the catalogue, and the candidate whose solution
/// confirms at least `min_stars` and leaves the least rotation kept. A blind match is free in
/// rotation, so a wrong orientation can match too, with the difference left as a rotation: the
/// count of stars does not tell them apart, the rotation does. The index and the solution.
pub fn best_orientation(
    candidates: &[InstrumentProfile],
    image: &ag_imaging::Image,
    catalogue: &dyn CatalogueSource,
    min_stars: usize,
) -> Option<(usize, Solution)> {
    let mut best: Option<(usize, Solution)> = None;
    for (k, profile) in candidates.iter().enumerate() {
        let Ok(sol) = solve_image(profile, image, catalogue, "orientation search") else { continue };
        let Some(pe) = sol.pointing_error.filter(|_| sol.n_matched >= min_stars) else { continue };
        let better =
            best.as_ref().is_none_or(|(_, b)| b.pointing_error.is_some_and(|q| pe.pa_deg.abs() < q.pa_deg.abs()));
        if better {
            best = Some((k, sol));
        }
    }
    best
}
