//! The LIFU AG (paper section 2): an off-axis imaging guider 94 mm from the LIFU, blind
//! acquisition by pattern matching against the catalogue, guiding on computed guide pixels.

mod acquire;
mod guide;
mod guider;
mod solve;

pub use guider::{
    dithered, AcquisitionResult, Ephemeris, GuidePositions, GuidingResult, HandoverAfterMove, LifuConfig, LifuGuider,
    ObPlan, Strategy, OFFSET_SIGMA_ARCSEC, OFFSET_SIGMA_FRACTION, SHORT_FIRST_EXPOSURE,
};
pub use solve::{
    best_orientation, chi2_dof, expected_positions, free_scale, median, pa_rotation_sign, photometric_scatter,
    pointing_error_at, pointing_error_at_target, prepare_reference_stars, reference_cone, reference_stars, solve_image,
    transparency, usable, Expected, FrameView, MatchRow, PointingError, RefStar, Solution, SolveConfig, Solver,
};
