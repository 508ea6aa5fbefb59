//! `weave-ag astrometry` end to end: random rows through the binary, compared with ERFA C
//! (erfars) to 1 mas on the sky; malformed rows stop the run and leave no output.

mod common;
use common::*;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha20Rng;

const HEADER: &str = "case_id,utc_iso,dut1_s,xp_arcsec,yp_arcsec,lon_deg,lat_deg,height_m,temp_c,pressure_hpa,rh,wavelength_um,ra_icrs_deg,dec_icrs_deg,pmra_masyr,pmdec_masyr,parallax_mas,rv_kms,epoch_jyear";

struct Row {
    id: String,
    date: (i32, i32, i32, i32, i32, f64),
    v: [f64; 17],
}

impl Row {
    fn csv(&self) -> String {
        let (y, mo, d, h, mi, s) = self.date;
        let mut out = format!("{},{y:04}-{mo:02}-{d:02}T{h:02}:{mi:02}:{s:09.6}Z", self.id);
        for x in self.v {
            out.push_str(&format!(",{x}"));
        }
        out
    }

    /// ERFA: ra_app, dec_app, az, zd, ha, ra_obs, dec_obs (radians).
    fn erfa(&self) -> [f64; 7] {
        use erfars::*;
        let (y, mo, d, h, mi, s) = self.date;
        let v = self.v;
        let ((u1, u2), _) = timescales::Dtf2d(true, y, mo, d, h, mi, s).unwrap();
        let ((t1, t2), _) = timescales::Utctai(u1, u2).unwrap();
        let (tt1, tt2) = timescales::Taitt(t1, t2);
        let dec = v[11].to_radians();
        let mas = (1.0f64 / 3.6e6).to_radians();
        let (e1, e2) = calendar::Epj2jd(v[16]);
        let ((ra2, dec2, pmr2, pmd2, px2, rv2), _) = astrometry::Pmsafe(
            v[10].to_radians(),
            dec,
            v[12] * mas / dec.cos(),
            v[13] * mas,
            v[14] / 1000.0,
            v[15],
            e1,
            e2,
            tt1,
            tt2,
        )
        .unwrap();
        let mut astrom = Astrom::default();
        let eo = astrometry::Apci13(tt1, tt2, &mut astrom);
        astrom.pmt = 0.0;
        let (ri, di) = astrometry::Atciq(ra2, dec2, pmr2, pmd2, px2, rv2, &astrom);
        let ((aob, zob, hob, dob, rob), _) = astrometry::Atio13(
            ri,
            di,
            u1,
            u2,
            v[0],
            v[3].to_radians(),
            v[4].to_radians(),
            v[5],
            (v[1] / 3600.0).to_radians(),
            (v[2] / 3600.0).to_radians(),
            v[7],
            v[6],
            v[8],
            v[9],
        )
        .unwrap();
        let anp = |a: f64| a.rem_euclid(std::f64::consts::TAU);
        [anp(ri - eo), di, aob, zob, hob, anp(rob - eo), dob]
    }
}

