//! `weave-ag report`, `campaign` and `flux-loss`: the paper's statistics from telemetry, checked
//! against an independent recomputation; campaigns, their AG log and the side-by-side report.

mod common;
use common::*;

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
    // The conditions of each OB come from its telemetry; every R^2 is there.
    let ob0 = &r["obs"][0];
    for k in ["zd_deg", "rotator_deg", "wind_m_s", "seeing_arcsec", "cadence_s", "true_rms_xy_arcsec"] {
        assert!(ob0[k].as_f64().is_some_and(f64::is_finite), "{k}: {ob0}");
    }
    for k in ["r2_rms_xy_vs_seeing", "r2_rms_xy_vs_wind", "r2_rms_xy_vs_zd", "r2_rms_xy_vs_rotator", "flux_loss"] {
        assert!(r["summary"]["LIFU"].get(k).is_some(), "{k}");
    }
    for f in [
        "index.html",
        "rms_boxes.png",
        "rms_conditions.png",
        "lifu_ensemble.png",
        "lifu_psd.png",
        "lifu_cumulative.png",
    ] {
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
        // One-sided density (arcsec^2/Hz): 2 dt / N |H|^2, once at 0 and N/2.
        let c = if k == 0 || 2 * k == n { 1.0 } else { 2.0 };
        let want = c * 10.0 / n as f64 * (re * re + im * im);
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
    assert_eq!(c["conditions"], "paper", "campaigns draw the paper's spread of conditions by default");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/report.json")).unwrap()).unwrap();
    assert_eq!(r["obs"].as_array().unwrap().len(), 2);
    assert!(dir.join("report/index.html").exists());
    // The AG log: per OB its replay line, a line per telemetry row, its result line.
    let log = std::fs::read_to_string(dir.join("ag.log")).unwrap();
    let rows = std::fs::read_to_string(dir.join("telemetry.csv")).unwrap().lines().count() - 1;
    assert_eq!(log.lines().filter(|l| l.starts_with("weave-ag-frame v1 ")).count(), rows);
    assert_eq!(log.lines().filter(|l| l.starts_with("weave-ag-replay v1 ")).count(), 2);
    assert_eq!(log.lines().filter(|l| l.starts_with("weave-ag-ob v1 ")).count(), 2);
    assert!(
        log.lines().any(|l| l.contains("phase=guiding") && l.contains(" zd=") && !l.contains(" zd=-")),
        "conditions in the log"
    );
    // A logged replay line runs the same OB again.
    let replay = log.lines().find(|l| l.starts_with("weave-ag-replay v1 ")).unwrap();
    let again = dir.join("again");
    let o = run(&["simulate", "--replay", replay, "--survey", "none", "--out", again.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let first: Vec<&str> = log.lines().filter(|l| l.starts_with("weave-ag-frame v1 ob=1 ")).collect();
    let replayed = std::fs::read_to_string(again.join("ag.log")).unwrap();
    let replayed: Vec<&str> = replayed.lines().filter(|l| l.starts_with("weave-ag-frame v1 ")).collect();
    assert_eq!(first, replayed, "the replay logs the same frames");
    let o = run(&["campaign", "--mode", "ifu", "--out", dir.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("expected lifu or mos"));
    let o = run(&["campaign", "--obs", "0", "--out", dir.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--obs 0"));
    // The paper's dataset has its own numbers of OBs.
    let o = run(&["campaign", "--mode", "paper", "--obs", "5", "--out", dir.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--obs 5") && e.contains("592 LIFU and 149 MOS"), "{e}");
}

#[test]
fn a_compared_campaign_reports_both_algorithms_beside_the_paper() {
    let dir = tmpdir("compare");
    let o = run(&[
        "campaign",
        "--compare",
        "--obs",
        "2",
        "--seed",
        "60",
        "--exposures",
        "1",
        "--exposure-time",
        "60",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/report.json")).unwrap()).unwrap();
    let labels: Vec<&str> =
        r["summary_by_input"].as_array().unwrap().iter().map(|s| s["label"].as_str().unwrap()).collect();
    assert_eq!(labels, ["improved", "baseline"]);
    assert_eq!(r["paper"]["LIFU"]["rms_xy_median_arcsec"], 0.24);
    for s in r["summary_by_input"].as_array().unwrap() {
        let l = &s["summary"]["LIFU"];
        assert_eq!(l["n_obs"], 2);
        for k in ["rms_xy_median_arcsec", "true_rms_xy_median_arcsec", "cadence_median_s", "acquisition_frames_median"]
        {
            assert!(l[k].as_f64().is_some_and(f64::is_finite), "{k}: {l}");
        }
    }
    let html = std::fs::read_to_string(dir.join("report/index.html")).unwrap();
    for col in ["paper LIFU", "paper MOS", "improved LIFU", "baseline LIFU", "Table 2", "rms_conditions.png"] {
        assert!(html.contains(col), "index.html lacks {col:?}");
    }
    assert!(dir.join("report/rms_conditions.png").exists());
    // The twin's calibration: the baseline beside the paper's Table 2, metric by metric.
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/twin_calibration.json")).unwrap()).unwrap();
    assert_eq!(t["mode"], "LIFU");
    let checks = t["checks"].as_array().unwrap();
    assert_eq!(checks.len(), 13, "{t}");
    let first = &checks[0];
    assert_eq!((first["metric"].as_str(), first["paper"].as_f64()), (Some("acquisition success (%)"), Some(96.0)));
    let obs: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("baseline/obs.json")).unwrap()).unwrap();
    let acquired = obs.iter().filter(|o| o["acquisition"]["success"] == true).count() as f64 / obs.len() as f64;
    assert_eq!(first["twin"].as_f64(), Some(100.0 * acquired), "the baseline's acquisitions, from its OBs");
    let guiding = &checks[7];
    assert_eq!(guiding["metric"], "guiding rms, median (arcsec)");
    assert_eq!(guiding["twin"], r["summary_by_input"][1]["summary"]["LIFU"]["rms_xy_median_arcsec"], "from the report");
    // The guiding failure rate beside Table 2's 0 %, from the OBs' summaries.
    let failure = &checks[12];
    assert_eq!((failure["metric"].as_str(), failure["paper"].as_f64()), (Some("guiding failure rate (%)"), Some(0.0)));
    let acq: Vec<&serde_json::Value> = obs.iter().filter(|o| o["acquisition"]["success"] == true).collect();
    let failed = acq.iter().filter(|o| o["guiding"]["failure"].is_string()).count() as f64;
    assert_eq!(failure["twin"].as_f64(), Some(100.0 * failed / acq.len() as f64), "{failure}");
    assert!(failure["pass"].is_null(), "no tolerance given");
    let (p, f) = (t["passed"].as_u64().unwrap(), t["failed"].as_u64().unwrap());
    assert_eq!(p + f, checks.iter().filter(|c| !c["pass"].is_null()).count() as u64);
    // The same seeds, so the same fields, for both algorithms.
    let obs = |d: &str| -> Vec<serde_json::Value> {
        let v: Vec<serde_json::Value> =
            serde_json::from_str(&std::fs::read_to_string(dir.join(d).join("obs.json")).unwrap()).unwrap();
        v.iter().map(|o| o["field"].clone()).collect()
    };
    assert_eq!(obs("improved"), obs("baseline"));
}

#[test]
fn telemetry_survives_a_killed_process_and_a_cut_last_line_is_left_out() {
    let dir = tmpdir("killed");
    let sim = dir.join("sim");
    let mut child = bin()
        .args(["simulate", "--seed", "8", "--exposures", "3", "--exposure-time", "1020", "--survey", "none"])
        .args(["--out", sim.to_str().unwrap()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it (SIGKILL: no chance to clean up) once guiding has started.
    let csv = sim.join("telemetry.csv");
    let t0 = std::time::Instant::now();
    loop {
        let n = std::fs::read_to_string(&csv).map(|t| t.matches(",LIFU,guiding,").count()).unwrap_or(0);
        if n >= 5 || t0.elapsed().as_secs() > 60 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.kill().unwrap();
    let status = child.wait().unwrap();
    assert!(!status.success(), "the OB was still running when killed");
    let text = std::fs::read_to_string(&csv).unwrap();
    let header_fields = text.lines().next().unwrap().split(',').count();
    let rows: Vec<&str> = text.lines().skip(1).collect();
    assert!(rows.iter().filter(|l| l.contains(",LIFU,guiding,")).count() >= 5, "{} rows", rows.len());
    // Every row written is whole (flushed per frame), and so is the log.
    assert!(text.ends_with('\n') && rows.iter().all(|l| l.split(',').count() == header_fields));
    let log = std::fs::read_to_string(sim.join("ag.log")).unwrap();
    assert!(log.lines().filter(|l| l.starts_with("weave-ag-frame v1 ")).count() >= rows.len());
    // The report analyses it; a copy cut in the middle of its last line loses only that line.
    let cut = dir.join("cut.csv");
    let last = rows.last().unwrap();
    std::fs::write(&cut, &text[..text.len() - 1 - last.len() / 2]).unwrap();
    let out = dir.join("rep");
    let o = run(&["report", csv.to_str().unwrap(), cut.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("cut short"), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let obs = r["obs"].as_array().unwrap();
    assert_eq!(obs.len(), 2, "both files analysed");
    let frames: Vec<i64> = obs.iter().map(|o| o["n_frames"].as_i64().unwrap()).collect();
    assert_eq!(frames[1], frames[0] - 1, "the cut copy lost its last guiding frame only");
}
