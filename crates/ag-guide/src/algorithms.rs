//! The guide loop's plug-ins, in the spirit of PHD2's guide algorithms: each role is a trait or
//! a small type with the present behaviours as implementations, chosen by name in the
//! configuration, never by an `if` in the loop.
//!
//! - [`GuideAlgorithm`]: from the stars measured on a guide frame to the error estimate.
//!   [`GuideStarXy`] (`guide_star_xy`, the paper's baseline: one guide star, x and y only) and
//!   [`MultiStarKalman`] (`multi_star_kalman`: every matched unblended star, rotation through a
//!   Kalman filter with an outlier gate and a conditioning monitor, translation at the filtered
//!   rotation). [`GuideAlgorithmKind`] names them; [`GuideAlgorithmKind::build`] makes one.
//! - [`DriftIntegral`]: the AG's slow integral of the measured error (LIFU and MOS).
//! - [`CorrectionLimits`]: the maximum step (an error beyond it is not sent) and an optional
//!   maximum rate (a correction is cut to what the rate allows since the last one).
//! - [`RotationKalman`]: the filter inside `multi_star_kalman`.

use ag_astrometry::{PixelXY, PlateXY};
use ag_devices::GuideCorrection;
use ag_match::{fit_rigid, PointPair, RigidConfig};
use serde::{Deserialize, Serialize};

use crate::telemetry::FrameStatus;

/// A guide star measured on a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StarPair {
    /// Index in the reference stars.
    pub index: usize,
    /// Expected plate position (mm).
    pub expected: PlateXY,
    /// Measured plate position (mm).
    pub measured: PlateXY,
    /// Position error (mm, 1 sigma per axis, blending included).
    pub sigma_mm: f64,
    /// SNR.
    pub snr: f64,
    /// FWHM (px).
    pub fwhm_px: f64,
    /// Expected detector position (px).
    pub expected_px: PixelXY,
    /// Flux (e-).
    pub flux: f64,
}

/// A guide frame's error estimate on the plate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Rotation of measured against expected about the plate origin (rad).
    pub rotation_rad: f64,
    /// Its variance (rad^2; 0 when not measured).
    pub rotation_variance: f64,
    /// Translation (mm).
    pub translation_mm: (f64, f64),
    /// The frame's status (rotation used, outlier, degenerate, off).
    pub status: FrameStatus,
    /// Whether the rotation is known well enough to correct.
    pub rotation_usable: bool,
}

/// From a guide frame's measured stars to its error estimate.
pub trait GuideAlgorithm: std::fmt::Debug + Send {
    /// Its name in the configuration.
    fn name(&self) -> &'static str;
    /// Measure only the guide star (else every unblended star on the detector).
    fn guide_star_only(&self) -> bool;
    /// Whether it measures rotation at all (telemetry reports none, not zero, when not).
    fn measures_rotation(&self) -> bool;
    /// The estimate from `pairs` (non-empty; `guide` is the guide star's index), `dt` s after
    /// the previous frame; rigid fits are made about `centre_mm`.
    fn estimate(&mut self, pairs: &[StarPair], guide: usize, dt: f64, centre_mm: (f64, f64)) -> Estimate;
    /// The correction just sent will remove this plate rotation (rad) through the TCS loop.
    fn sent(&mut self, plate_rotation_rad: f64);
    /// The field moved (a dither): what followed the old positions no longer applies.
    fn dithered(&mut self);
    /// Something the operator should know, once (after the estimate that showed it).
    fn notice(&mut self) -> Option<String> {
        None
    }
}

/// The guide algorithms by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GuideAlgorithmKind {
    /// [`GuideStarXy`].
    GuideStarXy,
    /// [`MultiStarKalman`].
    MultiStarKalman,
}

impl std::str::FromStr for GuideAlgorithmKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "guide_star_xy" => Ok(Self::GuideStarXy),
            "multi_star_kalman" => Ok(Self::MultiStarKalman),
            other => Err(format!("{other:?} is not a guide algorithm (guide_star_xy, multi_star_kalman)")),
        }
    }
}

/// The settings of [`MultiStarKalman`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KalmanSettings {
    /// Gain the TCS applies to guide corrections (for the filter's prediction).
    pub tcs_gain: f64,
    /// Random-walk process noise (rad^2 per s).
    pub process_rad2_per_s: f64,
    /// Rotation is measured from this many stars on.
    pub min_stars: usize,
    /// Sigma clipping of the per-frame rigid fit.
    pub clip_sigma: f64,
    /// Rotation measurements worse than this (1 sigma, deg) are not used.
    pub max_sigma_deg: f64,
    /// Rotation is corrected only once the filter's sigma is below this (deg).
    pub enable_sigma_deg: f64,
    /// The rotation error as guiding begins: 0 (acquisition has just removed what it measured)
    /// to this 1 sigma (deg), what acquisition knew; `None`: the first measurement starts the
    /// filter. A guide frame of three stars must not set the rotation alone: at the LIFU's 94
    /// mm from the AG detector, 23 mdeg taken from one such frame and used for the translation
    /// there put the target 0.7 arcsec off (the twin, seed 368 of the paper's dataset).
    pub start_sigma_deg: Option<f64>,
    /// Each star's position error that every frame shares (plate mm, 1 sigma): a catalogue
    /// entry at an unresolved binary's photocentre, a blend, a galaxy listed as a star. Frames
    /// cannot average it away; through the fit's weights
    /// ([`systematic_rotation_variance`]) it is the prior of the rotation it puts into every
    /// fit of the same stars ([`BiasedRotationKalman`]'s `b`), large where two bright stars
    /// close together outweigh the rest.
    pub systematic_mm: f64,
}

