//! INDI's own CCD simulator (Debian's indi-bin, under indiserver) draws the stars `weave-ag sim
//! gsc` gives it, with its own optics and noise: a frame nobody here rendered. The stars the AG
//! detects in it are matched blind (asterism hashing, rotation and translation free) to the
//! stars gsc listed, projected at the plate scale the simulator states (206.3 arcsec per mm
//! of focal length times the pixel size).

use std::time::Duration;

use ag_indi::{Client, Value};
use ag_testkit::indi::IndiServer;

const SCOPE: &str = "Telescope Simulator";
const CCD: &str = "CCD Simulator";
const T: Duration = Duration::from_secs(30);

#[test]
fn indis_ccd_simulator_draws_our_sky_and_the_ag_matches_it() {
    let shim = ag_testkit::scratch_dir("gsc-shim");
    let gsc = shim.join("gsc");
    std::fs::write(&gsc, format!("#!/bin/sh\nexec \"{}\" sim gsc \"$@\"\n", env!("CARGO_BIN_EXE_weave-ag"))).unwrap();
    std::fs::set_permissions(&gsc, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let server = IndiServer::start("sky", &["indi_simulator_telescope", "indi_simulator_ccd"], Some(&shim));
    let c = Client::connect(&server.addr(), Duration::from_secs(5)).unwrap();
    for d in [SCOPE, CCD] {
        c.connect_device(d, T).unwrap_or_else(|e| panic!("{d}: {e}\n{}", server.log()));
    }
    for (d, p) in [(SCOPE, "EQUATORIAL_EOD_COORD"), (CCD, "CCD_EXPOSURE"), (CCD, "CCD1"), (CCD, "SCOPE_INFO")] {
        c.wait_for(d, p, T, "to be defined", |_| true).unwrap_or_else(|e| panic!("{e}\n{}", server.log()));
    }
    c.change(SCOPE, "ON_COORD_SET", &[("TRACK", Value::Switch(true))], T).unwrap();
    c.change_through_busy(
        SCOPE,
        "EQUATORIAL_EOD_COORD",
        &[("RA", Value::Number(11.0)), ("DEC", Value::Number(35.0))],
        Duration::from_secs(5),
        Duration::from_secs(120),
    )
    .unwrap();
    let focal_mm = 1000.0;
    c.change(CCD, "SCOPE_INFO", &[("FOCAL_LENGTH", Value::Number(focal_mm)), ("APERTURE", Value::Number(200.0))], T)
        .unwrap();
    let pixel_um = c.number(CCD, "CCD_INFO", "CCD_PIXEL_SIZE_X").expect("CCD_INFO's pixel size");
    c.enable_blobs(CCD).unwrap();
    let before = c.get(CCD, "CCD1").map_or(0, |h| h.updates);
    c.start_change(CCD, "CCD_EXPOSURE", &[("CCD_EXPOSURE_VALUE", Value::Number(2.0))]).unwrap();
    let blob = c.wait_for(CCD, "CCD1", T, "to send the frame", |h| h.updates > before).unwrap().vector;
    let Some(Value::Blob { data, .. }) = blob.get("CCD1") else { panic!("no BLOB") };
    let image = ag_imaging::read_image(data).unwrap();
    assert!(!server.log().contains("Got no stars"), "the simulator drew no star:\n{}", server.log());

    // Where the simulator looked: the scope's position of date, which it turns into J2000.
    // The stars are taken about the position of date; precession since J2000 (about 20 arcmin)
    // moves the field but not the pattern, and the matcher is free in translation.
    let (ra_h, dec) = (
        c.number(SCOPE, "EQUATORIAL_EOD_COORD", "RA").unwrap(),
        c.number(SCOPE, "EQUATORIAL_EOD_COORD", "DEC").unwrap(),
    );
    let scale_arcsec = 206.3 * pixel_um / focal_mm;
    let half_diag_arcmin = scale_arcsec * ((image.nx * image.nx + image.ny * image.ny) as f64).sqrt() / 2.0 / 60.0;
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_weave-ag"))
        .args(["sim", "gsc", "-c", &format!("{}", ra_h * 15.0), &format!("{dec}"), "-r"])
        .arg(format!("{}", half_diag_arcmin + 30.0))
        .args(["-m", "0", "17", "-n", "3000"])
        .output()
        .unwrap();
    let (ra0, dec0) = ((ra_h * 15.0f64).to_radians(), dec.to_radians());
    let px_per_rad = 206_264.8 / scale_arcsec;
    let reference: Vec<ag_match::Point> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let f: Vec<f64> = l.split_whitespace().skip(1).take(4).filter_map(|v| v.parse().ok()).collect();
            let (ra, de, mag) = (f.first()?.to_radians(), f.get(1)?.to_radians(), *f.get(3)?);
            let den = de.sin() * dec0.sin() + de.cos() * dec0.cos() * (ra - ra0).cos();
            let xi = de.cos() * (ra - ra0).sin() / den;
            let eta = (de.sin() * dec0.cos() - de.cos() * dec0.sin() * (ra - ra0).cos()) / den;
            Some(ag_match::Point { x: xi * px_per_rad, y: eta * px_per_rad, mag: Some(mag) })
        })
        .collect();
    let cfg = ag_imaging::DetectConfig { fwhm_px: 3.0, ..Default::default() };
    let det = ag_imaging::detect(&image.data, image.nx, image.ny, None, &cfg);
    let measured: Vec<ag_match::Point> = det
        .sources
        .iter()
        .map(|s| ag_match::Point {
            x: s.x - image.nx as f64 / 2.0,
            y: s.y - image.ny as f64 / 2.0,
            mag: Some(-2.5 * s.flux.max(1.0).log10()),
        })
        .collect();
    assert!(measured.len() >= 10 && reference.len() >= 10, "{} detected, {} listed", measured.len(), reference.len());
    let mut mc = ag_match::MatchConfig { tolerance: 1.5, ..Default::default() };
    mc.hash.max_separation = (image.nx.max(image.ny)) as f64;
    let result = ag_match::Matcher::new(mc).hash(&measured, &reference).unwrap();
    let fit = result.fit.as_ref().unwrap_or_else(|| panic!("no match: {}", result.message));
    // Pairs within the 1.5 px tolerance, at least twenty, rms well under a pixel (the simulator's
    // stars are drawn at their computed positions, with noise).
    assert!(result.pairs.len() >= 20, "{} pairs: {}", result.pairs.len(), result.message);
    assert!(fit.rms < 0.7, "rms {} px", fit.rms);
    eprintln!(
        "INDI CCD simulator frame {}x{}: {} detected, {} listed, {} matched, rotation {:.2} deg, rms {:.3} px",
        image.nx,
        image.ny,
        measured.len(),
        reference.len(),
        result.pairs.len(),
        fit.rotation_rad.to_degrees(),
        fit.rms
    );
}
