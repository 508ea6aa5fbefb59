//! `weave-ag sim tcs --listen` and `sim camera --listen --tcs` as separate processes sharing one
//! simulated telescope; the guide-packet link on the TCS's pty.

mod common;
use common::*;

use std::io::{BufRead, BufReader};
use std::process::{Child, Stdio};
use std::time::Duration;

use ag_devices::link::SerialGuideLink;
use ag_devices::net::{RemoteCamera, RemoteTcs};
use ag_devices::{Camera, CardValue, ExposeRequest, GuideCorrection, Tcs};

struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Start a server and read the lines it prints before serving.
fn start(args: &[&str], lines: usize) -> (Server, Vec<String>) {
    let mut child = bin().args(args).stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn().unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut got = Vec::new();
    for _ in 0..lines {
        let mut l = String::new();
        out.read_line(&mut l).unwrap();
        got.push(l.trim().to_string());
    }
    (Server(child), got)
}

fn addr(line: &str) -> String {
    line.strip_prefix("listening on ").unwrap_or_else(|| panic!("unexpected first line {line:?}")).to_string()
}

#[test]
fn separate_processes_share_one_simulated_telescope() {
    let (_tcs, l) = start(&["sim", "tcs", "--listen", "127.0.0.1:0", "--pointing-error", "5,-3", "--pty"], 2);
    let tcs_addr = addr(&l[0]);
    let pty = l[1].strip_prefix("guide link on ").unwrap().to_string();
    let (_cam, l) = start(&["sim", "camera", "--listen", "127.0.0.1:0", "--tcs", &tcs_addr], 1);
    let cam_addr = addr(&l[0]);
    let mut tcs = RemoteTcs::connect(&tcs_addr).unwrap();
    tcs.slew(ag_astrometry::Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 }).unwrap();
    let t0 = tcs.time();
    let mut cam = RemoteCamera::connect(&cam_addr).unwrap();
    let frame = cam.expose(&ExposeRequest { exposure_s: 5.0, window: None }).unwrap();
    assert_eq!((frame.nx, frame.ny), (1072, 977));
    assert_eq!(frame.card("AGMODE"), Some(&CardValue::Text("LIFU".into())));
    assert_eq!(frame.card("FLDRA"), Some(&CardValue::Real(165.0)));
    // The exposure and its 3 s readout ran on the TCS's clock: the shared time moved on by 8 s.
    let dt = tcs.time().tt().unwrap().years_since(&t0.tt().unwrap()) * 365.25 * 86400.0;
    assert!((dt - 8.0).abs() < 0.01, "{dt}");
    // Stars are there.
    let bright = frame.data.iter().filter(|v| **v > 3000.0).count();
    assert!(bright > 20, "{bright} bright pixels");
    // The pty guide link: refused while the loop is open, accepted once closed.
    let mut link = SerialGuideLink::open(&pty, Duration::from_secs(2)).unwrap();
    let c = GuideCorrection { dx_arcsec: 0.5, dy_arcsec: -0.2, drot_deg: 0.0 };
    assert!(link.send(&c).unwrap_err().to_string().contains("Refused"));
    tcs.set_guiding(true).unwrap();
    link.send(&c).unwrap();
    // A malformed request to the TCS server is answered with a reason, not a crash.
    let e = tcs.rotator_offset(f64::NAN).unwrap_err().to_string();
    assert!(e.contains("rotator offset") || e.contains("number"), "{e}");
    assert!(tcs.state().is_ok(), "server still up");
}
