//! The calibrated digital twin: the values that make the simulator behave like the WHT and WEAVE
//! on sky, each with the figure of the paper (Table 2 and section 5) it reproduces. What the paper
//! does not constrain is marked ILLUSTRATIVE.
//!
//! | value | reproduces |
//! |---|---|
//! | [`WHT_MOVES`]: offsets 9 s + size / 30 arcsec/s, rotator 4 s + angle / 0.05 deg/s | the acquisition cadence of Table 2: 25-30 s per LIFU iteration (10 s exposure, 3 s readout, an offset and a rotator move) and 20-25 s per MOS iteration (5 s exposure, 3 s readout, an offset and a rotator move) |
//!
//! The split between the fixed and the size-dependent parts, and between offset and rotator, is
//! ILLUSTRATIVE: the paper gives the cadence, not its parts.

use crate::tcs::MoveTimes;

/// How long the WHT takes to offset and to move the rotator during acquisition (see the table).
pub const WHT_MOVES: MoveTimes =
    MoveTimes { offset_settle_s: 9.0, offset_rate_arcsec_s: 30.0, rotator_settle_s: 4.0, rotator_rate_deg_s: 0.05 };