impl GuideAlgorithmKind {
    /// The algorithm, ready for an OB.
    pub fn build(self, kalman: KalmanSettings) -> Box<dyn GuideAlgorithm> {
        match self {
            Self::GuideStarXy => Box::new(GuideStarXy),
            Self::MultiStarKalman => Box::new(MultiStarKalman::new(kalman)),
        }
    }
}

/// The paper's WEAVE algorithm: the guide star's offset from its guide pixel, x and y only.
#[derive(Debug, Clone, Copy, Default)]
pub struct GuideStarXy;

impl GuideAlgorithm for GuideStarXy {
    fn name(&self) -> &'static str {
        "guide_star_xy"
    }
    fn guide_star_only(&self) -> bool {
        true
    }
    fn measures_rotation(&self) -> bool {
        false
    }
    fn estimate(&mut self, pairs: &[StarPair], guide: usize, _dt: f64, _centre_mm: (f64, f64)) -> Estimate {
        let p = pairs.iter().find(|p| p.index == guide).unwrap_or(&pairs[0]);
        Estimate {
            rotation_rad: 0.0,
            rotation_variance: 0.0,
            translation_mm: (p.measured.x_mm - p.expected.x_mm, p.measured.y_mm - p.expected.y_mm),
            status: FrameStatus::Guiding,
            rotation_usable: false,
        }
    }
    fn sent(&mut self, _plate_rotation_rad: f64) {}
    fn dithered(&mut self) {}
}

/// Every measured star: the rotation from a weighted rigid fit, through a
/// [`BiasedRotationKalman`] (predicted by what the TCS removed, gated at 4 sigma, the guide
/// stars' shared error kept apart from the rotation, corrected only once its sigma is below
/// `enable_sigma_deg`: the conditioning monitor), a star whose scatter about the fits stands
/// out against the others' weighing less ([`ScatterWeights`]), and the translation as the
/// weighted mean at the filtered rotation.
#[derive(Debug, Clone)]
pub struct MultiStarKalman {
    settings: KalmanSettings,
    filter: BiasedRotationKalman,
    last_sent: f64,
    /// The shared rotation has been reported.
    told: bool,
    scatter: ScatterWeights,
}

/// Per reference star, how far it scatters about the frames' rigid fits against its own stated
/// error: the running mean over about ten frames of its squared normalised residual per axis,
/// z = r^2 / (2 sigma^2). A star whose z exceeds [`ScatterWeights::STANDS_OUT`] times the
/// median z of the frame's stars has its variance inflated by the excess, so it weighs as a
/// star that scatters that much; stars whose stated errors are too small alike keep their
/// relative weights.
#[derive(Debug, Clone, Default)]
pub struct ScatterWeights {
    stars: std::collections::HashMap<usize, (f64, u32)>,
}

impl ScatterWeights {
    /// How many times the median normalised scatter (in variance) a star may show before it
    /// weighs less: 2, 1.4 times the median in rms. Over ten frames of two axes an honest star's
    /// z has a spread of about 30 % (chi-square of 20 degrees of freedom: beyond twice its mean
    /// in 0.5 % of frames, and then only just). 4 left the unit test's wandering star turning
    /// the filter by 9.4 mdeg (its pull on the fit raises the others' scatter, and the median
    /// with it); 1 and 0.5 helped seed 321 of the paper's LIFU OBs but made seed 62 worse.
    pub const STANDS_OUT: f64 = 2.0;
    /// Frames a star must have been in the fits before its scatter counts.
    pub const MIN_FRAMES: u32 = 5;
    /// Weight of the newest frame in the running mean (about ten frames).
    const GAIN: f64 = 0.1;

    /// The variance factor (>= 1) of each of `pairs`.
    pub fn factors(&self, pairs: &[StarPair]) -> Vec<f64> {
        let z: Vec<Option<f64>> = pairs
            .iter()
            .map(|p| self.stars.get(&p.index).filter(|(_, n)| *n >= Self::MIN_FRAMES).map(|(z, _)| *z))
            .collect();
        let mut known: Vec<f64> = z.iter().flatten().copied().filter(|v| v.is_finite()).collect();
        if known.len() < 3 {
            return vec![1.0; pairs.len()];
        }
        known.sort_by(f64::total_cmp);
        let median = known[known.len() / 2];
        if median.is_nan() || median <= 0.0 {
            return vec![1.0; pairs.len()];
        }
        z.iter().map(|z| z.map_or(1.0, |z| (z / (Self::STANDS_OUT * median)).max(1.0))).collect()
    }

    /// Take in a fit's residuals (mm, per pair; NaN where not computed).
    pub fn record(&mut self, pairs: &[StarPair], residuals: &[f64]) {
        for (p, r) in pairs.iter().zip(residuals) {
            let s2 = p.sigma_mm * p.sigma_mm;
            if !(r.is_finite() && s2.is_finite() && s2 > 0.0) {
                continue;
            }
            let z = r * r / (2.0 * s2);
            let e = self.stars.entry(p.index).or_insert((z, 0));
            e.0 += Self::GAIN * (z - e.0);
            e.1 = e.1.saturating_add(1);
        }
    }
}

impl MultiStarKalman {
    /// A fresh filter.
    pub fn new(settings: KalmanSettings) -> Self {
        let filter = match settings.start_sigma_deg {
            Some(s) if s.is_finite() && s > 0.0 => BiasedRotationKalman::starting(0.0, s.to_radians().powi(2)),
            _ => BiasedRotationKalman::default(),
        };
        MultiStarKalman { settings, filter, last_sent: 0.0, told: false, scatter: ScatterWeights::default() }
    }

