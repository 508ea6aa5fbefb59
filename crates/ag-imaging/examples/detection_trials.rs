//! Measure issue 3's detection figures on seeded synthetic frames:
//! `cargo run --release -p ag-imaging --example detection_trials -- [N]`.

#[path = "../tests/common/frames.rs"]
mod frames;

use ag_imaging::{flags, measure_fibres, DetectConfig, Detector, FibreRegion};
use frames::{associate, make, Kind, NX, NY};

fn main() {
    let n: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(20);
    let cfg = DetectConfig::default();
    for kind in [Kind::Sparse, Kind::Typical, Kind::Crowded, Kind::Lifu, Kind::Mos] {
        let (mut found, mut total, mut fp_clean, mut fp_flagged) = (0usize, 0usize, 0usize, 0usize);
        let mut bins = [(0usize, 0usize); 5]; // SNR 5-10, 10-20, 20-50, 50-100, >100
        let mut res = Vec::new();
        let mut fwhm_err = Vec::new();
        let mut times = Vec::new();
        // One detector for the whole run, as the AG keeps one (its buffers are reused).
        let mut detector = Detector::new(cfg.clone());
        for seed in 0..n {
            let f = make(kind, seed);
            let t0 = std::time::Instant::now();
            let sources: Vec<ag_imaging::Source> = if kind == Kind::Mos {
                let regions: Vec<FibreRegion> =
                    f.fibres.iter().map(|&(x, y, r)| FibreRegion { x, y, radius: r }).collect();
                measure_fibres(&f.data, NX, NY, &regions, &DetectConfig { threshold_sigma: 3.0, ..cfg.clone() })
                    .unwrap()
                    .1
                    .iter()
                    .filter_map(|m| m.source)
                    .collect()
            } else {
                let mask = if kind == Kind::Lifu { Some(&f.mask[..]) } else { None };
                detector.detect(&f.data, NX, NY, mask).sources
            };
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            let pos: Vec<(f64, f64)> = sources.iter().map(|s| (s.x, s.y)).collect();
            let a = associate(&f.truth, &pos, 2.0);
            let mut matched = vec![false; sources.len()];
            for (i, t) in f.truth.iter().enumerate() {
                total += 1;
                let b = match t.peak_snr {
                    s if s < 10.0 => 0,
                    s if s < 20.0 => 1,
                    s if s < 50.0 => 2,
                    s if s < 100.0 => 3,
                    _ => 4,
                };
                bins[b].1 += 1;
                if let Some(j) = a[i] {
                    found += 1;
                    bins[b].0 += 1;
                    matched[j] = true;
                    let s = sources[j];
                    // Isolated (no other truth star within 8 px), clean, unsaturated, SNR > 20.
                    let isolated =
                        f.truth.iter().enumerate().all(|(k, o)| k == i || (o.x - t.x).hypot(o.y - t.y) > 8.0);
                    if t.peak_snr > 20.0 && s.flags == 0 && isolated {
                        res.push((s.x - t.x, s.y - t.y));
                        fwhm_err.push(s.fwhm / frames::FWHM - 1.0);
                    }
                }
            }
            for (j, s) in sources.iter().enumerate() {
                if !matched[j] {
                    if s.flags & (flags::SHARP | flags::BAD_PIXEL) == 0 {
                        fp_clean += 1;
                    } else {
                        fp_flagged += 1;
                    }
                }
            }
        }
        let rms = (res.iter().map(|r| r.0 * r.0 + r.1 * r.1).sum::<f64>() / (2.0 * res.len().max(1) as f64)).sqrt();
        fwhm_err.sort_by(|a, b| a.total_cmp(b));
        let med_fwhm = fwhm_err.get(fwhm_err.len() / 2).copied().unwrap_or(f64::NAN);
        times.sort_by(|a, b| a.total_cmp(b));
        let bin_txt: Vec<String> = bins
            .iter()
            .map(|(f, t)| if *t > 0 { format!("{:.3}", *f as f64 / *t as f64) } else { "-".into() })
            .collect();
        println!(
            "{kind:?}: completeness {:.3} (SNR 5-10 {}, 10-20 {}, 20-50 {}, 50-100 {}, >100 {}); false positives per frame {:.2} unflagged, {:.2} flagged as artefacts; centroid rms (SNR>20, per axis) {:.4} px over {} stars; FWHM median error {:+.2} %; time median {:.2} ms",
            found as f64 / total as f64, bin_txt[0], bin_txt[1], bin_txt[2], bin_txt[3], bin_txt[4],
            fp_clean as f64 / n as f64, fp_flagged as f64 / n as f64, rms, res.len(), 100.0 * med_fwhm, times[times.len() / 2]
        );
    }
}
