//! `weave-ag simulate` (a short OB end to end), its replay line, and `weave-ag solve` on a
//! rendered frame, with the contract's JSON fields and named errors for bad input.

mod common;
use common::*;

fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_short_ob_acquires_guides_and_replays_identically() {
    let dir = tmpdir("simulate");
    let out = dir.join("a");
    let o = run(&[
        "simulate",
        "--seed",
        "3",
        "--exposures",
        "1",
        "--exposure-time",
        "90",
        "--survey",
        "none",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = json(&out.join("summary.json"));
    let a = &s["acquisition"];
    assert_eq!(a["success"], true, "{a}");
    for k in ["iterations", "duration_s", "final_error_arcsec", "final_rotation_error_deg"] {
        assert!(a[k].is_number(), "acquisition.{k}: {a}");
    }
    let g = &s["guiding"];
    for k in ["n_frames", "rms_x_arcsec", "rms_y_arcsec", "rms_xy_arcsec", "rms_rot_mdeg", "true_rms_xy_arcsec"] {
        assert!(g[k].is_number(), "guiding.{k}: {g}");
    }
    assert!(g["true_rms_xy_arcsec"].as_f64().unwrap() < 0.5, "{g}");
    // Telemetry: the contract's columns, one row per frame, as many as the summary says.
    let text = std::fs::read_to_string(out.join("telemetry.csv")).unwrap();
    let header = text.lines().next().unwrap();
    for c in [
        "ob_id",
        "exposure",
        "frame",
        "time_utc",
        "mode",
        "phase",
        "dx_arcsec",
        "dy_arcsec",
        "drot_mdeg",
        "applied_dx_arcsec",
        "applied_dy_arcsec",
        "applied_drot_mdeg",
        "n_stars",
        "fwhm_arcsec",
        "transparency",
        "snr",
        "status",
    ] {
        assert!(header.split(',').any(|h| h == c), "column {c} missing from {header}");
    }
    let guiding_rows = text.lines().filter(|l| l.contains(",guiding,")).count();
    assert_eq!(guiding_rows as u64, g["n_frames"].as_u64().unwrap());
    let tables = ag_imaging::read_tables(&std::fs::read(out.join("telemetry.fits")).unwrap()).unwrap();
    assert_eq!(tables[0].n_rows(), text.lines().count() - 1, "FITS table holds every row");
    // The finding chart (the test machine has no internet: rendered from the catalogue).
    let png = std::fs::read(out.join("finding_chart.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000);
    assert_eq!(s["finding_chart"]["file"], "finding_chart.png");
    // Replay: the same line gives the same observation.
    let line = std::fs::read_to_string(out.join("replay.txt")).unwrap();
    let out_b = dir.join("b");
    let o = run(&["simulate", "--replay", line.trim(), "--survey", "none", "--out", out_b.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(text, std::fs::read_to_string(out_b.join("telemetry.csv")).unwrap(), "replay differs");
    // A malformed replay line is named.
    let o =
        run(&["simulate", "--replay", "weave-ag-replay v1 mode=lifu seed=x", "--out", dir.join("c").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--replay"));
}

#[test]
fn solve_matches_a_rendered_frame_and_names_bad_input() {
    let dir = tmpdir("solve");
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    let o = run(&[
        "sim",
        "render",
        "--mode",
        "lifu",
        "--field",
        "201.5,-12.0",
        "--pa",
        "66",
        "--time",
        "2026-04-20T00:40:00Z",
        "--output",
        &p("f.fits"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&["sim", "catalog", "--field", "201.5,-12.0", "--radius", "0.6", "--output", &p("c.csv")]);
    assert!(o.status.success());
    let o = run(&["solve", &p("f.fits"), "--catalog", &p("c.csv"), "--output", &p("s.json")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = json(&dir.join("s.json"));
    assert_eq!(s["status"], "matched", "{s}");
    assert_eq!(s["mode"], "LIFU");
    for k in [
        "n_detected",
        "n_reference",
        "n_matched",
        "tx_mm",
        "ty_mm",
        "dx_arcsec",
        "dy_arcsec",
        "drot_deg",
        "rms_arcsec",
        "elapsed_ms",
    ] {
        assert!(s[k].is_number(), "{k}: {s}");
    }
    for k in ["method", "message"] {
        assert!(s[k].is_string(), "{k}");
    }
    // The render points the telescope exactly: the transform is the identity within the noise.
    assert!(s["dx_arcsec"].as_f64().unwrap().abs() < 0.1 && s["dy_arcsec"].as_f64().unwrap().abs() < 0.1, "{s}");
    let m = &s["matches"][0];
    for k in ["source_id", "x_px", "y_px", "expected_x_px", "expected_y_px"] {
        assert!(m[k].is_number(), "matches[0].{k}");
    }
    let id = m["source_id"].as_i64().unwrap().to_string();
    let o = run(&["solve", &p("f.fits"), "--catalog", &p("c.csv"), "--guide-star", &id]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["guide_star"]["source_id"].as_i64().unwrap().to_string(), id);
    // A catalogue of the field centre only does not reach the off-axis detector: the message
    // says where the detector looks and how far the catalogue must reach.
    let o = run(&["sim", "catalog", "--field", "201.5,-12.0", "--radius", "0.2", "--output", &p("small.csv")]);
    assert!(o.status.success());
    let o = run(&["solve", &p("f.fits"), "--catalog", &p("small.csv")]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["status"], "sparse", "{v}");
    let msg = v["message"].as_str().unwrap();
    assert!(msg.contains("deg from the field centre") && msg.contains("must cover"), "{msg}");
    let reach: f64 = msg.split("deg about that point (").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
    assert!((0.5..0.7).contains(&reach), "the detector is 0.46 deg off axis: {msg}");
    // Bad input.
    std::fs::write(dir.join("bad.fits"), b"SIMPLE  =                    T / truncated").unwrap();
    let o = run(&["solve", &p("bad.fits"), "--catalog", &p("c.csv")]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.fits"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&["solve", &p("f.fits"), "--catalog", &p("missing.csv")]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("missing.csv"));
    let o = run(&[
        "sim",
        "render",
        "--mode",
        "mos",
        "--field",
        "201.5,-12.0",
        "--time",
        "2026-04-20T00:40:00Z",
        "--output",
        &p("m.fits"),
    ]);
    assert!(o.status.success());
    let o = run(&["solve", &p("m.fits"), "--catalog", &p("c.csv")]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("MOS"));
}

#[test]
fn mos_frames_are_solved_fibre_by_fibre_and_a_mos_ob_runs_end_to_end() {
    let dir = tmpdir("solve-mos");
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    let o = run(&[
        "sim",
        "render",
        "--mode",
        "mos",
        "--field",
        "150,30",
        "--time",
        "2025-03-01T23:00:00Z",
        "--output",
        &p("m.fits"),
        "--fibres",
        &p("fib.csv"),
        "--calibration",
        &p("cal.csv"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&[
        "solve",
        &p("m.fits"),
        "--fibres",
        &p("fib.csv"),
        "--calibration",
        &p("cal.csv"),
        "--exclude",
        "3,5",
        "--output",
        &p("s.json"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = json(&dir.join("s.json"));
    assert_eq!(s["status"], "matched", "{s}");
    assert_eq!(s["mode"], "MOS");
    assert_eq!(s["n_reference"], 6, "two fibres excluded");
    let m = s["matches"].as_array().unwrap();
    assert!(m.len() >= 5 && m.iter().all(|f| f["fibre_id"] != 3 && f["fibre_id"] != 5));
    for k in ["fibre_id", "source_id", "x_px", "y_px", "expected_x_px", "expected_y_px", "snr"] {
        assert!(m[0][k].is_number(), "matches[0].{k}");
    }
    // The telescope pointed exactly: measured on expected within the centroid's 0.3 px and the
    // atmosphere's image motion that each fibre sees on its own (per axis, in the default 0.8
    // arcsec seeing and 5 s; 0.229 arcsec pixels), to 3.5 sigma of its radial distribution.
    let own = ag_sim::camera::image_motion_rms_arcsec(0.8, 5.0) * (1.0 - ag_sim::twin::MOS_COMMON_TILT_FRACTION).sqrt()
        / 0.229;
    let limit = 0.3f64.hypot(3.5 * own);
    for f in m {
        let d = (f["x_px"].as_f64().unwrap() - f["expected_x_px"].as_f64().unwrap())
            .hypot(f["y_px"].as_f64().unwrap() - f["expected_y_px"].as_f64().unwrap());
        assert!(d < limit, "fibre {}: {d} px (limit {limit:.2} px)", f["fibre_id"]);
    }
    // Missing set-up or a broken calibration file is named.
    let o = run(&["solve", &p("m.fits")]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--fibres"));
    std::fs::write(dir.join("bad.csv"), "fibre_id,ccd_x_px,ccd_y_px,orientation_deg\n1,abc,3,4\n").unwrap();
    let o = run(&["solve", &p("m.fits"), "--fibres", &p("fib.csv"), "--calibration", &p("bad.csv")]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("bad.csv line 2, column ccd_x_px"), "{e}");
    // A whole MOS OB in simulated time.
    let out = dir.join("ob");
    let o = run(&[
        "simulate",
        "--mode",
        "mos",
        "--seed",
        "3",
        "--exposures",
        "1",
        "--exposure-time",
        "60",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = json(&out.join("summary.json"));
    assert_eq!(s["mode"], "MOS");
    assert_eq!(s["acquisition"]["success"], true, "{s}");
    assert!(s["guiding"]["true_rms_xy_arcsec"].as_f64().unwrap() < 0.4, "{s}");
    assert!(std::fs::read_to_string(out.join("replay.txt")).unwrap().contains("mode=mos"));
}

#[test]
fn calibrations_and_fibre_views_from_the_command_line() {
    let dir = tmpdir("calibrate");
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    for (what, tol) in [("positions", 0.1), ("orientations", 1.0)] {
        let o = run(&["calibrate", what, "--simulate", "--seed", "2", "--output", &p("cal.csv")]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["accepted"], true);
        let worst =
            v["fibres"].as_array().unwrap().iter().map(|f| f["truth_error"].as_f64().unwrap()).fold(0.0, f64::max);
        assert!(worst < tol, "{what}: worst {worst} against the simulator's truth");
        let text = std::fs::read_to_string(dir.join("cal.csv")).unwrap();
        assert!(text.starts_with("fibre_id,ccd_x_px,ccd_y_px,orientation_deg,diameter_px"));
        assert_eq!(text.lines().count(), 9);
    }
    assert!(!run(&["calibrate", "focus", "--simulate", "--output", &p("x.csv")]).status.success());
    assert!(!run(&["calibrate", "positions", "--output", &p("x.csv")]).status.success(), "--simulate is required");
    // Fibre views of a rendered MOS frame.
    let o = run(&[
        "sim",
        "render",
        "--mode",
        "mos",
        "--field",
        "150,30",
        "--time",
        "2025-03-01T23:00:00Z",
        "--output",
        &p("m.fits"),
        "--fibres",
        &p("fib.csv"),
    ]);
    assert!(o.status.success());
    let o = run(&[
        "fibre-view",
        &p("m.fits"),
        "--fibres",
        &p("fib.csv"),
        "--remapped",
        &p("r.fits"),
        "--representation",
        &p("r.png"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = ag_imaging::read_image(&std::fs::read(dir.join("r.fits")).unwrap()).unwrap();
    assert_eq!(r.ny, 29);
    assert!(r.nx > 8 * 25, "eight tiles side by side: {} px", r.nx);
    assert!(std::fs::read(dir.join("r.png")).unwrap().starts_with(b"\x89PNG"));
}

#[test]
fn negative_option_values_are_values_and_a_negative_seed_is_refused_by_name() {
    let dir = tmpdir("negative");
    let d = dir.to_str().unwrap();
    let o = run(&["focus", "--simulate", "--mode", "internal", "--seed", "2", "--true-focus", "-0.05", "--out", d]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&["simulate", "--seed", "-1", "--out", d]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--seed") && e.contains("negative"), "{e}");
    let o = run(&["simulate", "--seeing", "-1", "--out", d]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("seeing -1"), "{e}");
}

#[test]
fn a_seed_is_the_same_ob_in_simulate_and_campaign() {
    let dir = tmpdir("same-ob");
    let (s, c) = (dir.join("s"), dir.join("c"));
    let o =
        run(&["simulate", "--seed", "7", "--exposures", "1", "--exposure-time", "60", "--out", s.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&[
        "campaign",
        "--obs",
        "1",
        "--seed",
        "7",
        "--exposures",
        "1",
        "--exposure-time",
        "60",
        "--quiet",
        "--out",
        c.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let replay = std::fs::read_to_string(s.join("replay.txt")).unwrap();
    let obs: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(c.join("obs.json")).unwrap()).unwrap();
    assert_eq!(obs[0]["replay"].as_str().unwrap(), replay.trim());
}

/// The issue-18 reproducer: a 3 deg rotator error was corrected by 2998 mdeg with only a
/// warning. Every correction now passes one gate (2 deg a step): the move is refused, the
/// acquisition fails saying why, and nothing beyond the gate is ever applied.
#[test]
fn a_rotation_beyond_the_gate_is_refused_not_sent() {
    let dir = tmpdir("gate");
    let out = dir.join("o");
    let o = run(&[
        "simulate",
        "--rotation-error",
        "3",
        "--seed",
        "2",
        "--exposures",
        "1",
        "--exposure-time",
        "300",
        "--survey",
        "none",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["acquisition"]["success"], false);
    let why = s["acquisition"]["failure"].as_str().unwrap();
    assert!(why.contains("correction gate") && why.contains("rotation step"), "{why}");
    let csv = std::fs::read_to_string(out.join("telemetry.csv")).unwrap();
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let k = head.iter().position(|c| *c == "applied_drot_mdeg").unwrap();
    for l in lines {
        let v: f64 = l.split(',').nth(k).unwrap().parse().unwrap_or(0.0);
        assert!(v.abs() <= 2000.0, "applied {v} mdeg");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A campaign killed midway keeps every OB it had finished (DIR/done, one file each), and
/// `--resume` runs only the rest: the result is the uninterrupted campaign's, OB for OB.
#[test]
fn a_killed_campaign_resumes_from_the_obs_it_finished() {
    let dir = tmpdir("resume");
    let args = |out: &std::path::Path| -> Vec<String> {
        ["campaign", "--obs", "6", "--seed", "40", "--exposures", "1", "--exposure-time", "300", "--quiet", "--out"]
            .iter()
            .map(|s| s.to_string())
            .chain([out.display().to_string()])
            .collect()
    };
    let whole = dir.join("whole");
    let o = run(&args(&whole).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!whole.join("done").exists(), "the checkpoint is removed once the campaign is whole");
    // Killed once some OBs are kept.
    let cut = dir.join("cut");
    let mut child =
        bin().args(args(&cut)).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let t0 = std::time::Instant::now();
    let kept = |d: &std::path::Path| {
        std::fs::read_dir(d.join("done"))
            .map(|r| r.filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().starts_with("ob_")).count())
            .unwrap_or(0)
    };
    while kept(&cut) < 1 {
        assert!(t0.elapsed() < std::time::Duration::from_secs(120), "no OB finished");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let n = kept(&cut);
    assert!(n >= 1, "{n} OBs kept");
    // Other options: refused.
    let mut other = args(&cut);
    other[4] = "41".into();
    other.push("--resume".into());
    let o = run(&other.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("other options"));
    let mut again = args(&cut);
    again.push("--resume".into());
    let o = run(&again.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let obs = |d: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("obs.json")).unwrap()).unwrap()
    };
    assert_eq!(obs(&cut), obs(&whole), "resumed ({n} kept) and uninterrupted campaigns agree OB for OB");
    let csv = |d: &std::path::Path| std::fs::read_to_string(d.join("telemetry.csv")).unwrap();
    assert_eq!(csv(&cut), csv(&whole));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Two OBs of the 500-OB LIFU campaign (seeds 14 and 39, their science exposures shortened to
/// 60 s) that the improved AG failed before: under thick cloud with 2.1-arcsec seeing the field
/// stayed ambiguous on its second look (it now lengthens the exposure), and after a cloud
/// lasting 857 s the 120-s frames' stars, trailed by the tracking drift, failed their profile
/// fits (their centroids now count when fewer than three stars are usable). Since the twin's
/// telescope jitters (`ag_sim::twin::TRACKING_JITTER`) the first no longer looks ambiguous, and
/// since the twin's seeing wanders through the OB (`ag_sim::twin::ob_seeing`) it finds too few
/// stars once, lengthens its exposure to 10 s and acquires (before: too few stars, then too weak
/// a match, up to 40 s). Seed 513 of the paper's dataset (thick cloud, transparency 0.007) is
/// ambiguous on its second and third frames, lengthens to 40 s and acquires. All three acquire;
/// what they hand over is loose (0.35, 0.41 and 0.30 arcsec true error for 513, 14 and 39),
/// bounded here at 4 times the 0.25 arcsec limit.
#[test]
fn an_ambiguous_field_under_cloud_and_a_trailed_one_after_it_are_acquired() {
    let cases = [
        ("ambiguous", REPLAY_513, ["ambiguous (two distinct solutions", "lengthening the exposure to 40 s"]),
        ("cloudy", REPLAY_14, ["no_stars", "lengthening the exposure to 10 s"]),
        ("trailed", REPLAY_39, ["waiting up to 900 s", ""]),
    ];
    for (name, line, warning) in cases {
        let dir = tmpdir(&format!("hard-{name}"));
        let o = run(&["simulate", "--replay", line, "--survey", "none", "--out", dir.to_str().unwrap()]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let s = json(&dir.join("summary.json"));
        let a = &s["acquisition"];
        assert_eq!(a["success"], true, "{name}: {}", a["failure"]);
        let warnings: Vec<&str> = a["warnings"].as_array().unwrap().iter().filter_map(|w| w.as_str()).collect();
        assert!(warnings.iter().any(|w| warning.iter().all(|part| w.contains(part))), "{name}: {warnings:?}");
        let e = a["final_error_arcsec"].as_f64().unwrap();
        assert!(e < 1.0, "{name}: {e} arcsec handed over");
    }
}

/// A sparse field (one catalogue star on the detector) is acquired at an offset where 17 are,
/// then the telescope returns blind: the hand-over error is where the return left the target,
/// seen by the first guide frame, not the offset field's (the paper's dataset, baseline seed
/// 581: 161 arcsec in its summary before, its guiding's true error 0.1-0.7 arcsec).
#[test]
fn a_sparse_fields_hand_over_error_is_taken_after_the_return() {
    let dir = tmpdir("sparse-return");
    let o = run(&["simulate", "--replay", REPLAY_581, "--survey", "none", "--out", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let a = &json(&dir.join("summary.json"))["acquisition"];
    assert_eq!(a["success"], true, "{}", a["failure"]);
    let warnings = a["warnings"].to_string();
    assert!(warnings.contains("then returning blind"), "{warnings}");
    let e = a["final_error_arcsec"].as_f64().unwrap();
    // 2 arcsec: the return's 161-arcsec offset at the twin's 0.2 % + 0.02 arcsec is 0.3-0.5
    // arcsec, with the drift and jitter of the acquisition at the offset field.
    assert!(e < 2.0, "{e} arcsec at hand-over");
}

/// The MOS guider follows the seeing: seed 48 of the paper's MOS OBs starts at the DIMM's 0.52
/// arcsec and its stars widen to 1.2 arcsec under thin cloud twenty minutes in. With the filter
/// held at 0.52 arcsec the fibre's sky mask (1.5 filter FWHM) left the star's wings in the sky and
/// 57 of 374 guide frames lost every star. Seed 137's seeing goes from 1.0 to 2.2 arcsec: followed
/// without a bound, the filter outgrew the fibre's sky, took the sky's light for the star's, ran
/// away to 4.6 arcsec and lost every star in 147 of its last 277 frames. Now none is lost in either.
#[test]
fn mos_guiding_follows_the_seeing_and_keeps_its_stars() {
    for (seed, line) in [(48, REPLAY_MOS_48), (137, REPLAY_MOS_137)] {
        let dir = tmpdir(&format!("mos-seeing-{seed}"));
        let o = run(&["simulate", "--replay", line, "--survey", "none", "--out", dir.to_str().unwrap()]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let g = &json(&dir.join("summary.json"))["guiding"];
        assert_eq!(g["n_frames"], 374, "seed {seed}: {g}");
        let lost = g["n_lost"].as_u64().unwrap();
        assert!(lost <= 3, "seed {seed}: {lost} of 374 guide frames lost");
        // The requirement, 0.3 arcsec rms (seed 48: 0.21 with the lost frames, now 0.18; seed 137
        // in 2-arcsec seeing 0.29).
        let rms = g["rms_xy_arcsec"].as_f64().unwrap();
        assert!(rms < 0.32, "seed {seed}: guiding rms {rms} arcsec");
        // The telemetry's seeing stays a seeing, not the fibre's size.
        let text = std::fs::read_to_string(dir.join("telemetry.csv")).unwrap();
        let head: Vec<&str> = text.lines().next().unwrap().split(',').collect();
        let col = head.iter().position(|h| *h == "fwhm_arcsec").unwrap();
        let widest =
            text.lines().skip(1).filter_map(|l| l.split(',').nth(col)?.parse::<f64>().ok()).fold(0.0f64, f64::max);
        assert!(widest < 3.0, "seed {seed}: FWHM up to {widest} arcsec");
    }
}

const REPLAY_581: &str = "weave-ag-replay v1 mode=lifu seed=581 start=2026-11-01T00:32:05.996Z field=20.309215508094894,-22.659772053129448,296.15356837798237 seeing=0.659486850959557 pointing_error=2.9334529872656683,-5.845572428044015 rotation_error=-0.002287458931025388 drift=1.0505104170027297,0.6825296076196947 rotator_drift=0.0154420955537687 wind=11.23552370757481 transparency=0.7854313480510708 weather=10.812582778653423,766.192461932389,0.5805066770642723 guide_mag=19.455403441521273 exposures=1,60 baseline=true dither=0 fibres=8 wtl=false clouds=0:0.7854313480510708,600:0.5103225872048831,1200:0.9408836672097849,1800:0.8602371377365398,2400:0.5929809402862339,3000:1,3600:0.5914929666446488,4200:0.9187130641363531,4800:0.7462517221555756,5400:1,6000:0.6382347084348139,6600:0.9811002453128784,7200:0.7456160337291962,7800:1,8400:0.8664187050847176,9000:1,9600:1,10200:1,10800:1,11400:0.6028603344190092,12000:0.6084067896378389,12600:0.6363727182059942,13200:0.49443797464450867,13800:0.8622377006001459,14400:1";
const REPLAY_513: &str = "weave-ag-replay v1 mode=lifu seed=513 start=2026-11-08T01:45:49.616Z field=53.713201152232614,-7.854568379865807,227.43088981489538 seeing=0.4278912639441572 pointing_error=1.8857803720772124,2.5164980132624017 rotation_error=0.08544858154582469 drift=-2.763160414799101,3.2257004346349776 rotator_drift=0.019734371649703125 wind=6.253202509061808 transparency=0.006999966944202004 weather=0.3872017486021251,776.188909016759,0.14261267788087612 guide_mag=15.19948723571114 exposures=1,60 baseline=false dither=0 fibres=8 wtl=false clouds=0:0.006999966944202004,495.421999185744:0.006999966944202004,615.421999185744:0.5512593250633259,1215.421999185744:0.22136313792668885,1815.421999185744:0.4153449799276411,2415.421999185744:0.3951170271618862,3015.421999185744:0.3652927538736834,3615.421999185744:0.28706553348460967,4215.421999185744:0.3867572341711698,4815.421999185744:0.2528118785866294,5415.421999185744:0.2676526187813908,6015.421999185744:0.4612157604942987,6615.421999185744:0.30464491734661625,7215.421999185744:0.453160146723359,7815.421999185744:0.4092054309322125,8415.421999185744:0.44188999552419994,9015.421999185744:0.37009479859193717,9615.421999185744:0.41936089375272967,10215.421999185744:0.270510880690343,10815.421999185744:0.479654984299896,11415.421999185744:0.5487051925683195,12015.421999185744:0.46743134919114765,12615.421999185744:0.35819815710571595,13215.421999185744:0.27800844248333645,13815.421999185744:0.34180254410025845";
const REPLAY_14: &str = "weave-ag-replay v1 mode=lifu seed=14 start=2026-03-31T22:20:11.922Z field=115.25844371524083,34.2127796176939,210.36632809745197 seeing=2.2653701311176486 pointing_error=18.08414342629263,-3.8634330295615222 rotation_error=0.2394805553737604 drift=34.992354694727304,10.645945936023443 rotator_drift=-0.023873443213290838 wind=10.36794605982306 transparency=0.0431412938361273 weather=1.1143055974618932,778.5832095676612,0.6737310586063496 guide_mag=16.629898023883758 exposures=1,60 baseline=false dither=0 fibres=8 wtl=false clouds=0:0.0431412938361273,89.15113229698277:0.0431412938361273,209.15113229698278:0.9224091739312474,809.1511322969827:1,1409.1511322969827:0.9261882828877578,2009.1511322969827:0.7108222772634077,2609.1511322969827:0.39434669374094655,3209.1511322969827:1,3809.1511322969827:0.9270492263206335,4409.151132296983:0.9976178962093523,5009.151132296983:0.7320079695344448,5609.151132296983:1,6209.151132296983:0.9356216593241011,6809.151132296983:0.7585807713116591,7409.151132296983:0.893625699077689,8009.151132296983:0.6095448395325227,8609.151132296982:1,9209.151132296982:0.9042721083370794,9809.151132296982:1,10409.151132296982:1,11009.151132296982:0.5929947190616063,11609.151132296982:1,12209.151132296982:0.8349531977995615,12809.151132296982:1,13409.151132296982:0.9845135407121411,14009.151132296982:0.8137999149721075";
const REPLAY_39: &str = "weave-ag-replay v1 mode=lifu seed=39 start=2026-04-21T22:19:34.868Z field=204.31933719658798,50.33302559915947,22.764480016601798 seeing=0.7289235604529934 pointing_error=-4.6443865393422445,-17.414784946264145 rotation_error=-0.17837101992128118 drift=-2.5745272416820213,39.363661048394235 rotator_drift=0.017967274677040554 wind=1.5246687285999192 transparency=0.009990892599658421 weather=1.4978325671817017,776.9751892189595,0.5745459242700945 guide_mag=19.342524497051485 exposures=1,60 baseline=false dither=0 fibres=8 wtl=false clouds=0:0.009990892599658421,857.158605920391:0.009990892599658421,977.158605920391:0.2276043367121115,1577.158605920391:0.21040650984795536,2177.158605920391:0.22884840412083898,2777.158605920391:0.13186555690828672,3377.158605920391:0.2773658110481701,3977.158605920391:0.18067867189749806,4577.158605920391:0.36852293518953855,5177.158605920391:0.30435984254141685,5777.158605920391:0.2513139421342373,6377.158605920391:0.17492200777316808,6977.158605920391:0.28601553286569875,7577.158605920391:0.20042438997369044,8177.158605920391:0.20060504017839048,8777.158605920391:0.22797511321833647,9377.158605920391:0.22814655037221804,9977.158605920391:0.1900721334909779,10577.158605920391:0.3031814303309295,11177.158605920391:0.17670197974393564,11777.158605920391:0.19815341396697073,12377.158605920391:0.19559814172898848,12977.158605920391:0.32718246504606835,13577.158605920391:0.31993477761527217,14177.158605920391:0.2346978137101788";
const REPLAY_MOS_48: &str = "weave-ag-replay v1 mode=mos seed=48 start=2026-04-14T02:29:09.849Z field=210.55263833305048,36.84953528696613,104.0114520492893 seeing=0.5216269501844059 pointing_error=1.5778502784500872,1.6960175047009043 rotation_error=-0.0077154630374751156 drift=8.549779537840886,-2.260867485699002 rotator_drift=-0.015150842526131615 wind=3.7332623428091143 transparency=1 weather=3.102890284179902,770.3151645859597,0.7686925333120975 guide_mag=16.48824279320089 exposures=3,1020 baseline=false dither=0 fibres=8 wtl=false fibre_errors=1:0.011337211745046226:0.051447059745081784,2:0.024673955806603504:-0.16759599301169847,3:0.09630223363578579:-0.0774754292135344,4:-0.1652966544595268:-0.0832168311547537,5:-0.061077446361317504:0.04816181044321223,6:-0.009779877418339553:0.09916618740359322,7:-0.13663267512988772:0.07499851003223967,8:-0.04220457346502654:0.02669228411584786";
const REPLAY_MOS_137: &str = "weave-ag-replay v1 mode=mos seed=137 start=2026-03-09T00:19:46.895Z field=164.87001135474281,36.29269362100828,94.43076192054787 seeing=0.9238226618230599 pointing_error=-0.6567330172638217,-0.44989388935695623 rotation_error=-0.013783700511182028 drift=2.578974047830477,6.859176511217849 rotator_drift=-0.04836659350447423 wind=7.215808089549242 transparency=1 weather=1.4007504740783572,774.2516722759594,0.7730568960111874 guide_mag=17.975414585464524 exposures=3,1020 baseline=false dither=0 fibres=8 wtl=false fibre_errors=1:-0.025479039844540807:0.03189090281365208,2:-0.16781546923136847:0.09008920097533661,3:-0.061990739512843285:-0.17394804134137556,4:0.0825169292591366:0.12573922726657327,5:-0.0045418381282863384:-0.1121552488910672,6:-0.06279024255761616:0.04781102872487186,7:0.09073343129640024:-0.1317885933579754,8:0.07912909682765845:-0.02039486597429656";
