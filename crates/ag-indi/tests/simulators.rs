//! The client against INDI's own simulators under Debian's indiserver: a real server and real
//! drivers nobody here wrote. The telescope slews to a field; the CCD takes an exposure and
//! sends it as a FITS BLOB, which the AG's FITS reader reads at the size CCD_INFO announces.

use std::time::Duration;

use ag_indi::{Client, PropState, Value};
use ag_testkit::indi::IndiServer;

const SCOPE: &str = "Telescope Simulator";
const CCD: &str = "CCD Simulator";
const T: Duration = Duration::from_secs(30);

fn connected(server: &IndiServer) -> Client {
    let c = Client::connect(&server.addr(), Duration::from_secs(5)).expect("connecting to indiserver");
    for d in [SCOPE, CCD] {
        c.connect_device(d, T).unwrap_or_else(|e| panic!("{d}: {e}\n{}", server.log()));
    }
    // A connected driver then defines the rest of its properties.
    for (d, p) in [(SCOPE, "EQUATORIAL_EOD_COORD"), (CCD, "CCD_EXPOSURE"), (CCD, "CCD1")] {
        c.wait_for(d, p, T, "to be defined", |_| true).unwrap_or_else(|e| panic!("{e}\n{}", server.log()));
    }
    c
}

#[test]
fn the_simulators_slew_and_expose_and_the_frame_is_read() {
    let server = IndiServer::start("slew-expose", &["indi_simulator_telescope", "indi_simulator_ccd"], None);
    let c = connected(&server);
    assert!(c.devices().contains(&SCOPE.to_string()) && c.devices().contains(&CCD.to_string()), "{:?}", c.devices());
    // Slew: ON_COORD_SET to TRACK, then the coordinates (hours, degrees, of date).
    c.change(SCOPE, "ON_COORD_SET", &[("TRACK", Value::Switch(true))], T).expect("track on coordinate set");
    let target = [("RA", Value::Number(11.0)), ("DEC", Value::Number(35.0))];
    let t0 = std::time::Instant::now();
    let coord = c
        .change_through_busy(SCOPE, "EQUATORIAL_EOD_COORD", &target, Duration::from_secs(5), Duration::from_secs(120))
        .expect("the slew ends");
    assert_ne!(coord.state, Some(PropState::Alert));
    let (ra, dec) = (
        c.number(SCOPE, "EQUATORIAL_EOD_COORD", "RA").unwrap(),
        c.number(SCOPE, "EQUATORIAL_EOD_COORD", "DEC").unwrap(),
    );
    // The simulator's Dec ends on the target. Its RA axis, once there, waits untracked for the
    // Dec axis to finish, so RA runs ahead by the sidereal rate (15.04 arcsec of RA per second)
    // for part of the slew: measured 150 arcsec after a 10 s slew. Bound: that rate over the
    // whole slew, plus 10 arcsec.
    let slew_s = t0.elapsed().as_secs_f64();
    assert!(
        (ra - 11.0) * 15.0 * 3600.0 >= -10.0 && (ra - 11.0) * 15.0 * 3600.0 < 15.04 * slew_s + 10.0,
        "RA {ra} h after {slew_s} s"
    );
    assert!((dec - 35.0).abs() * 3600.0 < 10.0, "Dec {dec} deg");

    let info = c.wait_for(CCD, "CCD_INFO", T, "to be defined", |_| true).unwrap().vector;
    let (nx, ny) = (info.number("CCD_MAX_X").unwrap() as usize, info.number("CCD_MAX_Y").unwrap() as usize);
    c.enable_blobs(CCD).unwrap();
    let before = c.updates(CCD, "CCD1").unwrap_or(0);
    c.start_change(CCD, "CCD_EXPOSURE", &[("CCD_EXPOSURE_VALUE", Value::Number(1.0))]).unwrap();
    let blob = c.wait_for(CCD, "CCD1", T, "to send the frame", |h| h.updates > before).unwrap().vector;
    let Some(Value::Blob { format, data }) = blob.get("CCD1") else { panic!("no BLOB: {blob:?}") };
    assert_eq!(format, ".fits");
    let image = ag_imaging::read_image(data).expect("the CCD simulator's FITS");
    assert_eq!((image.nx, image.ny), (nx, ny), "the frame's size is CCD_INFO's");
    // A frame of its noise and sky glow: not blank.
    let (lo, hi) = image.data.iter().fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(hi > lo, "a blank frame: {lo}..{hi}");
}

#[test]
fn a_change_the_driver_refuses_is_an_alert_with_its_message_and_a_dead_server_is_named() {
    let mut server = IndiServer::start("alert", &["indi_simulator_telescope", "indi_simulator_ccd"], None);
    let c = connected(&server);
    // An element the property does not have is refused before sending.
    let e = c.change(CCD, "CCD_EXPOSURE", &[("NO_SUCH", Value::Number(1.0))], T).unwrap_err();
    assert!(e.to_string().contains("CCD Simulator.CCD_EXPOSURE.NO_SUCH"), "{e}");
    // An exposure beyond the driver's range: the driver answers Alert.
    let e = c.change(CCD, "CCD_EXPOSURE", &[("CCD_EXPOSURE_VALUE", Value::Number(1e9))], T).unwrap_err();
    assert!(matches!(e, ag_indi::IndiError::Alert { .. }), "{e}");
    // The server killed: every wait ends at once, naming the closed connection.
    server.kill();
    let e = c.wait_for(CCD, "CCD1", T, "to send the frame", |_| false).unwrap_err();
    assert!(e.to_string().contains("closed"), "{e}");
    assert!(!c.is_open());
}
