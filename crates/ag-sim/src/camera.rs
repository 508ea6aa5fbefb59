//! The simulated AG camera: LIFU and MOS frames rendered through the project's own astrometric
//! chain at the telescope's ACTUAL pointing, so that pointing errors, drifts and dithers appear
//! on the detector as they would on the sky.
//!
//! A star of Gaia magnitude G gives `10^(-0.4 (G - zero_point)) x exposure x transparency`
//! electrons, spread by a circular Moffat PSF (beta 2.5 by default) and integrated over each
//! pixel (5 x 5 sub-samples within 3 px of the centre). The PSF's FWHM is the seeing, widened in
//! quadrature by any extra blur the exposure carries (windshake within the exposure, defocus).
//! A star that moves during the exposure (offsets at a rate, drift) is drawn as a streak of
//! sub-exposures at most 0.25 px apart. Then sky, photon and read noise (seeded), bias, gain and
//! saturation.
//!
//! LIFU: the overscan columns hold bias and read noise only; the detector has fixed bright
//! columns, hot pixels and a flat-field structure (vignetting and pixel response), the same in
//! every frame of a camera (they belong to the CCD, not the exposure).
//!
//! MOS: each deployed guide fibre carries the light falling on its 270 um core at the plate to its
//! calibrated place and orientation on the CCD. Inside a fibre image: stars, sky, the fixed
//! pattern of the bundle's cores and the fibre's throughput; outside: bias and read noise. A
//! parked fibre is dark; in lamp mode every deployed fibre is lit uniformly.
//!
//! Deterministic for a seed. Values not given by the paper are ILLUSTRATIVE.

use crate::hash::mix;
use ag_astrometry::{
    AstrometryError, FrameAstrometry, InstrumentProfile, ObservingConditions, PixelXY, PlateXY, Pointing, PreparedStar,
};
use ag_catalog::GaiaStar;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Camera and sky settings. Values not given by the paper are ILLUSTRATIVE.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    /// Bias level (ADU).
    pub bias_adu: f64,
    /// Read noise (ADU).
    pub read_noise_adu: f64,
    /// Gain (e- per ADU).
    pub gain: f64,
    /// Saturation (ADU).
    pub saturation_adu: f64,
    /// Sky (e- per pixel per second). ILLUSTRATIVE: dark sky, about G = 21.5 per arcsec^2.
    /// A bright moon is about 10 times more.
    pub sky_e_per_px_s: f64,
    /// G magnitude giving 1 e- per second. ILLUSTRATIVE.
    pub zero_point_g: f64,
    /// Moffat beta of the PSF.
    pub moffat_beta: f64,
    /// Fraction of light that reaches the detector (thin cloud < 1).
    pub transparency: f64,
    /// Focal ratio of the beam (defocus blur = defocus / focal ratio). The WHT prime focus with
    /// the WEAVE corrector is about f/2.8.
    pub focal_ratio: f64,
    /// LIFU: bright columns (column, extra e- per pixel per second).
    pub bright_columns: Vec<(usize, f64)>,
    /// LIFU: fraction of hot pixels.
    pub hot_pixel_fraction: f64,
    /// LIFU: rms pixel-to-pixel response non-uniformity.
    pub prnu: f64,
    /// LIFU: fractional loss of response at the detector corners (vignetting).
    pub vignetting: f64,
    /// MOS: lamp illumination inside a fibre (e- per pixel per second).
    pub lamp_e_per_px_s: f64,
    /// MOS: rms of the bundle's fixed core pattern inside a fibre image.
    pub core_pattern_rms: f64,
    /// Seed of the fixed detector and bundle structure.
    pub detector_seed: u64,
    /// MOS: best position of the relay's internal focus actuator (mm).
    pub internal_best_focus_mm: f64,
    /// MOS: telescope-equivalent defocus per mm of relay actuator. ILLUSTRATIVE: the relay's
    /// beam is about 2.8 times faster than the telescope's, so its depth of focus (~25 um,
    /// paper section 3.7.3) is that much shallower.
    pub relay_defocus_factor: f64,
    /// Readout and transfer of a frame (s): time passes (the telescope moves on) between the
    /// end of an exposure and the frame reaching the AG. ILLUSTRATIVE: 3 s, so that the AG's
    /// 5 s guide exposures give a cadence of 8.5 s, within the paper's 8-10 s (Table 2).
    pub readout_s: f64,
    /// MOS: the share of the atmospheric image motion's variance that all guide fibres see
    /// alike (the turbulence close to the ground, whose footprints of the different fibres
    /// overlap); the rest each fibre sees on its own. See [`crate::twin::MOS_COMMON_TILT_FRACTION`].
    pub mos_common_tilt_fraction: f64,
    /// LIFU: the differential image motion across the AG detector as a multiple of Shao &
    /// Colavita's (see [`tilt_gradient_rms`]); 0: every star moves with one tilt. See
    /// [`crate::twin::LIFU_TILT_GRADIENT_SCALE`].
    pub lifu_tilt_gradient_scale: f64,
    /// MOS: the AG relay's own blur (FWHM arcsec on the sky), added in quadrature to every fibre
    /// image. See [`crate::twin::MOS_OPTICS_FWHM_ARCSEC`].
    pub mos_optics_fwhm_arcsec: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            bias_adu: 1000.0,
            read_noise_adu: 5.0,
            gain: 1.0,
            saturation_adu: 65535.0,
            sky_e_per_px_s: 5.0,
            zero_point_g: 25.0,
            moffat_beta: 2.5,
            transparency: 1.0,
            focal_ratio: 2.8,
            bright_columns: vec![(301, 4.0), (777, 2.0)],
            hot_pixel_fraction: 1e-4,
            prnu: 0.01,
            vignetting: 0.05,
            lamp_e_per_px_s: 2000.0,
            core_pattern_rms: 0.05,
            detector_seed: 0x5EED,
            internal_best_focus_mm: 0.0,
            relay_defocus_factor: 2.8,
            readout_s: 3.0,
            mos_common_tilt_fraction: crate::twin::MOS_COMMON_TILT_FRACTION,
            lifu_tilt_gradient_scale: crate::twin::LIFU_TILT_GRADIENT_SCALE,
            mos_optics_fwhm_arcsec: crate::twin::MOS_OPTICS_FWHM_ARCSEC,
        }
    }
}

impl CameraConfig {
    /// A camera without detector artefacts (flat response, no bright columns or hot pixels).
    pub fn ideal() -> Self {
        CameraConfig {
            bright_columns: Vec::new(),
            hot_pixel_fraction: 0.0,
            prnu: 0.0,
            vignetting: 0.0,
            core_pattern_rms: 0.0,
            ..CameraConfig::default()
        }
    }
}

