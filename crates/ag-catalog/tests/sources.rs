//! Catalogue sources: the Gaia CSV reader (empty fields, bad values, cone selection) and the TAP
//! client against a TAP service played on loopback.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;

use ag_catalog::*;

const DATA: &str = include_str!("data/gaia_cone_280_35.csv");

#[test]
fn gaia_csv_reads_empty_fields_as_zero_motion() {
    let cat = GaiaCsv::from_reader(DATA.as_bytes(), "fixture").unwrap();
    assert_eq!(cat.stars().len(), 5);
    let s = cat.stars()[2];
    assert_eq!(s.source_id, 2091177597418221568);
    assert_eq!((s.star.pmra_masyr, s.star.pmdec_masyr, s.star.parallax_mas, s.star.rv_kms), (0.0, 0.0, 0.0, 0.0));
    assert!((s.g_mag - 15.9981).abs() < 1e-9);
    assert_eq!(cat.stars()[1].star.rv_kms, -45.12);
}

#[test]
fn cone_selects_by_separation_and_magnitude() {
    let cat = GaiaCsv::from_reader(DATA.as_bytes(), "fixture").unwrap();
    // The fifth star is 0.26 deg from the centre.
    assert_eq!(cat.cone(280.0, 35.0, 0.1, None).unwrap().len(), 4);
    assert_eq!(cat.cone(280.0, 35.0, 0.3, None).unwrap().len(), 5);
    assert_eq!(cat.cone(280.0, 35.0, 0.3, Some(15.0)).unwrap().len(), 2);
    assert!(matches!(cat.cone(280.0, 95.0, 0.3, None), Err(CatalogError::BadQuery(_))));
    assert!((separation_deg(10.0, 89.9, 190.0, 89.9) - 0.2).abs() < 1e-9);
}

#[test]
fn malformed_catalogues_name_line_and_column() {
    let bad = DATA.replace("279.98765432101", "two-seventy-nine");
    let e = GaiaCsv::from_reader(bad.as_bytes(), "cat.csv").unwrap_err().to_string();
    assert!(e.contains("cat.csv line 2, column ra"), "{e}");
    let no_dec = "source_id,ra,pmra\n1,2,3\n";
    let e = GaiaCsv::from_reader(no_dec.as_bytes(), "cat.csv").unwrap_err().to_string();
    assert!(e.contains("no column \"dec\""), "{e}");
    let impossible = DATA.replace("35.01234567890", "135.0");
    let e = GaiaCsv::from_reader(impossible.as_bytes(), "cat.csv").unwrap_err().to_string();
    assert!(e.contains("line 2") && e.contains("dec"), "{e}");
    let e = GaiaCsv::from_path(std::path::Path::new("/nonexistent/cat.csv")).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/cat.csv"), "{e}");
}

#[test]
fn csv_round_trip() {
    let cat = GaiaCsv::from_reader(DATA.as_bytes(), "fixture").unwrap();
    let mut out = Vec::new();
    write_gaia_csv(cat.stars(), &mut out).unwrap();
    let back = GaiaCsv::from_reader(&out[..], "written").unwrap();
    for (a, b) in cat.stars().iter().zip(back.stars()) {
        assert_eq!(a.source_id, b.source_id);
        assert!((a.star.ra_deg - b.star.ra_deg).abs() < 1e-11 && (a.g_mag - b.g_mag).abs() < 1e-4);
    }
}

