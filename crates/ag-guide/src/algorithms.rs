//! Guide-loop building blocks shared by the LIFU and MOS guiders: the slow drift integral, the
//! rotation Kalman filter with its outlier gate, and the correction gate.

use ag_devices::GuideCorrection;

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

/// The correction gate: an error beyond it is not sent (a misidentification or a jump, not a
/// guide error the loop should chase).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectionGate {
    /// Largest translation (arcsec).
    pub max_arcsec: f64,
    /// Largest rotation (deg).
    pub max_rot_deg: f64,
}

impl CorrectionGate {
    /// Whether an error of (dx, dy) arcsec and `drot` deg is beyond the gate.
    pub fn refuses(&self, dx: f64, dy: f64, drot: f64) -> bool {
        dx.hypot(dy) > self.max_arcsec || drot.abs() > self.max_rot_deg
    }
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
