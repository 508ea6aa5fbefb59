//! A server that misbehaves: the client names what is wrong, ends its waits at once or at the
//! timeout, and never hangs or panics.

use std::io::{Read, Write};
use std::net::TcpListener;
use std::time::{Duration, Instant};

use ag_indi::{Client, IndiError};

/// A one-client server that sends `text` once connected and then holds the connection open.
fn server(text: &'static str) -> String {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        if let Ok((mut s, _)) = l.accept() {
            let _ = s.write_all(text.as_bytes());
            let mut sink = [0u8; 1024];
            s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
            while matches!(s.read(&mut sink), Ok(n) if n > 0) {}
        }
    });
    addr
}

const DEF: &str = "<defNumberVector device=\"CCD\" name=\"CCD_EXPOSURE\" state=\"Idle\" perm=\"rw\">\
    <defNumber name=\"CCD_EXPOSURE_VALUE\" min=\"0\" max=\"10\">1</defNumber></defNumberVector>\n";

#[test]
fn malformed_xml_closes_the_connection_with_the_reason_and_ends_waits_at_once() {
    let addr = server("<defNumberVector device=\"CCD\" name=\"X\"><defNumber name=\"A\">1</defText></defNumberVector>");
    let c = Client::connect(&addr, Duration::from_secs(2)).unwrap();
    let t0 = Instant::now();
    let e = c.wait_for("CCD", "CCD_EXPOSURE", Duration::from_secs(20), "to be defined", |_| true).unwrap_err();
    assert!(matches!(e, IndiError::Xml(_)), "{e}");
    assert!(e.to_string().contains("defText"), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(5));
}

#[test]
fn a_blob_that_is_not_fits_is_delivered_as_what_it_is_and_refused_by_the_fits_reader() {
    let addr = server(
        "<defBLOBVector device=\"CCD\" name=\"CCD1\" state=\"Idle\" perm=\"ro\"><defBLOB name=\"CCD1\"/></defBLOBVector>\
         <setBLOBVector device=\"CCD\" name=\"CCD1\" state=\"Ok\"><oneBLOB name=\"CCD1\" size=\"13\" format=\".fits\">bm90IGEgZnJhbWUhIQ==</oneBLOB></setBLOBVector>",
    );
    let c = Client::connect(&addr, Duration::from_secs(2)).unwrap();
    let v = c.wait_for("CCD", "CCD1", Duration::from_secs(5), "to send the frame", |h| h.updates > 0).unwrap().vector;
    let Some(ag_indi::Value::Blob { data, .. }) = v.get("CCD1") else { panic!("{v:?}") };
    assert_eq!(data, b"not a frame!!");
    let e = ag_imaging::read_image(data).unwrap_err().to_string();
    assert!(e.contains("2880"), "{e}");
}

#[test]
fn a_silent_driver_is_a_timeout_naming_the_property_and_an_alert_carries_its_message() {
    let addr = server(DEF);
    let c = Client::connect(&addr, Duration::from_secs(2)).unwrap();
    c.wait_for("CCD", "CCD_EXPOSURE", Duration::from_secs(5), "to be defined", |_| true).unwrap();
    let t0 = Instant::now();
    let e = c
        .change(
            "CCD",
            "CCD_EXPOSURE",
            &[("CCD_EXPOSURE_VALUE", ag_indi::Value::Number(2.0))],
            Duration::from_millis(500),
        )
        .unwrap_err();
    assert!(matches!(e, IndiError::Timeout { .. }), "{e}");
    assert!(e.to_string().contains("CCD.CCD_EXPOSURE to answer"), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(3));

    let addr = server(
        "<defNumberVector device=\"CCD\" name=\"CCD_EXPOSURE\" state=\"Idle\" perm=\"rw\">\
         <defNumber name=\"CCD_EXPOSURE_VALUE\">1</defNumber></defNumberVector>\
         <setNumberVector device=\"CCD\" name=\"CCD_EXPOSURE\" state=\"Alert\" message=\"shutter jammed\"/>",
    );
    let c = Client::connect(&addr, Duration::from_secs(2)).unwrap();
    c.wait_for("CCD", "CCD_EXPOSURE", Duration::from_secs(5), "to be in Alert", |h| h.updates > 0).unwrap();
    // A change sent now is answered by nothing new: the timeout, not the old Alert, is the
    // answer (the Alert came before it was sent).
    let e = c
        .change(
            "CCD",
            "CCD_EXPOSURE",
            &[("CCD_EXPOSURE_VALUE", ag_indi::Value::Number(2.0))],
            Duration::from_millis(300),
        )
        .unwrap_err();
    assert!(matches!(e, IndiError::Timeout { .. }), "{e}");
    assert_eq!(c.get("CCD", "CCD_EXPOSURE").unwrap().vector.message.as_deref(), Some("shutter jammed"));
}

#[test]
fn nothing_listening_is_a_connection_error_naming_the_address() {
    let port = ag_testkit::free_port();
    let e = Client::connect(&format!("127.0.0.1:{port}"), Duration::from_secs(1)).err().unwrap();
    assert!(e.to_string().contains(&format!("127.0.0.1:{port}")), "{e}");
}