/// One exposure's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exposure {
    /// Mid-exposure conditions.
    pub conditions: ObservingConditions,
    /// Where the telescope really points at mid-exposure (image motion included).
    pub actual: Pointing,
    /// How far the pointing moved from the start to the end of the exposure (arcsec, East and
    /// North in the tangent plane): a streak.
    pub motion_arcsec: (f64, f64),
    /// Exposure time (s).
    pub exposure_s: f64,
    /// Seeing FWHM (arcsec).
    pub seeing_arcsec: f64,
    /// Extra Gaussian blur (rms arcsec per axis, e.g. windshake within the exposure).
    pub blur_rms_arcsec: f64,
    /// Telescope focus minus best focus (mm).
    pub defocus_mm: f64,
    /// MOS: atmospheric image motion drawn for each guide fibre on its own (rms arcsec per
    /// axis), on top of `actual`'s common part. The fibres lie 0.1-2 deg apart, far beyond the
    /// few arcminutes over which the atmosphere's tilt is correlated, so each sees its own.
    /// Drawn from `seed` and the fibre's id; none without a seed.
    pub fibre_motion_rms_arcsec: f64,
    /// LIFU: the differential image motion across the detector, a linear field about its
    /// centre: a star `d` pixels from the centre moves by `tilt_gradient . d` pixels (the high
    /// layers' tilts decorrelate over arcminutes; see [`tilt_gradient_rms`]). The camera draws
    /// it symmetric (a Hessian of the phase: scale and shear, no rotation), but a rigid fit to
    /// a few stars spread unevenly takes part of a shear for a rotation, which the 74 mm lever
    /// arm to the rotator axis turns into a translation at the LIFU: the "estimator noise" in
    /// rotation of the paper's section 2.2.4.
    pub tilt_gradient: [[f64; 2]; 2],
    /// Noise seed; `None` renders without noise.
    pub seed: Option<u64>,
}

impl Exposure {
    /// A still, focused exposure.
    pub fn still(
        conditions: ObservingConditions,
        actual: Pointing,
        exposure_s: f64,
        seeing_arcsec: f64,
        seed: Option<u64>,
    ) -> Self {
        Exposure {
            conditions,
            actual,
            motion_arcsec: (0.0, 0.0),
            exposure_s,
            seeing_arcsec,
            blur_rms_arcsec: 0.0,
            defocus_mm: 0.0,
            fibre_motion_rms_arcsec: 0.0,
            tilt_gradient: [[0.0; 2]; 2],
            seed,
        }
    }

    /// This exposure's own image motion in fibre `id` (mm on the plate, x and y).
    fn fibre_motion_mm(&self, id: u32, mm_per_arcsec: f64) -> (f64, f64) {
        let (Some(seed), s) = (self.seed, self.fibre_motion_rms_arcsec) else { return (0.0, 0.0) };
        if s <= 0.0 {
            return (0.0, 0.0);
        }
        // Two normal deviates by Box-Muller from the hash of (seed, fibre).
        let h = mix(seed ^ mix(0xF1B2_E000 ^ id as u64));
        let u1 = ((h >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
        let u2 = ((mix(h) >> 11) as f64) / (1u64 << 53) as f64;
        let r = (-2.0 * u1.ln()).sqrt() * s * mm_per_arcsec;
        let a = std::f64::consts::TAU * u2;
        (r * a.cos(), r * a.sin())
    }

    /// The PSF FWHM on the sky (arcsec) at a defocus of `defocus_mm`: seeing, blur and the
    /// geometric defocus disc (diameter defocus / focal ratio, second moment d/4) in quadrature.
    pub fn fwhm_arcsec(&self, profile: &InstrumentProfile, focal_ratio: f64, defocus_mm: f64) -> f64 {
        let s = 2.0 * (2.0 * std::f64::consts::LN_2).sqrt();
        (self.seeing_arcsec.powi(2)
            + (s * self.blur_rms_arcsec).powi(2)
            + defocus_fwhm_arcsec(profile, focal_ratio, defocus_mm).powi(2))
        .sqrt()
    }
}

/// The FWHM (arcsec, Gaussian-equivalent) of the geometric defocus disc at `defocus_mm` in the
/// telescope's beam: diameter defocus / focal ratio, second moment d / 4.
pub fn defocus_fwhm_arcsec(profile: &InstrumentProfile, focal_ratio: f64, defocus_mm: f64) -> f64 {
    let scale_mm_per_arcsec = profile.optics.focal_plane_scale_um_per_arcsec * 1e-3;
    let disc_sigma = (defocus_mm.abs() / focal_ratio) / scale_mm_per_arcsec / 4.0;
    2.0 * (2.0 * std::f64::consts::LN_2).sqrt() * disc_sigma
}

/// A star as rendered (the truth file's row).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderedStar {
    /// Gaia source identifier.
    pub source_id: i64,
    /// Position on the detector at mid-exposure (px).
    pub x_px: f64,
    /// See `x_px`.
    pub y_px: f64,
    /// Electrons received (before fibre losses).
    pub flux_e: f64,
    /// G magnitude.
    pub g_mag: f64,
    /// MOS: the fibre it falls in (0 for LIFU).
    pub fibre_id: u32,
}

/// A star list propagated once (SOFA `pmsafe`) and reused for frames within a day of that
/// epoch: a [`PreparedStar`] carries its space motion linearly, which over a day differs from a
/// fresh propagation by far less than a micro-arcsecond. A camera keeps one per star list and
/// clears it when the list changes.
#[derive(Debug, Clone, Default)]
pub struct PropagatedStars {
    /// TT epoch (days since J2000), a fingerprint of the star list (its source ids) and, per
    /// star, its prepared form (None: no magnitude).
    at: Option<(f64, u64, Vec<Option<PreparedStar>>)>,
}

impl PropagatedStars {
    /// Forget the stars (the list changed).
    pub fn clear(&mut self) {
        self.at = None;
    }

