//! The device servers tried as an attacker would (issue 18's reproducers): hostile windows,
//! clients that stall or never read, endless lines, absurd telescope commands, damaged guide
//! packets. Every one is answered or refused by name; the servers stay up and keep serving
//! everyone else; nothing absurd reaches the telescope.

mod common;
use common::*;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::time::Duration;

use ag_devices::link::{encode, SerialGuideLink, ACK, NAK, PACKET_LEN, STX};
use ag_devices::net::RemoteTcs;
use ag_devices::{GuideCorrection, Tcs};

/// A raw client: send a line, read the answer line (a frame's pixels follow an `ok` expose).
struct Raw(BufReader<TcpStream>, TcpStream);

impl Raw {
    fn connect(addr: &str) -> Raw {
        let s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        Raw(BufReader::new(s.try_clone().unwrap()), s)
    }
    fn ask(&mut self, line: &str) -> serde_json::Value {
        self.1.write_all(line.as_bytes()).unwrap();
        self.1.write_all(b"\n").unwrap();
        let mut answer = String::new();
        self.0.read_line(&mut answer).unwrap();
        let v: serde_json::Value = serde_json::from_str(&answer).unwrap_or_else(|e| panic!("{e}: {answer:?}"));
        if v["ok"] == true && v["bytes"].is_u64() {
            let mut px = vec![0u8; v["bytes"].as_u64().unwrap() as usize];
            self.0.read_exact(&mut px).unwrap();
        }
        v
    }
}

fn servers() -> (Server, Server, String, String, String) {
    let (tcs, l) = start(&["sim", "tcs", "--listen", "127.0.0.1:0", "--pty"], 2);
    let tcs_addr = l[0].strip_prefix("listening on ").unwrap().to_string();
    let pty = l[1].strip_prefix("guide link on ").unwrap().to_string();
    let (cam, l) = start(&["sim", "camera", "--listen", "127.0.0.1:0", "--tcs", &tcs_addr], 1);
    let cam_addr = l[0].strip_prefix("listening on ").unwrap().to_string();
    let mut t = RemoteTcs::connect(&tcs_addr).unwrap();
    t.slew(ag_astrometry::Pointing { ra_deg: 165.0, dec_deg: 35.0, sky_pa_deg: 40.0 }).unwrap();
    (tcs, cam, tcs_addr, cam_addr, pty)
}