    /// Predict, then update from this frame's rigid fit; the frame's status.
    fn update_rotation(&mut self, pairs: &[StarPair], dt: f64, centre_mm: (f64, f64)) -> FrameStatus {
        let c = self.settings;
        // Predict: the TCS removed gain x what was sent last time.
        self.filter.predict(c.tcs_gain * self.last_sent, c.process_rad2_per_s, dt);
        if pairs.len() < c.min_stars {
            return FrameStatus::RotOff;
        }
        // A bright star whose centroid wanders with the seeing (an uncatalogued companion, a
        // galaxy listed as a star) turned every fit of a sparse field by tens of mdeg, which the
        // rotator then followed (seed 140 of the paper's LIFU OBs): it weighs as it scatters.
        let factors = self.scatter.factors(pairs);
        let pp: Vec<PointPair> = pairs
            .iter()
            .zip(&factors)
            .map(|(p, f)| {
                let w = 1.0 / (p.sigma_mm * p.sigma_mm * f);
                PointPair {
                    rx: p.expected.x_mm,
                    ry: p.expected.y_mm,
                    mx: p.measured.x_mm,
                    my: p.measured.y_mm,
                    wx: w,
                    wy: w,
                }
            })
            .collect();
        let rc = RigidConfig {
            centre: centre_mm,
            // Relative weights: the covariance is scaled by the reduced chi-square, so an
            // optimistic centroid error does not make the filter overconfident.
            weights_are_inverse_variances: false,
            clip_sigma: Some(c.clip_sigma),
            ..RigidConfig::default()
        };
        let Ok(fit) = fit_rigid(&pp, &rc) else { return FrameStatus::Guiding };
        self.scatter.record(pairs, &fit.residuals);
        let var = fit.covariance[0][0];
        let good = fit.rotation_solved && var.is_finite() && var.sqrt().to_degrees() < c.max_sigma_deg;
        if !good {
            return FrameStatus::RotDegenerate;
        }
        let shared = systematic_rotation_variance(&pp, &fit.used, c.systematic_mm);
        match self.filter.update(fit.rotation_rad, var, if shared.is_finite() { shared } else { 0.0 }) {
            RotationUpdate::Used => FrameStatus::Guiding,
            RotationUpdate::Outlier => FrameStatus::RotOutlier,
        }
    }
}

/// The variance (rad^2) a rigid fit's rotation gets from an error of `sigma_mm` per axis on
/// each star, the same in every frame, with the fit's weights: sigma^2 sum(w^2 r^2) /
/// (sum(w r^2))^2, radii about the weighted centroid of the stars used.
pub fn systematic_rotation_variance(pairs: &[PointPair], used: &[bool], sigma_mm: f64) -> f64 {
    let kept = || pairs.iter().zip(used).filter(|(_, u)| **u).map(|(p, _)| p);
    let w: f64 = kept().map(|p| p.wx).sum();
    if w.is_nan() || w <= 0.0 {
        return f64::INFINITY;
    }
    let (gx, gy) = (kept().map(|p| p.wx * p.rx).sum::<f64>() / w, kept().map(|p| p.wx * p.ry).sum::<f64>() / w);
    let r2 = |p: &PointPair| (p.rx - gx).powi(2) + (p.ry - gy).powi(2);
    let s1: f64 = kept().map(|p| p.wx * r2(p)).sum();
    let s2: f64 = kept().map(|p| p.wx * p.wx * r2(p)).sum();
    if s1.is_nan() || s1 <= 0.0 {
        return f64::INFINITY;
    }
    sigma_mm * sigma_mm * s2 / (s1 * s1)
}

/// Translation with the rotation fixed at `rot` (weighted mean of the stars' offsets).
fn weighted_translation(pairs: &[StarPair], rot: f64) -> (f64, f64) {
    let (sn, cs) = rot.sin_cos();
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    for p in pairs {
        let w = 1.0 / (p.sigma_mm * p.sigma_mm);
        sx += w * (p.measured.x_mm - (cs * p.expected.x_mm - sn * p.expected.y_mm));
        sy += w * (p.measured.y_mm - (sn * p.expected.x_mm + cs * p.expected.y_mm));
        sw += w;
    }
    (sx / sw, sy / sw)
}

impl GuideAlgorithm for MultiStarKalman {
    fn name(&self) -> &'static str {
        "multi_star_kalman"
    }
    fn guide_star_only(&self) -> bool {
        false
    }
    fn measures_rotation(&self) -> bool {
        true
    }
    fn estimate(&mut self, pairs: &[StarPair], _guide: usize, dt: f64, centre_mm: (f64, f64)) -> Estimate {
        let status = self.update_rotation(pairs, dt, centre_mm);
        let var = self.filter.variance();
        let usable = self.filter.initialised() && var.sqrt().to_degrees() < self.settings.enable_sigma_deg;
        // A rotation not known well enough for the rotator is not known well enough to move
        // the translation at the LIFU centre, 94 mm away, either: there, 0 (what acquisition
        // left).
        let rot = if usable { self.filter.rotation() } else { 0.0 };
        Estimate {
            rotation_rad: rot,
            rotation_variance: var,
            translation_mm: weighted_translation(pairs, rot),
            status,
            rotation_usable: usable,
        }
    }
    fn sent(&mut self, plate_rotation_rad: f64) {
        self.last_sent = plate_rotation_rad;
    }
    fn dithered(&mut self) {
        self.last_sent = 0.0;
    }
    /// Once the guide stars' shared rotation is three times its prior and above the enabling
    /// sigma: the loop holds a rotation its stars disagree with, which the operator should know.
    fn notice(&mut self) -> Option<String> {
        let (b, prior) = (self.filter.bias(), self.filter.bias_prior());
        let big = b.abs() > 3.0 * prior.sqrt() && b.abs().to_degrees() > self.settings.enable_sigma_deg;
        (big && !self.told).then(|| {
            self.told = true;
            format!(
                "the guide stars read the rotation at least {:.0} mdeg from acquisition's, frame after frame: taken as their \
                 shared error (a binary, a blend, a galaxy among them?); the rotation is held at acquisition's and only \
                 its changes are followed",
                b.abs().to_degrees() * 1e3
            )
        })
    }
}

