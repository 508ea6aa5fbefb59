//! How a mount's guide pulses move the pointing, as PHD2 calibrates it: each axis's pulse moves
//! the pointing along some direction on the sky at some rate. Which way "North" goes depends on
//! the mount (a German equatorial mount's Dec axis reverses with the pier side); the rates on its
//! guide rate and, in RA, on the declination. A calibration pulses each axis, measures the move
//! from frames, and keeps the two vectors; a correction is then the pulse pair that makes it.

/// The motion (arcsec East, North on the sky) per millisecond of each axis's pulse.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PulseCalibration {
    /// Per ms of a TIMED_GUIDE_E pulse (a W pulse moves by minus this).
    pub per_ms_e: (f64, f64),
    /// Per ms of a TIMED_GUIDE_N pulse (S: minus this).
    pub per_ms_n: (f64, f64),
    /// Measured from frames, or assumed from the mount's stated guide rate.
    pub measured: bool,
}

/// Why a calibration is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("pulse calibration: {0}")]
pub struct CalibrationError(pub String);

impl PulseCalibration {
    /// As the mount states it: E moves East, N moves North, at these rates (arcsec/s on the sky).
    pub fn assumed(rate_e_arcsec_s: f64, rate_n_arcsec_s: f64) -> PulseCalibration {
        PulseCalibration {
            per_ms_e: (rate_e_arcsec_s / 1000.0, 0.0),
            per_ms_n: (0.0, rate_n_arcsec_s / 1000.0),
            measured: false,
        }
    }

    /// From two measured moves: `moved_e` (arcsec East, North) after an E pulse of `e_ms`, and
    /// `moved_n` after an N pulse of `n_ms`. Refused when a move is too small to measure (under
    /// `min_arcsec`), not a number, or the two axes are within 30 deg of parallel.
    pub fn from_moves(
        e_ms: f64,
        moved_e: (f64, f64),
        n_ms: f64,
        moved_n: (f64, f64),
        min_arcsec: f64,
    ) -> Result<PulseCalibration, CalibrationError> {
        let all = [e_ms, n_ms, moved_e.0, moved_e.1, moved_n.0, moved_n.1];
        if all.iter().any(|v| !v.is_finite()) || e_ms <= 0.0 || n_ms <= 0.0 {
            return Err(CalibrationError(format!(
                "pulses {e_ms}, {n_ms} ms moved {moved_e:?}, {moved_n:?}: not usable numbers"
            )));
        }
        let (le, ln) = (moved_e.0.hypot(moved_e.1), moved_n.0.hypot(moved_n.1));
        for (axis, l) in [("E", le), ("N", ln)] {
            if l < min_arcsec {
                return Err(CalibrationError(format!(
                    "the {axis} pulse moved the pointing {l:.2} arcsec, under the {min_arcsec} needed: a stuck axis or no guide port?"
                )));
            }
        }
        let sin = (moved_e.0 * moved_n.1 - moved_e.1 * moved_n.0) / (le * ln);
        if sin.abs() < 0.5 {
            return Err(CalibrationError(format!(
                "the two axes move within {:.0} deg of the same direction",
                sin.asin().to_degrees().abs()
            )));
        }
        Ok(PulseCalibration {
            per_ms_e: (moved_e.0 / e_ms, moved_e.1 / e_ms),
            per_ms_n: (moved_n.0 / n_ms, moved_n.1 / n_ms),
            measured: true,
        })
    }

    /// The pulses (ms, signed: positive E and N, negative W and S) that move the pointing by
    /// (dx East, dy North) arcsec.
    pub fn pulses_for(&self, dx: f64, dy: f64) -> (f64, f64) {
        let (a, c) = self.per_ms_e;
        let (b, d) = self.per_ms_n;
        let det = a * d - b * c;
        ((d * dx - b * dy) / det, (a * dy - c * dx) / det)
    }

    /// The two axes' rates (arcsec/s) and their directions (deg East of North).
    pub fn describe(&self) -> String {
        let dir = |v: (f64, f64)| v.0.atan2(v.1).to_degrees().rem_euclid(360.0);
        format!(
            "E pulse {:.2} arcsec/s towards {:.1} deg, N pulse {:.2} arcsec/s towards {:.1} deg (East of North){}",
            1000.0 * self.per_ms_e.0.hypot(self.per_ms_e.1),
            dir(self.per_ms_e),
            1000.0 * self.per_ms_n.0.hypot(self.per_ms_n.1),
            dir(self.per_ms_n),
            if self.measured { "" } else { ", assumed from the guide rate" }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reversed_and_rotated_mount_is_calibrated_and_its_pulses_make_the_move_asked() {
        // E pulses move 6 arcsec/s towards 95 deg, N pulses 7.5 arcsec/s towards 182 deg (South:
        // a German mount past the meridian).
        let e = (6.0 * 95f64.to_radians().sin(), 6.0 * 95f64.to_radians().cos());
        let n = (7.5 * 182f64.to_radians().sin(), 7.5 * 182f64.to_radians().cos());
        let cal =
            PulseCalibration::from_moves(2000.0, (2.0 * e.0, 2.0 * e.1), 3000.0, (3.0 * n.0, 3.0 * n.1), 1.0).unwrap();
        let (te, tn) = cal.pulses_for(3.0, -2.0);
        let moved = (te * cal.per_ms_e.0 + tn * cal.per_ms_n.0, te * cal.per_ms_e.1 + tn * cal.per_ms_n.1);
        assert!((moved.0 - 3.0).abs() < 1e-9 && (moved.1 + 2.0).abs() < 1e-9, "{moved:?}");
        assert!(cal.describe().contains("towards 182.0 deg"), "{}", cal.describe());
        // The assumed calibration: plain rates.
        let a = PulseCalibration::assumed(6.0, 7.5);
        let (te, tn) = a.pulses_for(6.0, -7.5);
        assert!((te - 1000.0).abs() < 1e-9 && (tn + 1000.0).abs() < 1e-9);
    }

    #[test]
    fn unusable_calibrations_are_refused_by_name() {
        let e = PulseCalibration::from_moves(1000.0, (0.1, 0.0), 1000.0, (0.0, 5.0), 1.0).unwrap_err();
        assert!(e.0.contains("E pulse moved the pointing 0.10"), "{e}");
        let e = PulseCalibration::from_moves(1000.0, (5.0, 0.0), 1000.0, (5.0, 1.0), 1.0).unwrap_err();
        assert!(e.0.contains("same direction"), "{e}");
        assert!(PulseCalibration::from_moves(1000.0, (f64::NAN, 0.0), 1000.0, (0.0, 5.0), 1.0).is_err());
        assert!(PulseCalibration::from_moves(0.0, (5.0, 0.0), 1000.0, (0.0, 5.0), 1.0).is_err());
    }
}