#[test]
fn hostile_windows_stalled_clients_and_endless_lines_are_refused_and_others_still_served() {
    let (_t, _c, _tcs, cam, _pty) = servers();
    let mut a = Raw::connect(&cam);
    // The line that killed the camera server: a window whose end wraps.
    let v = a.ask(r#"{"cmd":"expose","t":1,"window":[18446744073709551615,0,2,2]}"#);
    assert_eq!(v["ok"], false, "{v}");
    for w in ["[-1,0,2,2]", "[\"a\",0,2,2]", "[1,2]", "[0.5,0,2,2]", "{}", "[0,0,0,5]", "[1070,0,5,5]"] {
        let v = a.ask(&format!(r#"{{"cmd":"expose","t":1,"window":{w}}}"#));
        assert_eq!(v["ok"], false, "window {w} is refused, not a full frame: {v}");
        assert!(v["error"].as_str().unwrap().contains("window"), "{v}");
    }
    assert_eq!(a.ask(r#"{"cmd":"expose","t":"long"}"#)["ok"], false);
    let v = a.ask(r#"{"cmd":"expose","t":1,"window":[10,20,30,40]}"#);
    assert_eq!((v["ok"].as_bool(), v["nx"].as_u64(), v["ny"].as_u64()), (Some(true), Some(30), Some(40)), "{v}");
    // Clients that hold the camera's connection idle, or ask for a frame and never read it,
    // block nobody: 200 more connections each get their answer.
    let _idle = TcpStream::connect(&cam).unwrap();
    let mut stuck = TcpStream::connect(&cam).unwrap();
    for _ in 0..3 {
        stuck.write_all(b"{\"cmd\":\"expose\",\"t\":1}\n").unwrap();
    }
    for k in 0..200 {
        let mut c = Raw::connect(&cam);
        let v = c.ask(r#"{"cmd":"lamp","on":false}"#);
        assert_eq!(v["ok"], true, "connection {k}: {v}");
    }
    // A line without end is cut at the limit and the connection closed; the server lives on.
    let mut long = TcpStream::connect(&cam).unwrap();
    long.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let junk = vec![b'x'; 200_000];
    let _ = long.write_all(&junk);
    let mut answer = String::new();
    BufReader::new(long).read_line(&mut answer).unwrap();
    assert!(answer.contains("request line over 65536 bytes"), "{answer}");
    assert_eq!(Raw::connect(&cam).ask(r#"{"cmd":"lamp","on":false}"#)["ok"], true);
}

#[test]
fn absurd_telescope_commands_are_refused_and_the_pointing_stays_put() {
    let (_t, _c, tcs_addr, _cam, pty) = servers();
    let mut tcs = RemoteTcs::connect(&tcs_addr).unwrap();
    let before = tcs.state().unwrap().field;
    tcs.set_guiding(true).unwrap();
    let e = tcs.guide(GuideCorrection { dx_arcsec: 1e300, dy_arcsec: 0.0, drot_deg: 0.0 }).unwrap_err().to_string();
    assert!(e.contains("limit"), "{e}");
    assert!(tcs.guide(GuideCorrection { dx_arcsec: 0.0, dy_arcsec: 0.0, drot_deg: 5.0 }).is_err());
    // Cumulative offsets: 3500 arcsec is allowed once, not a hundred times.
    tcs.offset(3500.0, 0.0).unwrap();
    let e = tcs.offset(3500.0, 0.0).unwrap_err().to_string();
    assert!(e.contains("would total"), "{e}");
    // Rotator offsets: 10 deg in all since the slew.
    for _ in 0..9 {
        tcs.rotator_offset(1.0).unwrap();
    }
    assert!(tcs.rotator_offset(2.0).unwrap_err().to_string().contains("10 deg"));
    let s = tcs.state().unwrap();
    assert!((s.rotator_offset_deg - 9.0).abs() < 1e-9 && (s.offset_arcsec.0 - 3500.0).abs() < 1e-9);
    // Guide packets at the i32 limit over the pty: refused, nothing applied.
    let mut link = SerialGuideLink::open(&pty, Duration::from_secs(2)).unwrap();
    let huge = GuideCorrection { dx_arcsec: 2147.0, dy_arcsec: -2147.0, drot_deg: 0.0 };
    assert!(link.send(&huge).unwrap_err().to_string().contains("Refused"));
    let after = tcs.state().unwrap();
    assert_eq!((after.field.ra_deg, after.field.dec_deg), (before.ra_deg, before.dec_deg));
}

#[test]
fn a_damaged_packet_gets_one_answer_and_the_next_packet_its_own() {
    let (_t, _c, tcs_addr, _cam, pty) = servers();
    let mut tcs = RemoteTcs::connect(&tcs_addr).unwrap();
    tcs.set_guiding(true).unwrap();
    // A packet damaged in flight, with STX bytes inside it: one NAK (and its reason), no more.
    let mut port = std::fs::OpenOptions::new().read(true).write(true).open(&pty).unwrap();
    ag_devices::link::raw_mode(&port, Duration::from_millis(500)).unwrap();
    let mut bad = encode(&GuideCorrection { dx_arcsec: 0.2, dy_arcsec: 0.1, drot_deg: 0.0 }).unwrap();
    bad[3] = STX;
    bad[7] = STX;
    bad[14] ^= 0x55;
    port.write_all(&bad).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let mut got = Vec::new();
    let mut b = [0u8; 64];
    loop {
        match port.read(&mut b) {
            Ok(0) | Err(_) => break,
            Ok(n) => got.extend_from_slice(&b[..n]),
        }
    }
    assert_eq!(got.iter().filter(|&&x| x == NAK).count(), 1, "one answer to one packet: {got:?}");
    assert!(!got.contains(&ACK));
    let good = encode(&GuideCorrection { dx_arcsec: 0.2, dy_arcsec: 0.1, drot_deg: 0.0 }).unwrap();
    assert_eq!(good.len(), PACKET_LEN);
    port.write_all(&good).unwrap();
    let mut a = [0u8; 1];
    port.read_exact(&mut a).unwrap();
    assert_eq!(a[0], ACK, "the next packet's answer is its own");
    drop(port);
    // The AG's sender discards a late answer before its next packet.
    let mut link = SerialGuideLink::open(&pty, Duration::from_secs(2)).unwrap();
    {
        let mut raw = std::fs::OpenOptions::new().write(true).open(&pty).unwrap();
        raw.write_all(&bad).unwrap();
    }
    std::thread::sleep(Duration::from_millis(300));
    link.send(&GuideCorrection { dx_arcsec: 0.1, dy_arcsec: 0.0, drot_deg: 0.0 }).unwrap();
}

/// Wrong but confident MOS solutions (issue 18): another field's fibre table was "matched" with
/// a 30 608 arcsec error, plate positions of 1e12 mm likewise, and a fibre moved by 0.5 mm
/// pulled the solution 1.36 arcsec off. Now the first two are refused, saying why, and the
/// moved fibre is rejected by name while the others give the right answer.
#[test]
fn a_fibre_table_that_does_not_fit_is_refused_and_a_moved_fibre_rejected() {
    let dir = tmpdir("mos-wrong");
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    for (field, frame, fibres) in [("165,35", "f.fits", "fib.csv"), ("120,40", "g.fits", "other.csv")] {
        let o = run(&[
            "sim",
            "render",
            "--mode",
            "mos",
            "--field",
            field,
            "--time",
            "2026-03-10T23:30:00Z",
            "--output",
            &p(frame),
            "--fibres",
            &p(fibres),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let table = std::fs::read_to_string(dir.join("fib.csv")).unwrap();
    let mut lines: Vec<Vec<String>> = table.lines().map(|l| l.split(',').map(String::from).collect()).collect();
    let xi = lines[0].iter().position(|c| c == "plate_x_mm").unwrap();
    let mut moved = lines.clone();
    moved[3][xi] = format!("{}", moved[3][xi].parse::<f64>().unwrap() + 0.5);
    for l in lines.iter_mut().skip(1) {
        l[xi] = "1e12".into();
    }
    let write = |name: &str, rows: &[Vec<String>]| {
        std::fs::write(dir.join(name), rows.iter().map(|r| r.join(",")).collect::<Vec<_>>().join("\n") + "\n").unwrap();
    };
    write("moved.csv", &moved);
    write("huge.csv", &lines);
    let solve = |fibres: &str| -> serde_json::Value {
        let o = run(&["solve", &p("f.fits"), "--fibres", &p(fibres), "--output", &p("sol.json")]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_str(&std::fs::read_to_string(dir.join("sol.json")).unwrap()).unwrap()
    };
    for t in ["other.csv", "huge.csv"] {
        let s = solve(t);
        assert_eq!(s["status"], "no_match", "{t}: {s}");
        assert!(s["message"].as_str().unwrap().contains("does not fit this field"), "{s}");
        assert!(s["pointing_error"].is_null());
    }
    let good = solve("fib.csv");
    let s = solve("moved.csv");
    assert_eq!(s["status"], "matched");
    assert!(s["message"].as_str().unwrap().contains("rejected as inconsistent with the others: fibre 3"), "{s}");
    for k in ["east_arcsec", "north_arcsec"] {
        let (a, b) = (s["pointing_error"][k].as_f64().unwrap(), good["pointing_error"][k].as_f64().unwrap());
        assert!((a - b).abs() < 0.05, "{k}: {a} with the moved fibre left out, {b} with the right table");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A LIFU catalogue scaled by 1 % was "matched" with a 16 arcsec wrong pointing error (rms 0.73
/// arcsec). Now it is refused, saying why; the right catalogue passes.
#[test]
fn a_catalogue_at_the_wrong_scale_is_refused() {
    let dir = tmpdir("lifu-scale");
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    assert!(run(&["sim", "catalog", "--field", "165,35", "--radius", "0.7", "--output", &p("cat.csv")])
        .status
        .success());
    let o = run(&[
        "sim",
        "render",
        "--mode",
        "lifu",
        "--field",
        "165,35",
        "--time",
        "2026-03-10T23:30:00Z",
        "--output",
        &p("f.fits"),
    ]);
    assert!(o.status.success());
    let text = std::fs::read_to_string(dir.join("cat.csv")).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let (ra, dec) = (head.iter().position(|c| *c == "ra").unwrap(), head.iter().position(|c| *c == "dec").unwrap());
    let mut scaled = vec![head.join(",")];
    for l in lines {
        let mut f: Vec<String> = l.split(',').map(String::from).collect();
        f[ra] = format!("{:.9}", 165.0 + (f[ra].parse::<f64>().unwrap() - 165.0) * 1.01);
        f[dec] = format!("{:.9}", 35.0 + (f[dec].parse::<f64>().unwrap() - 35.0) * 1.01);
        scaled.push(f.join(","));
    }
    std::fs::write(dir.join("scaled.csv"), scaled.join("\n") + "\n").unwrap();
    let solve = |cat: &str| -> serde_json::Value {
        let o = run(&["solve", &p("f.fits"), "--catalog", &p(cat), "--output", &p("sol.json")]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_str(&std::fs::read_to_string(dir.join("sol.json")).unwrap()).unwrap()
    };
    let good = solve("cat.csv");
    assert_eq!(good["status"], "matched", "{good}");
    // Refused by the chi-square or the free-scale check or, where the scaled catalogue fits two ways about
    // equally well (this field since the sky model of issue 17), as ambiguous. The free-scale
    // check itself is tested in ag-guide (tests/lifu.rs).
    let bad = solve("scaled.csv");
    let msg = bad["message"].as_str().unwrap();
    match bad["status"].as_str().unwrap() {
        // The chi-square (residuals against the centroid errors) is tested before the scale.
        "no_match" => assert!(msg.contains("free-scale fit gives scale 0.99") || msg.contains("chi-square"), "{bad}"),
        "ambiguous" => assert!(msg.contains("two distinct solutions"), "{bad}"),
        other => panic!("the scaled catalogue gave {other}: {bad}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}
