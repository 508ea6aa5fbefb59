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
    let before = c.updates(CCD, "CCD1").unwrap_or(0);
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
    // The stars move against the telescope: they are where the field is not. Both offsets and
    // the pulses are measured as the stars' shift, so their directions are compared alike.
    eprintln!("offset 40\" E: stars moved ({ex:.1}, {ey:.1}) px = {east:.1}\"; 30\" N: ({nx_:.1}, {ny_:.1}) px = {north:.1}\"");
    assert!((east - 40.0).abs() < 3.0, "East offset moved the stars {east} arcsec");
    assert!((north - 30.0).abs() < 3.0, "North offset moved the stars {north} arcsec");
    // East and North are perpendicular on the CCD.
    let cos = (ex * nx_ + ey * ny_) / (ex.hypot(ey) * nx_.hypot(ny_));
    assert!(cos.abs() < 0.1, "East and North at {} deg", cos.acos().to_degrees());

    // Guide pulses for an error of 8 arcsec West and 6 South: with the guide gain of 1, the
    // mount moves 8 East and 6 North.
    mount.set_guiding(true).unwrap();
    mount.guide_gain = 1.0;
    let (rate_e, rate_n) = mount.guide_rates();
    mount.guide(GuideCorrection { dx_arcsec: -8.0, dy_arcsec: -6.0, drot_deg: 0.0 }).unwrap();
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
    let e = mount.calibrate(f64::NAN, 5.0, &mut || Ok((0.0, 0.0))).unwrap_err();
    assert!(e.reason.contains("calibration pulse of NaN ms"), "{e}");
}

/// The imaging set-up of INDI's CCD simulator as the AG's generic imaging profile. Orientation
/// 90 deg without mirror: what the solver finds on the simulator's frames (rows as the driver
/// stores them), as its code predicts ((xi, eta) drawn at (-eta, xi)).
fn imaging_setup(c: &Client, site: [f64; 3]) -> ag_indi::profile::ImagingSetup {
    let (nx, ny) = (
        c.number(CCD, "CCD_INFO", "CCD_MAX_X").unwrap() as usize,
        c.number(CCD, "CCD_INFO", "CCD_MAX_Y").unwrap() as usize,
    );
    ag_indi::profile::ImagingSetup {
        name: "INDI CCD Simulator".into(),
        site_deg: site,
        focal_length_mm: FOCAL_MM,
        pixel_um: c.number(CCD, "CCD_INFO", "CCD_PIXEL_SIZE_X").unwrap(),
        nx,
        ny,
        orientation_deg: 90.0,
        flip_x: false,
        target_px: (400.0, 600.0),
    }
}

/// What one field gave.
struct FieldRun {
    acquired: bool,
    failure: String,
    iterations: usize,
    acq_s: f64,
    target_px: f64,
    guided: usize,
    lost: usize,
    rms_px: f64,
    calibration: String,
}

