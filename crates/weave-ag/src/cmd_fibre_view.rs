//! `weave-ag fibre-view`: the two MOS displays of paper section 3.1.
//!
//! - The remapped image (FITS, for ds9): each fibre's square crop pasted next to the others on
//!   a small raster, in fibre order; the gaps filled with noise of the bias's mean and standard
//!   deviation (seeded, so the file is reproducible).
//! - The fibre representation (PNG): only deployed fibres, each normalised to the same peak and
//!   resampled North up, East left (through the frame's astrometry, so sky PA, the relay's
//!   mirror and each fibre's orientation are all undone), placed at its relative plate position;
//!   the measured centroid (red cross) and the expected position (green circle) overlaid; North,
//!   East and the zenith direction in the corners.

use std::path::Path;

use ag_astrometry::{FrameAstrometry, InstrumentProfile, PixelXY};
use ag_guide::context::{frame_context, Mode};
use ag_guide::lifu::FrameView;
use ag_guide::mos::views::{bias_outside_fibres, remapped_image, FibrePanel};
use ag_guide::mos::{default_calibration, read_calibration, read_fibres, solve_mos, MosConfig};
use ag_imaging::{write_fits, Storage};
use anyhow::{bail, Context, Result};
use plotters::prelude::*;

use crate::output::AtomicFile;
use crate::plot::{init_fonts, FONT_FAMILY};