    fn get(
        &mut self,
        stars: &[GaiaStar],
        tt: ag_astrometry::TtEpoch,
    ) -> Result<&[Option<PreparedStar>], AstrometryError> {
        let days = (tt.jd1 - 2_451_545.0) + tt.jd2;
        // A list that is not the one cached (a caller that forgot to clear) is propagated anew.
        let print = stars.iter().fold(stars.len() as u64, |h, s| mix(h ^ s.source_id as u64));
        let stale = match &self.at {
            Some((epoch, fp, _)) => *fp != print || (days - epoch).abs() > 1.0,
            None => true,
        };
        if stale {
            let p = stars
                .iter()
                .map(|s| if s.g_mag.is_finite() { PreparedStar::propagate(&s.star, tt).map(Some) } else { Ok(None) })
                .collect::<Result<Vec<_>, _>>()?;
            self.at = Some((days, print, p));
        }
        Ok(self.at.as_ref().map(|a| a.2.as_slice()).unwrap_or(&[]))
    }
}

/// Plate positions of `stars` at the start and end of the exposure (None off the sky).
fn plate_tracks(
    exposure: &Exposure,
    geometry: &ag_astrometry::PlateGeometry,
    stars: &[GaiaStar],
    cache: Option<&mut PropagatedStars>,
) -> Result<Vec<Option<(PlateXY, PlateXY)>>, AstrometryError> {
    let (mx, my) = exposure.motion_arcsec;
    let a = FrameAstrometry::new(&exposure.conditions, &exposure.actual.offset_by(-mx / 2.0, -my / 2.0), geometry)?;
    let moving = mx != 0.0 || my != 0.0;
    let b = if moving {
        Some(FrameAstrometry::new(&exposure.conditions, &exposure.actual.offset_by(mx / 2.0, my / 2.0), geometry)?)
    } else {
        None
    };
    let tt = a.sky().tt();
    let mut fresh = PropagatedStars::default();
    let prepared = cache.unwrap_or(&mut fresh).get(stars, tt)?;
    let mut out = Vec::with_capacity(stars.len());
    for (p, s) in prepared.iter().zip(stars) {
        // An asteroid moves on its own: its places at the exposure's start and end, fresh.
        if let Some((s0, s1)) = crate::moving::positions(s, &exposure.conditions.utc, exposure.exposure_s) {
            let (p0, p1) = (PreparedStar::propagate(&s0, tt)?, PreparedStar::propagate(&s1, tt)?);
            out.push(a.plate(&p0).zip(b.as_ref().unwrap_or(&a).plate(&p1)));
            continue;
        }
        out.push(p.as_ref().and_then(|p| {
            let start = a.plate(p);
            let end = match &b {
                Some(b) => b.plate(p),
                None => start,
            };
            start.zip(end)
        }));
    }
    Ok(out)
}

fn flux_e(camera: &CameraConfig, exposure: &Exposure, g: f64) -> f64 {
    10f64.powf(-0.4 * (g - camera.zero_point_g)) * exposure.exposure_s * camera.transparency
}

/// Render a LIFU AG frame (ADU, row-major, profile size) and the truth list of stars that fall
/// on (or within 20 px of) the detector. Builds the CCD's fixed structure first; a camera that
/// renders many frames keeps a [`LifuCcd`] and calls [`render_lifu_on`].
pub fn render_lifu(
    profile: &InstrumentProfile,
    camera: &CameraConfig,
    exposure: &Exposure,
    stars: &[GaiaStar],
) -> Result<(Vec<f32>, Vec<RenderedStar>), AstrometryError> {
    render_lifu_on(&LifuCcd::new(profile, camera), profile, camera, exposure, stars)
}

/// The fixed structure of a LIFU AG CCD: response (flat field: vignetting and pixel response
/// non-uniformity), extra dark signal (hot pixels and bright columns, e- per second) and the
/// overscan columns. The same in every frame of a camera: it belongs to the CCD.
#[derive(Debug, Clone, PartialEq)]
pub struct LifuCcd {
    nx: usize,
    response: Vec<f32>,
    /// Extra dark signal (pixel index, e- per second): hot pixels and bright columns are few, and
    /// a sparse list keeps them out of the per-pixel pass.
    dark_e_per_s: Vec<(u32, f32)>,
}

impl LifuCcd {
    /// The CCD of `profile` with the artefacts of `camera` (drawn from its detector seed).
    pub fn new(profile: &InstrumentProfile, camera: &CameraConfig) -> Self {
        let (nx, ny) = (profile.lifu.detector.nx, profile.lifu.detector.ny);
        let hot_threshold = (camera.hot_pixel_fraction.clamp(0.0, 1.0) * u64::MAX as f64) as u64;
        let mut response = vec![1.0f32; nx * ny];
        let mut dark = vec![0.0f32; nx * ny];
        for y in 0..ny {
            for x in 0..nx {
                let u = (x as f64 / nx as f64 - 0.5) * 2.0;
                let v = (y as f64 / ny as f64 - 0.5) * 2.0;
                let key = (y as u64) << 32 | x as u64;
                let prnu = if camera.prnu > 0.0 {
                    camera.prnu * hash_unit(mix(camera.detector_seed ^ key)) as f64
                } else {
                    0.0
                };
                response[y * nx + x] = ((1.0 - camera.vignetting * (u * u + v * v) / 2.0) * (1.0 + prnu)) as f32;
                if hot_threshold > 0 && mix(!camera.detector_seed ^ key) < hot_threshold {
                    dark[y * nx + x] += 200.0;
                }
            }
        }
        for &(c, rate) in &camera.bright_columns {
            if c < nx {
                for y in 0..ny {
                    dark[y * nx + c] += rate as f32;
                }
            }
        }
        // Overscan columns see no light and no dark signal: bias and read noise only.
        for x in (0..nx).filter(|x| profile.lifu.overscan_columns.iter().any(|r| *x >= r[0] && *x < r[1])) {
            for y in 0..ny {
                response[y * nx + x] = 0.0;
                dark[y * nx + x] = 0.0;
            }
        }
        let dark_e_per_s = dark.iter().enumerate().filter(|(_, d)| **d != 0.0).map(|(i, d)| (i as u32, *d)).collect();
        LifuCcd { nx, response, dark_e_per_s }
    }
}

/// Render a LIFU frame on a prepared CCD.
pub fn render_lifu_on(
    ccd: &LifuCcd,
    profile: &InstrumentProfile,
    camera: &CameraConfig,
    exposure: &Exposure,
    stars: &[GaiaStar],
) -> Result<(Vec<f32>, Vec<RenderedStar>), AstrometryError> {
    render_lifu_cached(ccd, profile, camera, exposure, stars, None)
}

/// [`render_lifu_on`] with the stars' propagation kept in `cache` (for a camera's frames).
pub fn render_lifu_cached(
    ccd: &LifuCcd,
    profile: &InstrumentProfile,
    camera: &CameraConfig,
    exposure: &Exposure,
    stars: &[GaiaStar],
    cache: Option<&mut PropagatedStars>,
) -> Result<(Vec<f32>, Vec<RenderedStar>), AstrometryError> {
    let det = &profile.lifu.detector;
    let (nx, ny) = (det.nx, det.ny);
    if ccd.nx != nx || ccd.response.len() != nx * ny {
        return Err(AstrometryError::OutOfRange {
            name: "LIFU CCD model size",
            value: ccd.response.len() as f64,
            expected: "the profile's detector size",
        });
    }
    let tracks = plate_tracks(exposure, &profile.lifu.plate_geometry(&profile.optics), stars, cache)?;
    let fwhm_px =
        exposure.fwhm_arcsec(profile, camera.focal_ratio, exposure.defocus_mm) / profile.lifu.pixel_scale_arcsec;
    let psf = Moffat::new(fwhm_px, camera.moffat_beta);
    let mut electrons = vec![0.0f32; nx * ny];
    let mut truth = Vec::new();
    for (s, track) in stars.iter().zip(&tracks) {
        let Some((p0, p1)) = track else { continue };
        let (mut a, mut b) = (det.pixel(*p0), det.pixel(*p1));
        let mut mid = PixelXY { x: (a.x + b.x) / 2.0, y: (a.y + b.y) / 2.0 };
        let g = &exposure.tilt_gradient;
        let (u, v) = (mid.x - det.centre_px.x, mid.y - det.centre_px.y);
        let (ddx, ddy) = (g[0][0] * u + g[0][1] * v, g[1][0] * u + g[1][1] * v);
        for p in [&mut a, &mut b, &mut mid] {
            p.x += ddx;
            p.y += ddy;
        }
        if mid.x < -20.0 || mid.y < -20.0 || mid.x > nx as f64 + 20.0 || mid.y > ny as f64 + 20.0 {
            continue;
        }
        let flux = flux_e(camera, exposure, s.g_mag);
        psf.add_source(&mut electrons, (nx, ny), s, (a, b), flux, None, 1.0 / profile.lifu.pixel_scale_arcsec);
        truth.push(RenderedStar {
            source_id: s.source_id,
            x_px: mid.x,
            y_px: mid.y,
            flux_e: flux,
            g_mag: s.g_mag,
            fibre_id: 0,
        });
    }
    // Dark signal is not multiplied by the response: divide it out here, so that the per-pixel
    // pass, (electrons + sky) x response, adds it unscaled.
    let t = exposure.exposure_s as f32;
    for &(i, rate) in &ccd.dark_e_per_s {
        let r = ccd.response[i as usize];
        if r > 0.0 {
            electrons[i as usize] += rate * t / r;
        }
    }
    let sky = (camera.sky_e_per_px_s * exposure.exposure_s) as f32;
    let data = finish(camera, exposure, electrons, nx, sky, &ccd.response);
    Ok((data, truth))
}

/// A hash-derived number of mean 0 and unit variance (sum of four uniforms, rescaled).
fn hash_unit(h: u64) -> f32 {
    let s: u32 = (0..4).map(|k| ((h >> (16 * k)) & 0xFFFF) as u32).sum();
    // Mean 4 x 32767.5, variance 4 x (65536^2 - 1) / 12.
    (s as f32 - 131_070.0) / 37_837.23
}

/// Electrons to ADU row by row, in place (rows in parallel, each with its own generator seeded
/// from the frame seed and the row, so the frame does not depend on the number of threads).
/// Per pixel: `e = (electrons + sky) x response` (dark signal is already among the electrons),
/// then gain, bias, noise, saturation.
fn finish(
    camera: &CameraConfig,
    exposure: &Exposure,
    mut data: Vec<f32>,
    nx: usize,
    sky: f32,
    response: &[f32],
) -> Vec<f32> {
    let rn2 = (camera.read_noise_adu * camera.read_noise_adu) as f32;
    let (bias, inv_gain, sat) = (camera.bias_adu as f32, (1.0 / camera.gain) as f32, camera.saturation_adu as f32);
    data.par_chunks_mut(nx).enumerate().for_each(|(y, row)| {
        let n = row.len();
        let resp = &response[y * nx..y * nx + n];
        // Signal in electrons, then ADU with noise, in one pass over the row; indexed over equal
        // lengths with max/min rather than clamp so that the loops vectorise.
        let mut z = vec![0f32; if exposure.seed.is_some() { n } else { 0 }];
        if let Some(seed) = exposure.seed {
            crate::noise::fill_row(mix(seed ^ mix(y as u64)), &mut z);
        }
        adu_row(row, resp, &z, &RowConstants { sky, bias, inv_gain, rn2, sat });
    });
    data
}

/// Add a beta = 2.5 Moffat of peak `norm` to a row: pixel k at `x0 + k` px from the centre
/// (squared row offset `dy2`), inside the squared radius `r2_max` only. AVX2 where the CPU has it
/// (the same bits either way: see [`adu_row`]).
fn moffat25_row(row: &mut [f32], x0: f32, dy2: f32, inv_a2: f32, norm: f32, r2_max: f32) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { moffat25_row_avx2(row, x0, dy2, inv_a2, norm, r2_max) };
        return;
    }
    moffat25_row_kernel(row, x0, dy2, inv_a2, norm, r2_max);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn moffat25_row_avx2(row: &mut [f32], x0: f32, dy2: f32, inv_a2: f32, norm: f32, r2_max: f32) {
    moffat25_row_kernel(row, x0, dy2, inv_a2, norm, r2_max);
}

