//! `weave-ag match` end to end: a synthetic field in arcsec and the same field in mm; the JSON
//! keys of the interface contract; malformed input.

mod common;
use common::*;

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha20Rng;

/// 250 reference stars over 360 x 340 arcsec; 24 of those on a 245 x 224 detector, rotated by
/// 0.4 deg about the origin and shifted by (12, -7), with 0.1 arcsec noise, plus 4 spurious.
fn write_field(dir: &Path, scale: f64) -> (PathBuf, PathBuf, Vec<(String, String)>) {
    let mut rng = ChaCha20Rng::seed_from_u64(7);
    let (phi, tx, ty) = (0.4f64.to_radians(), 12.0, -7.0);
    let (s, c) = phi.sin_cos();
    let mut reference = String::from("id,x,y,mag\n");
    let mut measured = String::from("id,x,y,mag\n");
    let mut truth = Vec::new();
    for j in 0..250 {
        let (x, y, mag): (f64, f64, f64) =
            (rng.gen_range(-180.0..180.0), rng.gen_range(-170.0..170.0), rng.gen_range(12.0..20.0));
        reference.push_str(&format!("R{j},{},{},{mag}\n", x * scale, y * scale));
        let (mx, my) = (c * x - s * y + tx + rng.gen_range(-0.1..0.1), s * x + c * y + ty + rng.gen_range(-0.1..0.1));
        if mx.abs() < 122.0 && my.abs() < 112.0 && truth.len() < 24 && mag < 18.0 {
            truth.push((format!("M{j}"), format!("R{j}")));
            measured.push_str(&format!("M{j},{},{},{}\n", mx * scale, my * scale, mag + 0.1));
        }
    }
    for k in 0..4 {
        measured.push_str(&format!(
            "S{k},{},{},19.5\n",
            rng.gen_range(-120.0..120.0) * scale,
            rng.gen_range(-110.0..110.0) * scale
        ));
    }
    let (m, r) = (dir.join(format!("measured-{scale}.csv")), dir.join(format!("reference-{scale}.csv")));
    std::fs::write(&m, measured).unwrap();
    std::fs::write(&r, reference).unwrap();
    (m, r, truth)
}

#[test]
fn match_command_recovers_the_transform_in_any_unit() {
    let dir = tmpdir("match");
    // arcsec with the defaults; mm (56.7 um/arcsec) with the tolerance and prior scaled.
    for (scale, extra) in [(1.0, vec![]), (0.0567, vec!["--tolerance", "0.0567", "--max-shift", "1.7"])] {
        for method in ["auto", "vote", "hash"] {
            let (m, r, truth) = write_field(&dir, scale);
            let out = dir.join(format!("out-{scale}-{method}.json"));
            let mut args = vec![
                "match",
                "--measured",
                m.to_str().unwrap(),
                "--reference",
                r.to_str().unwrap(),
                "--method",
                method,
                "--output",
                out.to_str().unwrap(),
            ];
            args.extend(extra.iter().copied());
            let o = run(&args);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
            for key in [
                "status",
                "method",
                "rotation_deg",
                "tx",
                "ty",
                "covariance",
                "rms",
                "n_matched",
                "pairs",
                "false_alarm_probability",
                "elapsed_ms",
            ] {
                assert!(v.get(key).is_some(), "missing key {key}");
            }
            assert_eq!(v["status"], "matched", "{scale} {method}: {v}");
            assert!((v["rotation_deg"].as_f64().unwrap() - 0.4).abs() < 0.01, "{v}");
            assert!(
                (v["tx"].as_f64().unwrap() - 12.0 * scale).abs() < 0.1 * scale
                    && (v["ty"].as_f64().unwrap() + 7.0 * scale).abs() < 0.1 * scale,
                "{v}"
            );
            let pairs = v["pairs"].as_array().unwrap();
            assert!(pairs.len() >= 22, "{}", pairs.len());
            for p in pairs {
                let (a, b) = (p[0].as_str().unwrap(), p[1].as_str().unwrap());
                assert!(truth.iter().any(|(m, r)| m == a && r == b), "wrong pair {a} {b}");
            }
            assert_eq!(v["covariance"].as_array().unwrap().len(), 3);
            assert!(v["false_alarm_probability"].as_f64().unwrap() < 1e-6);
        }
    }
}

#[test]
fn malformed_match_input_is_named() {
    let dir = tmpdir("match-bad");
    let m = dir.join("m.csv");
    let r = dir.join("r.csv");
    std::fs::write(&r, "id,x,y\nA,1,2\n").unwrap();
    std::fs::write(&m, "id,x\nA,1\n").unwrap();
    let o = run(&["match", "--measured", m.to_str().unwrap(), "--reference", r.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("id, x, y"));
    std::fs::write(&m, "id,x,y\nA,1,2\nB,one,2\n").unwrap();
    let o = run(&["match", "--measured", m.to_str().unwrap(), "--reference", r.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("line 3") && e.contains("column x"), "{e}");
    let o = run(&["match", "--measured", m.to_str().unwrap(), "--reference", r.to_str().unwrap(), "--method", "guess"]);
    assert!(!o.status.success());
    // An empty measured list is a clean no_match, not an error.
    std::fs::write(&m, "id,x,y\n").unwrap();
    let o = run(&["match", "--measured", m.to_str().unwrap(), "--reference", r.to_str().unwrap()]);
    assert!(o.status.success());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["status"], "no_match");
}
