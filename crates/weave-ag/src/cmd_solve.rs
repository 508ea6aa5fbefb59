//! `weave-ag solve`: one LIFU AG frame against a catalogue: which stars are which, the plate
//! transform, and the pointing correction (JSON, issue 6 contract).

use std::path::Path;

use ag_astrometry::{FrameAstrometry, InstrumentProfile, PixelXY};
use ag_catalog::GaiaCsv;
use ag_guide::context::{frame_context, Mode};
use ag_guide::lifu::{reference_stars, FrameView, SolveConfig, Solver};
use anyhow::{bail, Context, Result};
use serde_json::json;

use crate::output::AtomicFile;

/// Options of `solve`.
pub struct SolveOptions<'a> {
    /// The frame.
    pub frame: &'a Path,
    /// LIFU: Gaia CSV.
    pub catalog: Option<&'a Path>,
    /// MOS: fibre set-up.
    pub fibres: Option<&'a Path>,
    /// MOS: calibration.
    pub calibration: Option<&'a Path>,
    /// MOS: excluded fibres.
    pub exclude: &'a [u32],
    /// Guide star to report.
    pub guide_star: Option<i64>,
    /// Instrument profile (default: embedded).
    pub profile: Option<&'a Path>,
    /// Output (default: stdout).
    pub output: Option<&'a Path>,
}

/// Run `solve`. Unreadable input stops with an error naming the problem; a frame that can be
/// read but not solved gives a JSON status ("no_stars", "sparse", "no_match", "ambiguous").
pub fn run(o: &SolveOptions) -> Result<()> {
    let profile = match o.profile {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading profile {}", p.display()))?;
            InstrumentProfile::from_toml_str(&text).with_context(|| format!("profile {}", p.display()))?
        }
        None => InstrumentProfile::weave(),
    };
    let image = ag_imaging::read_image_file(o.frame).with_context(|| format!("{}", o.frame.display()))?;
    let origin = o.frame.display().to_string();
    let ctx = frame_context(&image.header, &profile, &origin)?;
    let exptime = image.header.require_f64("EXPTIME").with_context(|| format!("{origin}: EXPTIME"))?;
    if ctx.mode == Mode::Mos {
        let Some(fibres) = o.fibres else { bail!("{origin}: AGMODE = 'MOS': give the fibre set-up with --fibres") };
        let targets = ag_guide::mos::read_fibres(fibres)?;
        let cal = match o.calibration {
            Some(p) => ag_guide::mos::read_calibration(p)?,
            None => ag_guide::mos::default_calibration(&profile),
        };
        let mut config = ag_guide::mos::MosConfig::new(&profile);
        config.exclude = o.exclude.to_vec();
        let view = FrameView { data: &image.data, nx: image.nx, ny: image.ny, exposure_s: exptime };
        let solution = ag_guide::mos::solve_mos(&profile, view, &ctx, &targets, &cal, &config);
        return emit(serde_json::to_value(&solution)?, o.output, solution.status, &solution.message, &origin);
    }
    let Some(catalog) = o.catalog else { bail!("{origin}: AGMODE = 'LIFU': give the catalogue with --catalog") };
    let geometry = profile.lifu.plate_geometry(&profile.optics);
    let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &geometry)
        .with_context(|| format!("{origin}: astrometry"))?;
    let config = SolveConfig::lifu(&profile);
    let catalogue = GaiaCsv::from_path(catalog)?;
    let refs = reference_stars(&profile, &fa, &catalogue, config.mag_range.1, 150.0)?;
    let mut solver = Solver::new(config);
    let view = FrameView { data: &image.data, nx: image.nx, ny: image.ny, exposure_s: exptime };
    let solution = solver.solve(&profile, view, &ctx, &refs);
    let mut value = serde_json::to_value(&solution)?;
    if let Some(id) = o.guide_star {
        let r = refs
            .iter()
            .find(|r| r.source_id == id)
            .with_context(|| format!("--guide-star {id}: not in {} near the AG detector", catalog.display()))?;
        let expected = fa.plate(&r.prepared).map(|p| profile.lifu.detector.pixel(p));
        let measured = solution.matches.iter().find(|m| m.source_id == id);
        value["guide_star"] = json!({
            "source_id": id,
            "g_mag": r.g_mag,
            "expected_x_px": expected.map(|p| p.x),
            "expected_y_px": expected.map(|p| p.y),
            "on_detector": expected.is_some_and(|p| profile.lifu.detector.contains(PixelXY { x: p.x, y: p.y })),
            "x_px": measured.map(|m| m.x_px),
            "y_px": measured.map(|m| m.y_px),
        });
    }
    emit(value, o.output, solution.status, &solution.message, &origin)
}

/// Write the JSON (file or stdout); an "error" status fails the command after writing.
fn emit(value: serde_json::Value, output: Option<&Path>, status: &str, message: &str, origin: &str) -> Result<()> {
    let text = serde_json::to_string_pretty(&value)?;
    match output {
        Some(path) => {
            let mut f = AtomicFile::create(path)?;
            std::io::Write::write_all(f.writer(), text.as_bytes())?;
            std::io::Write::write_all(f.writer(), b"\n")?;
            f.commit()?;
        }
        None => crate::output::print_line(&text)?,
    }
    if status == "error" {
        bail!("{origin}: {message}");
    }
    Ok(())
}
