//! Robust statistics: sigma-clipped median and standard deviation.

/// Median and standard deviation of the values after iterative `nsigma` clipping about the
/// median (at most 3 passes), ignoring non-finite values. `None` if nothing is left.
pub fn sigma_clipped_stats(values: &mut Vec<f32>, nsigma: f32) -> Option<(f32, f32)> {
    values.retain(|v| v.is_finite());
    for _ in 0..3 {
        if values.is_empty() {
            return None;
        }
        let med = median_in_place(values);
        let n = values.len() as f64;
        let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = values.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
        let sd = var.sqrt() as f32;
        let before = values.len();
        values.retain(|&v| (v - med).abs() <= nsigma * sd);
        if values.len() == before {
            // Nothing clipped: the same values, the same median.
            return Some((med.max(f32::MIN), sd));
        }
        if values.len() < 3 {
            return Some((median_in_place(values).max(f32::MIN), sd));
        }
    }
    if values.is_empty() {
        return None;
    }
    let med = median_in_place(values);
    let n = values.len() as f64;
    let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n;
    let sd = (values.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt() as f32;
    Some((med, sd))
}

/// Median by selection (reorders the slice). The mean of the two middle values for even length.
pub fn median_in_place(values: &mut [f32]) -> f32 {
    let n = values.len();
    if n == 0 {
        return f32::NAN;
    }
    let mid = n / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let m = *m;
    if n % 2 == 1 {
        m
    } else {
        let lower = values[..mid].iter().copied().fold(f32::NEG_INFINITY, f32::max);
        0.5 * (lower + m)
    }
}
