//! The seeing as the guide stars show it: an estimate for the telemetry and the filter width
//! a guider measures its next frame with (both modes).

use crate::lifu::median;

/// The seeing from measured stars (SNR, FWHM arcsec): the median FWHM of the stars with SNR
/// of at least 20 (fainter stars' windowed widths are biased high), or of the five best.
pub fn seeing_estimate(stars: impl Iterator<Item = (f64, f64)>) -> Option<f64> {
    let mut v: Vec<(f64, f64)> = stars.filter(|s| s.0.is_finite() && s.1.is_finite() && s.1 > 0.0).collect();
    let good: Vec<f64> = v.iter().filter(|s| s.0 >= 20.0).map(|s| s.1).collect();
    if !good.is_empty() {
        return median(good.into_iter());
    }
    v.sort_by(|a, b| b.0.total_cmp(&a.0));
    median(v.iter().take(5).map(|s| s.1))
}

/// The FWHM (px) to measure the next guide frame with: half-way (in log) from `current` to the
/// median FWHM of the stars measured at SNR 20 or more, and at most 12 % from `current` a frame
/// (one frame's widths, measured through the filter they were found with, move it only a
/// little: fed back whole they ran away in testing); `None` without such stars.
pub fn follow_fwhm(current: f64, stars: impl Iterator<Item = (f64, f64)>) -> Option<f64> {
    let good = stars.filter(|&(snr, f)| snr >= 20.0 && f.is_finite() && f > 0.0).map(|(_, f)| f);
    let measured = median(good)?;
    let step = (measured / current).clamp(1.0 / 1.25, 1.25).sqrt();
    (current.is_finite() && current > 0.0).then_some(current * step)
}

#[cfg(test)]
mod tests {
    use super::follow_fwhm;

    /// The seeing halving from 0.98 to 0.4 arcsec (4.3 to 1.75 px): the filter follows within
    /// 20 frames (3 minutes of guiding), never more than 12 % a frame, and not on faint stars.
    #[test]
    fn guiding_follows_the_seeing_slowly_and_on_bright_stars_only() {
        let mut f = 4.3;
        let mut frames = 0;
        while (f / 1.75 - 1.0f64).abs() > 0.02 {
            let next = follow_fwhm(f, [(60.0, 1.75), (25.0, 1.8), (8.0, 9.0)].into_iter()).unwrap();
            assert!(next < f && next >= f / 1.12, "{f} -> {next}");
            f = next;
            frames += 1;
        }
        assert!(frames <= 20, "{frames} frames");
        assert_eq!(follow_fwhm(4.3, [(8.0, 1.75), (15.0, f64::NAN)].into_iter()), None);
        assert_eq!(follow_fwhm(4.3, std::iter::empty()), None);
    }
}