#[inline(always)]
fn moffat25_row_kernel(row: &mut [f32], x0: f32, dy2: f32, inv_a2: f32, norm: f32, r2_max: f32) {
    // An i32 counter: its conversion to f32 vectorises, a usize's does not.
    for (k, v) in (0..row.len() as i32).zip(row.iter_mut()) {
        let dx = x0 + k as f32;
        let r2 = dx * dx + dy2;
        let t = 1.0 + r2 * inv_a2;
        let value = norm / (t * t * t.sqrt());
        *v += if r2 <= r2_max { value } else { 0.0 };
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn core_sums25_avx2(xs: &[[f64; 8]], ys: &[f64], alpha2: f64) -> [f64; 8] {
    core_sums25_kernel(xs, ys, alpha2)
}

/// [`Moffat::core_sums`] for beta = 2.5: `Moffat::point`'s closed form, lane by lane.
#[inline(always)]
fn core_sums25_kernel(xs: &[[f64; 8]], ys: &[f64], alpha2: f64) -> [f64; 8] {
    let mut s = [0.0f64; 8];
    for &y2 in ys {
        for row in xs {
            for (acc, &x2) in s.iter_mut().zip(row) {
                let t = 1.0 + (x2 + y2) / alpha2;
                *acc += 1.0 / (t * t * t.sqrt());
            }
        }
    }
    s
}

/// The per-pixel constants of [`adu_row`].
pub struct RowConstants {
    /// Sky (e- per pixel in the exposure).
    pub sky: f32,
    /// Bias (ADU).
    pub bias: f32,
    /// 1 / gain (ADU per e-).
    pub inv_gain: f32,
    /// Read noise squared (ADU^2).
    pub rn2: f32,
    /// Saturation (ADU).
    pub sat: f32,
}

/// One row from electrons to ADU: `e = (row + sky) x resp`, then `bias + e / gain` plus `z`
/// standard deviates of the photon and read noise (none if `z` is empty), within 0..sat.
/// Indexed over equal lengths, with max/min rather than clamp, so that it vectorises; on CPUs
/// with AVX2 the same code is compiled 8 lanes wide and chosen at run time. Both give the same
/// bits (IEEE add, multiply and square root, no fused multiply-add): a frame does not depend on
/// the machine.
pub fn adu_row(row: &mut [f32], resp: &[f32], z: &[f32], c: &RowConstants) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { adu_row_avx2(row, resp, z, c) };
        return;
    }
    adu_row_portable(row, resp, z, c);
}

/// [`adu_row`] for any x86-64 (or other) CPU.
pub fn adu_row_portable(row: &mut [f32], resp: &[f32], z: &[f32], c: &RowConstants) {
    adu_row_kernel(row, resp, z, c);
}

/// [`adu_row`] compiled for AVX2.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub unsafe fn adu_row_avx2(row: &mut [f32], resp: &[f32], z: &[f32], c: &RowConstants) {
    adu_row_kernel(row, resp, z, c);
}

#[inline(always)]
fn adu_row_kernel(row: &mut [f32], resp: &[f32], z: &[f32], c: &RowConstants) {
    let n = row.len();
    let resp = &resp[..n];
    let g2 = c.inv_gain * c.inv_gain;
    if z.is_empty() {
        for i in 0..n {
            let e = (row[i] + c.sky) * resp[i];
            row[i] = (c.bias + e * c.inv_gain).max(0.0).min(c.sat);
        }
    } else {
        let z = &z[..n];
        for i in 0..n {
            let e = (row[i] + c.sky) * resp[i];
            let var = e.max(0.0) * g2 + c.rn2;
            row[i] = (c.bias + e * c.inv_gain + z[i] * var.sqrt()).max(0.0).min(c.sat);
        }
    }
}

/// One guide fibre as deployed for an observation: where its plate end sits and where its image
/// falls on the MOS AG CCD (the simulator's truth; the AG has its own calibration).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FibreSetup {
    /// Fibre number.
    pub id: u32,
    /// Plate position of the fibre centre (mm).
    pub plate: PlateXY,
    /// Rotation of the fibre end on the plate (deg).
    pub plate_rotation_deg: f64,
    /// Centre of the fibre image on the CCD (px).
    pub ccd: PixelXY,
    /// Orientation of the fibre image (deg).
    pub orientation_deg: f64,
    /// Relative throughput.
    pub throughput: f64,
    /// A parked fibre carries no light.
    pub parked: bool,
    /// Focus offset of this fibre's plate position (mm; focal-plane tilt or curvature).
    pub focus_offset_mm: f64,
    /// The height of this fibre's output end in its alignment block, as the relay's defocus of
    /// its image in telescope-beam mm (see [`crate::twin::MOS_FIBRE_HEIGHT_SIGMA_MM`]). It blurs
    /// the fibre's image in quadrature with everything before the fibre: the telescope's focus
    /// cannot undo it, the relay's focus moves it.
    pub relay_defocus_mm: f64,
}