/// Run the command.
pub fn run(
    frame: &Path,
    fibres: &Path,
    calibration: Option<&Path>,
    remapped: &Path,
    representation: &Path,
) -> Result<()> {
    let profile = InstrumentProfile::weave();
    let image = ag_imaging::read_image_file(frame).with_context(|| format!("{}", frame.display()))?;
    let origin = frame.display().to_string();
    let ctx = frame_context(&image.header, &profile, &origin)?;
    if ctx.mode != Mode::Mos {
        bail!("{origin}: AGMODE = 'LIFU': fibre views are for MOS frames");
    }
    let targets = read_fibres(fibres)?;
    let cal = match calibration {
        Some(p) => read_calibration(p)?,
        None => default_calibration(&profile),
    };
    let mos = &profile.mos;
    let (nx, ny) = (image.nx, image.ny);
    let r = mos.fibre_diameter_px() / 2.0;
    let (bias, sigma) = bias_outside_fibres(&image.data, nx, ny, &cal, r).context("no pixels outside the fibres")?;
    // 1. The remapped image.
    let remap = remapped_image(&image.data, nx, ny, &cal, r, (bias, sigma), &origin);
    let mut f = AtomicFile::create(remapped)?;
    std::io::Write::write_all(f.writer(), &write_fits(&remap, Storage::Float32, &[]))?;
    f.commit()?;

    // 2. The representation.
    let view = FrameView { data: &image.data, nx, ny, exposure_s: image.header.get_f64("EXPTIME").unwrap_or(1.0) };
    let sol = solve_mos(&profile, view, &ctx, &targets, &cal, &MosConfig::new(&profile));
    let fa = FrameAstrometry::new(&ctx.conditions, &ctx.pointing, &mos.plate_geometry(&profile.optics))?;
    init_fonts();
    let (cw, ch) = (820u32, 820u32);
    let panel_arcsec = 6.0; // each panel spans 6 arcsec
    let panel_px = 64i32;
    let field_mm = 200.0; // the plate radius shown
    let to_canvas = |x_mm: f64, y_mm: f64| {
        let s = (cw as f64 / 2.0 - 60.0) / field_mm;
        ((cw as f64 / 2.0 + x_mm * s) as i32, (ch as f64 / 2.0 - y_mm * s) as i32)
    };
    let tmp = crate::output::TempPath::for_png(representation)?;
    {
        let root = BitMapBackend::new(&tmp, (cw, ch)).into_drawing_area();
        root.fill(&WHITE)?;
        let font = (FONT_FAMILY, 14).into_font();
        root.draw(&Text::new(
            format!("MOS fibre view, {}: {} ({} of {} fibres)", origin, sol.status, sol.n_detected, sol.n_reference),
            (8, 6),
            font.clone(),
        ))?;
        // Plate axes.
        let (ox, oy) = to_canvas(0.0, 0.0);
        root.draw(&PathElement::new(vec![(ox, oy), (ox + 40, oy)], BLACK.mix(0.4)))?;
        root.draw(&PathElement::new(vec![(ox, oy), (ox, oy - 40)], BLACK.mix(0.4)))?;
        root.draw(&Text::new("plate x", (ox + 42, oy - 6), font.clone()))?;
        root.draw(&Text::new("plate y", (ox - 20, oy - 56), font.clone()))?;
        for t in &targets {
            let Some(c) = cal.iter().find(|c| c.fibre_id == t.fibre_id) else { continue };
            let panel = FibrePanel::new(&profile, &fa, t.plate, c);
            // Resample North up, East left: panel pixel (i, j) -> sky offset -> plate -> CCD.
            let vals = panel.resample(&image.data, nx, ny, r, bias as f64, panel_px as usize, panel_arcsec);
            let peak = vals.iter().copied().filter(|v| v.is_finite()).fold(1e-9, f64::max);
            let (cx, cy) = to_canvas(t.plate.x_mm, t.plate.y_mm);
            let (px0, py0) = (cx - panel_px / 2, cy - panel_px / 2);
            for j in 0..panel_px {
                for i in 0..panel_px {
                    let v = vals[(j * panel_px + i) as usize];
                    if v.is_finite() {
                        let g = (255.0 * (1.0 - (v / peak).clamp(0.0, 1.0).sqrt())) as u8;
                        root.draw_pixel((px0 + i, py0 + j), &RGBColor(g, g, g))?;
                    }
                }
            }
            root.draw(&Circle::new((cx, cy), panel_px / 2 * (2.4 / 3.0) as i32 + 26, BLUE.mix(0.5)))?;
            root.draw(&Text::new(format!("{}", t.fibre_id), (px0, py0 - 16), font.clone()))?;
            // Overlays: the sky offset of a CCD position, on the panel.
            let panel_of = |p: PixelXY| {
                let (e, n) = panel.sky_offset(p);
                (cx + (-e / panel_arcsec * panel_px as f64) as i32, cy - (n / panel_arcsec * panel_px as f64) as i32)
            };
            if let Some(m) = sol.matches.iter().find(|m| m.fibre_id == t.fibre_id) {
                let (ex, ey) = panel_of(PixelXY { x: m.expected_x_px, y: m.expected_y_px });
                root.draw(&Circle::new((ex, ey), 5, GREEN.stroke_width(2)))?;
                let (mx, my) = panel_of(PixelXY { x: m.x_px, y: m.y_px });
                root.draw(&PathElement::new(vec![(mx - 5, my), (mx + 5, my)], RED.stroke_width(2)))?;
                root.draw(&PathElement::new(vec![(mx, my - 5), (mx, my + 5)], RED.stroke_width(2)))?;
            }
        }
        // Corners: North and East (panels are resampled North up, East left), and the zenith.
        let (bx, by) = (60, ch as i32 - 60);
        root.draw(&PathElement::new(vec![(bx, by), (bx, by - 40)], BLACK.stroke_width(2)))?;
        root.draw(&Text::new("N", (bx - 4, by - 58), font.clone()))?;
        root.draw(&PathElement::new(vec![(bx, by), (bx - 40, by)], BLACK.stroke_width(2)))?;
        root.draw(&Text::new("E", (bx - 56, by - 8), font.clone()))?;
        if let Some(q) = image.header.get_f64("PARANG") {
            // The zenith lies at position angle q (from North through East).
            let (zx, zy) = (cw as i32 - 70, ch as i32 - 60);
            let a = q.to_radians();
            let tip = (zx - (40.0 * a.sin()) as i32, zy - (40.0 * a.cos()) as i32);
            root.draw(&PathElement::new(vec![(zx, zy), tip], MAGENTA.stroke_width(2)))?;
            root.draw(&Text::new("zenith", (tip.0 - 20, tip.1 - 16), font.clone()))?;
        }
        root.draw(&Text::new("red: measured centroid; green: expected position", (8, ch as i32 - 22), font))?;
        root.present().with_context(|| format!("writing {}", representation.display()))?;
    }
    tmp.persist()?;
    Ok(())
}
