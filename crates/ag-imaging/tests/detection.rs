//! Detection on seeded synthetic frames with known truth: completeness, false positives,
//! centroid accuracy, FWHM, and frames that hold nothing usable. Issue 3's full figures come
//! from `cargo run --release -p ag-imaging --example detection_trials` (BENCHMARKS.md).

mod common;

use ag_imaging::{flags, measure_fibres, DetectConfig, Detector, EmptyReason, FibreRegion};
use common::frames::{associate, make, Kind, NX, NY};

struct Figures {
    completeness: f64,
    false_per_frame: f64,
    rms: f64,
    fwhm_err: f64,
}

fn run(kind: Kind, seeds: std::ops::Range<u64>) -> Figures {
    let mut det = Detector::new(DetectConfig::default());
    let (mut found, mut total, mut fp, mut res, mut fw) = (0, 0, 0, Vec::new(), Vec::new());
    let n = seeds.end - seeds.start;
    for seed in seeds {
        let f = make(kind, seed);
        let sources = if kind == Kind::Mos {
            let r: Vec<FibreRegion> = f.fibres.iter().map(|&(x, y, radius)| FibreRegion { x, y, radius }).collect();
            measure_fibres(&f.data, NX, NY, &r, &DetectConfig { threshold_sigma: 3.0, ..DetectConfig::default() })
                .unwrap()
                .1
                .iter()
                .filter_map(|m| m.source)
                .collect()
        } else {
            det.detect(&f.data, NX, NY, (kind == Kind::Lifu).then_some(&f.mask[..])).sources
        };
        let a = associate(&f.truth, &sources.iter().map(|s| (s.x, s.y)).collect::<Vec<_>>(), 2.0);
        let mut matched = vec![false; sources.len()];
        for (i, t) in f.truth.iter().enumerate() {
            total += 1;
            if let Some(j) = a[i] {
                found += 1;
                matched[j] = true;
                let s = sources[j];
                let isolated = f.truth.iter().enumerate().all(|(k, o)| k == i || (o.x - t.x).hypot(o.y - t.y) > 8.0);
                if t.peak_snr > 20.0 && s.flags == 0 && isolated {
                    res.push((s.x - t.x).powi(2) + (s.y - t.y).powi(2));
                    fw.push(s.fwhm / 3.5 - 1.0);
                }
            }
        }
        fp += sources
            .iter()
            .zip(&matched)
            .filter(|(s, m)| !**m && s.flags & (flags::SHARP | flags::BAD_PIXEL) == 0)
            .count();
    }
    fw.sort_by(|a, b| a.total_cmp(b));
    Figures {
        completeness: found as f64 / total as f64,
        false_per_frame: fp as f64 / n as f64,
        rms: (res.iter().sum::<f64>() / (2.0 * res.len() as f64)).sqrt(),
        fwhm_err: fw[fw.len() / 2],
    }
}

#[test]
fn typical_frames_meet_the_targets() {
    let f = run(Kind::Typical, 0..6);
    assert!(f.completeness >= 0.99, "completeness {}", f.completeness);
    assert!(f.false_per_frame <= 0.5, "false positives {}", f.false_per_frame);
    // Issue target 0.025 px for SNR > 20 (SEP: 0.027).
    assert!(f.rms <= 0.025, "centroid rms {}", f.rms);
    assert!(f.fwhm_err.abs() <= 0.03, "FWHM error {}", f.fwhm_err);
}

#[test]
fn lifu_artefacts_make_no_false_sources() {
    // Bright columns (one masked, one found automatically), bad and hot pixels, flat field.
    let f = run(Kind::Lifu, 0..4);
    assert!(f.completeness >= 0.98, "completeness {}", f.completeness);
    assert!(f.false_per_frame <= 0.5, "unflagged false positives {}", f.false_per_frame);
}

#[test]
fn crowded_frames_keep_centroids_within_target() {
    let f = run(Kind::Crowded, 0..2);
    assert!(f.completeness >= 0.9, "completeness {}", f.completeness);
    assert!(f.rms <= 0.06, "centroid rms {}", f.rms);
}

#[test]
fn mos_fibres_are_measured() {
    let f = run(Kind::Mos, 0..6);
    assert_eq!(f.completeness, 1.0);
    assert!(f.rms <= 0.025, "{}", f.rms);
}