/// Render a MOS AG frame: each fibre's image on the CCD. With `lamp` the fibres are lit
/// uniformly and the sky and stars are absent (the telescope's mirror covers are closed).
pub fn render_mos(
    profile: &InstrumentProfile,
    camera: &CameraConfig,
    exposure: &Exposure,
    fibres: &[FibreSetup],
    stars: &[GaiaStar],
    lamp: bool,
) -> Result<(Vec<f32>, Vec<RenderedStar>), AstrometryError> {
    render_mos_cached(profile, camera, exposure, fibres, stars, lamp, None)
}

/// [`render_mos`] with the stars' propagation kept in `cache` (for a camera's frames).
pub fn render_mos_cached(
    profile: &InstrumentProfile,
    camera: &CameraConfig,
    exposure: &Exposure,
    fibres: &[FibreSetup],
    stars: &[GaiaStar],
    lamp: bool,
    cache: Option<&mut PropagatedStars>,
) -> Result<(Vec<f32>, Vec<RenderedStar>), AstrometryError> {
    let mos = &profile.mos;
    let (nx, ny) = (mos.nx, mos.ny);
    let radius_px = mos.fibre_diameter_px() / 2.0;
    let radius_mm = radius_px / mos.px_per_mm();
    let px_per_arcsec = profile.optics.focal_plane_scale_um_per_arcsec * 1e-3 * mos.px_per_mm();
    let mut electrons = vec![0.0f32; nx * ny];
    let mut mask = vec![0.0f32; nx * ny];
    let mut truth = Vec::new();
    let tracks =
        if lamp { Vec::new() } else { plate_tracks(exposure, &mos.plate_geometry(&profile.optics), stars, cache)? };
    for f in fibres.iter().filter(|f| !f.parked) {
        let map = mos.fibre_mapping(f.plate, f.plate_rotation_deg, f.ccd, f.orientation_deg);
        // The fibre image's mask: core pattern times throughput; zero outside the core.
        let r = radius_px.ceil() as i64 + 1;
        let (cx, cy) = (f.ccd.x.round() as i64, f.ccd.y.round() as i64);
        let fibre_seed = mix(camera.detector_seed ^ f.id as u64);
        for py in (cy - r).max(0)..=(cy + r).min(ny as i64 - 1) {
            for px in (cx - r).max(0)..=(cx + r).min(nx as i64 - 1) {
                let cover = disc_coverage(px as f64 - f.ccd.x, py as f64 - f.ccd.y, radius_px);
                if cover > 0.0 {
                    let pattern = 1.0
                        + camera.core_pattern_rms as f32 * hash_unit(mix(fibre_seed ^ ((py as u64) << 32 | px as u64)));
                    mask[py as usize * nx + px as usize] = cover * pattern * f.throughput as f32;
                }
            }
        }
        if lamp {
            continue;
        }
        let sky_fwhm = exposure.fwhm_arcsec(profile, camera.focal_ratio, exposure.defocus_mm + f.focus_offset_mm);
        let relay = defocus_fwhm_arcsec(profile, camera.focal_ratio, f.relay_defocus_mm);
        let fwhm_px = (sky_fwhm.powi(2) + relay.powi(2) + camera.mos_optics_fwhm_arcsec.powi(2)).sqrt() * px_per_arcsec;
        let psf = Moffat::new(fwhm_px, camera.moffat_beta);
        let reach_mm = radius_mm + 5.0 * fwhm_px / mos.px_per_mm();
        let (ox, oy) = exposure.fibre_motion_mm(f.id, profile.optics.focal_plane_scale_um_per_arcsec * 1e-3);
        let moved = |p: &PlateXY| PlateXY { x_mm: p.x_mm + ox, y_mm: p.y_mm + oy };
        for (s, track) in stars.iter().zip(&tracks) {
            let Some((p0, p1)) = track.as_ref().map(|(a, b)| (moved(a), moved(b))) else { continue };
            let near = |p: &PlateXY| (p.x_mm - f.plate.x_mm).hypot(p.y_mm - f.plate.y_mm) < reach_mm;
            if !near(&p0) && !near(&p1) {
                continue;
            }
            let (a, b) = (map.pixel(p0), map.pixel(p1));
            let flux = flux_e(camera, exposure, s.g_mag);
            // Light only where the fibre is (the window keeps the work to the fibre's square).
            let window = ((cx - r).max(0), (cy - r).max(0), (cx + r).min(nx as i64 - 1), (cy + r).min(ny as i64 - 1));
            psf.add_source(&mut electrons, (nx, ny), s, (a, b), flux, Some(window), px_per_arcsec);
            let mid = PixelXY { x: (a.x + b.x) / 2.0, y: (a.y + b.y) / 2.0 };
            if (mid.x - f.ccd.x).hypot(mid.y - f.ccd.y) < radius_px + 2.0 * fwhm_px {
                truth.push(RenderedStar {
                    source_id: s.source_id,
                    x_px: mid.x,
                    y_px: mid.y,
                    flux_e: flux,
                    g_mag: s.g_mag,
                    fibre_id: f.id,
                });
            }
        }
    }
    let sky = if lamp { camera.lamp_e_per_px_s } else { camera.sky_e_per_px_s } * exposure.exposure_s;
    let data = finish(camera, exposure, electrons, nx, sky as f32, &mask);
    Ok((data, truth))
}

/// Fraction of the pixel centred at (dx, dy) from a disc centre that lies inside the disc
/// (4 x 4 sub-samples at the edge).
fn disc_coverage(dx: f64, dy: f64, r: f64) -> f32 {
    let d = dx.hypot(dy);
    if d <= r - 0.75 {
        return 1.0;
    }
    if d >= r + 0.75 {
        return 0.0;
    }
    let mut n = 0;
    for sy in 0..4 {
        for sx in 0..4 {
            let (u, v) = (dx - 0.5 + (sx as f64 + 0.5) / 4.0, dy - 0.5 + (sy as f64 + 0.5) / 4.0);
            if u * u + v * v <= r * r {
                n += 1;
            }
        }
    }
    n as f32 / 16.0
}

/// A circular Moffat PSF `(1 + r^2/alpha^2)^-beta`, tabulated in r^2 (linear interpolation;
/// 8192 steps out to the radius where it falls to 1e-6 of the peak: relative error below 1e-7).
struct Moffat {
    alpha2: f64,
    beta: f64,
    step: f64,
    values: Vec<f64>,
    /// Sub-samples per pixel side in the core (see [`Moffat::add`]).
    sub: usize,
    fwhm_px: f64,
}

impl Moffat {
    /// A Moffat of about `fwhm_px` (rounded to 1 % steps), kept per thread: a frame's galaxies
    /// ask for a few widths many times, and a table costs 8192 powers.
    fn widened(fwhm_px: f64, beta: f64) -> std::rc::Rc<Moffat> {
        thread_local! {
            static KEPT: std::cell::RefCell<std::collections::HashMap<(i64, u64), std::rc::Rc<Moffat>>> =
                std::cell::RefCell::new(std::collections::HashMap::new());
        }
        let step = (fwhm_px.max(1e-3).ln() / 0.01).round() as i64;
        KEPT.with(|k| {
            let mut k = k.borrow_mut();
            if k.len() > 512 {
                k.clear();
            }
            k.entry((step, beta.to_bits()))
                .or_insert_with(|| std::rc::Rc::new(Moffat::new((step as f64 * 0.01).exp(), beta)))
                .clone()
        })
    }

