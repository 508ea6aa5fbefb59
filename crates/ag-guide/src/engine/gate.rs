//! The one gate every correction the AG sends passes, in every mode and phase: acquisition
//! offsets and rotator offsets, and guide corrections. A largest step and a largest net total
//! per OB, per axis (East, North, rotation). What it refuses is never sent: an acquisition move
//! is answered to the mode as a refused move, a guide correction is recorded as refused
//! (`RefusedWild`, nothing applied), and either says so in a warning.
//!
//! The modes have their own, finer limits (the guide algorithms' wild-error gate, the largest
//! acquisition offset); this one is the last word, whatever a mode computes.

/// The gate's limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectionGate {
    /// Largest step per axis (arcsec): the LIFU's sparse-field offset (180 arcsec) passes.
    pub max_step_arcsec: f64,
    /// Largest rotation step (deg): the LIFU's blind acquisition meets rotator errors of 0.3 deg,
    /// and rides through a 1.5 deg encoder fault with a warning (a recorded replay, `enc`).
    pub max_step_rot_deg: f64,
    /// Largest net total per axis over an OB (arcsec): hours of drift (40 arcsec/h) pass.
    pub max_total_arcsec: f64,
    /// Largest net rotation over an OB (deg).
    pub max_total_rot_deg: f64,
}

impl Default for CorrectionGate {
    fn default() -> Self {
        CorrectionGate {
            max_step_arcsec: 300.0,
            max_step_rot_deg: 2.0,
            max_total_arcsec: 600.0,
            max_total_rot_deg: 3.0,
        }
    }
}

/// What has passed the gate in this OB (net, per axis).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Sent {
    /// East (arcsec).
    pub dx_arcsec: f64,
    /// North (arcsec).
    pub dy_arcsec: f64,
    /// Rotation (deg).
    pub drot_deg: f64,
}

impl CorrectionGate {
    /// Pass (dx, dy, drot) and add it to `sent`, or say why not (nothing added).
    pub fn pass(&self, sent: &mut Sent, dx: f64, dy: f64, drot: f64) -> Result<(), String> {
        if !(dx.is_finite() && dy.is_finite() && drot.is_finite()) {
            return Err(format!("correction ({dx}, {dy}) arcsec, {drot} deg is not finite"));
        }
        let (sx, sy) = (self.max_step_arcsec, self.max_step_rot_deg);
        if dx.abs() > sx || dy.abs() > sx {
            return Err(format!("step ({dx:+.2}, {dy:+.2}) arcsec beyond the gate's {sx} arcsec per axis"));
        }
        if drot.abs() > sy {
            return Err(format!("rotation step {drot:+.4} deg beyond the gate's {sy} deg (rotator-encoder fault?)"));
        }
        let t = (sent.dx_arcsec + dx, sent.dy_arcsec + dy, sent.drot_deg + drot);
        let (tx, tr) = (self.max_total_arcsec, self.max_total_rot_deg);
        if t.0.abs() > tx || t.1.abs() > tx {
            return Err(format!(
                "corrections would total ({:+.1}, {:+.1}) arcsec in this OB, beyond the gate's {tx} arcsec per axis",
                t.0, t.1
            ));
        }
        if t.2.abs() > tr {
            return Err(format!("rotations would total {:+.3} deg in this OB, beyond the gate's {tr} deg", t.2));
        }
        *sent = Sent { dx_arcsec: t.0, dy_arcsec: t.1, drot_deg: t.2 };
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_and_totals_are_held_per_axis_and_refusals_add_nothing() {
        let g = CorrectionGate::default();
        let mut s = Sent::default();
        g.pass(&mut s, 180.0, -20.0, 0.3).unwrap();
        g.pass(&mut s, -180.0, 20.0, -0.2).unwrap();
        assert!((s.dx_arcsec).abs() < 1e-12 && (s.drot_deg - 0.1).abs() < 1e-12);
        assert!(g.pass(&mut s, 0.0, 0.0, 2.998).unwrap_err().contains("rotation step"));
        assert!(g.pass(&mut s, 301.0, 0.0, 0.0).unwrap_err().contains("step"));
        assert!(g.pass(&mut s, f64::NAN, 0.0, 0.0).is_err());
        for _ in 0..2 {
            g.pass(&mut s, 0.0, 250.0, 0.0).unwrap();
        }
        let e = g.pass(&mut s, 0.0, 250.0, 0.0).unwrap_err();
        assert!(e.contains("would total"), "{e}");
        assert_eq!(s.dy_arcsec, 500.0, "the refused one added nothing");
    }
}
