//! Fuzz targets: one function per input weave-ag takes from outside, each feeding arbitrary
//! bytes to the real parser and checking what must hold whatever the input (no panic; where a
//! parser accepts, the invariants below). `fuzz/` runs them coverage-guided under libFuzzer
//! (`cargo fuzz run TARGET`); `tests/corpus.rs` replays the committed corpus (`fuzz/corpus/`)
//! and a short seeded mutation run in the test command.
//!
//! A target must not write files, listen on sockets or sleep in real time.

use std::path::Path;

/// A fuzz target: arbitrary bytes in, a panic when something that must hold does not.
pub type Target = fn(&[u8]);

/// The targets by name (the `fuzz/fuzz_targets/*.rs` and `fuzz/corpus/*` names).
pub const TARGETS: &[(&str, Target)] = &[
    ("fits", fits),
    ("gaia_csv", gaia_csv),
    ("telemetry_csv", telemetry_csv),
    ("fibres_csv", fibres_csv),
    ("tcs_line", tcs_line),
    ("guide_packets", guide_packets),
    ("api_json", api_json),
    ("phd2_line", phd2_line),
];

/// FITS: images (any BITPIX, BZERO/BSCALE) and binary tables. An image read has the size its
/// header says.
pub fn fits(data: &[u8]) {
    if let Ok(img) = ag_imaging::read_image(data) {
        assert_eq!(img.data.len(), img.nx * img.ny, "pixels as the header says");
    }
    if let Ok(tables) = ag_imaging::read_tables(data) {
        for t in &tables {
            let _ = t.n_rows();
        }
    }
}

/// A Gaia CSV as the archive writes it: stars read are finite where the AG computes with them.
pub fn gaia_csv(data: &[u8]) {
    use ag_catalog::CatalogueSource;
    if let Ok(cat) = ag_catalog::GaiaCsv::from_reader(data, "fuzz.csv") {
        if let Ok(stars) = cat.cone(165.0, 35.0, 180.0, None) {
            for s in stars {
                assert!(s.star.ra_deg.is_finite() && s.star.dec_deg.is_finite(), "{s:?}");
            }
        }
    }
}

/// A telemetry CSV (what `report` reads).
pub fn telemetry_csv(data: &[u8]) {
    let _ = ag_telemetry::parse_csv(data, Path::new("fuzz.csv"));
}

/// A FIBRES.csv (the MOS fibre set-up).
pub fn fibres_csv(data: &[u8]) {
    if let Ok(fibres) = ag_guide::mos::parse_fibres(data, "fuzz.csv") {
        assert!(!fibres.is_empty());
        for f in fibres {
            assert!(f.star.ra_deg.is_finite() && f.plate.x_mm.is_finite(), "{f:?}");
        }
    }
}

/// The TCS server's line protocol: every line is answered (a value or a reason), and the
/// simulated telescope's pointing stays on the sky.
pub fn tcs_line(data: &[u8]) {
    use ag_devices::Tcs;
    use std::sync::Arc;
    let start = ag_astrometry::UtcTime::parse_iso("2026-03-10T23:00:00Z").expect("a time");
    let clock = Arc::new(ag_devices::SimulatedClock::new(start, None).expect("a clock"));
    let mut tcs = ag_sim::tcs::SimTcs::new(ag_sim::tcs::SimTcsConfig::default(), clock);
    let text = String::from_utf8_lossy(data);
    for line in text.lines().take(64) {
        let _ = ag_sim::server::tcs_line(&mut tcs, line);
        if let Ok(s) = tcs.state() {
            let f = s.field;
            assert!(f.ra_deg.is_finite() && (-90.0..=90.0).contains(&f.dec_deg), "{f:?}");
        }
    }
}

/// The guide-packet stream as the TCS end frames it: one verdict per packet, and an accepted
/// packet encodes back to itself.
pub fn guide_packets(data: &[u8]) {
    use ag_devices::link::{decode, encode, PacketScanner, PACKET_LEN};
    let mut s = PacketScanner::default();
    let verdicts = s.push(data);
    assert!(verdicts.len() <= data.len() / PACKET_LEN, "at most one verdict per 16 bytes");
    for v in verdicts.into_iter().flatten() {
        let p = encode(&v).expect("an accepted correction encodes");
        assert_eq!(decode(&p).ok(), Some(v), "round trip");
    }
}

/// The control API's JSON bodies (OB, focus run, calibration).
pub fn api_json(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(ob) = ag_service::ob::ObRequest::parse(text) {
        assert!(ob.exposure_s.is_finite() && ob.field.ra_deg.is_finite(), "{ob:?}");
    }
    let _ = ag_service::ob::focus_request(text);
    let _ = ag_service::ob::calibration_request(text);
}

/// PHD2 lines: framing (1024-byte limit) and JSON-RPC parsing.
pub fn phd2_line(data: &[u8]) {
    use ag_service::phd2::rpc;
    let mut r = rpc::LineReader::default();
    for framed in r.push(data) {
        if let rpc::Framed::Line(l) = framed {
            // Bytes are bounded; invalid UTF-8 becomes one U+FFFD (three bytes) each, so count
            // characters (a first fuzz run found `len() <= MAX_LINE` too strict for that reason).
            assert!(l.chars().count() <= rpc::MAX_LINE);
            let _ = rpc::parse(&l);
        }
    }
}