/// Slew to `field` with a pointing error (arcsec East, North), calibrate the pulses on the AG's
/// own solutions of INDI's frames (as PHD2 calibrates), then one OB: blind acquisition to the
/// chosen pixel and `guide_s` seconds of 1 s guide frames.
fn run_field(
    mount: &mut IndiMount,
    camera: &mut IndiCamera,
    setup: &ag_indi::profile::ImagingSetup,
    field: ag_astrometry::Pointing,
    error: (f64, f64),
    guide_s: f64,
) -> Result<FieldRun, String> {
    let clock = ag_devices::SystemClock;
    mount.slew_with_error(field, error.0, error.1).map_err(|e| e.to_string())?;
    let sky = ag_sim::sky::SyntheticSky::default();
    // The camera's orientation and parity on this side of the pier: solved on the first frame
    // (the simulator turns its image by 180 deg with the pier side, as a German mount does).
    let first = ag_guide::frame::to_image(
        &camera.expose(&ExposeRequest { exposure_s: 2.0, window: None }).map_err(|e| e.to_string())?,
    );
    if let Ok(dir) = std::env::var("WEAVE_AG_INDI_DUMP") {
        // For diagnosis: the first frame of each field, for `weave-ag solve`.
        let name = format!("{dir}/field_{:.2}_{:.2}.fits", field.ra_deg, field.dec_deg);
        let _ = std::fs::create_dir_all(&dir);
        let _ = std::fs::write(&name, ag_imaging::write_fits(&first, ag_imaging::Storage::Float32, &[]));
        let _ = std::fs::write(format!("{dir}/profile.toml"), setup.to_toml());
    }
    // The camera's orientation, from the first frame (the one leaving the least rotation).
    let candidates = setup.orientations();
    let profiles: Vec<_> =
        candidates.iter().map(|s| s.profile()).collect::<Result<_, _>>().map_err(|e| e.to_string())?;
    let found = ag_guide::lifu::best_orientation(&profiles, &first, &sky, 10).map(|(k, _)| candidates[k].clone());
    let setup = &found.ok_or("no orientation of the camera matches the first frame")?;
    let profile = setup.profile().map_err(|e| e.to_string())?;
    let mut measure = || -> Result<(f64, f64), ag_devices::DeviceError> {
        let f = camera.expose(&ExposeRequest { exposure_s: 2.0, window: None })?;
        let solution = ag_guide::lifu::solve_image(&profile, &ag_guide::frame::to_image(&f), &sky, "INDI frame")
            .map_err(|e| ag_devices::DeviceError { device: "calibration", reason: e.to_string() })?;
        let pe = solution
            .pointing_error
            .ok_or_else(|| ag_devices::DeviceError { device: "calibration", reason: solution.message.clone() })?;
        Ok((pe.east_arcsec, pe.north_arcsec))
    };
    let calibration = format!(
        "camera at {} deg{}; {}",
        setup.orientation_deg,
        if setup.flip_x { " mirrored" } else { "" },
        mount.calibrate(3000.0, 5.0, &mut measure).map_err(|e| format!("calibration: {e}"))?.describe()
    );
    let mut config = ag_guide::lifu::LifuConfig::new(&profile);
    config.acq_exposure_s = 2.0;
    config.max_acq_exposure_s = 8.0;
    config.guide_exposure_s = 1.0;
    config.max_offset_arcsec = 400.0;
    // No rotator: the camera's angle is the profile's, and rotation is not corrected.
    config.rotator = false;
    config.converge_arcsec = 0.5;
    let mut guider = ag_guide::lifu::LifuGuider::new(&profile, config);
    let plan = ag_guide::lifu::ObPlan {
        ob_id: 1,
        field,
        guide_star: None,
        exposures: 1,
        exposure_s: guide_s,
        readout_s: 0.0,
        dithers: vec![],
        ephemeris: None,
    };
    let mut rows = Vec::new();
    let (acq, guiding) =
        guider.run_ob(mount, camera, &clock, &sky, &plan, &mut |r, _| rows.push(r)).map_err(|e| e.to_string())?;
    let scale = setup.scale_arcsec();
    let target_px = acq.last_error.map_or(f64::NAN, |(x, y, _)| x.hypot(y) / scale);
    let guided: Vec<_> =
        rows.iter().filter(|r| r.phase == ag_telemetry::Phase::Guiding && r.dx_arcsec.is_finite()).collect();
    let rms = (guided.iter().map(|r| r.dx_arcsec.powi(2) + r.dy_arcsec.powi(2)).sum::<f64>()
        / guided.len().max(1) as f64)
        .sqrt();
    Ok(FieldRun {
        acquired: acq.success,
        failure: acq.failure.clone(),
        iterations: acq.iterations,
        acq_s: acq.duration_s,
        target_px,
        guided: guided.len(),
        lost: guiding.map_or(0, |g| g.n_lost),
        rms_px: rms / scale,
        calibration,
    })
}

