//! What the camera tests share: ag-imaging's detector on a rendered LIFU frame.

use ag_astrometry::InstrumentProfile;
use ag_imaging::{DetectConfig, Detection, Detector};

/// ag-imaging's detector on a LIFU frame rendered in 0.8 arcsec seeing, the overscan columns
/// left out.
pub fn detect_lifu(profile: &InstrumentProfile, data: &[f32]) -> Detection {
    let d = &profile.lifu.detector;
    let region = Some([24, d.nx - 24, 0, d.ny]);
    Detector::new(DetectConfig { fwhm_px: 0.8 / 0.229, region, ..DetectConfig::default() })
        .detect(data, d.nx, d.ny, None)
}