    fn new(fwhm_px: f64, beta: f64) -> Self {
        let alpha = fwhm_px / (2.0 * (2f64.powf(1.0 / beta) - 1.0).sqrt());
        let alpha2 = alpha * alpha;
        let r2_max = alpha2 * (1e6f64.powf(1.0 / beta) - 1.0);
        let n = 8192;
        let step = r2_max / (n - 1) as f64;
        let values = (0..n).map(|i| (1.0 + i as f64 * step / alpha2).powf(-beta)).collect();
        // Pixel integration by an n x n midpoint rule errs at the peak by about
        // (1/24)(1/n^2) |laplacian f| / f = beta / (6 n^2 alpha^2) = 0.55 / (n FWHM)^2: n FWHM >= 12
        // keeps it below 0.4 % (symmetric, so centroids are untouched). Sharp images get 5 x 5,
        // 4.5-arcsec seeing one sample.
        let sub = ((12.0 / fwhm_px).ceil() as usize).clamp(1, 5);
        Moffat { alpha2, beta, step, values, sub, fwhm_px }
    }

    /// Radius (px) beyond which the profile times `norm` stays below `floor`.
    fn radius(&self, norm: f64, floor: f64) -> f64 {
        let mut i = self.values.len() - 1;
        while i > 0 && norm * self.values[i] < floor {
            i /= 2;
        }
        while i + 1 < self.values.len() && norm * self.values[i + 1] >= floor {
            i += 1;
        }
        ((i + 1) as f64 * self.step).sqrt()
    }

    /// Add `flux` moving uniformly from `a` to `b` during the exposure: one sub-exposure at the
    /// middle of each of n equal parts of the track, at most a tenth of the FWHM (and 1 px) long.
    /// That keeps the centroid exact and misses a variance of (part length)^2 / 12, under 0.2 %
    /// of the image's: the FWHM is right to 0.1 %. `window` = (x0, y0, x1, y1) inclusive limits.
    #[allow(clippy::too_many_arguments)]
    /// Add a source: a star as a streak from `a` to `b`, a galaxy ([`crate::extended`]) as its
    /// light points, each such a streak (`px_per_arcsec` scales the galaxy to the detector).
    #[allow(clippy::too_many_arguments)]
    fn add_source(
        &self,
        img: &mut [f32],
        (nx, ny): (usize, usize),
        source: &GaiaStar,
        (a, b): (PixelXY, PixelXY),
        flux: f64,
        window: Option<(i64, i64, i64, i64)>,
        px_per_arcsec: f64,
    ) {
        if !crate::extended::is_galaxy(source.source_id) {
            self.add_streak(img, nx, ny, (a, b), flux, window, true);
            return;
        }
        let shape = crate::extended::shape(source.source_id, source.g_mag);
        if shape.r_e_arcsec * px_per_arcsec > self.fwhm_px {
            // Larger than the seeing: the disc itself, its blur by the seeing left out (slight for
            // the large ones; a disc of r_e near the FWHM gets too sharp a core).
            let mid = PixelXY { x: (a.x + b.x) / 2.0, y: (a.y + b.y) / 2.0 };
            add_disc(img, (nx, ny), &shape, mid, flux, window, px_per_arcsec);
            return;
        }
        let points = crate::extended::light_points(&shape);
        let share = flux / points.len().max(1) as f64;
        // A large galaxy's points lie further apart than the seeing: each spread wider, so that
        // they merge into its profile rather than stand as stars.
        let spacing_px = crate::extended::point_spacing_arcsec(&shape) * px_per_arcsec;
        let wide;
        let psf = if spacing_px > 0.5 * self.fwhm_px {
            wide = Moffat::widened(self.fwhm_px.hypot(2.0 * spacing_px), self.beta);
            wide.as_ref()
        } else {
            self
        };
        // Point samples only: the points' spread already smooths the light over each pixel.
        for (dx, dy) in points {
            let (dx, dy) = (dx * px_per_arcsec, dy * px_per_arcsec);
            let shift = |p: PixelXY| PixelXY { x: p.x + dx, y: p.y + dy };
            psf.add_streak(img, nx, ny, (shift(a), shift(b)), share, window, false);
        }
    }

    /// Add a streak of sub-exposures from `a` to `b`; a still one pixel-integrated if `fine`.
    #[allow(clippy::too_many_arguments)]
    fn add_streak(
        &self,
        img: &mut [f32],
        nx: usize,
        ny: usize,
        (a, b): (PixelXY, PixelXY),
        flux: f64,
        window: Option<(i64, i64, i64, i64)>,
        fine: bool,
    ) {
        let len = (b.x - a.x).hypot(b.y - a.y);
        let part = (0.1 * self.fwhm_px).min(1.0);
        let n = ((len / part).ceil() as usize).clamp(1, 4000);
        let w = window.unwrap_or((0, 0, nx as i64 - 1, ny as i64 - 1));
        for k in 0..n {
            let t = (k as f64 + 0.5) / n as f64;
            let x = a.x + (b.x - a.x) * t;
            let y = a.y + (b.y - a.y) * t;
            self.add(img, nx, x, y, flux / n as f64, w, fine && n == 1);
        }
    }

    /// The profile at squared radius `r2` (px^2), peak 1: closed form for beta = 2.5 (the
    /// paper's, and the default), else the table.
    #[inline]
    fn point(&self, r2: f64) -> f64 {
        if self.beta == 2.5 {
            let t = 1.0 + r2 / self.alpha2;
            1.0 / (t * t * t.sqrt())
        } else {
            let u = r2 / self.step;
            let i = u as usize;
            if i + 1 >= self.values.len() {
                return 0.0;
            }
            let f = u - i as f64;
            self.values[i] + (self.values[i + 1] - self.values[i]) * f
        }
    }

    /// For one row of the 7 x 7 px pixel-integrated core, each column's sum of the profile over
    /// its m x m sub-samples (`xs[kx][column]`, `ys[ky]`: squared offsets), summed in the order
    /// ky, then kx, as one column alone would be: the columns run in lanes (AVX2 where the CPU
    /// has it), the bits are those of a column summed by itself. The eighth lane is padding.
    fn core_sums(&self, xs: &[[f64; 8]], ys: &[f64]) -> [f64; 8] {
        if self.beta != 2.5 {
            let mut s = [0.0f64; 8];
            for &y2 in ys {
                for row in xs {
                    for (acc, &x2) in s.iter_mut().zip(row) {
                        *acc += self.point(x2 + y2);
                    }
                }
            }
            return s;
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { core_sums25_avx2(xs, ys, self.alpha2) };
        }
        core_sums25_kernel(xs, ys, self.alpha2)
    }

