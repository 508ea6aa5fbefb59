//! `weave-ag predict`: the frame header gives the context (at mid-exposure), the catalogue the
//! stars; a star placed where the AG detector centre looks lands on the centre pixel.

mod common;
use common::*;

use ag_astrometry::*;
use ag_imaging::{write_fits, Header, Image, Storage, Value};

fn header(mode: &str) -> Header {
    let mut h = Header::new();
    for (k, v) in [("DATE-OBS", "2025-09-13T23:10:00.000"), ("AGMODE", mode), ("AGPROF", "WEAVE")] {
        h.set(k, Value::Str(v.into()), "");
    }
    for (k, v) in [
        ("EXPTIME", 600.0),
        ("FLDRA", 330.0),
        ("FLDDEC", 40.0),
        ("SKYPA", 25.0),
        ("DUT1", 0.05),
        ("XPOLE", 0.2),
        ("YPOLE", 0.3),
        ("AMBTEMP", 5.8),
        ("PRESSURE", 770.6),
        ("HUMIDITY", 0.367),
        ("WAVELEN", 0.65),
    ] {
        h.set(k, Value::Float(v), "");
    }
    h
}

#[test]
fn predict_uses_the_header_context_at_mid_exposure() {
    let dir = tmpdir("predict");
    let frame = dir.join("f.fits");
    std::fs::write(
        &frame,
        write_fits(&Image { nx: 4, ny: 4, data: vec![0.0; 16], header: header("LIFU") }, Storage::Float32, &[]),
    )
    .unwrap();
    // The ICRS place that the AG detector centre sees at mid-exposure (DATE-OBS + 300 s).
    let profile = InstrumentProfile::weave();
    let mid = ObservingConditions {
        utc: UtcTime::parse_iso("2025-09-13T23:15:00").unwrap(),
        site: profile.site(),
        eop: EarthOrientation::from_arcsec(0.05, 0.2, 0.3),
        weather: Weather { temperature_c: 5.8, pressure_hpa: 770.6, relative_humidity: 0.367, wavelength_um: 0.65 },
    };
    let fa = FrameAstrometry::new(
        &mid,
        &Pointing { ra_deg: 330.0, dec_deg: 40.0, sky_pa_deg: 25.0 },
        &profile.lifu.plate_geometry(&profile.optics),
    )
    .unwrap();
    let (ra, dec) = fa.icrs_of_plate(&profile.lifu.detector.plate(PixelXY { x: 535.5, y: 488.0 }));
    let catalog = dir.join("cat.csv");
    std::fs::write(
        &catalog,
        format!(
            "source_id,ra,dec,pmra,pmdec,parallax,radial_velocity,phot_g_mean_mag,ref_epoch\n1,330.0,40.0,,,,,12.0,2000.0\n2,{:.12},{:.12},,,,,15.0,2000.0\n3,335.0,40.0,,,,,14.0,2016.0\n",
            ra.to_degrees(),
            dec.to_degrees()
        ),
    )
    .unwrap();
    let out = dir.join("p.csv");
    let o = run(&[
        "predict",
        frame.to_str().unwrap(),
        "--catalog",
        catalog.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next().unwrap(), "source_id,plate_x_mm,plate_y_mm,x_px,y_px,on_detector");
    let rows: Vec<Vec<String>> = lines.map(|l| l.split(',').map(String::from).collect()).collect();
    assert_eq!(rows.len(), 2, "the star 3.8 deg away is outside the 2 deg cone: {text}");
    // The field centre lands on the optical axis, 94 mm from the AG: not on the detector.
    let (x, y): (f64, f64) = (rows[0][1].parse().unwrap(), rows[0][2].parse().unwrap());
    assert!(x.abs() < 1e-5 && (y - 20.0).abs() < 1e-5, "{x} {y}");
    assert_eq!(rows[0][5], "0");
    // The AG-centre star on the centre pixel (1e-3 px: the CSV keeps 4 decimals; the seconds of
    // exposure matter: at DATE-OBS instead of mid-exposure it would be off by far more).
    let (px, py): (f64, f64) = (rows[1][3].parse().unwrap(), rows[1][4].parse().unwrap());
    assert!((px - 535.5).abs() < 1e-3 && (py - 488.0).abs() < 1e-3, "{px} {py}");
    assert_eq!(rows[1][5], "1");
}

#[test]
fn predict_names_missing_or_wrong_keywords() {
    let dir = tmpdir("predict-bad");
    let catalog = dir.join("cat.csv");
    std::fs::write(&catalog, "source_id,ra,dec,pmra,pmdec,parallax,radial_velocity,phot_g_mean_mag,ref_epoch\n")
        .unwrap();
    let out = dir.join("p.csv");
    let cases = [
        ("FLDRA", Value::Str("soon".into()), "FLDRA"),
        ("AGPROF", Value::Str("SDSS".into()), "AGPROF"),
        ("AGMODE", Value::Str("FPI".into()), "AGMODE"),
        ("HUMIDITY", Value::Float(36.7), "humidity"),
        ("DATE-OBS", Value::Str("yesterday".into()), "DATE-OBS"),
    ];
    for (key, value, needle) in cases {
        let mut h = header("LIFU");
        h.set(key, value, "");
        let frame = dir.join("f.fits");
        std::fs::write(
            &frame,
            write_fits(&Image { nx: 2, ny: 2, data: vec![0.0; 4], header: h }, Storage::Float32, &[]),
        )
        .unwrap();
        let o = run(&[
            "predict",
            frame.to_str().unwrap(),
            "--catalog",
            catalog.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ]);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains(needle), "{needle}: {e}");
        assert!(!out.exists());
    }
}