#[test]
fn unusable_frames_say_why() {
    let mut det = Detector::new(DetectConfig::default());
    let n = NX * NY;
    for (data, reason) in [
        (vec![f32::NAN; n], EmptyReason::NoFinitePixels),
        (vec![0.0; n], EmptyReason::Flat),
        (vec![65535.0; n], EmptyReason::Saturated),
    ] {
        let d = det.detect(&data, NX, NY, None);
        assert!(d.sources.is_empty());
        assert_eq!(d.empty, Some(reason));
    }
    // Wrong buffer size is refused, not a panic.
    let d = det.detect(&[1.0; 10], NX, NY, None);
    assert!(d.sources.is_empty() && d.empty.is_some());
}

#[test]
fn centroid_errors_are_honest() {
    // The reported 1-sigma uncertainties should describe the actual errors: for isolated, clean
    // stars the normalised residuals have an rms between 0.7 and 1.4.
    let mut det = Detector::new(DetectConfig::default());
    let mut z = Vec::new();
    for seed in 10..22 {
        let f = make(Kind::Typical, seed);
        let s = det.detect(&f.data, NX, NY, None).sources;
        let a = associate(&f.truth, &s.iter().map(|s| (s.x, s.y)).collect::<Vec<_>>(), 2.0);
        for (i, t) in f.truth.iter().enumerate() {
            let isolated = f.truth.iter().enumerate().all(|(k, o)| k == i || (o.x - t.x).hypot(o.y - t.y) > 12.0);
            if let (Some(j), true) = (a[i], isolated) {
                if s[j].flags == 0 && s[j].x_err.is_finite() {
                    z.push((s[j].x - t.x) / s[j].x_err);
                    z.push((s[j].y - t.y) / s[j].y_err);
                }
            }
        }
    }
    let rms = (z.iter().map(|v| v * v).sum::<f64>() / z.len() as f64).sqrt();
    assert!(rms > 0.7 && rms < 1.4, "normalised residual rms {rms}");
}

#[test]
fn gaussian_psf_width_is_measured_too() {
    // Point-sampled Gaussian stars (FWHM 3.5 px) on a small frame: the better-fitting profile
    // (the Gaussian) gives the width to 3 % (the pixel correction assumes integration over the
    // pixel, so point sampling reads about 1.9 % low).
    let (nx, ny) = (300usize, 200usize);
    let s = 3.5 / 2.354_820_045;
    let stars = [(50.3, 60.7, 40000.0), (200.2, 150.1, 20000.0), (120.6, 30.4, 8000.0)];
    let data: Vec<f32> = (0..nx * ny)
        .map(|i| {
            let (x, y) = ((i % nx) as f64, (i / nx) as f64);
            let e: f64 = 50.0
                + stars
                    .iter()
                    .map(|&(sx, sy, f)| {
                        f / (2.0 * std::f64::consts::PI * s * s)
                            * (-((x - sx).powi(2) + (y - sy).powi(2)) / (2.0 * s * s)).exp()
                    })
                    .sum::<f64>();
            (1000.0 + e + 5.0 * (((i * 7919) % 1000) as f64 / 1000.0 - 0.5)) as f32
        })
        .collect();
    let d = Detector::new(DetectConfig::default()).detect(&data, nx, ny, None);
    assert_eq!(d.sources.len(), 3);
    for src in &d.sources {
        assert!(
            (src.fwhm / 3.5 - 1.0).abs() < 0.03,
            "fwhm {} (gauss {}, beta {})",
            src.fwhm,
            src.fwhm_gauss,
            src.moffat_beta
        );
    }
}

#[test]
fn bias_comes_from_the_overscan() {
    // Overscan columns hold bias + read noise only; the imaging area bias + sky.
    let f = make(Kind::Sparse, 5);
    let mut data = f.data.clone();
    let mut state = 1u64;
    for y in 0..NY {
        for x in (0..24).chain(NX - 24..NX) {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let u = ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5;
            data[y * NX + x] = 1000.0 + (u * 5.0 * 12f64.sqrt()) as f32;
        }
    }
    let cfg = DetectConfig {
        region: Some([24, NX - 24, 0, NY]),
        overscan_columns: vec![[0, 24], [NX - 24, NX]],
        ..DetectConfig::default()
    };
    let d = Detector::new(cfg).detect(&data, NX, NY, None);
    let b = d.bias.unwrap();
    assert!((b.level - 1000.0).abs() < 0.3, "{b:?}");
    assert!((b.sigma - 5.0).abs() < 0.3, "{b:?}");
    assert!((d.sky_level.unwrap() - 50.0).abs() < 1.0, "{:?}", d.sky_level);
}