    /// Add one star: pixel-integrated (up to 5 x 5 sub-samples within 3 px) if `fine`, out to where it
    /// falls below 0.1 e- per pixel (1 % of the sky noise of a typical frame) or to 40 px.
    #[allow(clippy::too_many_arguments)]
    fn add(&self, img: &mut [f32], nx: usize, x: f64, y: f64, flux: f64, w: (i64, i64, i64, i64), fine: bool) {
        let norm = flux * (self.beta - 1.0) / (std::f64::consts::PI * self.alpha2);
        let rf = self.radius(norm, 0.1).min(40.0);
        let r = rf.ceil() as i64;
        let r2_max = (rf + 0.5) * (rf + 0.5);
        let (cx, cy) = (x.round() as i64, y.round() as i64);
        // Point samples at the pixel centres, row by row. For beta = 2.5 the closed form in f32
        // has no table lookups and no branches, so the row loop vectorises.
        let closed = self.beta == 2.5;
        let (inv_a2, norm32, r2_max32) = ((1.0 / self.alpha2) as f32, norm as f32, r2_max as f32);
        let (xa, xb) = ((cx - r).max(w.0), (cx + r).min(w.2));
        if xa > xb {
            return;
        }
        let x0 = (xa as f64 - x) as f32;
        // The point sample at (px, py) (its row offset dy), as the row pass computes it.
        let sample = |px: i64, dy: f64| -> f32 {
            if closed {
                let dx = x0 + (px - xa) as f32;
                let r2 = dx * dx + (dy * dy) as f32;
                let t = 1.0 + r2 * inv_a2;
                if r2 <= r2_max32 {
                    norm32 / (t * t * t.sqrt())
                } else {
                    0.0
                }
            } else {
                let dx = px as f64 - x;
                let r2 = dx * dx + dy * dy;
                if r2 <= r2_max {
                    (norm * self.point(r2)) as f32
                } else {
                    0.0
                }
            }
        };
        for py in (cy - r).max(w.1)..=(cy + r).min(w.3) {
            let dy = py as f64 - y;
            let row = &mut img[py as usize * nx + xa as usize..=py as usize * nx + xb as usize];
            if closed {
                moffat25_row(row, x0, (dy * dy) as f32, inv_a2, norm32, r2_max32);
            } else {
                for (k, v) in row.iter_mut().enumerate() {
                    *v += sample(xa + k as i64, dy);
                }
            }
        }
        // The pixel-integrated core, 7 x 7 px about the nearest pixel, replaces those point
        // samples: m x m sub-samples, their squared offsets tabulated per column and per row.
        let m = if fine { self.sub } else { 1 };
        if m > 1 {
            let mf = m as f64;
            // Squared sub-sample offsets: xs[k][c] for column c of the stamp (laid out by
            // sub-sample, so that the seven columns' sums run side by side), ys[c][k] by row.
            let (mut xs, mut ys) = ([[0.0f64; 8]; 5], [[0.0f64; 5]; 7]);
            for c in 0..7 {
                let (dx, dy) = ((cx - 3 + c as i64) as f64 - x, (cy - 3 + c as i64) as f64 - y);
                for k in 0..m {
                    let (ddx, ddy) = (dx - 0.5 + (k as f64 + 0.5) / mf, dy - 0.5 + (k as f64 + 0.5) / mf);
                    xs[k][c] = ddx * ddx;
                    ys[c][k] = ddy * ddy;
                }
            }
            for (rr, ys_row) in ys.iter().enumerate() {
                let py = cy - 3 + rr as i64;
                if py < w.1 || py > w.3 {
                    continue;
                }
                let dy = py as f64 - y;
                let sums = self.core_sums(&xs[..m], &ys_row[..m]);
                for (c, s) in sums.iter().take(7).enumerate() {
                    let px = cx - 3 + c as i64;
                    if px < xa || px > xb {
                        continue;
                    }
                    // Only where the point pass drew (the stamp's disc).
                    let added = sample(px, dy);
                    if added == 0.0 {
                        continue;
                    }
                    let i = py as usize * nx + px as usize;
                    img[i] += (norm * s / (mf * mf)) as f32 - added;
                }
            }
        }
    }
}

/// Add an exponential disc of `flux` electrons centred at `c`, point-sampled out to five scale
/// lengths (the sum over that stamp carries all the flux), within `window` if given.
fn add_disc(
    img: &mut [f32],
    (nx, ny): (usize, usize),
    shape: &crate::extended::Shape,
    c: PixelXY,
    flux: f64,
    window: Option<(i64, i64, i64, i64)>,
    px_per_arcsec: f64,
) {
    let h = shape.r_e_arcsec / 1.678 * px_per_arcsec;
    let q = shape.axis_ratio.max(0.05);
    let (major, minor) = (h / q.sqrt(), h * q.sqrt());
    let (cs, sn) = (shape.pa_rad.cos(), shape.pa_rad.sin());
    let r = (5.0 * major).ceil().min(2000.0) as i64;
    let (cx, cy) = (c.x.round() as i64, c.y.round() as i64);
    let value = |px: i64, py: i64| {
        let (dx, dy) = (px as f64 - c.x, py as f64 - c.y);
        let (u, v) = (dx * cs + dy * sn, -dx * sn + dy * cs);
        let e = ((u / major).powi(2) + (v / minor).powi(2)).sqrt();
        if e <= 5.0 {
            (-e).exp()
        } else {
            0.0
        }
    };
    let mut total = 0.0;
    for py in cy - r..=cy + r {
        for px in cx - r..=cx + r {
            total += value(px, py);
        }
    }
    if total.is_nan() || total <= 0.0 {
        return;
    }
    let w = window.unwrap_or((0, 0, nx as i64 - 1, ny as i64 - 1));
    let scale = flux / total;
    for py in (cy - r).max(w.1).max(0)..=(cy + r).min(w.3).min(ny as i64 - 1) {
        for px in (cx - r).max(w.0).max(0)..=(cx + r).min(w.2).min(nx as i64 - 1) {
            img[py as usize * nx + px as usize] += (scale * value(px, py)) as f32;
        }
    }
}

/// Seeing: fixed, drawn for each frame uniformly from a range, or wandering in time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Seeing {
    /// The same FWHM (arcsec) every frame.
    Fixed(f64),
    /// Uniform in [min, max] arcsec, a new value per frame.
    Range(f64, f64),
    /// Seeing that changes within an OB (see [`SeeingWander`]).
    Wander(SeeingWander),
}

/// Seeing wandering in time: `start * exp(x(t) - x(t0))`, so the seeing is `start` at `t0_s`,
/// with x a stationary Gaussian process of rms `sigma_ln` and correlation
/// `2 exp(-|dt|/tau) - exp(-2|dt|/tau)`: smooth over a few minutes, independent after an
/// hour. Made as a sum of [`WANDER_MODES`] cosines with frequencies drawn from that
/// correlation's spectrum and random phases (spectral synthesis): a fixed function of time for a
/// seed, so no state is kept. Each frame is then scaled by a uniform factor within `1 +- jitter`.
/// The twin's amplitude and time are Racine's (1996), see `twin::SEEING_WANDER_SIGMA_LN`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeeingWander {
    /// FWHM at `t0_s` (arcsec).
    pub start: f64,
    /// When the seeing is `start` (s, the same origin as the frames' times).
    pub t0_s: f64,
    /// Rms of ln(seeing) over a night.
    pub sigma_ln: f64,
    /// Correlation time (s).
    pub tau_s: f64,
    /// Per-frame uniform scatter (fraction).
    pub jitter: f64,
    /// Seed of the modes.
    pub seed: u64,
    /// The values a frame's seeing is kept within (arcsec; `(0, inf)`: any).
    pub range: (f64, f64),
}

/// Cosines in a [`SeeingWander`].
pub const WANDER_MODES: usize = 32;

impl SeeingWander {
    /// The time a wander is evaluated at: seconds since J2000.0 (UTC's quasi-JD), the origin
    /// the camera gives its frames and `t0_s` must share.
    pub fn time_s(utc: &ag_astrometry::UtcTime) -> f64 {
        let (jd1, jd2) = utc.jd();
        ((jd1 - 2_451_545.0) + jd2) * 86_400.0
    }

