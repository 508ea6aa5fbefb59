//! `weave-ag sim render` and `sim catalog`: a noise-free frame's stars, measured by the detector
//! (an independent centroid, not the renderer's own numbers), land where `predict` says from the
//! header and the exported catalogue alone.

mod common;
use common::*;

use std::collections::HashMap;

fn read_csv(path: &std::path::Path) -> Vec<HashMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap();
    let h: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    r.records().map(|rec| h.iter().cloned().zip(rec.unwrap().iter().map(String::from)).collect()).collect()
}

fn f(row: &HashMap<String, String>, k: &str) -> f64 {
    row[k].parse().unwrap()
}

#[test]
fn noise_free_stars_land_where_predict_says() {
    let dir = tmpdir("sim-render");
    let (frame, truth, cat, pred, det) =
        (dir.join("f.fits"), dir.join("t.csv"), dir.join("c.csv"), dir.join("p.csv"), dir.join("d.csv"));
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    for (field, pa, time) in [("150,30", "0", "2025-03-01T23:00:00Z"), ("280.5,-5", "37", "2026-07-20T01:30:00Z")] {
        let out = run(&[
            "sim",
            "render",
            "--mode",
            "lifu",
            "--field",
            field,
            "--pa",
            pa,
            "--time",
            time,
            "--no-noise",
            "--output",
            &s(&frame),
            "--truth",
            &s(&truth),
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let out = run(&["sim", "catalog", "--field", field, "--radius", "0.6", "--output", &s(&cat)]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let out = run(&["predict", &s(&frame), "--catalog", &s(&cat), "--output", &s(&pred)]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let out = run(&["detect", &s(&frame), "--fwhm", "3.5", "--output", &s(&det)]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let truth = read_csv(&truth);
        let detections: Vec<_> =
            read_csv(&det).into_iter().filter(|d| d["flags"] == "0" && f(d, "snr") > 50.0).collect();
        let mut worst = 0.0f64;
        let mut n = 0;
        for p in read_csv(&pred).iter().filter(|p| p["on_detector"] == "1") {
            let (x, y) = (f(p, "x_px"), f(p, "y_px"));
            // Isolated: nothing else rendered within 15 px, no star of a tenth of its flux within
            // 30 px and none brighter within 60 px (doubles, faint neighbours and the Moffat wings
            // of bright ones bias centroids: at (280.5, -5), 7 deg from the plane, a star of ten
            // times the flux 54 px away moved one by 0.03 px).
            let me = truth.iter().find(|t| (f(t, "x_px") - x).hypot(f(t, "y_px") - y) < 0.5).map(|t| f(t, "flux"));
            let crowd = truth
                .iter()
                .filter(|t| {
                    let d = (f(t, "x_px") - x).hypot(f(t, "y_px") - y);
                    let flux = f(t, "flux") / me.unwrap_or(f64::INFINITY);
                    d < 15.0 || (d < 30.0 && flux > 0.1) || (d < 60.0 && flux > 1.0)
                })
                .count();
            if me.is_none() || crowd != 1 || x < 40.0 || y < 15.0 || x > 1032.0 || y > 962.0 {
                continue;
            }
            if let Some(d) = detections.iter().find(|d| (f(d, "x_px") - x).hypot(f(d, "y_px") - y) < 1.0) {
                let e = (f(d, "x_px") - x).hypot(f(d, "y_px") - y);
                worst = worst.max(e);
                n += 1;
            }
        }
        eprintln!("{field}: {n} isolated stars, worst |measured - predicted| = {worst:.4} px");
        assert!(n >= 5, "{field}: only {n} stars compared");
        // The acceptance: 0.02 px.
        assert!(worst < 0.02, "{field}: {worst} px");
    }
}

#[test]
fn mos_render_writes_the_fibre_set_up_and_bad_arguments_are_named() {
    let dir = tmpdir("sim-mos");
    let s = |p: std::path::PathBuf| p.to_str().unwrap().to_string();
    let out = run(&[
        "sim",
        "render",
        "--mode",
        "mos",
        "--field",
        "150,30",
        "--time",
        "2025-03-01T23:00:00Z",
        "--output",
        &s(dir.join("m.fits")),
        "--fibres",
        &s(dir.join("fib.csv")),
        "--truth",
        &s(dir.join("t.csv")),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let fibres = read_csv(&dir.join("fib.csv"));
    assert_eq!(fibres.len(), 8);
    let truth = read_csv(&dir.join("t.csv"));
    for fib in &fibres {
        assert!(
            truth.iter().any(|t| t["source_id"] == fib["source_id"] && t["fibre_id"] == fib["fibre_id"]),
            "guide star of fibre {} not rendered in it",
            fib["fibre_id"]
        );
    }
    let image = ag_imaging::read_image(&std::fs::read(dir.join("m.fits")).unwrap()).unwrap();
    assert_eq!(image.header.get_str("AGMODE"), Some("MOS"));
    for (args, needle) in [
        (vec!["--mode", "lifu", "--field", "150", "--time", "2025-03-01T23:00:00Z"], "RA,DEC"),
        (vec!["--mode", "lifu", "--field", "150,95", "--time", "2025-03-01T23:00:00Z"], "Dec 95"),
        (vec!["--mode", "ifu", "--field", "150,30", "--time", "2025-03-01T23:00:00Z"], "expected lifu or mos"),
        (vec!["--mode", "lifu", "--field", "150,30", "--time", "yesterday"], "--time"),
        (vec!["--mode", "lifu", "--field", "150,30", "--time", "2025-03-01T12:00:00Z", "--seeing", "0"], "--seeing"),
    ] {
        let mut a = vec!["sim", "render"];
        a.extend(args);
        let o = s(dir.join("bad.fits"));
        a.extend(["--output", &o]);
        let out = run(&a);
        assert!(!out.status.success());
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(e.contains(needle), "{needle:?} not in {e}");
        assert!(!dir.join("bad.fits").exists(), "no output left behind");
    }
}

/// An output path that is a directory is refused by name, and nothing half-written is left
/// beside it (a CSV through the atomic writer, a PNG through its temporary path).
#[test]
fn an_output_path_that_is_a_directory_is_refused_and_leaves_nothing_behind() {
    let dir = tmpdir("outdir");
    std::fs::create_dir_all(dir.join("cat.csv")).unwrap();
    let o = run(&[
        "sim",
        "catalog",
        "--field",
        "165,35",
        "--radius",
        "0.05",
        "--output",
        dir.join("cat.csv").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("is a directory"), "{}", String::from_utf8_lossy(&o.stderr));
    let d2 = dir.join("refr");
    std::fs::create_dir_all(d2.join("diffrefr.png")).unwrap();
    let o = run(&["diffrefr", "--output", d2.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("is a directory"), "{}", String::from_utf8_lossy(&o.stderr));
    for d in [&dir, &d2] {
        let left: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .filter(|n| n.contains("partial"))
            .collect();
        assert!(left.is_empty(), "left behind in {}: {left:?}", d.display());
    }
    let _ = std::fs::remove_dir_all(&dir);
}