/// A star in 0.3 arcsec seeing on the LIFU AG's 0.23 arcsec pixels (FWHM 1.3 px) is as sharp as
/// a hot pixel by the fixed peak-to-neighbours limit of 2.6 (3.6 when centred on a pixel): told
/// the PSF's width, the detector keeps such stars, centred on a pixel or between two, and still
/// flags single hot pixels (noise-free frame, sky 50 e-/px, stars of 20 000 e-, hot pixels of
/// 5000 e-).
#[test]
fn undersampled_stars_are_kept_and_hot_pixels_are_not() {
    let (nx, ny, fwhm) = (200usize, 200usize, 1.3f64);
    let sigma = fwhm / (8.0 * std::f64::consts::LN_2).sqrt();
    let mut img = vec![1050.0f32; nx * ny];
    let stars = [(50.0, 50.0), (120.5, 60.0), (80.3, 140.7), (150.0, 150.5)];
    let hot = [(30usize, 170usize), (170, 30), (100, 100)];
    // Pixel-integrated Gaussian: 8 x 8 samples per pixel.
    for &(sx, sy) in &stars {
        for y in (sy as usize - 6)..(sy as usize + 7) {
            for x in (sx as usize - 6)..(sx as usize + 7) {
                let mut v = 0.0;
                for i in 0..64 {
                    let (u, w) =
                        (x as f64 - 0.5 + ((i % 8) as f64 + 0.5) / 8.0, y as f64 - 0.5 + ((i / 8) as f64 + 0.5) / 8.0);
                    v += (-0.5 * ((u - sx).powi(2) + (w - sy).powi(2)) / (sigma * sigma)).exp();
                }
                img[y * nx + x] += (20_000.0 * v / 64.0 / (std::f64::consts::TAU * sigma * sigma)) as f32;
            }
        }
    }
    for &(x, y) in &hot {
        img[y * nx + x] += 5000.0;
    }
    let found = |cfg: DetectConfig| Detector::new(cfg).detect(&img, nx, ny, None).sources;
    let near = |s: &ag_imaging::Source, p: (f64, f64)| (s.x - p.0).hypot(s.y - p.1) < 1.0;
    let told = found(DetectConfig { fwhm_px: fwhm, box_size: 32, ..DetectConfig::default() });
    for p in stars {
        let s = told.iter().find(|s| near(s, p)).unwrap_or_else(|| panic!("star at {p:?} not found: {told:?}"));
        assert_eq!(s.flags & flags::SHARP, 0, "star at {p:?} flagged sharp: {s:?}");
    }
    for (x, y) in hot {
        let p = (x as f64, y as f64);
        let s = told.iter().find(|s| near(s, p)).unwrap_or_else(|| panic!("hot pixel at {p:?} not found"));
        assert_ne!(s.flags & flags::SHARP, 0, "hot pixel at {p:?} taken for a star: {s:?}");
    }
    // Told a 3.5 px PSF, the centred star is a hot pixel to the fixed limit: the case above.
    let untold = found(DetectConfig { box_size: 32, ..DetectConfig::default() });
    let s = untold.iter().find(|s| near(s, stars[0])).expect("the centred star found");
    assert_ne!(s.flags & flags::SHARP, 0, "{s:?}");
}

mod never_panics {
    use ag_imaging::{measure_fibres, DetectConfig, Detector, FibreRegion};
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 300, .. ProptestConfig::default() })]

        /// Any frame size (down to 1 x 1), any pixel values (NaN and infinities included), any
        /// fibre positions: a result, never a panic.
        #[test]
        fn detection_and_fibres_survive_anything(
            nx in 1usize..40, ny in 1usize..40,
            vals in proptest::collection::vec(prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(65535.0f32), -10.0f32..70000.0], 1..1600),
            fx in -50.0f64..90.0, fy in -50.0f64..90.0, fr in 0.0f64..30.0,
        ) {
            let data: Vec<f32> = (0..nx * ny).map(|i| vals[i % vals.len()]).collect();
            let d = Detector::new(DetectConfig::default()).detect(&data, nx, ny, None);
            for s in &d.sources {
                prop_assert!(s.x.is_finite() && s.y.is_finite());
            }
            let _ = measure_fibres(&data, nx, ny, &[FibreRegion { x: fx, y: fy, radius: fr }], &DetectConfig::default());
        }
    }
}
