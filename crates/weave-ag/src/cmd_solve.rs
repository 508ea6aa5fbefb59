//! `weave-ag solve`: one LIFU AG frame against a catalogue: which stars are which, the plate
//! transform, and the pointing correction (JSON, issue 6 contract).

use std::path::Path;

use ag_astrometry::{FrameAstrometry, InstrumentProfile, PixelXY};
use ag_catalog::GaiaCsv;
use ag_guide::context::{frame_context, AgMode};
use ag_guide::lifu::{reference_stars, FrameView, SolveConfig, Solver};
use anyhow::{bail, Context, Result};
use serde_json::json;

use crate::output::AtomicFile;

/// Options of `solve`.
pub struct SolveOptions<'a> {
    /// The frame.
    pub frame: &'a Path,
    /// Gaia CSV.
    pub catalog: &'a Path,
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
    let bytes = std::fs::read(o.frame).with_context(|| format!("reading {}", o.frame.display()))?;
    let image = ag_imaging::read_image(&bytes).with_context(|| format!("{}", o.frame.display()))?;
    let origin = o.frame.display().to_string();
    let ctx = frame_context(&image.header, &profile, &origin)?;
    if ctx.mode != AgMode::Lifu {
        bail!("{origin}: AGMODE = 'MOS': MOS frames need --fibres and --calibration (the MOS AG, issue 7)");
    }
    let exptime = image.header.require_f64("EXPTIME").with_context(|| format!("{origin}: EXPTIME"))?;
    let geometry = profile.lifu.plate_geometry(&profile.optics);
    let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &geometry)
        .with_context(|| format!("{origin}: astrometry"))?;
    let config = SolveConfig::lifu(&profile);
    let catalogue = GaiaCsv::from_path(o.catalog)?;
    let refs = reference_stars(&profile, &fa, &catalogue, config.mag_range.1, 150.0)?;
    let mut solver = Solver::new(config);
    let view = FrameView { data: &image.data, nx: image.nx, ny: image.ny, exposure_s: exptime };
    let solution = solver.solve(&profile, view, &ctx, &refs);
    let mut value = serde_json::to_value(&solution)?;
    if let Some(id) = o.guide_star {
        let r = refs
            .iter()
            .find(|r| r.source_id == id)
            .with_context(|| format!("--guide-star {id}: not in {} near the AG detector", o.catalog.display()))?;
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
    let text = serde_json::to_string_pretty(&value)?;
    match o.output {
        Some(path) => {
            let mut f = AtomicFile::create(path)?;
            std::io::Write::write_all(f.writer(), text.as_bytes())?;
            std::io::Write::write_all(f.writer(), b"\n")?;
            f.commit()?;
        }
        None => println!("{text}"),
    }
    if solution.status == "error" {
        bail!("{origin}: {}", solution.message);
    }
    Ok(())
}