/// Blind acquisition and guiding on INDI's simulators, through the AG's own engine. One field in
/// the test command; `WEAVE_AG_INDI_FIELDS=20` runs twenty (random fields, pointing errors up to
/// 5 arcmin; the simulators run in real time, about a minute a field) and prints a line each.
#[test]
fn indi_fields_are_acquired_blind_to_the_chosen_pixel_and_guided() {
    use rand::{Rng, SeedableRng};
    let n: usize = std::env::var("WEAVE_AG_INDI_FIELDS").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
    let (server, c) = start("acquire");
    let clock: Arc<dyn ag_devices::Clock> = Arc::new(ag_devices::SystemClock);
    let mut mount = IndiMount::new(c.clone(), SCOPE, clock).unwrap_or_else(|e| panic!("{e}\n{}", server.log()));
    // INDI's simulated sky has no air: no refraction.
    mount.weather.pressure_hpa = 0.0;
    let setup = imaging_setup(&c, mount.site_deg);
    let cards_from = mount.clone();
    let mut camera = IndiCamera::new(c.clone(), CCD, &setup.name, Box::new(move || cards_from.header_cards())).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20);
    let mut good = 0;
    for k in 0..n {
        // The first field 3 arcmin off; then random fields, errors uniform in a 5 arcmin disc.
        let (field, error) = if k == 0 {
            (ag_astrometry::Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 0.0 }, (150.0, -100.0))
        } else {
            let (r, a): (f64, f64) = (300.0 * rng.gen::<f64>().sqrt(), rng.gen_range(0.0..std::f64::consts::TAU));
            // A field at least 30 deg above the simulated site's horizon now.
            let field = loop {
                let p = ag_astrometry::Pointing {
                    ra_deg: rng.gen_range(0.0..360.0),
                    dec_deg: rng.gen_range(-60.0..75.0),
                    sky_pa_deg: 0.0,
                };
                let now = ag_devices::Clock::now(&ag_devices::SystemClock);
                if ag_indi::mount::horizon(p.ra_deg, p.dec_deg, now, mount.site_deg).is_ok_and(|(zd, _, _)| zd < 60.0) {
                    break p;
                }
            };
            (field, (r * a.sin(), r * a.cos()))
        };
        let t0 = std::time::Instant::now();
        let run = run_field(&mut mount, &mut camera, &setup, field, error, 20.0);
        let line = match &run {
            Ok(r) => format!(
                "acquired {} after {} iterations ({:.0} s), target {:.2} px from the chosen pixel; {} guide frames, {} lost, rms {:.2} px {}; {}",
                r.acquired, r.iterations, r.acq_s, r.target_px, r.guided, r.lost, r.rms_px, if r.acquired { "" } else { &r.failure }, r.calibration
            ),
            Err(e) => format!("error: {e}"),
        };
        eprintln!(
            "INDI field {k}: ({:.2}, {:.2}) error ({:.0}, {:.0}) arcsec, {:.0} s wall: {line}",
            field.ra_deg,
            field.dec_deg,
            error.0,
            error.1,
            t0.elapsed().as_secs_f64()
        );
        if let Ok(r) = &run {
            // The issue's acquisition bar: acquired, the target within 1 px of the chosen pixel;
            // and guiding held (no frame lost). The short guiding run's rms is reported; the
            // first field's is held to 0.5 px (the guiding bar of the issue is over 20 minutes).
            if r.acquired && r.target_px < 1.0 && r.lost == 0 && r.guided >= 10 {
                good += 1;
            }
            if k == 0 {
                assert!(r.rms_px < 0.5, "the first field guided at {:.2} px rms", r.rms_px);
            }
        }
    }
    eprintln!("INDI fields: {good} of {n} acquired blind to within 1 px of the chosen pixel and guided");
    // The issue's bar: 19 of 20 (95 %); one field in the test command must succeed.
    assert!(good as f64 >= 0.95 * n as f64, "{good} of {n} fields\n{}", server.log());
}
