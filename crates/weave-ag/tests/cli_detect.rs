//! `weave-ag detect` end to end: frames written as FITS, the CSV columns, several frames in one
//! call, and bad input (corrupt FITS, blank frame, mismatched mask).

mod common;
use common::*;

use ag_imaging::{write_fits, Header, Image, Storage, Value};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, Normal};

/// A 300 x 200 frame with Gaussian stars (FWHM 3.5 px) on bias 1000 + sky 50, read noise 5.
fn frame(stars: &[(f64, f64, f64)], seed: u64) -> Image {
    let (nx, ny) = (300usize, 200usize);
    let s = 3.5 / 2.3548;
    let mut rng = ChaCha20Rng::seed_from_u64(seed);
    let g = Normal::new(0.0, 1.0).unwrap();
    let data = (0..nx * ny)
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
            (1000.0 + e + g.sample(&mut rng) * (e + 25.0).sqrt()) as f32
        })
        .collect();
    let _ = rng.gen::<u8>();
    let mut header = Header::new();
    header.set("EXPTIME", Value::Float(5.0), "s");
    Image { nx, ny, data, header }
}

#[test]
fn detect_writes_one_row_per_source_for_every_frame() {
    let dir = tmpdir("detect");
    let stars = [(50.3, 60.7, 40000.0), (200.2, 150.1, 20000.0), (120.6, 30.4, 8000.0)];
    let a = dir.join("a.fits");
    let b = dir.join("b.fits");
    std::fs::write(&a, write_fits(&frame(&stars, 1), Storage::Unsigned16, &[])).unwrap();
    std::fs::write(&b, write_fits(&frame(&stars[..2], 2), Storage::Float32, &[])).unwrap();
    let out = dir.join("stars.csv");
    let o = run(&["detect", a.to_str().unwrap(), b.to_str().unwrap(), "--output", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next().unwrap(), "frame,x_px,y_px,x_err_px,y_err_px,flux,peak,fwhm_px,snr,flags");
    let rows: Vec<Vec<String>> = lines.map(|l| l.split(',').map(String::from).collect()).collect();
    let in_a: Vec<&Vec<String>> = rows.iter().filter(|r| r[0].ends_with("a.fits")).collect();
    let in_b: Vec<&Vec<String>> = rows.iter().filter(|r| r[0].ends_with("b.fits")).collect();
    assert_eq!((in_a.len(), in_b.len()), (3, 2), "{text}");
    for (sx, sy, flux) in stars {
        let r = in_a
            .iter()
            .find(|r| {
                (r[1].parse::<f64>().unwrap() - sx).abs() < 0.5 && (r[2].parse::<f64>().unwrap() - sy).abs() < 0.5
            })
            .expect("star found");
        let (x, y): (f64, f64) = (r[1].parse().unwrap(), r[2].parse().unwrap());
        assert!((x - sx).abs() < 0.1 && (y - sy).abs() < 0.1, "{x} {y} vs {sx} {sy}");
        let f: f64 = r[5].parse().unwrap();
        assert!((f / flux - 1.0).abs() < 0.05, "flux {f} vs {flux}");
        let fwhm: f64 = r[7].parse().unwrap();
        assert!((fwhm / 3.5 - 1.0).abs() < 0.05, "fwhm {fwhm}");
        assert_eq!(r[9], "0");
    }
}

#[test]
fn bad_input_is_reported_by_name() {
    let dir = tmpdir("detect-bad");
    let out = dir.join("stars.csv");
    let corrupt = dir.join("corrupt.fits");
    let mut bytes = write_fits(&frame(&[(50.0, 50.0, 1e4)], 3), Storage::Float32, &[]);
    bytes.truncate(5000);
    std::fs::write(&corrupt, &bytes).unwrap();
    let o = run(&["detect", corrupt.to_str().unwrap(), "--output", out.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("corrupt.fits") && e.contains("truncated"), "{e}");
    assert!(!out.exists());

    // A blank frame: no rows, and a warning that says why.
    let blank = dir.join("blank.fits");
    let mut img = frame(&[], 4);
    img.data.iter_mut().for_each(|v| *v = 0.0);
    std::fs::write(&blank, write_fits(&img, Storage::Float32, &[])).unwrap();
    let o = run(&["detect", blank.to_str().unwrap(), "--output", out.to_str().unwrap()]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("all pixels are equal"));
    assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 1);

    // A mask of the wrong size.
    let mask = dir.join("mask.fits");
    std::fs::write(
        &mask,
        write_fits(&Image { nx: 10, ny: 10, data: vec![0.0; 100], header: Header::new() }, Storage::Float32, &[]),
    )
    .unwrap();
    let o =
        run(&["detect", blank.to_str().unwrap(), "--mask", mask.to_str().unwrap(), "--output", out.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("mask is 10 x 10"));
}

#[test]
fn mos_frames_are_measured_at_the_profile_fibre_positions() {
    // Eight fibre images (21 px cores) at the embedded profile's calibration, one star each,
    // bias only outside the fibres.
    let profile = ag_astrometry::InstrumentProfile::weave();
    let (nx, ny) = (profile.mos.nx, profile.mos.ny);
    let r = profile.mos.fibre_diameter_px() / 2.0;
    let s = 3.5 / 2.3548;
    let mut rng = ChaCha20Rng::seed_from_u64(9);
    let g = Normal::new(0.0, 1.0).unwrap();
    let stars: Vec<(f64, f64)> = profile
        .mos
        .fibres
        .iter()
        .map(|f| (f.ccd_x_px + rng.gen_range(-3.0..3.0), f.ccd_y_px + rng.gen_range(-3.0..3.0)))
        .collect();
    let data: Vec<f32> = (0..nx * ny)
        .map(|i| {
            let (x, y) = ((i % nx) as f64, (i / nx) as f64);
            let inside = profile.mos.fibres.iter().any(|f| (x - f.ccd_x_px).hypot(y - f.ccd_y_px) <= r);
            let e = if inside {
                50.0 + stars
                    .iter()
                    .map(|&(sx, sy)| {
                        20000.0 / (2.0 * std::f64::consts::PI * s * s)
                            * (-((x - sx).powi(2) + (y - sy).powi(2)) / (2.0 * s * s)).exp()
                    })
                    .sum::<f64>()
            } else {
                0.0
            };
            (1000.0 + e + g.sample(&mut rng) * (e + 25.0).sqrt()) as f32
        })
        .collect();
    let mut header = Header::new();
    header.set("AGMODE", Value::Str("MOS".into()), "");
    let dir = tmpdir("detect-mos");
    let path = dir.join("mos.fits");
    std::fs::write(&path, write_fits(&Image { nx, ny, data, header }, Storage::Unsigned16, &[])).unwrap();
    let out = dir.join("stars.csv");
    let o = run(&["detect", path.to_str().unwrap(), "--output", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    let rows: Vec<Vec<f64>> =
        text.lines().skip(1).map(|l| l.split(',').skip(1).map(|v| v.parse().unwrap()).collect()).collect();
    assert_eq!(rows.len(), 8, "{text}");
    for (sx, sy) in stars {
        assert!(
            rows.iter().any(|r| (r[0] - sx).abs() < 0.1 && (r[1] - sy).abs() < 0.1),
            "star at {sx}, {sy} not found in {text}"
        );
    }
}