/// Serve one HTTP request on loopback with `status` and `body`; return the request text.
fn serve_once(status: &str, body: &'static str) -> (String, std::thread::JoinHandle<String>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/tap", listener.local_addr().unwrap());
    let status = status.to_string();
    let handle = std::thread::spawn(move || {
        let (stream, _) = listener.accept().unwrap();
        let mut reader = BufReader::new(stream.try_clone().unwrap());
        let mut head = String::new();
        let mut length = 0usize;
        loop {
            let mut line = String::new();
            reader.read_line(&mut line).unwrap();
            if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                length = v.trim().parse().unwrap();
            }
            head.push_str(&line);
            if line == "\r\n" {
                break;
            }
        }
        let mut form = vec![0u8; length];
        reader.read_exact(&mut form).unwrap();
        let mut stream = stream;
        write!(
            stream,
            "HTTP/1.1 {status}\r\nContent-Type: text/csv\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        )
        .unwrap();
        head + &String::from_utf8_lossy(&form)
    });
    (url, handle)
}

#[test]
fn tap_client_sends_adql_and_parses_the_csv_answer() {
    let (url, server) = serve_once("200 OK", DATA);
    let client = TapClient::new(&url);
    let stars = client.cone(280.0, 35.0, 0.3, Some(19.0)).unwrap();
    assert_eq!(stars.len(), 5);
    let request = server.join().unwrap();
    assert!(request.starts_with("POST /tap/sync"), "{request}");
    let decoded = request.replace('+', " ");
    for needle in
        ["FORMAT=csv", "LANG=ADQL", "REQUEST=doQuery", "gaiadr3.gaia_source", "CONTAINS", "CIRCLE", "phot_g_mean_mag"]
    {
        assert!(decoded.contains(needle), "request lacks {needle}: {decoded}");
    }
}

#[test]
fn tap_errors_are_reported_with_their_cause() {
    let (url, server) = serve_once("500 Internal Server Error", "ERROR: table gaiadr3.gaia_source is not available");
    let e = TapClient::new(&url).cone(280.0, 35.0, 0.3, None).unwrap_err();
    server.join().unwrap();
    let text = e.to_string();
    assert!(matches!(e, CatalogError::Http { status: 500, .. }) && text.contains("not available"), "{text}");
    // Nobody listening: a network error naming the URL.
    let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let url = format!("http://127.0.0.1:{port}/tap");
    let e = TapClient::new(&url).cone(280.0, 35.0, 0.3, None).unwrap_err();
    assert!(matches!(e, CatalogError::Network { .. }) && e.to_string().contains(&url), "{e}");
}

#[test]
fn hips2fits_client_asks_for_a_tan_cutout_and_refuses_what_is_not_fits() {
    use ag_catalog::{Cutout, Hips2Fits};
    // A minimal FITS file (header only, NAXIS = 0), as text.
    let mut fits = String::new();
    for card in
        ["SIMPLE  =                    T", "BITPIX  =                    8", "NAXIS   =                    0", "END"]
    {
        fits.push_str(&format!("{card:<80}"));
    }
    while fits.len() % 2880 != 0 {
        fits.push(' ');
    }
    let body: &'static str = Box::leak(fits.into_boxed_str());
    let (url, server) = serve_once("200 OK", body);
    let cut = Cutout { ra_deg: 150.0, dec_deg: 30.0, fov_deg: 0.1, width: 300, height: 280, rotation_deg: 12.5 };
    let bytes = Hips2Fits::new(&url).fetch(&cut).unwrap();
    assert!(bytes.starts_with(b"SIMPLE") && bytes.len() == 2880);
    let request = server.join().unwrap();
    for needle in [
        "GET /tap?hips=CDS%2FP%2FDSS2%2Fred",
        "projection=TAN",
        "width=300",
        "height=280",
        "format=fits",
        "rotation_angle=12.5",
    ] {
        assert!(request.contains(needle), "request lacks {needle}: {request}");
    }
    // An HTML error page with status 200 is not a cut-out.
    let (url, server) = serve_once("200 OK", "<html>service down</html>");
    let e = Hips2Fits::new(&url).fetch(&cut).unwrap_err().to_string();
    server.join().unwrap();
    assert!(e.contains("not a FITS file"), "{e}");
    assert!(Hips2Fits::new(&url).fetch(&Cutout { fov_deg: 0.0, ..cut }).is_err());
}
