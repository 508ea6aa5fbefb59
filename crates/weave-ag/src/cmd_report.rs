//! `weave-ag report INPUT... --out DIR`: the paper's per-OB statistics from telemetry CSV files
//! (equations 6-10) and their summary per mode, as DIR/report.json. Files that cannot be read
//! are reported by name and skipped; the rest is analysed. (Plots and the HTML page: to come.)

use std::path::{Path, PathBuf};

use ag_report::telemetry::{ob_stats, read_csv, Row};
use anyhow::{bail, Context, Result};
use serde_json::json;

use crate::output::AtomicFile;

fn quantile(v: &[f64], q: f64) -> serde_json::Value {
    let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return serde_json::Value::Null;
    }
    v.sort_by(f64::total_cmp);
    let pos = q * (v.len() - 1) as f64;
    let (i, f) = (pos.floor() as usize, pos - pos.floor());
    json!(v[i] + (v[(i + 1).min(v.len() - 1)] - v[i]) * f)
}

fn num(v: f64) -> serde_json::Value {
    if v.is_finite() {
        json!(v)
    } else {
        serde_json::Value::Null
    }
}

/// Run it: write the report and print its summary.
pub fn run(inputs: &[PathBuf], out: &Path) -> Result<()> {
    let report = write_report(inputs, out)?;
    crate::output::print_line(&serde_json::to_string_pretty(
        &json!({"summary": report["summary"], "skipped": report["skipped"]}),
    )?)
}

