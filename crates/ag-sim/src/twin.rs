//! The calibrated digital twin: the values that make the simulator behave like the WHT and WEAVE
//! on sky, each with the figure of the paper (Table 2 and section 5) it reproduces. What the paper
//! does not constrain is marked ILLUSTRATIVE.
//!
//! | value | reproduces |
//! |---|---|
//! | [`WHT_MOVES`]: offsets 9 s + size / 30 arcsec/s, rotator 4 s + angle / 0.05 deg/s | the acquisition cadence of Table 2: 25-30 s per LIFU iteration (10 s exposure, 3 s readout, an offset and a rotator move) and 20-25 s per MOS iteration (5 s exposure, 3 s readout, an offset and a rotator move) |
//! | [`MOS_POINTING_SIGMA_ARCSEC`], [`MOS_ROTATOR_SIGMA_DEG`]: the MOS pointing error after a slew, normal per axis; the rotator error, normal | section 5.2: no star visible in any guide fibre at the first frame in 41 of 149 MOS OBs (28 %) |
//! | [`FPI_MEDIAN_S`], [`FPI_SIGMA_LN`]: the operator's FPI acquisition, log-normal | section 3.5: "generally takes under three minutes"; Table 2: MOS acquisition with the FPI 309 (756) s |
//! | [`FPI_RESIDUAL_ARCSEC`], [`FPI_RESIDUAL_DEG`]: what the FPI leaves | ILLUSTRATIVE: a star or two put in their 4.8-arcsec fibres by eye |
//! | [`draw_transparency`]: clear (78 %, 0.85-1), thin cirrus (15 %, 0.1-0.85, log-uniform), thick cloud ([`THICK_CLOUD_FRACTION`], 0.001-0.1, log-uniform) per LIFU OB | section 5.2: 24 of 592 LIFU acquisitions (4 %) failed, "primarily in sparse fields or under cloudy conditions"; the fractions are ILLUSTRATIVE, the thick-cloud share CALIBRATED to the 96 % success. MOS OBs stay clear: the paper's MOS sample has no failures but empty fibres |
//!
//! The split between the fixed and the size-dependent parts, and between offset and rotator, is
//! ILLUSTRATIVE: the paper gives the cadence, not its parts.

use crate::tcs::MoveTimes;

/// How long the WHT takes to offset and to move the rotator during acquisition (see the table).
pub const WHT_MOVES: MoveTimes =
    MoveTimes { offset_settle_s: 9.0, offset_rate_arcsec_s: 30.0, rotator_settle_s: 4.0, rotator_rate_deg_s: 0.05 };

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

/// Share of LIFU OBs under thick cloud. CALIBRATED to Table 2's 96 % LIFU success.
pub const THICK_CLOUD_FRACTION: f64 = 0.07;

/// An OB's transparency (fraction of the clear-sky flux), as the table says.
pub fn draw_transparency<R: rand::Rng>(rng: &mut R) -> f64 {
    let u: f64 = rng.gen_range(0.0..1.0);
    let log_uniform = |rng: &mut R, lo: f64, hi: f64| (lo.ln() + rng.gen_range(0.0..1.0) * (hi / lo).ln()).exp();
    if u < THICK_CLOUD_FRACTION {
        log_uniform(rng, 0.001, 0.1)
    } else if u < THICK_CLOUD_FRACTION + 0.15 {
        log_uniform(rng, 0.1, 0.85)
    } else {
        rng.gen_range(0.85..1.0)
    }
}
