//! How guiding rides through faults (issue 18). While guiding, a fault never ends the OB at
//! once and never moves the telescope:
//!
//! - **The camera fails** (a timeout, a refused connection while its server restarts): no frame,
//!   no correction; a warning; the exposure is retried after a backoff (2, 4, 8, 16, then every
//!   30 s) until it works ("camera back" says so) or `device_timeout_s` has passed since the
//!   first failure, when the OB ends failed with the reason.
//! - **A frame cannot be used** (the mode refuses it: a corrupt or mis-sized frame, a header the
//!   astrometry cannot use): no correction, a warning, the next frame at once; the same timeout.
//! - **The TCS refuses or fails a guide correction**: the frame is recorded with nothing applied
//!   (the correction is taken back out of the gate's totals), a warning, the next frame; the
//!   same timeout.
//! - **No star on the frame at all** (status `no_stars`: thick cloud, a blank frame): corrections
//!   paused, exposures go on, a warning ("possible cloud") and another when the stars are back;
//!   these frames do not count towards the mode's lost-star limit (which is for a guide star
//!   lost among visible stars), but the OB ends failed after `dark_timeout_s` without a star.
//!
//! - **The guide star unmeasured on a guided frame** (saturated or flagged, the other stars
//!   carrying the frame): a warning when it starts and when the star is measured again.
//!
//! A guide star lost among visible stars (a trail or a cosmic ray across it) is the mode's
//! lost-frame rule; a glitching frame is the mode's and the gate's to refuse.

/// The limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resilience {
    /// How long a device or frame fault may last before the OB ends (s).
    pub device_timeout_s: f64,
    /// How long guiding may see no star at all before the OB ends (s).
    pub dark_timeout_s: f64,
    /// The longest wait between camera retries (s).
    pub max_backoff_s: f64,
}

impl Default for Resilience {
    fn default() -> Self {
        Resilience { device_timeout_s: 120.0, dark_timeout_s: 600.0, max_backoff_s: 30.0 }
    }
}

impl Resilience {
    /// The wait before retry `n` (from 1): 2, 4, 8, 16, then the cap.
    pub fn backoff_s(&self, n: u32) -> f64 {
        (2f64.powi(n.clamp(1, 10) as i32)).min(self.max_backoff_s)
    }
}
