//! A whole simulated night, as issue 15's acceptance asks: `weave-ag serve` with a real Redis
//! noticeboard (Debian's redis-server) and `--out`, driven by `weave-ag sequencer` through the
//! shipped `examples/NIGHT.toml` (a focus run, a calibration, ten OBs in both modes with
//! dithers, a WTL plate and a non-sidereal target). Every step must succeed, and every OB's
//! telemetry must be the same row for row on disk, in the Redis stream (read with redis-cli,
//! an independent client) and in `weave-ag report`.

mod common;
use common::*;

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::process::Stdio;
use std::time::{Duration, Instant};

use ag_testkit::Redis;

type Row = BTreeMap<String, String>;

/// The rows of a telemetry CSV as column -> cell text.
fn csv_rows(path: &std::path::Path) -> Vec<Row> {
    let mut r = csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let head: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    r.records().map(|rec| head.iter().cloned().zip(rec.unwrap().iter().map(String::from)).collect()).collect()
}

#[test]
fn a_sequencer_night_of_ten_obs_with_redis_keeps_every_row_equal_on_disk_in_the_stream_and_in_the_report() {
    let redis = Redis::start("night");
    let dir = tmpdir("night");
    let out = dir.join("out");
    let mut serve = bin()
        .args(["serve", "--listen", "127.0.0.1:0", "--speed", "max", "--seed", "4"])
        .args(["--start", "2026-03-10T21:00:00Z", "--redis", &redis.url(), "--out"])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(serve.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let server = line.trim().strip_prefix("listening on ").unwrap_or_else(|| panic!("{line:?}")).to_string();
    let queue = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/NIGHT.toml");
    let report = dir.join("steps.json");
    let seq = bin()
        .args(["sequencer", "--server", &server, "--queue"])
        .arg(&queue)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&seq.stdout).to_string();
    let pid = serve.id().to_string();
    assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = serve.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "serve did not end after SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "serve exits 0 on SIGTERM");
    assert!(seq.status.success(), "every step done:\n{text}\n{}", String::from_utf8_lossy(&seq.stderr));
    assert!(text.contains("12 of 12 steps done"), "{text}");
    let steps: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let obs: Vec<u64> = steps.as_array().unwrap().iter().filter_map(|s| s["ob_id"].as_u64()).collect();
    assert_eq!(obs.len(), 10);
    // Dithers seen by the sequencer: OBs 101, 103 (two) and 109 each settled again after theirs.
    let dithers: u64 = steps
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|s| s["line"].as_str())
        .filter_map(|l| l.split(", ").find_map(|p| p.strip_suffix(" dithers")?.parse::<u64>().ok()))
        .sum();
    assert_eq!(dithers, 4, "{text}");

    // The stream, read by redis-cli, against each OB's telemetry.csv: the same rows, the same
    // cells, in the same order, nothing lost or doubled.
    let stream: Vec<Row> =
        redis.stream("weave:ag:telemetry").into_iter().map(|(_, fields)| fields.into_iter().collect()).collect();
    let mut on_disk = 0;
    let mut files = Vec::new();
    for id in &obs {
        let path = out.join(format!("ob_{id}")).join("telemetry.csv");
        let rows = csv_rows(&path);
        let mine: Vec<&Row> = stream.iter().filter(|r| r["ob_id"] == id.to_string()).collect();
        assert_eq!(rows.len(), mine.len(), "OB {id}: rows on disk and in the stream");
        assert!(rows.len() >= 20, "OB {id}: {} rows", rows.len());
        for (k, (a, b)) in rows.iter().zip(&mine).enumerate() {
            assert_eq!(&a, b, "OB {id}, row {k}: disk and stream differ");
        }
        on_disk += rows.len();
        files.push(path);
    }
    assert_eq!(on_disk, stream.len(), "the stream holds the night's rows and no others");

    // The report of those files: per OB, the guiding frames and rms the stream's rows give.
    let rdir = dir.join("report");
    let mut args: Vec<String> = vec!["report".into()];
    args.extend(files.iter().map(|p| p.display().to_string()));
    args.extend(["--out".into(), rdir.display().to_string()]);
    let o = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rdir.join("report.json")).unwrap()).unwrap();
    let reported = rep["obs"].as_array().unwrap();
    assert_eq!(reported.len(), 10);
    for ob in reported {
        let id = ob["ob_id"].as_u64().unwrap().to_string();
        let guided: Vec<(f64, f64)> = stream
            .iter()
            .filter(|r| r["ob_id"] == id && r["phase"] == "guiding")
            .filter_map(|r| Some((r["dx_arcsec"].parse::<f64>().ok()?, r["dy_arcsec"].parse::<f64>().ok()?)))
            .collect();
        assert_eq!(ob["n_frames"].as_u64().unwrap() as usize, guided.len(), "OB {id}");
        let rms_x = (guided.iter().map(|g| g.0 * g.0).sum::<f64>() / guided.len() as f64).sqrt();
        let got = ob["rms_x_arcsec"].as_f64().unwrap();
        // The same six-decimal cells summed in another order: equal to rounding.
        assert!((got - rms_x).abs() < 1e-9, "OB {id}: report rms_x {got}, stream {rms_x}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
