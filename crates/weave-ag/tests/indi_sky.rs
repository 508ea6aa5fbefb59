//! INDI's own CCD and telescope simulators (Debian's indi-bin, under indiserver) with the stars
//! `weave-ag sim gsc` gives the CCD simulator: frames nobody here rendered, of our sky.
//!
//! 1. The stars the AG detects are matched blind (asterism hashing, rotation and translation
//!    free) to the stars gsc listed, projected at the plate scale the simulator states
//!    (206.3 arcsec per mm of focal length times the pixel size).
//! 2. Through the AG's device traits (`IndiMount`, `IndiCamera`): a slew, an offset and guide
//!    pulses move the stars on the CCD by what was asked.

use std::sync::Arc;
use std::time::Duration;

use ag_devices::{Camera, ExposeRequest, GuideCorrection, Tcs};
use ag_indi::{Client, IndiCamera, IndiMount, Value};
use ag_testkit::indi::IndiServer;

const SCOPE: &str = "Telescope Simulator";
const CCD: &str = "CCD Simulator";
const T: Duration = Duration::from_secs(30);
const FOCAL_MM: f64 = 1000.0;

/// indiserver with the two simulators and our gsc first on their PATH; both devices connected,
/// the CCD's focal length set.
fn start(name: &str) -> (IndiServer, Arc<Client>) {
    let shim = ag_testkit::scratch_dir(&format!("gsc-shim-{name}"));
    let gsc = shim.join("gsc");
    std::fs::write(&gsc, format!("#!/bin/sh\nexec \"{}\" sim gsc \"$@\"\n", env!("CARGO_BIN_EXE_weave-ag"))).unwrap();
    std::fs::set_permissions(&gsc, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let server = IndiServer::start(name, &["indi_simulator_telescope", "indi_simulator_ccd"], Some(&shim));
    let c = Client::connect(&server.addr(), Duration::from_secs(5)).unwrap();
    for d in [SCOPE, CCD] {
        c.connect_device(d, T).unwrap_or_else(|e| panic!("{d}: {e}\n{}", server.log()));
    }
    for (d, p) in [(SCOPE, "EQUATORIAL_EOD_COORD"), (CCD, "CCD_EXPOSURE"), (CCD, "CCD1"), (CCD, "SCOPE_INFO")] {
        c.wait_for(d, p, T, "to be defined", |_| true).unwrap_or_else(|e| panic!("{e}\n{}", server.log()));
    }
    c.change(CCD, "SCOPE_INFO", &[("FOCAL_LENGTH", Value::Number(FOCAL_MM)), ("APERTURE", Value::Number(200.0))], T)
        .unwrap();
    (server, Arc::new(c))
}

fn scale_arcsec(c: &Client) -> f64 {
    206.3 * c.number(CCD, "CCD_INFO", "CCD_PIXEL_SIZE_X").expect("CCD_INFO's pixel size") / FOCAL_MM
}

/// Stars detected in a frame, about its centre (px), brightest first.
fn detected(nx: usize, ny: usize, data: &[f32]) -> Vec<ag_match::Point> {
    let cfg = ag_imaging::DetectConfig { fwhm_px: 3.0, ..Default::default() };
    ag_imaging::detect(data, nx, ny, None, &cfg)
        .sources
        .iter()
        .map(|s| ag_match::Point {
            x: s.x - nx as f64 / 2.0,
            y: s.y - ny as f64 / 2.0,
            mag: Some(-2.5 * s.flux.max(1.0).log10()),
        })
        .collect()
}

/// Match two point lists blind (rotation and translation free): the fit and the pairs.
fn matched(
    measured: &[ag_match::Point],
    reference: &[ag_match::Point],
    size_px: usize,
) -> (ag_match::rigid::RigidFit, usize) {
    let mut mc = ag_match::MatchConfig { tolerance: 1.5, ..Default::default() };
    mc.hash.max_separation = size_px as f64;
    let result = ag_match::Matcher::new(mc).hash(measured, reference).unwrap();
    let fit = result.fit.clone().unwrap_or_else(|| panic!("no match: {}", result.message));
    (fit, result.pairs.len())
}

#[test]
fn indis_ccd_simulator_draws_our_sky_and_the_ag_matches_it() {
    let (server, c) = start("sky");
    c.change(SCOPE, "ON_COORD_SET", &[("TRACK", Value::Switch(true))], T).unwrap();
    let target = [("RA", Value::Number(11.0)), ("DEC", Value::Number(35.0))];
    c.change_through_busy(SCOPE, "EQUATORIAL_EOD_COORD", &target, Duration::from_secs(5), Duration::from_secs(120))
        .unwrap();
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
    let scale = scale_arcsec(&c);
    let half_diag_arcmin = scale * ((image.nx * image.nx + image.ny * image.ny) as f64).sqrt() / 2.0 / 60.0;
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_weave-ag"))
        .args(["sim", "gsc", "-c", &format!("{}", ra_h * 15.0), &format!("{dec}"), "-r"])
        .arg(format!("{}", half_diag_arcmin + 30.0))
        .args(["-m", "0", "17", "-n", "3000"])
        .output()
        .unwrap();
    let (ra0, dec0) = ((ra_h * 15.0f64).to_radians(), dec.to_radians());
    let px_per_rad = 206_264.8 / scale;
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
    let measured = detected(image.nx, image.ny, &image.data);
    assert!(measured.len() >= 10 && reference.len() >= 10, "{} detected, {} listed", measured.len(), reference.len());
    let (fit, pairs) = matched(&measured, &reference, image.nx.max(image.ny));
    // Pairs within the 1.5 px tolerance, at least twenty, rms well under a pixel (the simulator's
    // stars are drawn at their computed positions, with noise).
    assert!(pairs >= 20, "{pairs} pairs");
    assert!(fit.rms < 0.7, "rms {} px", fit.rms);
    eprintln!(
        "INDI CCD simulator frame {}x{}: {} detected, {} listed, {pairs} matched, rotation {:.2} deg, rms {:.3} px",
        image.nx,
        image.ny,
        measured.len(),
        reference.len(),
        fit.rotation_rad.to_degrees(),
        fit.rms
    );
}

/// The shift of the stars (px, x and y) from frame `a` to frame `b`, by a blind match of the two.
fn shift(a: &[ag_match::Point], b: &[ag_match::Point], size: usize) -> (f64, f64, f64) {
    let (fit, pairs) = matched(b, a, size);
    assert!(pairs >= 15, "{pairs} stars in common");
    assert!(fit.rotation_rad.to_degrees().abs() < 0.05, "the field rotated by {} deg", fit.rotation_rad.to_degrees());
    (fit.tx, fit.ty, fit.rms)
}

#[test]
fn through_the_ag_device_traits_offsets_and_guide_pulses_move_the_stars_by_what_was_asked() {
    let (server, c) = start("devices");
    let clock: Arc<dyn ag_devices::Clock> = Arc::new(ag_devices::SystemClock);
    let mut mount = IndiMount::new(c.clone(), SCOPE, clock).unwrap_or_else(|e| panic!("{e}\n{}", server.log()));
    let cards_from = mount.clone();
    let mut camera = IndiCamera::new(c.clone(), CCD, "INDI test", Box::new(move || cards_from.header_cards())).unwrap();
    let field = ag_astrometry::Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 0.0 };
    mount.slew(field).unwrap_or_else(|e| panic!("{e}\n{}", server.log()));
    let scale = scale_arcsec(&c);
    let (nx, ny, _) = camera.geometry().unwrap();
    let expose = |camera: &mut IndiCamera| {
        let f = camera.expose(&ExposeRequest { exposure_s: 1.0, window: None }).unwrap();
        assert_eq!((f.nx, f.ny), (nx, ny));
        detected(f.nx, f.ny, &f.data)
    };
    let f0 = camera.expose(&ExposeRequest { exposure_s: 1.0, window: None }).unwrap();
    // The header: the driver's DATE-OBS, the AG's mode and profile, the mount's field.
    assert!(matches!(f0.card("DATE-OBS"), Some(ag_devices::CardValue::Text(_))), "{:?}", f0.header);
    assert_eq!(f0.card("AGPROF"), Some(&ag_devices::CardValue::Text("INDI test".into())));
    assert_eq!(f0.card("FLDRA"), Some(&ag_devices::CardValue::Real(165.0)));
    let s0 = detected(f0.nx, f0.ny, &f0.data);

    // An offset of 40 arcsec East, then 30 North: the stars move by that over the plate scale.
    // 3 arcsec: the simulator's RA axis runs ahead at the sidereal rate while a move finishes
    // (see the slew test), a fraction of a second here.
    mount.offset(40.0, 0.0).unwrap();
    let s1 = expose(&mut camera);
    let (ex, ey, _) = shift(&s0, &s1, nx.max(ny));
    mount.offset(0.0, 30.0).unwrap();
    let s2 = expose(&mut camera);
    let (nx_, ny_, _) = shift(&s1, &s2, nx.max(ny));
    let east = ex.hypot(ey) * scale;
    let north = nx_.hypot(ny_) * scale;
    eprintln!("offset 40\" E: stars moved ({ex:.1}, {ey:.1}) px = {east:.1}\"; 30\" N: ({nx_:.1}, {ny_:.1}) px = {north:.1}\"");
    assert!((east - 40.0).abs() < 3.0, "East offset moved the stars {east} arcsec");
    assert!((north - 30.0).abs() < 3.0, "North offset moved the stars {north} arcsec");
    // East and North are perpendicular on the CCD.
    let cos = (ex * nx_ + ey * ny_) / (ex.hypot(ey) * nx_.hypot(ny_));
    assert!(cos.abs() < 0.1, "East and North at {} deg", cos.acos().to_degrees());

    // Guide pulses: 8 arcsec East and 6 North at the mount's guide rate.
    mount.set_guiding(true).unwrap();
    let (rate_e, rate_n) = mount.guide_rates();
    mount.guide(GuideCorrection { dx_arcsec: 8.0, dy_arcsec: 6.0, drot_deg: 0.0 }).unwrap();
    let s3 = expose(&mut camera);
    let (gx, gy, _) = shift(&s2, &s3, nx.max(ny));
    // In the East and North directions just measured.
    let (ue, un) = ((ex / east * scale, ey / east * scale), (nx_ / north * scale, ny_ / north * scale));
    let along_e = (gx * ue.0 + gy * ue.1) * scale;
    let along_n = (gx * un.0 + gy * un.1) * scale;
    eprintln!(
        "pulses at {rate_e:.2} and {rate_n:.2} arcsec/s for 8\" E, 6\" N: moved {along_e:.1}\" E, {along_n:.1}\" N"
    );
    assert!((along_e - 8.0).abs() < 1.5 && (along_n - 6.0).abs() < 1.5, "pulses moved {along_e} E, {along_n} N");

    // What the mount lacks is refused by name, and an over-long pulse is refused unsent.
    assert!(mount.rotator_offset(0.1).unwrap_err().reason.contains("no rotator"));
    assert!(mount
        .guide(GuideCorrection { dx_arcsec: 500.0, dy_arcsec: 0.0, drot_deg: 0.0 })
        .unwrap_err()
        .reason
        .contains("limit"));
    assert!(camera.set_lamp(true).is_err());
}
