//! `weave-ag report INPUT... --out DIR`: the paper's per-OB statistics from telemetry CSV files
//! (equations 6-10), their summary per mode (the paper's Table 2 rebuilt from the data, beside
//! the paper's own numbers; one column per input and mode), the correlations of the rms with the
//! conditions (Fig. 13), the flux-loss estimate of section 6.2, the figures and an HTML page.
//! Files that cannot be read are reported by name and skipped; the rest is analysed.

use std::path::{Path, PathBuf};

use ag_report::table2::{paper_table, summaries, Table2};
use ag_report::telemetry::{ob_stats, read_csv, Row};
use anyhow::{bail, Context, Result};
use serde_json::{json, Value};

use crate::output::AtomicFile;

fn num(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else {
        Value::Null
    }
}

/// Table 2 columns by mode, as report.json carries them.
fn by_mode(columns: Vec<(&'static str, Table2)>) -> Result<serde_json::Map<String, Value>> {
    columns.into_iter().map(|(m, t)| Ok((m.to_string(), serde_json::to_value(t)?))).collect()
}

/// A short name for an input: its directory for `.../NAME/telemetry.csv`, else its file stem.
fn label_of(p: &Path) -> String {
    let stem = p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    match p.parent().and_then(|d| d.file_name()) {
        Some(d) if stem == "telemetry" => d.to_string_lossy().to_string(),
        _ => stem,
    }
}

/// Run it: write the report and print its summary.
pub fn run(inputs: &[PathBuf], out: &Path) -> Result<()> {
    let report = write_report(inputs, out)?;
    crate::output::print_line(&serde_json::to_string_pretty(
        &json!({"summary": report["summary"], "summary_by_input": report["summary_by_input"], "skipped": report["skipped"]}),
    )?)
}

/// Write DIR/report.json, the figures and index.html; returns report.json's content.
pub fn write_report(inputs: &[PathBuf], out: &Path) -> Result<Value> {
    let mut rows: Vec<Row> = Vec::new();
    let mut skipped = Vec::new();
    let mut read = Vec::new();
    for (k, p) in inputs.iter().enumerate() {
        match read_csv(p, k) {
            Ok((mut r, warnings)) => {
                for w in &warnings {
                    eprintln!("weave-ag: warning: {w}");
                }
                rows.append(&mut r);
                read.push(k);
            }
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
    let obs: Vec<Value> = stats
        .iter()
        .map(|s| {
            json!({
                "ob_id": s.ob_id, "input": s.source, "mode": s.mode, "n_frames": s.n_frames,
                "rms_x_arcsec": num(s.rms_x_arcsec), "rms_y_arcsec": num(s.rms_y_arcsec),
                "rms_xy_arcsec": num(s.rms_xy_arcsec), "rms_rot_mdeg": num(s.rms_rot_mdeg),
                "cumulative_x_arcsec": s.cumulative.0, "cumulative_y_arcsec": s.cumulative.1,
                "cumulative_rot_mdeg": s.cumulative.2,
                "cumulative_sent_x_arcsec": s.cumulative_sent.0, "cumulative_sent_y_arcsec": s.cumulative_sent.1,
                "cumulative_sent_rot_mdeg": s.cumulative_sent.2,
                "guided": s.guided,
                "acquisition_frames": s.acquisition.0, "acquisition_duration_s": num(s.acquisition.1),
                "acquisition_error_arcsec": num(s.final_acquisition.0.hypot(s.final_acquisition.1)),
                "acquisition_rotation_mdeg": num(s.final_acquisition.2),
                "cadence_s": num(s.cadence_s),
                "seeing_arcsec": num(s.seeing_arcsec), "wind_m_s": num(s.wind_m_s),
                "zd_deg": num(s.zd_deg), "rotator_deg": num(s.rotator_deg),
                "true_rms_xy_arcsec": num(s.true_rms_xy_arcsec),
                "psd": {"frequency_hz": s.psd.0, "x": s.psd.1, "y": s.psd.2,
                        "units": "arcsec^2/Hz, one-sided; its integral over frequency is the mean square"},
            })
        })
        .collect();
    let summary = by_mode(summaries(&stats, None))?;
    let by_input: Vec<Value> = read
        .iter()
        .map(|&k| -> Result<Value> {
            Ok(json!({"input": inputs[k].display().to_string(), "label": label_of(&inputs[k]),
                      "summary": by_mode(summaries(&stats, Some(k)))?}))
        })
        .collect::<Result<_>>()?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let report = json!({
        "summary": summary,
        "summary_by_input": by_input,
        "paper": by_mode(paper_table())?,
        "obs": obs,
        "skipped": skipped,
        "inputs": inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
    });
    let mut f = AtomicFile::create(&out.join("report.json"))?;
    serde_json::to_writer_pretty(&mut *f.writer(), &report)?;
    f.commit()?;
    // The figures and the page.
    let mut imgs = vec![("rms_boxes.png".to_string(), "Fig. 9: rms per OB".to_string())];
    figures::boxes(&out.join("rms_boxes.png"), &stats)?;
    let labels: Vec<String> = inputs.iter().map(|p| label_of(p)).collect();
    figures::conditions(&out.join("rms_conditions.png"), &stats, &labels)?;
    imgs.push(("rms_conditions.png".into(), "Fig. 13: rms against the conditions".into()));
    for mode in ["LIFU", "MOS"] {
        if stats.iter().any(|s| s.mode.as_str() == mode && s.n_frames > 0) {
            let m = mode.to_ascii_lowercase();
            figures::ensemble(&out.join(format!("{m}_ensemble.png")), &rows, mode)?;
            figures::psds(&out.join(format!("{m}_psd.png")), &stats, mode)?;
            figures::cumulative(&out.join(format!("{m}_cumulative.png")), &rows, mode)?;
            imgs.extend([
                (format!("{m}_ensemble.png"), format!("Fig. 8: {mode} residuals against time")),
                (format!("{m}_psd.png"), format!("Fig. 10: {mode} power spectra")),
                (format!("{m}_cumulative.png"), format!("Fig. 11: {mode} cumulative corrections")),
            ]);
        }
    }
    let mut f = AtomicFile::create(&out.join("index.html"))?;
    std::io::Write::write_all(f.writer(), html(&report, &imgs).as_bytes())?;
    f.commit()?;
    Ok(report)
}

/// Table 2 as HTML: one row per metric, the paper's columns, then one per input and mode.
fn table2(report: &Value) -> String {
    let fmt = |v: &Value, digits: usize, pct: bool| -> String {
        match v {
            Value::Null => "n/a".into(),
            Value::String(s) => s.clone(),
            v => v.as_f64().map_or("n/a".into(), |x| {
                if pct {
                    format!("{:.0} %", 100.0 * x)
                } else {
                    format!("{x:.digits$}")
                }
            }),
        }
    };
    let pair = |s: &Value, a: &str, b: &str, d: usize| format!("{} ({})", fmt(&s[a], d, false), fmt(&s[b], d, false));
    type Cell<'a> = Box<dyn Fn(&Value) -> String + 'a>;
    let rows: Vec<(&str, Cell)> = vec![
        ("OBs", Box::new(|s: &Value| fmt(&s["n_obs"], 0, false))),
        ("Acquisition success (reached guiding)", Box::new(|s: &Value| fmt(&s["success_rate"], 0, true))),
        (
            "Acquisition duration, median (90th) s",
            Box::new(move |s: &Value| pair(s, "acquisition_duration_median_s", "acquisition_duration_p90_s", 0)),
        ),
        (
            "Iterations, median (90th)",
            Box::new(move |s: &Value| pair(s, "acquisition_frames_median", "acquisition_frames_p90", 0)),
        ),
        (
            "Translational error at hand-over, median (90th) arcsec",
            Box::new(move |s: &Value| pair(s, "acquisition_error_median_arcsec", "acquisition_error_p90_arcsec", 2)),
        ),
        (
            "Rotation error at hand-over, median (90th) mdeg",
            Box::new(move |s: &Value| pair(s, "acquisition_rotation_median_mdeg", "acquisition_rotation_p90_mdeg", 2)),
        ),
        ("Guiding cadence, median s", Box::new(|s: &Value| fmt(&s["cadence_median_s"], 1, false))),
        (
            "Guiding rms xy (AG-measured), median (90th) arcsec",
            Box::new(move |s: &Value| pair(s, "rms_xy_median_arcsec", "rms_xy_p90_arcsec", 3)),
        ),
        (
            "Guiding rms rotation, median (90th) mdeg",
            Box::new(move |s: &Value| pair(s, "rms_rot_median_mdeg", "rms_rot_p90_mdeg", 2)),
        ),
        ("Requirement (0.3 arcsec rms) met", Box::new(|s: &Value| fmt(&s["fraction_rms_xy_below_0.3"], 0, true))),
        (
            "True rms xy (simulator), median (90th) arcsec",
            Box::new(move |s: &Value| pair(s, "true_rms_xy_median_arcsec", "true_rms_xy_p90_arcsec", 3)),
        ),
        ("True rms below 0.3 arcsec", Box::new(|s: &Value| fmt(&s["fraction_true_rms_xy_below_0.3"], 0, true))),
        (
            "R^2 rms vs seeing / wind / ZD / rotator",
            Box::new(|s: &Value| {
                format!(
                    "{} / {} / {} / {}",
                    fmt(&s["r2_rms_xy_vs_seeing"], 2, false),
                    fmt(&s["r2_rms_xy_vs_wind"], 2, false),
                    fmt(&s["r2_rms_xy_vs_zd"], 2, false),
                    fmt(&s["r2_rms_xy_vs_rotator"], 2, false)
                )
            }),
        ),
        (
            "Flux in a 1.3-arcsec fibre: centred / median / 90th offset",
            Box::new(|s: &Value| {
                let f = &s["flux_loss"];
                if f.is_null() {
                    "n/a".into()
                } else {
                    format!(
                        "{} / {} / {}",
                        fmt(&f["centred"], 3, false),
                        fmt(&f["median"], 3, false),
                        fmt(&f["p90"], 3, false)
                    )
                }
            }),
        ),
    ];
    let mut cols: Vec<(String, Value)> = Vec::new();
    for mode in ["LIFU", "MOS"] {
        cols.push((format!("paper {mode}"), report["paper"][mode].clone()));
    }
    for inp in report["summary_by_input"].as_array().into_iter().flatten() {
        for mode in ["LIFU", "MOS"] {
            if let Some(s) = inp["summary"].get(mode) {
                cols.push((format!("{} {mode}", inp["label"].as_str().unwrap_or("?")), s.clone()));
            }
        }
    }
    let esc = |t: &str| t.replace('&', "&amp;").replace('<', "&lt;");
    let mut h = String::from("<table border=\"1\" cellpadding=\"4\"><tr><th>metric</th>");
    for (name, _) in &cols {
        h += &format!("<th>{}</th>", esc(name));
    }
    h += "</tr>";
    for (name, f) in &rows {
        h += &format!("<tr><td>{}</td>", esc(name));
        for (_, s) in &cols {
            h += &format!("<td>{}</td>", esc(&f(s)));
        }
        h += "</tr>";
    }
    h + "</table>"
}

fn html(report: &Value, imgs: &[(String, String)]) -> String {
    format!(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>weave-ag report</title></head><body>\
         <h1>AG performance</h1><h2>Table 2, rebuilt from the telemetry</h2>{}\
         <p>Paper: on-sky 2024-2025 (its Table 2; the MOS acquisition without FPI). Acquisition figures are over \
         the OBs that reached guiding; the hand-over errors are the AG's own last acquisition measurement. \
         Rows marked simulator exist only for simulated telemetry. Flux fractions follow section 6.2 with the \
         median rms as the Rayleigh sigma.</p>{}\
         <p><a href=\"report.json\">report.json</a> has every number; skipped inputs: {}</p></body></html>",
        table2(report),
        imgs.iter().map(|(i, c)| format!("<h3>{c}</h3><p><img src=\"{i}\"></p>")).collect::<String>(),
        report["skipped"].as_array().map_or(0, |v| v.len())
    )
}

/// The figures of the report (PNG) and index.html.
pub mod figures {
    use std::path::Path;

    use ag_report::telemetry::{ObStats, Row};
    use anyhow::Result;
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

    /// Series per OB: (time since the first guiding frame s, dx, dy) of the guiding phase.
    fn series(rows: &[Row], mode: &str) -> Vec<Vec<(f64, f64, f64)>> {
        let mut by: std::collections::BTreeMap<(usize, u64), Vec<&Row>> = Default::default();
        for r in rows
            .iter()
            .filter(|r| r.mode.as_str() == mode && r.phase == ag_telemetry::Phase::Guiding && r.dx.is_finite())
        {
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
        let tmp = crate::output::TempPath::for_png(path)?;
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
            let lines = [
                (0usize, BLUE.mix(0.5), Some("2 sigma (2.3 / 97.7 %)")),
                (1, RED.mix(0.8), Some("1 sigma (15.9 / 84.1 %)")),
                (2, RED.mix(1.0), Some("median")),
                (3, RED.mix(0.8), None),
                (4, BLUE.mix(0.5), None),
            ];
            for (k, colour, label) in lines {
                let series =
                    c.draw_series(LineSeries::new(env.iter().map(|e| (e.0, e.1[k])), colour.stroke_width(2)))?;
                if let Some(l) = label {
                    series
                        .label(l)
                        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
                }
            }
            c.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
            root.present()?;
        }
        tmp.persist()
    }

    /// Fig. 9: box plots of the per-OB rms (x, y, xy) per mode.
    pub fn boxes(path: &Path, stats: &[ObStats]) -> Result<()> {
        init_fonts();
        let tmp = crate::output::TempPath::for_png(path)?;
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
                        .filter(|s| s.mode.as_str() == mode)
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
            c.draw_series(LineSeries::new([(0.0, 0.3), (7.0, 0.3)], BLUE.mix(0.5)))?
                .label("0.3 arcsec requirement")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE.mix(0.5)));
            c.draw_series([Rectangle::new([(0.0, 0.0), (0.0, 0.0)], BLACK.stroke_width(2))])?
                .label("LIFU")
                .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], BLACK.stroke_width(2)));
            c.draw_series([Rectangle::new([(0.0, 0.0), (0.0, 0.0)], RED.stroke_width(2))])?
                .label("MOS")
                .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], RED.stroke_width(2)));
            c.configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()?;
            root.present()?;
        }
        tmp.persist()
    }

    /// Fig. 10: PSD of x against period, median and 16/84 % envelopes over the OBs of a mode.
    pub fn psds(path: &Path, stats: &[ObStats], mode: &str) -> Result<()> {
        init_fonts();
        let m: Vec<&ObStats> = stats.iter().filter(|s| s.mode.as_str() == mode && s.psd.1.len() > 2).collect();
        let tmp = crate::output::TempPath::for_png(path)?;
        {
            let root = BitMapBackend::new(&tmp, (900, 500)).into_drawing_area();
            root.fill(&WHITE)?;
            let mut c = ChartBuilder::on(&root)
                .caption(format!("{mode}: PSD of x against period ({} OBs)", m.len()), (FONT_FAMILY, 18))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d((20.0f64..5000.0).log_scale(), (1e-5f64..1e3).log_scale())?;
            c.configure_mesh()
                .x_desc("period (s)")
                .y_desc("PSD (arcsec^2/Hz, one-sided)")
                .label_style((FONT_FAMILY, 13))
                .draw()?;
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
            for (k, colour, label) in [
                (0usize, BLUE.mix(0.6), Some("16 / 84 % of the OBs")),
                (1, RED.mix(1.0), Some("median")),
                (2, BLUE.mix(0.6), None),
            ] {
                let series = c.draw_series(LineSeries::new(
                    env.iter().filter(|e| e.1[k] > 0.0).map(|e| (e.0, e.1[k].clamp(1e-5, 1e3))),
                    colour.stroke_width(2),
                ))?;
                if let Some(l) = label {
                    series
                        .label(l)
                        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
                }
            }
            c.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
            root.present()?;
        }
        tmp.persist()
    }

    /// Fig. 13: the rms of each OB against its seeing, wind, zenith distance and rotator angle,
    /// one colour per input and mode (`labels[source]`), each with the R^2 of a straight line
    /// in the legend.
    pub fn conditions(path: &Path, stats: &[ObStats], labels: &[String]) -> Result<()> {
        init_fonts();
        let tmp = crate::output::TempPath::for_png(path)?;
        {
            let root = BitMapBackend::new(&tmp, (1100, 850)).into_drawing_area();
            root.fill(&WHITE)?;
            let ymax = stats.iter().map(|s| s.rms_xy_arcsec).filter(|v| v.is_finite()).fold(0.3, f64::max) * 1.1;
            // The series: (input, mode) pairs that have guided OBs.
            let mut series: Vec<(usize, &str)> = Vec::new();
            for s in stats.iter().filter(|s| s.guided) {
                if !series.contains(&(s.source, s.mode.as_str())) {
                    series.push((s.source, s.mode.as_str()));
                }
            }
            series.sort();
            type Get = fn(&ObStats) -> f64;
            let panels: [(&str, Get, (f64, f64)); 4] = [
                ("seeing (arcsec)", |s| s.seeing_arcsec, (0.0, 5.0)),
                ("wind (m/s)", |s| s.wind_m_s, (0.0, 20.0)),
                ("zenith distance (deg)", |s| s.zd_deg, (0.0, 70.0)),
                ("rotator angle (deg)", |s| s.rotator_deg, (-360.0, 360.0)),
            ];
            for (area, (name, get, range)) in root.split_evenly((2, 2)).iter().zip(panels) {
                let pts = |(source, mode): (usize, &str)| -> Vec<(f64, f64)> {
                    stats
                        .iter()
                        .filter(|s| s.source == source && s.mode.as_str() == mode && s.guided)
                        .map(|s| (get(s), s.rms_xy_arcsec))
                        .filter(|p| p.0.is_finite() && p.1.is_finite())
                        .collect()
                };
                let all: Vec<(f64, f64)> = series.iter().flat_map(|&k| pts(k)).collect();
                // The axis spans the data (within the physical range), with a margin.
                let (lo, hi) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| (a.0.min(p.0), a.1.max(p.0)));
                let (lo, hi) = if lo.is_finite() { (lo.max(range.0), hi.min(range.1)) } else { range };
                let pad = ((hi - lo) * 0.05).max(0.5);
                let mut c = ChartBuilder::on(area)
                    .caption(format!("rms vs {name}"), (FONT_FAMILY, 15))
                    .margin(8)
                    .x_label_area_size(35)
                    .y_label_area_size(50)
                    .build_cartesian_2d((lo - pad)..(hi + pad), 0.0..ymax)?;
                c.configure_mesh().x_desc(name).y_desc("rms xy (arcsec)").label_style((FONT_FAMILY, 12)).draw()?;
                for (k, &key) in series.iter().enumerate() {
                    let colour = Palette99::pick(k).mix(0.65);
                    let p = pts(key);
                    let r2 = ag_report::telemetry::r_squared(&p);
                    let label = format!(
                        "{} {}: R^2 {}",
                        labels.get(key.0).map(String::as_str).unwrap_or("?"),
                        key.1,
                        if r2.is_finite() { format!("{r2:.2}") } else { "n/a".into() }
                    );
                    c.draw_series(p.into_iter().map(|q| Circle::new(q, 3, colour.filled())))?
                        .label(label)
                        .legend(move |(x, y)| Circle::new((x + 5, y), 4, colour.filled()));
                }
                c.draw_series(LineSeries::new([(lo - pad, 0.3), (hi + pad, 0.3)], BLUE.mix(0.5)))?;
                c.configure_series_labels()
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK.mix(0.3))
                    .label_font((FONT_FAMILY, 11))
                    .position(SeriesLabelPosition::UpperRight)
                    .draw()?;
            }
            root.present()?;
        }
        tmp.persist()
    }

    /// Fig. 11: cumulative x corrections (equation 8) against time for every OB of a mode.
    pub fn cumulative(path: &Path, rows: &[Row], mode: &str) -> Result<()> {
        init_fonts();
        // Per OB: (t, sum of the corrections sent, sum of the measured offsets), x only.
        let mut by: std::collections::BTreeMap<(usize, u64), Vec<&Row>> = Default::default();
        for r in rows
            .iter()
            .filter(|r| r.mode.as_str() == mode && r.phase == ag_telemetry::Phase::Guiding && r.dx.is_finite())
        {
            by.entry((r.source, r.ob_id)).or_default().push(r);
        }
        let cums: Vec<Vec<(f64, f64, f64)>> = by
            .into_values()
            .map(|mut v| {
                v.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
                let t0 = v[0].t_s;
                let (mut sent, mut measured) = (0.0, 0.0);
                v.iter()
                    .map(|r| {
                        sent += if r.sent_dx.is_finite() { r.sent_dx } else { 0.0 };
                        measured += r.dx;
                        (r.t_s - t0, sent, measured)
                    })
                    .collect()
            })
            .collect();
        let tmax = cums.iter().flat_map(|v| v.last().map(|p| p.0)).fold(120.0, f64::max);
        let ymax = cums.iter().flatten().map(|p| p.1.abs().max(p.2.abs())).fold(1.0, f64::max);
        let tmp = crate::output::TempPath::for_png(path)?;
        {
            let root = BitMapBackend::new(&tmp, (900, 500)).into_drawing_area();
            root.fill(&WHITE)?;
            let mut c = ChartBuilder::on(&root)
                .caption(format!("{mode}: cumulative x corrections per OB (eq. 8)"), (FONT_FAMILY, 18))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(0.0..tmax, -ymax..ymax)?;
            c.configure_mesh()
                .x_desc("time since guiding started (s)")
                .y_desc("cumulative x (arcsec)")
                .label_style((FONT_FAMILY, 13))
                .draw()?;
            for (k, v) in cums.iter().enumerate() {
                let colour = Palette99::pick(k).mix(0.7);
                let sent = c.draw_series(LineSeries::new(v.iter().map(|p| (p.0, p.1)), colour.stroke_width(2)))?;
                if k == 0 {
                    sent.label("sum of the corrections sent to the TCS (applied_dx; the TCS applies its 0.3 gain)")
                        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(2)));
                }
                let measured =
                    c.draw_series(DashedLineSeries::new(v.iter().map(|p| (p.0, p.2)), 4, 4, colour.into()))?;
                if k == 0 {
                    measured
                        .label("sum of the measured offsets dx (the paper's X_n; equal to the above for the baseline)")
                        .legend(|(x, y)| PathElement::new([(x, y), (x + 6, y)], BLACK));
                }
            }
            c.configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()?;
            root.present()?;
        }
        tmp.persist()
    }
}
