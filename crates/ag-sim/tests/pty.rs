//! The emulated serial guide link: packets sent by the AG's end are applied to the simulated
//! TCS (gain 0.3), refused ones are NAKed with a reason, and line noise does not lose sync.

use std::io::Write;
use std::sync::Arc;
use std::time::Duration;

use ag_astrometry::*;
use ag_devices::link::{encode, SerialGuideLink};
use ag_devices::{GuideCorrection, SimulatedClock, Tcs};
use ag_sim::pty::PtyLink;
use ag_sim::tcs::{SimTcs, SimTcsConfig};

#[test]
fn guide_packets_over_a_pty_move_the_simulated_telescope() {
    let clock = Arc::new(SimulatedClock::new(UtcTime::parse_iso("2025-09-13T22:00:00Z").unwrap(), None).unwrap());
    let mut tcs = SimTcs::new(SimTcsConfig { pointing_error_arcsec: (2.0, -1.0), ..SimTcsConfig::default() }, clock);
    tcs.slew(Pointing { ra_deg: 330.0, dec_deg: 30.0, sky_pa_deg: 0.0 }).unwrap();
    let link = PtyLink::open().unwrap();
    let path = link.path().to_str().unwrap().to_string();
    let server_tcs = tcs.clone();
    let server = std::thread::spawn(move || link.serve(server_tcs));
    let mut ag = SerialGuideLink::open(&path, Duration::from_secs(2)).unwrap();
    let c = GuideCorrection { dx_arcsec: 2.0, dy_arcsec: -1.0, drot_deg: 0.0 };
    // The loop is open: refused, and the telescope does not move.
    let e = ag.send(&c).unwrap_err().to_string();
    assert!(e.contains("Refused"), "{e}");
    assert_eq!(tcs.pointing_error().unwrap().0, 2.0);
    tcs.set_guiding(true).unwrap();
    ag.send(&c).unwrap();
    let (dx, dy, _) = tcs.pointing_error().unwrap();
    assert!((dx - 1.4).abs() < 1e-9 && (dy + 0.7).abs() < 1e-9, "{dx} {dy}");
    // Line noise, then a valid packet: the receiver resynchronises on STX.
    {
        let mut raw = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        raw.write_all(&[0x55, 0xAA, 0x00]).unwrap();
    }
    ag.send(&c).unwrap();
    let (dx, _, _) = tcs.pointing_error().unwrap();
    assert!((dx - 0.8).abs() < 1e-9, "{dx}");
    // A corrupted packet is NAKed with its reason.
    let mut p = encode(&c).unwrap();
    p[3] ^= 1;
    {
        let mut raw = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        raw.write_all(&p).unwrap();
    }
    std::thread::sleep(Duration::from_millis(100));
    let (dx2, _, _) = tcs.pointing_error().unwrap();
    assert_eq!(dx, dx2, "a bad packet is not applied");
    drop(ag);
    drop(server);
}
