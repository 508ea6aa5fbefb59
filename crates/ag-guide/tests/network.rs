//! The AG against simulators in server mode: a TCS server and a camera server (which asks the
//! TCS server what the telescope did) on loopback, the AG talking to both through the network
//! clients only. The same code path as separate processes.

use std::net::TcpListener;
use std::sync::Arc;

use ag_astrometry::*;
use ag_devices::net::{RemoteCamera, RemoteClock, RemoteTcs};
use ag_devices::{SimulatedClock, Tcs};
use ag_guide::lifu::{LifuConfig, LifuGuider, ObPlan};
use ag_sim::camera::{CameraConfig, Seeing};
use ag_sim::device::{CameraMode, SimCamera};
use ag_sim::server::{serve_camera, serve_tcs, RemoteTelescope};
use ag_sim::sky::SyntheticSky;
use ag_sim::tcs::{SimTcs, SimTcsConfig};

#[test]
fn the_ag_acquires_through_tcs_and_camera_servers() {
    let field = Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 };
    let clock = Arc::new(SimulatedClock::new(UtcTime::parse_iso("2026-03-10T23:30:00Z").unwrap(), None).unwrap());
    let config = SimTcsConfig { pointing_error_arcsec: (9.0, -4.0), rotator_error_deg: 0.1, ..SimTcsConfig::default() };
    let truth_tcs = SimTcs::new(config, clock);
    let tcs_listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let tcs_addr = tcs_listener.local_addr().unwrap().to_string();
    let served = truth_tcs.clone();
    std::thread::spawn(move || serve_tcs(tcs_listener, served, None));
    // The AG slews through the network.
    let mut tcs = RemoteTcs::connect(&tcs_addr).unwrap();
    tcs.slew(field).unwrap();
    let sky = SyntheticSky::default();
    let camera = SimCamera::new(
        RemoteTelescope::connect(&tcs_addr).unwrap(),
        InstrumentProfile::weave(),
        CameraConfig::default(),
        CameraMode::Lifu,
        sky.truth_cone(field.ra_deg, field.dec_deg, 0.65, None).unwrap(),
        Seeing::Fixed(0.8),
        5,
    );
    let cam_listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let cam_addr = cam_listener.local_addr().unwrap().to_string();
    std::thread::spawn(move || serve_camera(cam_listener, camera, None));
    let mut cam = RemoteCamera::connect(&cam_addr).unwrap();
    let clock = RemoteClock::connect(&tcs_addr).unwrap();
    let profile = InstrumentProfile::weave();
    let mut guider = LifuGuider::new(&profile, LifuConfig::new(&profile));
    let plan = ObPlan {
        ob_id: 1,
        field,
        guide_star: None,
        exposures: 1,
        // Five guide frames at the 8.5 s cadence.
        exposure_s: 45.0,
        readout_s: 0.0,
        dithers: Vec::new(),
        ephemeris: None,
    };
    let mut frames = 0;
    let (acq, guiding) = guider.run_ob(&mut tcs, &mut cam, &clock, &sky, &plan, &mut |_, _| frames += 1).unwrap();
    assert!(acq.success, "{}", acq.failure);
    assert!(guiding.unwrap().n_frames >= 4);
    // The shared telescope really moved: the truth is at the field.
    let (dx, dy, dr) = truth_tcs.pointing_error().unwrap();
    assert!(dx.hypot(dy) < 0.5 && dr.abs() < 0.02, "({dx}, {dy}, {dr})");
    // Errors travel back with their reason.
    let e = tcs.offset(5000.0, 0.0).unwrap_err().to_string();
    assert!(e.contains("1 deg limit"), "{e}");
    assert!(RemoteTcs::connect("127.0.0.1:1").is_err());
}
