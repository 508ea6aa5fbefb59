//! `weave-ag predict`: where the catalogue stars of a frame's field should appear.

use std::path::Path;

use ag_astrometry::{FrameAstrometry, InstrumentProfile, PreparedStar};
use ag_catalog::{CatalogueSource, GaiaCsv};
use anyhow::{Context, Result};

use crate::output::AtomicFile;
use ag_guide::context::{frame_context, Mode};

/// The CSV columns, in order.
pub const COLUMNS: [&str; 6] = ["source_id", "plate_x_mm", "plate_y_mm", "x_px", "y_px", "on_detector"];

/// Run the command: one row per catalogue star within 2 deg of the field centre. LIFU frames give
/// pixels on the LIFU AG detector; MOS frames give plate coordinates only (which fibre sees a
/// star needs the fibre set-up, which `solve` and `simulate` take), with empty pixel columns.
pub fn run(frame: &Path, catalog: &Path, output: &Path) -> Result<()> {
    // The header is all it needs: the pixels are never read.
    let header = ag_imaging::read_header_file(frame).with_context(|| format!("{}", frame.display()))?;
    let profile = InstrumentProfile::weave();
    let ctx = frame_context(&header, &profile, &frame.display().to_string())?;
    let geometry = match ctx.mode {
        Mode::Lifu => profile.lifu.plate_geometry(&profile.optics),
        Mode::Mos => profile.mos.plate_geometry(&profile.optics),
    };
    let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &geometry)
        .with_context(|| format!("{}: astrometry", frame.display()))?;
    let cat = GaiaCsv::from_path(catalog)?;
    let stars = cat.cone(ctx.pointing.ra_deg, ctx.pointing.dec_deg, 2.0, None)?;
    let mut out = AtomicFile::create(output)?;
    {
        let mut w = csv::Writer::from_writer(out.writer());
        w.write_record(COLUMNS)?;
        for s in stars {
            let prepared =
                PreparedStar::propagate(&s.star, fa.sky().tt()).with_context(|| format!("star {}", s.source_id))?;
            let Some(plate) = fa.plate(&prepared) else { continue };
            let (x, y, on) = match ctx.mode {
                Mode::Lifu => {
                    let px = profile.lifu.detector.pixel(plate);
                    (format!("{:.4}", px.x), format!("{:.4}", px.y), profile.lifu.detector.contains(px))
                }
                Mode::Mos => (String::new(), String::new(), false),
            };
            w.write_record([
                s.source_id.to_string(),
                format!("{:.6}", plate.x_mm),
                format!("{:.6}", plate.y_mm),
                x,
                y,
                (on as u8).to_string(),
            ])?;
        }
        w.flush()?;
    }
    out.commit()
}
