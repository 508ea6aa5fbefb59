//! `weave-ag simulate`: a whole OB in simulated time (run by `ag-harness`: the AG unmodified
//! against the simulated TCS and camera on the synthetic sky, the simulator's truth beside the
//! AG's own measurements). This file only writes what the run gave: replay.txt, telemetry.csv
//! (flushed per row), ag.log, telemetry.fits, summary.json and the LIFU finding chart.

use std::io::Write;
use std::path::Path;

use ag_astrometry::{FrameAstrometry, InstrumentProfile};
use ag_guide::telemetry::{fits_table, CsvWriter};
use ag_harness::summary::FindingChart;
use ag_harness::{ob_line, run_scenario, ObSummary, Scenario};
use ag_imaging::{write_fits, Image, Storage};
use ag_sim::sky::SyntheticSky;
use anyhow::{Context, Result};

use crate::output::AtomicFile;

/// The finding chart of an OB's first acquisition frame.
fn finding_chart(
    summary: &ObSummary,
    first: Option<&(ag_guide::context::FrameContext, ag_guide::lifu::Solution)>,
    survey: Option<&str>,
    out: &Path,
) -> Result<Option<FindingChart>> {
    let Some((ctx, sol)) = first else { return Ok(None) };
    let profile = InstrumentProfile::weave();
    let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &profile.lifu.plate_geometry(&profile.optics))?;
    let refs = ag_guide::lifu::reference_stars(&profile, &fa, &SyntheticSky::default(), 20.5, 150.0)?;
    let hips = survey.map(|url| ag_catalog::Hips2Fits {
        timeout: std::time::Duration::from_secs(3),
        ..ag_catalog::Hips2Fits::new(url)
    });
    let guide = summary.guiding.as_ref().map(|g| g.guide_star);
    let bg = crate::chart::write_atomic(
        &out.join("finding_chart.png"),
        &profile,
        &fa,
        &refs,
        Some(sol),
        guide,
        hips.as_ref(),
    )?;
    let file = "finding_chart.png".to_string();
    Ok(Some(match bg {
        crate::chart::Background::Hips(s) => FindingChart { file, background: s, survey_unavailable: None },
        crate::chart::Background::Catalogue(why) => {
            FindingChart { file, background: "catalogue".into(), survey_unavailable: why.into() }
        }
    }))
}

/// Run `simulate` into `out`; `survey` is the hips2fits service for the chart background
/// (`None`: render it from the catalogue).
pub fn run(scenario: &Scenario, out: &Path, survey: Option<&str>) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("replay.txt"), scenario.to_line() + "\n")
        .with_context(|| format!("writing {}", out.join("replay.txt").display()))?;
    let path = out.join("telemetry.csv");
    let file = std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    let mut csv = CsvWriter::new(std::io::BufWriter::new(file))?;
    // The AG log: the OB's replay line, a line per frame (flushed as it comes), the OB's result.
    let log_path = out.join("ag.log");
    let mut log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
    writeln!(log, "{}", scenario.to_line())?;
    let wall = std::time::Instant::now();
    let outcome = run_scenario(scenario, 1, &mut |row| {
        csv.write(row).map_err(|e| e.to_string())?;
        writeln!(log, "{}", ag_guide::telemetry::log_line(row)).map_err(|e| e.to_string())
    })?;
    writeln!(log, "{}", ob_line(1, &outcome.summary))?;
    let mut summary = outcome.summary;
    summary.wall_s = Some(wall.elapsed().as_secs_f64());
    summary.finding_chart = finding_chart(&summary, outcome.first.as_ref(), survey, out)?;
    write_ob_end(out, &outcome.rows, &summary)
}

/// An OB's last files: telemetry.fits (an empty primary image, then the AGTELEM table of
/// `rows`) and summary.json; the summary printed.
pub fn write_ob_end(out: &Path, rows: &[ag_telemetry::TelemetryRow], summary: &impl serde::Serialize) -> Result<()> {
    let empty = Image { nx: 0, ny: 0, data: vec![], header: Default::default() };
    let mut f = AtomicFile::create(&out.join("telemetry.fits"))?;
    std::io::Write::write_all(f.writer(), &write_fits(&empty, Storage::Float32, &[fits_table(rows)]))?;
    f.commit()?;
    let mut f = AtomicFile::create(&out.join("summary.json"))?;
    serde_json::to_writer_pretty(&mut *f.writer(), summary)?;
    f.commit()?;
    crate::output::print_line(&serde_json::to_string_pretty(summary)?)?;
    Ok(())
}