/// The AG's own slow integral of the measured error, added to each correction, so that a steady
/// drift leaves no lag (the TCS's fixed-gain integrator alone trails a ramp by the drift per
/// frame over its gain: 0.1-0.2 arcsec for the drifts of the paper's Fig. 11).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftIntegral {
    /// Gain on the integral (0 disables).
    pub gain: f64,
    /// Largest correction the integral may add (arcsec).
    pub limit_arcsec: f64,
    /// Largest rotation it may add (deg).
    pub limit_rot_deg: f64,
    sum: (f64, f64, f64),
}

impl DriftIntegral {
    /// An empty integral.
    pub fn new(gain: f64, limit_arcsec: f64, limit_rot_deg: f64) -> Self {
        DriftIntegral { gain, limit_arcsec, limit_rot_deg, sum: (0.0, 0.0, 0.0) }
    }

    /// Whether it runs at all.
    pub fn enabled(&self) -> bool {
        self.gain > 0.0
    }

    /// Forget the past (after a dither: the old error no longer applies).
    pub fn reset(&mut self) {
        self.sum = (0.0, 0.0, 0.0);
    }

    /// Add this frame's measured error (arcsec, arcsec, deg) and add the integral's share to the
    /// correction.
    pub fn apply(&mut self, dx: f64, dy: f64, drot: f64, correction: &mut GuideCorrection) {
        if !self.enabled() {
            return;
        }
        let lim = self.limit_arcsec / self.gain;
        let rlim = self.limit_rot_deg / self.gain;
        self.sum.0 = (self.sum.0 + dx).clamp(-lim, lim);
        self.sum.1 = (self.sum.1 + dy).clamp(-lim, lim);
        self.sum.2 = (self.sum.2 + drot).clamp(-rlim, rlim);
        correction.dx_arcsec += self.gain * self.sum.0;
        correction.dy_arcsec += self.gain * self.sum.1;
        correction.drot_deg += self.gain * self.sum.2;
    }
}

/// What the rotation filter made of a measurement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RotationUpdate {
    /// Used (or the filter started from it).
    Used,
    /// More than 4 sigma from the prediction: not used.
    Outlier,
}

/// A one-state Kalman filter on the plate rotation error (rad), random-walk process noise. An
/// outlier gate rejects a measurement more than 4 sigma from the prediction (a misidentified or
/// blended star, a cosmic ray); three in a row are believed (the rotator really moved) and the
/// filter restarts from the measurement.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RotationKalman {
    x: f64,
    p: f64,
    initialised: bool,
    rejected: u32,
}

impl RotationKalman {
    /// Outliers in a row after which a measurement is believed.
    pub const MAX_REJECTED: u32 = 3;

    /// The estimate (plate rad), 0 before the first measurement.
    pub fn rotation(&self) -> f64 {
        if self.initialised {
            self.x
        } else {
            0.0
        }
    }

    /// The estimate's variance (rad^2; 0 before the first measurement).
    pub fn variance(&self) -> f64 {
        self.p
    }

    /// Whether a measurement has been taken.
    pub fn initialised(&self) -> bool {
        self.initialised
    }

    /// Predict: the TCS removed `removed` (plate rad) since the last frame; `q_per_s` (rad^2/s)
    /// of random walk over `dt` seconds.
    pub fn predict(&mut self, removed: f64, q_per_s: f64, dt: f64) {
        if self.initialised {
            self.x -= removed;
            self.p += q_per_s * dt;
        }
    }

    /// Update with a measurement `z` of variance `var`.
    pub fn update(&mut self, z: f64, var: f64) -> RotationUpdate {
        let nu = z - self.x;
        let gate = 16.0 * (self.p + var);
        if self.initialised && nu * nu > gate && self.rejected < Self::MAX_REJECTED {
            self.rejected += 1;
            RotationUpdate::Outlier
        } else if self.initialised && self.rejected < Self::MAX_REJECTED {
            let k = self.p / (self.p + var);
            self.x += k * nu;
            self.p *= 1.0 - k;
            self.rejected = 0;
            RotationUpdate::Used
        } else {
            *self = RotationKalman { x: z, p: var, initialised: true, rejected: 0 };
            RotationUpdate::Used
        }
    }
}

/// The rotation error `x` (plate rad) and the rotation `b` that the guide stars' shared errors
/// put into every fit of them, which the frames measure together, `z = x + b`. `b` stays (the
/// same stars, the same errors); `x` is a random walk moved by what the TCS removes. Started
/// from what acquisition knew of `x` (its full-frame fits: longer exposures, more stars), a
/// configuration whose two bright stars disagree with their predicted places reads the constant
/// disagreement as `b` and the rotator's drift, a change, as `x`: the loop holds the rotation
/// acquisition left instead of nulling a biased reading (in the twin, seed 294 of the paper's
/// dataset: a constant -80 mdeg read as rotation took the rotator to +78 mdeg). The gate and the
/// three-outlier restart are [`RotationKalman`]'s; a restart believes the rotator moved and keeps
/// `b`. Without a start, the first measurement is all rotation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BiasedRotationKalman {
    /// (x, b).
    s: (f64, f64),
    /// Covariance of (x, b).
    p: [[f64; 2]; 2],
    /// `x` known (a start or a first measurement).
    initialised: bool,
    /// `b`'s variance set (at the first measurement).
    biased: bool,
    rejected: u32,
    /// `b`'s prior variance.
    b_prior: f64,
}