/// Write DIR/report.json, the figures and index.html; returns report.json's content.
pub fn write_report(inputs: &[PathBuf], out: &Path) -> Result<serde_json::Value> {
    let mut rows: Vec<Row> = Vec::new();
    let mut skipped = Vec::new();
    for (k, p) in inputs.iter().enumerate() {
        match read_csv(p, k) {
            Ok(mut r) => rows.append(&mut r),
            Err(e) => {
                eprintln!("weave-ag: warning: skipping {e}");
                skipped.push(e);
            }
        }
    }
    if rows.is_empty() {
        bail!("no telemetry to analyse ({} file(s) skipped)", skipped.len());
    }
    let stats = ob_stats(&rows);
    let obs: Vec<serde_json::Value> = stats
        .iter()
        .map(|s| {
            json!({
                "ob_id": s.ob_id, "input": s.source, "mode": s.mode, "n_frames": s.n_frames,
                "rms_x_arcsec": num(s.rms_x_arcsec), "rms_y_arcsec": num(s.rms_y_arcsec),
                "rms_xy_arcsec": num(s.rms_xy_arcsec), "rms_rot_mdeg": num(s.rms_rot_mdeg),
                "cumulative_x_arcsec": s.cumulative.0, "cumulative_y_arcsec": s.cumulative.1,
                "cumulative_rot_mdeg": s.cumulative.2,
                "acquisition_frames": s.acquisition.0, "acquisition_duration_s": num(s.acquisition.1),
                "seeing_arcsec": num(s.seeing_arcsec),
                "psd": {"frequency_hz": s.psd.0, "x": s.psd.1, "y": s.psd.2},
            })
        })
        .collect();
    let mut summary = serde_json::Map::new();
    for mode in ["LIFU", "MOS"] {
        let m: Vec<_> = stats.iter().filter(|s| s.mode == mode).collect();
        if m.is_empty() {
            continue;
        }
        let xy: Vec<f64> = m.iter().map(|s| s.rms_xy_arcsec).collect();
        let fin: Vec<f64> = xy.iter().copied().filter(|v| v.is_finite()).collect();
        summary.insert(
            mode.to_string(),
            json!({
                "n_obs": m.len(),
                "rms_xy_median_arcsec": quantile(&xy, 0.5),
                "rms_xy_p90_arcsec": quantile(&xy, 0.9),
                "fraction_rms_xy_below_0.3": if fin.is_empty() { serde_json::Value::Null } else { json!(fin.iter().filter(|v| **v <= 0.3).count() as f64 / fin.len() as f64) },
                "acquisition_frames_median": quantile(&m.iter().map(|s| s.acquisition.0 as f64).collect::<Vec<_>>(), 0.5),
                "acquisition_frames_p90": quantile(&m.iter().map(|s| s.acquisition.0 as f64).collect::<Vec<_>>(), 0.9),
                "acquisition_duration_median_s": quantile(&m.iter().map(|s| s.acquisition.1).collect::<Vec<_>>(), 0.5),
                "r2_rms_xy_vs_seeing": num(ag_report::telemetry::r_squared(&m.iter().map(|s| (s.seeing_arcsec, s.rms_xy_arcsec)).collect::<Vec<_>>())),
            }),
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let report = json!({"summary": summary, "obs": obs, "skipped": skipped, "inputs": inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>()});
    let mut f = AtomicFile::create(&out.join("report.json"))?;
    serde_json::to_writer_pretty(&mut *f.writer(), &report)?;
    f.commit()?;
    // The figures and the page.
    let mut imgs = vec!["rms_boxes.png".to_string()];
    figures::boxes(&out.join("rms_boxes.png"), &stats)?;
    for mode in ["LIFU", "MOS"] {
        if stats.iter().any(|s| s.mode == mode && s.n_frames > 0) {
            let m = mode.to_ascii_lowercase();
            figures::ensemble(&out.join(format!("{m}_ensemble.png")), &rows, mode)?;
            figures::psds(&out.join(format!("{m}_psd.png")), &stats, mode)?;
            figures::cumulative(&out.join(format!("{m}_cumulative.png")), &rows, mode)?;
            imgs.extend([format!("{m}_ensemble.png"), format!("{m}_psd.png"), format!("{m}_cumulative.png")]);
        }
    }
    let table: String = summary
        .iter()
        .map(|(mode, v)| {
            format!(
                "<tr><td>{mode}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                v["n_obs"],
                v["acquisition_frames_median"],
                v["acquisition_frames_p90"],
                v["acquisition_duration_median_s"],
                v["rms_xy_median_arcsec"],
                v["fraction_rms_xy_below_0.3"]
            )
        })
        .collect();
    let mut f = AtomicFile::create(&out.join("index.html"))?;
    std::io::Write::write_all(
        f.writer(),
        format!(
            "<!doctype html><html><head><meta charset=\"utf-8\"><title>weave-ag report</title></head><body>\
             <h1>AG performance</h1><table border=\"1\"><tr><th>mode</th><th>OBs</th><th>acq. frames median</th>\
             <th>acq. frames 90th</th><th>acq. span median (s)</th><th>rms xy median (arcsec)</th><th>rms xy &le; 0.3</th></tr>{table}</table>\
             {}<p><a href=\"report.json\">report.json</a>; skipped: {}</p></body></html>",
            imgs.iter().map(|i| format!("<p><img src=\"{i}\"></p>")).collect::<String>(),
            skipped.len()
        )
        .as_bytes(),
    )?;
    f.commit()?;
    Ok(report)
}

/// The figures of the report (PNG) and index.html.
pub mod figures {
    use std::path::Path;

    use ag_report::telemetry::{ObStats, Row};
    use anyhow::{Context, Result};
    use plotters::prelude::*;

    use crate::plot::{init_fonts, FONT_FAMILY};

    fn quantiles(mut v: Vec<f64>, qs: &[f64]) -> Option<Vec<f64>> {
        v.retain(|x| x.is_finite());
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(
            qs.iter()
                .map(|q| {
                    let p = q * (v.len() - 1) as f64;
                    let (i, f) = (p.floor() as usize, p - p.floor());
                    v[i] + (v[(i + 1).min(v.len() - 1)] - v[i]) * f
                })
                .collect(),
        )
    }

    fn save(tmp: &Path, path: &Path) -> Result<()> {
        std::fs::rename(tmp, path).with_context(|| format!("writing {}", path.display()))
    }

    /// Series per OB: (time since the first guiding frame s, dx, dy) of the guiding phase.
    fn series(rows: &[Row], mode: &str) -> Vec<Vec<(f64, f64, f64)>> {
        let mut by: std::collections::BTreeMap<(usize, u64), Vec<&Row>> = Default::default();
        for r in rows.iter().filter(|r| r.mode == mode && r.phase == "guiding" && r.dx.is_finite()) {
            by.entry((r.source, r.ob_id)).or_default().push(r);
        }
        by.into_values()
            .map(|mut v| {
                v.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
                let t0 = v[0].t_s;
                v.iter().map(|r| (r.t_s - t0, r.dx, r.dy)).collect()
            })
            .collect()
    }

    /// Fig. 8: every OB's x corrections against time, alpha-blended, with the median and the 1- and
    /// 2-sigma envelopes in 120-s bins.
    pub fn ensemble(path: &Path, rows: &[Row], mode: &str) -> Result<()> {
        init_fonts();
        let s = series(rows, mode);
        let tmax = s.iter().flat_map(|v| v.last().map(|p| p.0)).fold(120.0, f64::max);
        let tmp = path.with_extension("partial.png");
        {
            let root = BitMapBackend::new(&tmp, (1000, 500)).into_drawing_area();
            root.fill(&WHITE)?;
            let mut c = ChartBuilder::on(&root)
                .caption(
                    format!("{mode}: x residuals of {} OBs (median, 1 and 2 sigma per 120 s)", s.len()),
                    (FONT_FAMILY, 18),
                )
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(0.0..tmax, -1.0..1.0)?;
            c.configure_mesh()
                .x_desc("time since guiding started (s)")
                .y_desc("dx (arcsec)")
                .label_style((FONT_FAMILY, 13))
                .draw()?;
            for v in &s {
                c.draw_series(LineSeries::new(v.iter().map(|p| (p.0, p.1.clamp(-1.0, 1.0))), BLACK.mix(0.05)))?;
            }
            let nb = (tmax / 120.0).ceil() as usize;
            let mut env: Vec<(f64, Vec<f64>)> = Vec::new();
            for b in 0..nb {
                let vals: Vec<f64> = s
                    .iter()
                    .flat_map(|v| {
                        v.iter().filter(|p| p.0 >= b as f64 * 120.0 && p.0 < (b + 1) as f64 * 120.0).map(|p| p.1)
                    })
                    .collect();
                if let Some(q) = quantiles(vals, &[0.0228, 0.1587, 0.5, 0.8413, 0.9772]) {
                    env.push(((b as f64 + 0.5) * 120.0, q));
                }
            }
            for (k, colour) in
                [(0usize, BLUE.mix(0.5)), (1, RED.mix(0.8)), (2, RED.mix(1.0)), (3, RED.mix(0.8)), (4, BLUE.mix(0.5))]
            {
                c.draw_series(LineSeries::new(env.iter().map(|e| (e.0, e.1[k])), colour.stroke_width(2)))?;
            }
            root.present()?;
        }
        save(&tmp, path)
    }

    /// Fig. 9: box plots of the per-OB rms (x, y, xy) per mode.
    pub fn boxes(path: &Path, stats: &[ObStats]) -> Result<()> {
        init_fonts();
        let tmp = path.with_extension("partial.png");
        {
            let root = BitMapBackend::new(&tmp, (800, 500)).into_drawing_area();
            root.fill(&WHITE)?;
            let ymax = stats.iter().map(|s| s.rms_xy_arcsec).filter(|v| v.is_finite()).fold(0.3, f64::max) * 1.1;
            let mut c = ChartBuilder::on(&root)
                .caption("rms per OB: boxes (quartiles), whiskers (5-95 %)", (FONT_FAMILY, 18))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(0.0..7.0, 0.0..ymax)?;
            c.configure_mesh()
                .disable_x_mesh()
                .x_labels(0)
                .y_desc("rms (arcsec)")
                .label_style((FONT_FAMILY, 13))
                .draw()?;
            let mut x = 0.5;
            for mode in ["LIFU", "MOS"] {
                for (name, get) in [("x", 0usize), ("y", 1), ("xy", 2)] {
                    let v: Vec<f64> = stats
                        .iter()
                        .filter(|s| s.mode == mode)
                        .map(|s| [s.rms_x_arcsec, s.rms_y_arcsec, s.rms_xy_arcsec][get])
                        .collect();
                    if let Some(q) = quantiles(v, &[0.05, 0.25, 0.5, 0.75, 0.95]) {
                        let colour = if mode == "LIFU" { BLACK } else { RED };
                        c.draw_series([Rectangle::new([(x - 0.3, q[1]), (x + 0.3, q[3])], colour.stroke_width(2))])?;
                        c.draw_series(LineSeries::new([(x - 0.3, q[2]), (x + 0.3, q[2])], colour.stroke_width(3)))?;
                        c.draw_series(LineSeries::new([(x, q[0]), (x, q[1])], colour))?;
                        c.draw_series(LineSeries::new([(x, q[3]), (x, q[4])], colour))?;
                        c.draw_series([Text::new(
                            format!("{mode} {name}"),
                            (x - 0.35, ymax * 0.97),
                            (FONT_FAMILY, 12),
                        )])?;
                    }
                    x += 1.0;
                }
                x += 0.5;
            }
            c.draw_series(LineSeries::new([(0.0, 0.3), (7.0, 0.3)], BLUE.mix(0.5)))?;
            root.present()?;
        }
        save(&tmp, path)
    }

    /// Fig. 10: PSD of x against period, median and 16/84 % envelopes over the OBs of a mode.
    pub fn psds(path: &Path, stats: &[ObStats], mode: &str) -> Result<()> {
        init_fonts();
        let m: Vec<&ObStats> = stats.iter().filter(|s| s.mode == mode && s.psd.1.len() > 2).collect();
        let tmp = path.with_extension("partial.png");
        {
            let root = BitMapBackend::new(&tmp, (900, 500)).into_drawing_area();
            root.fill(&WHITE)?;
            let mut c = ChartBuilder::on(&root)
                .caption(format!("{mode}: PSD of x against period (median, 16/84 %)"), (FONT_FAMILY, 18))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d((20.0f64..5000.0).log_scale(), (1e-4f64..1e3).log_scale())?;
            c.configure_mesh().x_desc("period (s)").y_desc("PSD (arcsec^2)").label_style((FONT_FAMILY, 13)).draw()?;
            // Common period bins (log-spaced).
            let edges: Vec<f64> = (0..=30).map(|k| 20.0 * 250f64.powf(k as f64 / 30.0)).collect();
            let mut env = Vec::new();
            for w in edges.windows(2) {
                let vals: Vec<f64> = m
                    .iter()
                    .flat_map(|s| {
                        s.psd
                            .0
                            .iter()
                            .zip(&s.psd.1)
                            .skip(1)
                            .filter(|(f, _)| (1.0 / **f) >= w[0] && (1.0 / **f) < w[1])
                            .map(|(_, p)| *p)
                    })
                    .collect();
                if let Some(q) = quantiles(vals, &[0.16, 0.5, 0.84]) {
                    env.push(((w[0] * w[1]).sqrt(), q));
                }
            }
            for (k, colour) in [(0usize, BLUE.mix(0.6)), (1, RED.mix(1.0)), (2, BLUE.mix(0.6))] {
                c.draw_series(LineSeries::new(
                    env.iter().filter(|e| e.1[k] > 0.0).map(|e| (e.0, e.1[k].clamp(1e-4, 1e3))),
                    colour.stroke_width(2),
                ))?;
            }
            root.present()?;
        }
        save(&tmp, path)
    }

    /// Fig. 11: cumulative x corrections (equation 8) against time for every OB of a mode.
    pub fn cumulative(path: &Path, rows: &[Row], mode: &str) -> Result<()> {
        init_fonts();
        let s = series(rows, mode);
        let cums: Vec<Vec<(f64, f64)>> = s
            .iter()
            .map(|v| {
                let mut acc = 0.0;
                v.iter()
                    .map(|p| {
                        acc += p.1;
                        (p.0, acc)
                    })
                    .collect()
            })
            .collect();
        let tmax = s.iter().flat_map(|v| v.last().map(|p| p.0)).fold(120.0, f64::max);
        let ymax = cums.iter().flatten().map(|p| p.1.abs()).fold(1.0, f64::max);
        let tmp = path.with_extension("partial.png");
        {
            let root = BitMapBackend::new(&tmp, (900, 500)).into_drawing_area();
            root.fill(&WHITE)?;
            let mut c = ChartBuilder::on(&root)
                .caption(format!("{mode}: cumulative x corrections per OB"), (FONT_FAMILY, 18))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(0.0..tmax, -ymax..ymax)?;
            c.configure_mesh()
                .x_desc("time since guiding started (s)")
                .y_desc("sum of dx (arcsec)")
                .label_style((FONT_FAMILY, 13))
                .draw()?;
            for (k, v) in cums.iter().enumerate() {
                c.draw_series(LineSeries::new(v.iter().copied(), Palette99::pick(k).mix(0.6)))?;
            }
            root.present()?;
        }
        save(&tmp, path)
    }
}