    /// The stationary process x at `t_s` seconds.
    fn x(&self, t_s: f64) -> f64 {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x5EE1_4C0D);
        let a = 1.0 / self.tau_s.max(1e-3);
        let mut x = 0.0;
        let mut modes = 0;
        while modes < WANDER_MODES {
            // The spectrum of the correlation above is proportional to
            // 1 / ((a^2 + w^2)(4 a^2 + w^2)): a Cauchy of scale a, thinned by 4 a^2 / (4 a^2 + w^2).
            let u: f64 = rng.gen_range(-0.5..0.5);
            let omega = (std::f64::consts::PI * u).tan() * a;
            let keep: f64 = rng.gen_range(0.0..1.0);
            let phase: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
            if keep < 4.0 * a * a / (4.0 * a * a + omega * omega) {
                x += (omega * t_s + phase).cos();
                modes += 1;
            }
        }
        self.sigma_ln * x * (2.0 / WANDER_MODES as f64).sqrt()
    }

    /// ln(seeing / start) at `t_s` seconds, without the per-frame jitter.
    pub fn ln_factor(&self, t_s: f64) -> f64 {
        self.x(t_s) - self.x(self.t0_s)
    }
}

impl Seeing {
    /// The seeing of one frame taken at `t_s` seconds (only a wandering seeing looks at it).
    pub fn draw(&self, rng: &mut impl Rng, t_s: f64) -> f64 {
        match *self {
            Seeing::Fixed(s) => s,
            Seeing::Range(a, b) if b > a => rng.gen_range(a..b),
            Seeing::Range(a, _) => a,
            Seeing::Wander(w) => {
                let j = if w.jitter > 0.0 { rng.gen_range(1.0 - w.jitter..1.0 + w.jitter) } else { 1.0 };
                // max, then min: a range the wrong way round gives its upper end, not a panic.
                (w.start * w.ln_factor(t_s).exp() * j).max(w.range.0).min(w.range.1)
            }
        }
    }
}

/// Rms atmospheric image motion per axis (arcsec) averaged over an exposure:
/// [`crate::twin::IMAGE_MOTION_1S_ARCSEC`] for a 1 s exposure in 0.7 arcsec seeing, scaling as
/// seeing^(5/6) (Kolmogorov tilt, fixed aperture) and as exposure^(-1/6). The tilt's temporal
/// spectrum goes as f^(-2/3) below about 0.3 v/D (Conan, Rousset & Madec 1995, JOSA A 12,
/// 1559): for a 4.2 m aperture and 10 m/s winds, below about 0.7 Hz, down to where the outer
/// scale flattens it (tens of metres: hundredths of a Hz), so an average over 1-60 s keeps
/// variance as T^(-1/3), not the T^(-1) of white noise. The tilt of a 4.2 m aperture in 0.7
/// arcsec seeing is 0.17 arcsec rms at an instant, less with the outer scale. Each frame draws
/// its own: the low-frequency correlation between frames, which a loop could follow, is not
/// modelled.
pub fn image_motion_rms_arcsec(seeing_arcsec: f64, exposure_s: f64) -> f64 {
    crate::twin::IMAGE_MOTION_1S_ARCSEC * (seeing_arcsec / 0.7).powf(5.0 / 6.0) * exposure_s.max(0.1).powf(-1.0 / 6.0)
}

/// Rms of the diagonal elements of the LIFU AG's tilt gradient (differential image motion per
/// unit separation, dimensionless) over an exposure, `scale` times Shao & Colavita's (1992, A&A
/// 262, 353) narrow-angle limit: two stars `theta` apart move apart by 540 D^(-2/3) theta
/// T^(-1/2) arcsec rms (theta in rad, D in m, T in s, for a Mauna Kea turbulence profile),
/// which for the WHT's 4.2 m is 1.0e-3 T^(-1/2), scaled as the tilt with seeing^(5/6). Over
/// the AG's 4 arcmin (plus or minus 120 arcsec from its centre) that is 0.038 arcsec at the
/// edge in a 10 s frame. The law is linear in theta while theta h < D (h the layer's height:
/// 87 arcsec for 10 km), so it overstates the field's edges for the highest layers.
pub fn tilt_gradient_rms(seeing_arcsec: f64, exposure_s: f64, scale: f64) -> f64 {
    let d_m: f64 = 4.2;
    let k = 540.0 / 206_264.806 * d_m.powf(-2.0 / 3.0);
    scale * k * (seeing_arcsec / 0.7).powf(5.0 / 6.0) * exposure_s.max(0.1).powf(-0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each fibre's own image motion has the rms asked for on each axis, is independent of the
    /// next fibre's, and is absent without a seed.
    #[test]
    fn each_fibre_sees_its_own_image_motion() {
        let conditions = ObservingConditions {
            utc: ag_astrometry::UtcTime::parse_iso("2026-03-10T22:30:00Z").unwrap(),
            site: ag_astrometry::Site::wht(),
            eop: ag_astrometry::EarthOrientation::from_arcsec(0.0, 0.0, 0.0),
            weather: ag_astrometry::Weather::wht_mean(0.65),
        };
        let actual = Pointing { ra_deg: 10.0, dec_deg: 20.0, sky_pa_deg: 0.0 };
        let mut e = Exposure::still(conditions, actual, 5.0, 0.7, None);
        e.fibre_motion_rms_arcsec = 0.05;
        assert_eq!(e.fibre_motion_mm(3, 0.06), (0.0, 0.0));
        let n = 20_000;
        let (mut sxx, mut syy, mut sxy12) = (0.0, 0.0, 0.0);
        for k in 0..n {
            e.seed = Some(k);
            let (x1, y1) = e.fibre_motion_mm(1, 1.0);
            let (x2, _) = e.fibre_motion_mm(2, 1.0);
            sxx += x1 * x1;
            syy += y1 * y1;
            sxy12 += x1 * x2;
        }
        let (rx, ry) = ((sxx / n as f64).sqrt(), (syy / n as f64).sqrt());
        // 20 000 draws: the rms is known to 0.5 %, the correlation to 0.007 (1 sigma).
        assert!((rx / 0.05 - 1.0).abs() < 0.03 && (ry / 0.05 - 1.0).abs() < 0.03, "{rx} {ry}");
        assert!((sxy12 / n as f64 / 0.05f64.powi(2)).abs() < 0.04);
    }

    /// The AVX2 builds of the row kernels give the same bits as the portable ones, so a frame
    /// (and a replay) does not depend on the machine.
    #[test]
    fn vector_kernels_match_the_portable_ones_bit_for_bit() {
        let n = 1037;
        let mut state = 7u64;
        let mut next = || {
            state = mix(state);
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        let e: Vec<f32> = (0..n).map(|_| next() * 5e4 - 10.0).collect();
        let resp: Vec<f32> = (0..n).map(|_| 0.9 + 0.2 * next()).collect();
        let z: Vec<f32> = (0..n).map(|_| 6.0 * next() - 3.0).collect();
        let c = RowConstants { sky: 25.0, bias: 1000.0, inv_gain: 0.8, rn2: 25.0, sat: 65535.0 };
        let mut a = e.clone();
        adu_row_portable(&mut a, &resp, &z, &c);
        let mut b = e.clone();
        adu_row(&mut b, &resp, &z, &c);
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        let mut m1 = vec![0.5f32; 81];
        let mut m2 = m1.clone();
        moffat25_row_kernel(&mut m1, -40.3, 2.7, 0.07, 1234.5, 1600.0);
        moffat25_row(&mut m2, -40.3, 2.7, 0.07, 1234.5, 1600.0);
        assert!(m1.iter().zip(&m2).all(|(x, y)| x.to_bits() == y.to_bits()));
        // Inside the radius the profile was added, outside not.
        assert!(m1[40] > 700.0 && m1[0] == 0.5, "{} {}", m1[40], m1[0]);
    }
}