impl BiasedRotationKalman {
    /// Knowing `x` with variance `px` before any measurement.
    pub fn starting(x: f64, px: f64) -> Self {
        BiasedRotationKalman { s: (x, 0.0), p: [[px, 0.0], [0.0, 0.0]], initialised: true, ..Self::default() }
    }

    /// The rotation estimate (plate rad), 0 before the first measurement.
    pub fn rotation(&self) -> f64 {
        if self.initialised {
            self.s.0
        } else {
            0.0
        }
    }

    /// The rotation's variance (rad^2).
    pub fn variance(&self) -> f64 {
        self.p[0][0]
    }

    /// The shared error's rotation (plate rad).
    pub fn bias(&self) -> f64 {
        self.s.1
    }

    /// Its prior variance (rad^2; 0 before the first measurement).
    pub fn bias_prior(&self) -> f64 {
        self.b_prior
    }

    /// Whether the rotation is known.
    pub fn initialised(&self) -> bool {
        self.initialised
    }

    /// See [`RotationKalman::predict`].
    pub fn predict(&mut self, removed: f64, q_per_s: f64, dt: f64) {
        if self.initialised {
            self.s.0 -= removed;
            self.p[0][0] += q_per_s * dt;
        }
    }

    /// Update with a fit's rotation `z` of variance `var`, whose stars' shared error turns it
    /// with the variance `shared` (rad^2: `b`'s prior, at the first measurement).
    pub fn update(&mut self, z: f64, var: f64, shared: f64) -> RotationUpdate {
        let shared = if shared.is_finite() { shared.max(0.0) } else { 0.0 };
        if !self.initialised {
            *self = BiasedRotationKalman {
                s: (z, 0.0),
                p: [[var, 0.0], [0.0, shared]],
                initialised: true,
                biased: true,
                rejected: 0,
                b_prior: shared,
            };
            return RotationUpdate::Used;
        }
        if !self.biased {
            self.biased = true;
            self.p[1][1] = shared;
            self.b_prior = shared;
        }
        let p = self.p;
        let nu = z - self.s.0 - self.s.1;
        let s = p[0][0] + p[0][1] + p[1][0] + p[1][1] + var;
        if nu * nu > 16.0 * s && self.rejected < RotationKalman::MAX_REJECTED {
            self.rejected += 1;
            return RotationUpdate::Outlier;
        }
        if self.rejected >= RotationKalman::MAX_REJECTED {
            // Believed: the rotator moved; the shared error stays.
            self.s.0 = z - self.s.1;
            self.p = [[var + p[1][1], -p[1][1]], [-p[1][1], p[1][1]]];
            self.rejected = 0;
            return RotationUpdate::Used;
        }
        let k = ((p[0][0] + p[0][1]) / s, (p[1][0] + p[1][1]) / s);
        self.s.0 += k.0 * nu;
        self.s.1 += k.1 * nu;
        // P = (I - K H) P with H = [1, 1].
        let hp = (p[0][0] + p[1][0], p[0][1] + p[1][1]);
        self.p = [[p[0][0] - k.0 * hp.0, p[0][1] - k.0 * hp.1], [p[1][0] - k.1 * hp.0, p[1][1] - k.1 * hp.1]];
        self.rejected = 0;
        RotationUpdate::Used
    }
}

/// The correction limits. The maximum step is a gate: an error beyond it is not sent (a
/// misidentification or a jump, not a guide error the loop should chase). The maximum rate,
/// when set, cuts a correction to what the rate allows over the time since the previous frame
/// (the TCS then catches up over several frames instead of jumping).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectionLimits {
    /// Largest translation (arcsec).
    pub max_arcsec: f64,
    /// Largest rotation (deg).
    pub max_rot_deg: f64,
    /// Largest translation per second of time between frames (arcsec/s); none: no limit.
    pub max_rate_arcsec_per_s: Option<f64>,
}

impl CorrectionLimits {
    /// Whether an error of (dx, dy) arcsec and `drot` deg is beyond the maximum step.
    pub fn refuses(&self, dx: f64, dy: f64, drot: f64) -> bool {
        dx.hypot(dy) > self.max_arcsec || drot.abs() > self.max_rot_deg
    }

    /// Cut the translation of `c` to the maximum rate over `dt` s; whether it was cut.
    pub fn limit_rate(&self, c: &mut GuideCorrection, dt: f64) -> bool {
        let Some(rate) = self.max_rate_arcsec_per_s else { return false };
        let size = c.dx_arcsec.hypot(c.dy_arcsec);
        let allowed = rate * dt.max(0.0);
        if size > allowed && size > 0.0 {
            let f = allowed / size;
            c.dx_arcsec *= f;
            c.dy_arcsec *= f;
            true
        } else {
            false
        }
    }
}

