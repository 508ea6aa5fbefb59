//! `weave-ag focus --simulate`: the best focus and the focal-plane tilt come back as the
//! simulator set them, and a sweep that does not bracket the focus is reported, not fitted.

mod common;
use common::*;

fn focus(dir: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["focus", "--simulate", "--out", dir.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = run(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(&std::fs::read_to_string(dir.join("focus.json")).unwrap()).unwrap()
}

#[test]
fn mos_focus_and_tilt_are_recovered() {
    let dir = tmpdir("focus-mos");
    let d = focus(&dir, &["--mode", "mos", "--seed", "3", "--true-focus", "0.04", "--true-tilt", "0.02"]);
    let err_um = (d["best_focus_mm"].as_f64().unwrap() - 0.04).abs() * 1000.0;
    assert!(err_um < 10.0, "best focus {err_um:.1} um off (the relay's depth of focus is 25 um)");
    let tilt = d["tilt_deg"].as_f64().unwrap();
    assert!((tilt - 0.02).abs() < 0.005, "tilt {tilt}");
    assert!(d["plane_rms_um"].as_f64().unwrap() < 20.0);
    assert_eq!(d["per_star"].as_array().unwrap().len(), 8);
    for k in ["id", "best_focus_mm", "min_fwhm_arcsec", "rms_residual"] {
        assert!(!d["per_star"][0][k].is_null(), "per_star[0].{k}");
    }
    for f in ["focus_curves.png", "focal_plane.png", "index.html", "focus_history.csv"] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    // A second run appends to the history.
    focus(&dir, &["--mode", "mos", "--seed", "4"]);
    assert_eq!(std::fs::read_to_string(dir.join("focus_history.csv")).unwrap().lines().count(), 3);
}

#[test]
fn a_sweep_that_misses_the_focus_is_reported() {
    let dir = tmpdir("focus-miss");
    let d = focus(&dir, &["--mode", "lifu", "--seed", "2", "--true-focus", "0.45"]);
    let w: Vec<String> = d["warnings"].as_array().unwrap().iter().map(|w| w.as_str().unwrap().to_string()).collect();
    assert!(w.iter().any(|w| w.contains("does not bracket the focus") || w.contains("no parabola")), "{w:?}");
    // Nothing that is outside the sweep is passed off as the best focus.
    if let Some(b) = d["best_focus_mm"].as_f64() {
        assert!(b.abs() <= 0.2 + 1e-9, "best focus {b} outside the sweep");
    }
    let dir = tmpdir("focus-internal");
    let d = focus(&dir, &["--mode", "internal", "--seed", "1", "--true-focus=-0.03"]);
    assert!((d["best_focus_mm"].as_f64().unwrap() + 0.03).abs() < 0.015, "{}", d["best_focus_mm"]);
    assert!(!run(&["focus", "--mode", "mos", "--out", dir.to_str().unwrap()]).status.success(), "--simulate required");
}

#[test]
fn a_tumble_less_ob_reacquires_after_blind_offsets_of_degrees() {
    let dir = tmpdir("wtl");
    let o = run(&[
        "simulate",
        "--mode",
        "mos",
        "--wtl",
        "--seed",
        "3",
        "--exposure-time",
        "60",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let f = s["wtl_fields"].as_array().unwrap();
    assert_eq!(f.len(), 3);
    for field in f {
        assert_eq!(field["acquisition_success"], true, "{field}");
        assert!(field["iterations"].as_u64().unwrap() <= 6, "{field}");
    }
    assert!(
        f[1]["offset_deg"].as_f64().unwrap() > 5.0 && f[2]["offset_deg"].as_f64().unwrap() > 5.0,
        "blind offsets of degrees"
    );
    assert!(!run(&["simulate", "--wtl", "--out", dir.to_str().unwrap()]).status.success(), "--wtl needs --mode mos");
}

#[test]
fn flux_loss_prints_the_papers_figures_and_refuses_nonsense() {
    let o = run(&["flux-loss", "--sigma", "0.21", "--seeing", "0.7", "--fibre", "1.3"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!((v["centred"].as_f64().unwrap() - 0.672).abs() < 5e-4);
    assert!((v["median"].as_f64().unwrap() - 0.647).abs() < 1e-3);
    assert!((v["p90_offset_arcsec"].as_f64().unwrap() - 0.3187).abs() < 1e-4);
    assert!((v["p90"].as_f64().unwrap() - 0.588).abs() < 1.5e-3, "not the paper's 0.582: see ag-report's docs");
    let o = run(&["flux-loss", "--sigma", "0", "--seeing", "0.7", "--fibre", "1.3"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--sigma"));
}

#[test]
fn report_numbers_equal_an_independent_recomputation_and_bad_files_are_skipped_by_name() {
    let dir = tmpdir("report");
    let sim = dir.join("sim");
    let o = run(&[
        "simulate",
        "--seed",
        "6",
        "--exposures",
        "1",
        "--exposure-time",
        "300",
        "--survey",
        "none",
        "--out",
        sim.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let csv = sim.join("telemetry.csv");
    std::fs::write(dir.join("broken.csv"), "ob_id,mode,phase\n1,LIFU").unwrap();
    let out = dir.join("rep");
    let o = run(&[
        "report",
        csv.to_str().unwrap(),
        dir.join("broken.csv").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("broken.csv"), "the bad file is named");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(r["skipped"].as_array().unwrap().len(), 1);
    for f in ["index.html", "rms_boxes.png", "lifu_ensemble.png", "lifu_psd.png", "lifu_cumulative.png"] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    // Two files whose OBs share ids stay two OBs (they were once merged into one, months long).
    let out2 = dir.join("rep2");
    let o = run(&["report", csv.to_str().unwrap(), csv.to_str().unwrap(), "--out", out2.to_str().unwrap()]);
    assert!(o.status.success());
    let r2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out2.join("report.json")).unwrap()).unwrap();
    assert_eq!(r2["obs"].as_array().unwrap().len(), 2);
    let ob = &r["obs"][0];
    // Independent recomputation from the CSV.
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let h: Vec<&str> = lines.next().unwrap().split(',').collect();
    let c = |n: &str| h.iter().position(|x| *x == n).unwrap();
    let (mut x, mut y, mut t) = (Vec::new(), Vec::new(), Vec::new());
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        if f[c("phase")] != "guiding" || f[c("dx_arcsec")].is_empty() {
            continue;
        }
        x.push(f[c("dx_arcsec")].parse::<f64>().unwrap());
        y.push(f[c("dy_arcsec")].parse::<f64>().unwrap());
        let ts = f[c("time_utc")];
        let hms: Vec<f64> = ts[11..ts.len() - 1].split(':').map(|v| v.parse().unwrap()).collect();
        t.push(hms[0] * 3600.0 + hms[1] * 60.0 + hms[2]);
    }
    let rel = |a: f64, b: f64| ((a - b) / b.abs().max(1e-300)).abs();
    let rx = (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt();
    let ry = (y.iter().map(|v| v * v).sum::<f64>() / y.len() as f64).sqrt();
    assert!(rel(ob["rms_x_arcsec"].as_f64().unwrap(), rx) < 1e-9);
    assert!(rel(ob["rms_xy_arcsec"].as_f64().unwrap(), rx.hypot(ry)) < 1e-9);
    assert!(rel(ob["cumulative_x_arcsec"].as_f64().unwrap(), x.iter().sum::<f64>()) < 1e-9);
    // PSD: the 10-s grid by a different interpolation walk, the DFT by a rotating phasor.
    let n = ((t[t.len() - 1] - t[0]) / 10.0).floor() as usize + 1;
    let grid: Vec<f64> = (0..n)
        .map(|k| {
            let tt = t[0] + 10.0 * k as f64;
            let j = t.iter().rposition(|v| *v <= tt).unwrap().min(t.len() - 2);
            x[j] + (x[j + 1] - x[j]) * ((tt - t[j]) / (t[j + 1] - t[j])).clamp(0.0, 1.0)
        })
        .collect();
    let got = ob["psd"]["x"].as_array().unwrap();
    assert_eq!(got.len(), n / 2 + 1);
    for k in [0usize, 1, 3, n / 4, n / 2] {
        let (mut re, mut im) = (0.0f64, 0.0f64);
        let (c0, s0) = (
            (-2.0 * std::f64::consts::PI * k as f64 / n as f64).cos(),
            (-2.0 * std::f64::consts::PI * k as f64 / n as f64).sin(),
        );
        let (mut pc, mut ps) = (1.0f64, 0.0f64);
        for v in &grid {
            re += v * pc;
            im += v * ps;
            (pc, ps) = (pc * c0 - ps * s0, pc * s0 + ps * c0);
        }
        let want = re * re + im * im;
        assert!(rel(got[k].as_f64().unwrap(), want) < 1e-9 || want < 1e-20, "PSD bin {k}: {} vs {want}", got[k]);
    }
}

#[test]
fn a_campaign_writes_its_statistics_telemetry_and_report() {
    let dir = tmpdir("campaign");
    let o = run(&[
        "campaign",
        "--obs",
        "2",
        "--seed",
        "40",
        "--exposures",
        "1",
        "--exposure-time",
        "30",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("campaign.json")).unwrap()).unwrap();
    assert_eq!(c["obs"], 2);
    assert_eq!(c["acquisition"]["success_rate"], 1.0, "{c}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/report.json")).unwrap()).unwrap();
    assert_eq!(r["obs"].as_array().unwrap().len(), 2);
    assert!(dir.join("report/index.html").exists());
    let o = run(&["campaign", "--mode", "ifu", "--out", dir.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("expected lifu or mos"));
}