#[test]
fn astrometry_command_agrees_with_erfa() {
    let mut rng = ChaCha20Rng::seed_from_u64(42);
    let mut rows = Vec::new();
    for i in 0..400 {
        let date = (
            rng.gen_range(2020..=2030),
            rng.gen_range(1..=12),
            rng.gen_range(1..=28),
            rng.gen_range(0..24),
            rng.gen_range(0..60),
            (rng.gen_range(0.0..59.9f64) * 1e6).round() / 1e6,
        );
        let v = [
            rng.gen_range(-0.5..0.5),                                    // dut1_s
            rng.gen_range(-0.3..0.3),                                    // xp
            rng.gen_range(-0.3..0.5),                                    // yp
            -17.881861,                                                  // lon
            28.760639,                                                   // lat
            2344.0,                                                      // height
            rng.gen_range(-5.0..20.0),                                   // temp
            if i % 10 == 0 { 0.0 } else { rng.gen_range(740.0..790.0) }, // pressure
            rng.gen_range(0.0..1.0),                                     // rh
            rng.gen_range(0.4..0.9),                                     // wavelength
            rng.gen_range(0.0..360.0),                                   // ra
            rng.gen_range(-30.0..89.0),                                  // dec
            rng.gen_range(-3000.0..3000.0),                              // pmra
            rng.gen_range(-3000.0..3000.0),                              // pmdec
            rng.gen_range(0.0..300.0),                                   // parallax
            rng.gen_range(-100.0..100.0),                                // rv
            2016.0,                                                      // epoch
        ];
        rows.push(Row { id: format!("c{i}"), date, v });
    }
    // Keep the stars that are up (zd <= 75 deg), as the acceptance criterion does.
    rows.retain(|r| r.erfa()[3].to_degrees() <= 75.0);
    assert!(rows.len() > 100);
    let dir = tmpdir("astrometry");
    let input = dir.join("in.csv");
    let mut text = format!("{HEADER},extra\n");
    for r in &rows {
        text.push_str(&r.csv());
        text.push_str(",ignored\n");
    }
    std::fs::write(&input, text).unwrap();
    let output = dir.join("out.csv");
    let st = bin().args(["astrometry", "--input"]).arg(&input).arg("--output").arg(&output).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let out = std::fs::read_to_string(&output).unwrap();
    let mut lines = out.lines();
    assert_eq!(lines.next().unwrap(), "case_id,ra_app_deg,dec_app_deg,az_deg,zd_deg,ha_deg,ra_obs_deg,dec_obs_deg");
    let mut worst = 0.0f64;
    for (r, line) in rows.iter().zip(lines.by_ref()) {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f[0], r.id);
        let got: Vec<f64> = f[1..].iter().map(|x| x.parse::<f64>().unwrap().to_radians()).collect();
        let e = r.erfa();
        let wrap = |d: f64| (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        let mas = |d: f64| d.to_degrees() * 3.6e6;
        let diffs = [
            mas(wrap(got[0] - e[0])) * e[1].cos(),
            mas(got[1] - e[1]),
            mas(wrap(got[2] - e[2])) * e[3].sin(),
            mas(got[3] - e[3]),
            mas(wrap(got[4] - e[4])) * e[6].cos(),
            mas(wrap(got[5] - e[5])) * e[6].cos(),
            mas(got[6] - e[6]),
        ];
        for d in diffs {
            worst = worst.max(d.abs());
        }
        assert!(diffs.iter().all(|d| d.abs() < 1.0), "{}: {diffs:?}", r.id);
    }
    assert!(lines.next().is_none(), "one output row per input row");
    println!("worst difference from ERFA: {worst:.2e} mas over {} rows", rows.len());
}

#[test]
fn malformed_row_names_line_and_column_and_leaves_no_output() {
    let dir = tmpdir("malformed");
    let input = dir.join("in.csv");
    let good = "a,2025-07-07T23:30:00Z,0.1,0.2,0.3,-17.881861,28.760639,2344,5.8,770.6,0.367,0.65,280.0,30.0,1.0,2.0,3.0,0.0,2016.0";
    let bad = "b,2025-07-07T23:30:00Z,0.1,0.2,0.3,-17.881861,28.760639,2344,5.8,770.6,0.367,0.65,280.0,thirty,1.0,2.0,3.0,0.0,2016.0";
    std::fs::write(&input, format!("{HEADER}\n{good}\n{bad}\n")).unwrap();
    let output = dir.join("out.csv");
    let st = bin().args(["astrometry", "--input"]).arg(&input).arg("--output").arg(&output).output().unwrap();
    assert!(!st.status.success());
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("line 3") && err.contains("dec_icrs_deg"), "{err}");
    assert!(!output.exists(), "no partial output");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "no temporary file left behind");

    // A bad time, out-of-range humidity and a missing column are named too.
    for (row, needle) in [
        (good.replace("2025-07-07T23:30:00Z", "2025-13-07T23:30:00Z"), "utc_iso"),
        (good.replace(",0.367,", ",1.7,"), "relative humidity"),
    ] {
        std::fs::write(&input, format!("{HEADER}\n{row}\n")).unwrap();
        let st = bin().args(["astrometry", "--input"]).arg(&input).arg("--output").arg(&output).output().unwrap();
        let err = String::from_utf8_lossy(&st.stderr);
        assert!(!st.status.success() && err.contains(needle) && err.contains("line 2"), "{err}");
        assert!(!output.exists());
    }
    std::fs::write(&input, "case_id,utc_iso\nx,2025-07-07T23:30:00Z\n").unwrap();
    let st = bin().args(["astrometry", "--input"]).arg(&input).arg("--output").arg(&output).output().unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success() && err.contains("dut1_s"), "{err}");
}

#[test]
fn diffrefr_writes_the_figure_and_its_numbers() {
    let dir = tmpdir("diffrefr");
    let st = bin().args(["diffrefr", "--output"]).arg(&dir).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let png = std::fs::read(dir.join("diffrefr.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let csv = std::fs::read_to_string(dir.join("diffrefr.csv")).unwrap();
    // z = 60, lower edge: ERFA's refco model gives 3.20 arcsec.
    let edge: f64 = csv
        .lines()
        .find(|l| l.starts_with("60,") && l.split(',').nth(2) == Some("1.0000"))
        .unwrap()
        .split(',')
        .nth(3)
        .unwrap()
        .parse()
        .unwrap();
    assert!((edge - 3.20).abs() < 0.01, "{edge}");
}