/// A unit normal deviate from a xorshift state (twelve uniforms less six): noise for tests.
#[cfg(test)]
pub(crate) fn test_normal(state: &mut u64) -> f64 {
    (0..12)
        .map(|_| {
            *state ^= *state << 13;
            *state ^= *state >> 7;
            *state ^= *state << 17;
            (*state >> 11) as f64 / (1u64 << 53) as f64
        })
        .sum::<f64>()
        - 6.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_integral_is_clamped_and_reset() {
        let mut d = DriftIntegral::new(0.05, 1.0, 0.05);
        let mut c = GuideCorrection { dx_arcsec: 0.0, dy_arcsec: 0.0, drot_deg: 0.0 };
        for _ in 0..1000 {
            c = GuideCorrection { dx_arcsec: 0.0, dy_arcsec: 0.0, drot_deg: 0.0 };
            d.apply(1.0, -1.0, 1.0, &mut c);
        }
        assert!((c.dx_arcsec - 1.0).abs() < 1e-12 && (c.dy_arcsec + 1.0).abs() < 1e-12);
        assert!((c.drot_deg - 0.05).abs() < 1e-12);
        d.reset();
        let mut c = GuideCorrection { dx_arcsec: 0.0, dy_arcsec: 0.0, drot_deg: 0.0 };
        d.apply(0.2, 0.0, 0.0, &mut c);
        assert!((c.dx_arcsec - 0.01).abs() < 1e-12);
        let mut off = DriftIntegral::new(0.0, 1.0, 0.05);
        let mut c = GuideCorrection { dx_arcsec: 0.3, dy_arcsec: 0.0, drot_deg: 0.0 };
        off.apply(1.0, 1.0, 1.0, &mut c);
        assert_eq!(c.dx_arcsec, 0.3);
    }

    #[test]
    fn the_rate_limit_cuts_and_the_step_gate_refuses() {
        let mut l = CorrectionLimits { max_arcsec: 5.0, max_rot_deg: 0.2, max_rate_arcsec_per_s: None };
        assert!(l.refuses(4.0, 3.1, 0.0) && l.refuses(0.0, 0.0, 0.3) && !l.refuses(3.0, 3.0, 0.1));
        let mut c = GuideCorrection { dx_arcsec: 3.0, dy_arcsec: 4.0, drot_deg: 0.01 };
        assert!(!l.limit_rate(&mut c, 1.0), "no rate limit by default");
        l.max_rate_arcsec_per_s = Some(0.5);
        assert!(l.limit_rate(&mut c, 2.0));
        assert!(
            (c.dx_arcsec.hypot(c.dy_arcsec) - 1.0).abs() < 1e-12 && (c.dx_arcsec / c.dy_arcsec - 0.75).abs() < 1e-12
        );
        assert_eq!(c.drot_deg, 0.01);
        assert!(!l.limit_rate(&mut c, 10.0));
    }

    #[test]
    fn the_baseline_measures_the_guide_star_only_and_the_kalman_all() {
        let p = |index, dx: f64| StarPair {
            index,
            expected: PlateXY { x_mm: index as f64, y_mm: -(index as f64) },
            measured: PlateXY { x_mm: index as f64 + dx, y_mm: -(index as f64) },
            sigma_mm: 0.001,
            snr: 50.0,
            fwhm_px: 3.0,
            expected_px: PixelXY { x: 0.0, y: 0.0 },
            flux: 1e4,
        };
        let pairs = [p(0, 0.01), p(1, 0.03), p(2, 0.02)];
        let k = KalmanSettings {
            tcs_gain: 0.3,
            process_rad2_per_s: 1e-12,
            min_stars: 3,
            clip_sigma: 3.0,
            max_sigma_deg: 0.1,
            enable_sigma_deg: 0.01,
            start_sigma_deg: None,
            systematic_mm: 0.0,
        };
        let mut b = GuideAlgorithmKind::GuideStarXy.build(k);
        let e = b.estimate(&pairs, 1, 5.0, (0.0, 0.0));
        assert_eq!(e.translation_mm, (pairs[1].measured.x_mm - 1.0, 0.0));
        assert!(b.guide_star_only() && !b.measures_rotation() && !e.rotation_usable);
        let mut m = "multi_star_kalman".parse::<GuideAlgorithmKind>().unwrap().build(k);
        let e = m.estimate(&pairs, 1, 5.0, (0.0, 0.0));
        assert!(!m.guide_star_only() && m.measures_rotation());
        assert!(e.translation_mm.0 > 0.0099 && e.translation_mm.0 < 0.0301, "a mean of all three: {e:?}");
        assert!("kalman".parse::<GuideAlgorithmKind>().is_err());
    }

    /// Three stars 10 mm apart turned by 23 mdeg, each 3-4 um off: a fit of about 20 mdeg sigma.
    /// Alone it would set the rotation (and, once usable, at the LIFU's 94 mm lever arm the
    /// translation there); started from what acquisition knew (0 +/- 2 mdeg), the filter moves
    /// by the Kalman gain only.
    #[test]
    fn guiding_starts_from_what_acquisition_knew_of_the_rotation() {
        let rot = 23e-3_f64.to_radians();
        let (sn, cs) = rot.sin_cos();
        let p = |index, x: f64, y: f64, n: (f64, f64)| StarPair {
            index,
            expected: PlateXY { x_mm: x, y_mm: y },
            measured: PlateXY { x_mm: cs * x - sn * y + n.0, y_mm: sn * x + cs * y + n.1 },
            sigma_mm: 0.003,
            snr: 30.0,
            fwhm_px: 3.0,
            expected_px: PixelXY { x: 0.0, y: 0.0 },
            flux: 1e4,
        };
        let pairs =
            [p(0, -10.0, 0.0, (0.004, -0.003)), p(1, 10.0, 0.0, (-0.003, 0.004)), p(2, 0.0, 10.0, (0.002, -0.004))];
        let settings = |start_sigma_deg| KalmanSettings {
            tcs_gain: 0.3,
            process_rad2_per_s: 1e-12,
            min_stars: 3,
            clip_sigma: 5.0,
            max_sigma_deg: 0.1,
            enable_sigma_deg: 0.01,
            start_sigma_deg,
            systematic_mm: 0.0,
        };
        let mut m = MultiStarKalman::new(settings(None));
        let alone = m.estimate(&pairs, 0, 5.0, (0.0, 0.0));
        let (own, v) = (m.filter.rotation(), alone.rotation_variance);
        assert!(own.abs() > 10e-3_f64.to_radians() && !alone.rotation_usable, "{own} {alone:?}");
        // Not usable: the translation is taken at acquisition's rotation, not at this one.
        assert_eq!((alone.rotation_rad, alone.translation_mm), (0.0, weighted_translation(&pairs, 0.0)));
        // The prior, grown by the random walk over the frame's 5 s.
        let prior = 2e-3_f64.to_radians().powi(2) + 1e-12 * 5.0;
        let e = MultiStarKalman::new(settings(Some(2e-3))).estimate(&pairs, 0, 5.0, (0.0, 0.0));
        let gained = own * prior / (prior + v);
        assert!((e.rotation_rad - gained).abs() < 1e-9, "{} against {gained}", e.rotation_rad);
        assert!(e.rotation_rad.abs() < 0.2 * own.abs() && e.rotation_usable, "{e:?}");
    }

    /// With equal weights the shared error's rotation variance is the fit's own for that error
    /// (ag-match's covariance, weights as inverse variances). Two bright stars 2 mm apart
    /// outweigh four faint ones (1/300 the weight, 8.5 mm out): these halve it, where with equal
    /// weights they would lower it a hundredfold.
    #[test]
    fn a_shared_error_turns_the_fit_by_what_its_weights_say() {
        let pp = |x: f64, y: f64, w: f64| PointPair { rx: x, ry: y, mx: x, my: y, wx: w, wy: w };
        let s = 0.002_f64;
        let equal: Vec<PointPair> = [(-3.0, 1.0), (2.0, -4.0), (5.0, 5.0), (-6.0, -2.0)]
            .iter()
            .map(|&(x, y)| pp(x, y, 1.0 / (s * s)))
            .collect();
        let rc = RigidConfig { weights_are_inverse_variances: true, ..RigidConfig::default() };
        let fit = fit_rigid(&equal, &rc).unwrap();
        let shared = systematic_rotation_variance(&equal, &fit.used, s);
        assert!((shared / fit.covariance[0][0] - 1.0).abs() < 1e-6, "{shared} against {}", fit.covariance[0][0]);
        let bright = [pp(0.0, -1.0, 1.0), pp(0.0, 1.0, 1.0)];
        let faint = [pp(-6.0, -6.0, 3e-3), pp(6.0, 6.0, 3e-3), pp(-6.0, 6.0, 3e-3), pp(6.0, -6.0, 3e-3)];
        let two = systematic_rotation_variance(&bright, &[true; 2], s);
        assert!((two - s * s / 2.0).abs() < 1e-15, "two stars 2 mm apart: {two}");
        let all: Vec<PointPair> = bright.iter().chain(faint.iter()).copied().collect();
        let weighted = systematic_rotation_variance(&all, &[true; 6], s);
        let mut alike = all.clone();
        alike.iter_mut().for_each(|p| (p.wx, p.wy) = (1.0, 1.0));
        let unweighted = systematic_rotation_variance(&alike, &[true; 6], s);
        assert!(weighted > 0.3 * two && unweighted < two / 30.0, "{weighted} {unweighted} against {two}");
        assert!(systematic_rotation_variance(&all, &[false; 6], s).is_infinite());
    }

    /// The twin's seed 294 in miniature: guide frames read the rotation 80 mdeg low (two bright
    /// stars that disagree with their predicted places), 35 mdeg noise each, while the rotator drifts 0.1
    /// mdeg per frame; acquisition left the rotation 0 +/- 2 mdeg; the TCS removes 0.3 of each
    /// correction. A filter of the rotation alone nulls the reading and turns the rotator 85
    /// mdeg; keeping the shared error apart (its prior 8 mdeg, as seed 294's stars give it)
    /// 34 mdeg (the rotator drifts 36 over the run, followed through 35 mdeg of noise).
    #[test]
    fn a_constant_misreading_is_not_taken_for_rotation() {
        let mdeg = |v: f64| (v * 1e-3).to_radians();
        let (bias, noise, drift, q) = (mdeg(-80.0), mdeg(35.0), mdeg(0.1), mdeg(0.29).powi(2));
        let run = |shared_prior: f64| {
            let mut rng = 0x9e37_79b9_7f4a_7c15_u64;
            let mut f = BiasedRotationKalman::starting(0.0, mdeg(2.0).powi(2));
            let (mut truth, mut worst, mut sent) = (0.0_f64, 0.0_f64, 0.0);
            for _ in 0..360 {
                truth += drift - 0.3 * sent;
                f.predict(0.3 * sent, q, 1.0);
                f.update(truth + bias + noise * test_normal(&mut rng), noise * noise, shared_prior);
                sent = f.rotation();
                worst = worst.max(truth.abs());
            }
            (worst.to_degrees() * 1e3, f)
        };
        let (alone, _) = run(0.0);
        // The shared rotation's prior as seed 294's stars give it at 0.01 arcsec each.
        let (apart, filter) = run(mdeg(8.0).powi(2));
        assert!(alone > 60.0, "the rotation alone: the rotator taken {alone:.1} mdeg");
        assert!(apart < 40.0 && apart < 0.5 * alone, "kept apart: at most {apart:.1} mdeg (alone {alone:.1})");
        // The operator is told once that the stars and acquisition disagree.
        let settings = KalmanSettings {
            tcs_gain: 0.3,
            process_rad2_per_s: q,
            min_stars: 3,
            clip_sigma: 3.0,
            max_sigma_deg: 0.1,
            enable_sigma_deg: 0.01,
            start_sigma_deg: Some(2e-3),
            systematic_mm: 0.0,
        };
        let mut m = MultiStarKalman::new(settings);
        assert_eq!(m.notice(), None, "nothing to say before a frame");
        m.filter = filter;
        let told = m.notice().unwrap_or_default();
        assert!(told.contains("from acquisition's") && told.contains("mdeg"), "{told}");
        assert_eq!(m.notice(), None, "said once");
    }

    /// A bright star whose centroid wanders by 0.26 arcsec (15 um) with the seeing (an
    /// uncatalogued companion; seed 140 of the paper's LIFU OBs in the twin) among seven honest
    /// ones and no true rotation: weighted by its own position error alone it turns every fit
    /// (the filter then sends tens of mdeg), weighted by its scatter it is one star among eight.
    #[test]
    fn a_star_that_scatters_beyond_its_error_weighs_less_in_the_rotation() {
        let settings = KalmanSettings {
            tcs_gain: 0.3,
            process_rad2_per_s: (1e-8f64).to_radians().to_radians(),
            min_stars: 3,
            clip_sigma: 4.0,
            max_sigma_deg: 0.1,
            enable_sigma_deg: 0.01,
            start_sigma_deg: Some(2e-3),
            systematic_mm: 0.01 * 56.7e-3,
        };
        let stars = [
            (-6.3, -68.8),
            (-5.5, -75.1),
            (-0.5, -74.4),
            (2.9, -80.0),
            (-1.6, -69.9),
            (-2.2, -76.6),
            (4.0, -76.4),
            (1.1, -76.1),
        ];
        let sigma = [0.001, 0.001, 0.002, 0.003, 0.004, 0.008, 0.009, 0.01];
        let mut m = MultiStarKalman::new(settings);
        let mut rng = 0x2545_f491_4f6c_dd1d_u64;
        let mut worst = 0.0f64;
        for frame in 0..300 {
            let wander = 0.015 * (1.0 + (frame as f64 / 40.0).sin());
            let pairs: Vec<StarPair> = stars
                .iter()
                .zip(sigma)
                .enumerate()
                .map(|(index, (&(x, y), s))| {
                    let bad = if index == 1 { wander } else { 0.0 };
                    let measured =
                        PlateXY { x_mm: x + bad + s * test_normal(&mut rng), y_mm: y + s * test_normal(&mut rng) };
                    StarPair {
                        index,
                        expected: PlateXY { x_mm: x, y_mm: y },
                        measured,
                        sigma_mm: s,
                        snr: 0.1 / s,
                        fwhm_px: 8.0,
                        expected_px: PixelXY { x: 0.0, y: 0.0 },
                        flux: 1e5,
                    }
                })
                .collect();
            let e = m.estimate(&pairs, 0, 8.5, (0.0, -75.0));
            m.sent(0.0);
            if frame >= 30 {
                worst = worst.max(e.rotation_rad.abs().to_degrees() * 1e3);
            }
        }
        assert!(worst < 5.0, "the filter's rotation reached {worst:.1} mdeg with none");
    }

    /// Stars whose stated errors are all too small alike (each scatters three times its
    /// error) keep their relative weights; one that scatters far beyond the others weighs as
    /// it scatters; below three known stars, or before five frames, nothing changes.
    #[test]
    fn scatter_weights_inflate_only_the_star_that_stands_out() {
        let pair = |index, sigma_mm| StarPair {
            index,
            expected: PlateXY { x_mm: 0.0, y_mm: 0.0 },
            measured: PlateXY { x_mm: 0.0, y_mm: 0.0 },
            sigma_mm,
            snr: 10.0,
            fwhm_px: 8.0,
            expected_px: PixelXY { x: 0.0, y: 0.0 },
            flux: 1e5,
        };
        let pairs: Vec<StarPair> = (0..6).map(|i| pair(i, 0.001 * (i + 1) as f64)).collect();
        let mut w = ScatterWeights::default();
        // Residual (2-D) 3 sqrt(2) sigma: z = 9 for every star but star 0, which is 20 sigma.
        let residuals: Vec<f64> =
            pairs.iter().map(|p| if p.index == 0 { 20.0 } else { 3.0 } * 2f64.sqrt() * p.sigma_mm).collect();
        for frame in 0..40 {
            if frame < ScatterWeights::MIN_FRAMES as usize {
                assert!(w.factors(&pairs).iter().all(|&f| f == 1.0), "frame {frame}: too early");
            }
            w.record(&pairs, &residuals);
        }
        let f = w.factors(&pairs);
        assert!(f[1..].iter().all(|&f| f == 1.0), "the alike stars keep their weights: {f:?}");
        // z0 tends to 400 against a median of 9: 400 / (2 x 9) = 22.2.
        let expected = 400.0 / (ScatterWeights::STANDS_OUT * 9.0);
        assert!((f[0] - expected).abs() < 0.5, "the star that stands out: {} against {expected}", f[0]);
        assert_eq!(w.factors(&pairs[..2]), vec![1.0, 1.0], "two stars have no median to stand out from");
        // A NaN residual (a star the fit did not use) leaves that star's record alone.
        w.record(&pairs[..1], &[f64::NAN]);
        assert_eq!(w.factors(&pairs)[0], f[0]);
    }

    #[test]
    fn the_filter_rejects_an_outlier_and_believes_three() {
        let mut f = RotationKalman::default();
        assert_eq!(f.update(1e-4, 1e-8), RotationUpdate::Used);
        assert_eq!(f.update(1.1e-4, 1e-8), RotationUpdate::Used);
        assert!(f.variance() < 1e-8);
        for _ in 0..3 {
            assert_eq!(f.update(5e-3, 1e-8), RotationUpdate::Outlier);
        }
        assert_eq!(f.update(5e-3, 1e-8), RotationUpdate::Used);
        assert_eq!(f.rotation(), 5e-3, "restarted from the believed measurement");
    }
}
