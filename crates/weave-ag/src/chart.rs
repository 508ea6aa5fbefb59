//! The LIFU finding chart (the paper's Fig. 3b): the AG detector's view of the field with the
//! catalogue stars, the matched stars (the asterism and its confirming stars), the guide star
//! and the detector footprint, over a sky background: a hips2fits cut-out when the service
//! answers, otherwise an image rendered from the catalogue.

use std::path::Path;

use ag_astrometry::{FrameAstrometry, InstrumentProfile, PixelXY};
use ag_catalog::{Cutout, Hips2Fits};
use ag_guide::lifu::{RefStar, Solution};
use anyhow::{Context, Result};
use plotters::prelude::*;

use crate::plot::{init_fonts, FONT_FAMILY};

/// Chart margin around the detector (px of the detector).
const MARGIN: f64 = 150.0;
/// Chart pixels per detector pixel.
const SCALE: f64 = 0.5;

/// Where the background came from.
pub enum Background {
    /// A hips2fits cut-out (survey name).
    Hips(String),
    /// Rendered from the catalogue (with the reason the survey was not used).
    Catalogue(String),
}

fn gnomonic(a0: f64, d0: f64, a: f64, d: f64) -> (f64, f64) {
    let cosc = d0.sin() * d.sin() + d0.cos() * d.cos() * (a - a0).cos();
    (d.cos() * (a - a0).sin() / cosc, (d0.cos() * d.sin() - d0.sin() * d.cos() * (a - a0).cos()) / cosc)
}

/// Write the chart to `path`.
pub fn write(
    path: &Path,
    profile: &InstrumentProfile,
    fa: &FrameAstrometry,
    refs: &[RefStar],
    solution: Option<&Solution>,
    guide_star: Option<i64>,
    hips: Option<&Hips2Fits>,
) -> Result<Background> {
    init_fonts();
    let det = &profile.lifu.detector;
    let (w, h) = (((det.nx as f64 + 2.0 * MARGIN) * SCALE) as u32, ((det.ny as f64 + 2.0 * MARGIN) * SCALE) as u32);
    let to_chart = |p: PixelXY| ((p.x + MARGIN) * SCALE, (det.ny as f64 - 1.0 - p.y + MARGIN) * SCALE);
    let from_chart =
        |i: u32, j: u32| PixelXY { x: i as f64 / SCALE - MARGIN, y: det.ny as f64 - 1.0 - (j as f64 / SCALE - MARGIN) };
    // Sky of the chart centre and scale (for the survey cut-out).
    let centre = det.plate(PixelXY { x: (det.nx as f64 - 1.0) / 2.0, y: (det.ny as f64 - 1.0) / 2.0 });
    let (ra0, dec0) = fa.icrs_of_plate(&centre);
    let px_arcsec = profile.lifu.pixel_scale_arcsec / SCALE;
    // The sky direction of every chart pixel, on a coarse grid interpolated bilinearly (the
    // inverse chain per pixel would cost a second).
    let step = 16u32;
    let (gw, gh) = (w / step + 2, h / step + 2);
    let mut grid = vec![(0.0, 0.0); (gw * gh) as usize];
    for j in 0..gh {
        for i in 0..gw {
            let p = from_chart(i * step, j * step);
            let (a, d) = fa.icrs_of_plate(&det.plate(p));
            grid[(j * gw + i) as usize] = gnomonic(ra0, dec0, a, d);
        }
    }
    let sky_at = |i: u32, j: u32| {
        let (gi, gj) = (i / step, j / step);
        let (fx, fy) = ((i % step) as f64 / step as f64, (j % step) as f64 / step as f64);
        let g = |a: u32, b: u32| grid[(b.min(gh - 1) * gw + a.min(gw - 1)) as usize];
        let (p00, p10, p01, p11) = (g(gi, gj), g(gi + 1, gj), g(gi, gj + 1), g(gi + 1, gj + 1));
        let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
        (
            lerp(lerp(p00.0, p10.0, fx), lerp(p01.0, p11.0, fx), fy),
            lerp(lerp(p00.1, p10.1, fx), lerp(p01.1, p11.1, fx), fy),
        )
    };
    // Background.
    let mut img = vec![0.0f64; (w * h) as usize];
    let background = match hips.map(|hp| fetch_hips(hp, ra0, dec0, w.max(h) as usize, px_arcsec)) {
        Some(Ok((cut, data, survey))) => {
            // TAN cut-out, North up, East left: xi -> -x, eta -> +y.
            let s = (cut.fov_deg / cut.width as f64).to_radians();
            for j in 0..h {
                for i in 0..w {
                    let (xi, eta) = sky_at(i, j);
                    let x = (cut.width as f64 - 1.0) / 2.0 - xi / s;
                    let y = (cut.height as f64 - 1.0) / 2.0 + eta / s;
                    if x >= 0.0 && y >= 0.0 && (x as usize) < cut.width && (y as usize) < cut.height {
                        img[(j * w + i) as usize] = data[y as usize * cut.width + x as usize] as f64;
                    }
                }
            }
            Background::Hips(survey)
        }
        other => {
            let why = match other {
                Some(Err(e)) => format!("{e:#}"),
                _ => "no survey requested".into(),
            };
            for r in refs {
                let Some(p) = fa.plate(&r.prepared) else { continue };
                let (cx, cy) = to_chart(det.pixel(p));
                let amp = 10f64.powf(-0.4 * (r.g_mag - 12.0));
                let sigma = 1.2 + 0.4 * (20.0 - r.g_mag).max(0.0);
                let rad = (3.0 * sigma).ceil() as i64;
                for dy in -rad..=rad {
                    for dx in -rad..=rad {
                        let (x, y) = (cx as i64 + dx, cy as i64 + dy);
                        if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
                            let r2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                            img[(y as u32 * w + x as u32) as usize] += amp * (-r2 / (2.0 * sigma * sigma)).exp();
                        }
                    }
                }
            }
            Background::Catalogue(why)
        }
    };
    // Stretch: asinh about the median, inverted (dark stars on a light sky, as a printed chart).
    let mut sorted: Vec<f64> = img.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    let med = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
    let hi = sorted.get(sorted.len() * 998 / 1000).copied().unwrap_or(1.0);
    let soft = ((hi - med) / 50.0).max(1e-12);
    let norm = ((hi - med) / soft).asinh().max(1e-12);
    let root = BitMapBackend::new(path, (w, h + 40)).into_drawing_area();
    root.fill(&WHITE)?;
    for j in 0..h {
        for i in 0..w {
            let v = img[(j * w + i) as usize];
            let t = (((v - med).max(0.0) / soft).asinh() / norm).clamp(0.0, 1.0);
            let g = (255.0 * (1.0 - t)) as u8;
            root.draw_pixel((i as i32, j as i32 + 40), &RGBColor(g, g, g))?;
        }
    }
    let area = root.margin(40, 0, 0, 0);
    let font = (FONT_FAMILY, 13).into_font();
    // The detector footprint.
    let (x0, y0) = to_chart(PixelXY { x: -0.5, y: det.ny as f64 - 0.5 });
    let (x1, y1) = to_chart(PixelXY { x: det.nx as f64 - 0.5, y: -0.5 });
    area.draw(&Rectangle::new([(x0 as i32, y0 as i32), (x1 as i32, y1 as i32)], BLUE.stroke_width(2)))?;
    // Catalogue stars, matched stars, the guide star.
    let matched: Vec<i64> = solution.map(|s| s.matches.iter().map(|m| m.source_id).collect()).unwrap_or_default();
    for r in refs {
        let Some(p) = fa.plate(&r.prepared) else { continue };
        let (cx, cy) = to_chart(det.pixel(p));
        if cx < 0.0 || cy < 0.0 || cx > w as f64 || cy > h as f64 {
            continue;
        }
        let size = (9.0 - 0.4 * (r.g_mag - 12.0)).clamp(3.0, 9.0) as i32;
        let colour = if matched.contains(&r.source_id) { GREEN.stroke_width(2) } else { RED.mix(0.7).stroke_width(1) };
        area.draw(&Circle::new((cx as i32, cy as i32), size, colour))?;
        if Some(r.source_id) == guide_star {
            let (a, b) = (cx as i32, cy as i32);
            for d in [
                ((a - 16, b), (a - 6, b)),
                ((a + 6, b), (a + 16, b)),
                ((a, b - 16), (a, b - 6)),
                ((a, b + 6), (a, b + 16)),
            ] {
                area.draw(&PathElement::new(vec![d.0, d.1], MAGENTA.stroke_width(2)))?;
            }
        }
    }
    // The four brightest matched stars: the asterism the hash would use, joined.
    let mut asterism: Vec<(f64, (i32, i32))> = refs
        .iter()
        .filter(|r| matched.contains(&r.source_id))
        .filter_map(|r| fa.plate(&r.prepared).map(|p| (r.g_mag, to_chart(det.pixel(p)))))
        .map(|(g, (x, y))| (g, (x as i32, y as i32)))
        .collect();
    asterism.sort_by(|a, b| a.0.total_cmp(&b.0));
    if asterism.len() >= 4 {
        let q: Vec<(i32, i32)> = asterism[..4].iter().map(|a| a.1).collect();
        area.draw(&PathElement::new(vec![q[0], q[1], q[2], q[3], q[0]], GREEN.mix(0.6).stroke_width(1)))?;
    }
    // North and East from the astrometry (a step of 20 arcsec in eta and xi).
    let s0 = fa.standard_of_plate(&centre);
    let arrow = |dxi: f64, deta: f64| {
        let st = ag_astrometry::Standard { xi: s0.xi + dxi, eta: s0.eta + deta };
        let p = det.pixel(fa.plate_of_standard(&st));
        to_chart(p)
    };
    let base = to_chart(det.pixel(centre));
    let ofs = ((w as f64) * 0.08, (h as f64) * 0.12);
    let d = (20.0f64 / 3600.0).to_radians();
    for (tip, label) in [(arrow(0.0, d), "N"), (arrow(d, 0.0), "E")] {
        let from = (ofs.0 as i32, ofs.1 as i32);
        let to = ((ofs.0 + tip.0 - base.0) as i32, (ofs.1 + tip.1 - base.1) as i32);
        area.draw(&PathElement::new(vec![from, to], BLACK.stroke_width(2)))?;
        area.draw(&Text::new(label, to, font.clone()))?;
    }
    let bg = match &background {
        Background::Hips(s) => format!("background {s} (hips2fits)"),
        Background::Catalogue(_) => "background rendered from the catalogue".to_string(),
    };
    let status = solution.map(|s| format!("{} {}/{} ({})", s.status, s.n_matched, s.n_reference, s.method));
    root.draw(&Text::new(
        format!("LIFU AG finding chart, detector centre {:.5} {:+.5}; {bg}", ra0.to_degrees(), dec0.to_degrees()),
        (6, 4),
        font.clone(),
    ))?;
    root.draw(&Text::new(
        format!(
            "blue detector, red catalogue, green matched (4 brightest joined), magenta guide star; {}",
            status.unwrap_or_default()
        ),
        (6, 21),
        font,
    ))?;
    root.present().with_context(|| format!("writing {}", path.display()))?;
    Ok(background)
}

fn fetch_hips(hp: &Hips2Fits, ra0: f64, dec0: f64, size: usize, px_arcsec: f64) -> Result<(Cutout, Vec<f32>, String)> {
    let cut = Cutout {
        ra_deg: ra0.to_degrees(),
        dec_deg: dec0.to_degrees(),
        fov_deg: size as f64 * px_arcsec / 3600.0,
        width: size,
        height: size,
        rotation_deg: 0.0,
    };
    let bytes = hp.fetch(&cut)?;
    let image = ag_imaging::read_image(&bytes).context("hips2fits answer")?;
    if (image.nx, image.ny) != (cut.width, cut.height) {
        anyhow::bail!("hips2fits answered {} x {} px for a {} x {} request", image.nx, image.ny, cut.width, cut.height);
    }
    Ok((cut, image.data, hp.hips.clone()))
}

/// Write the chart atomically (plotters writes a temporary file, renamed into place).
pub fn write_atomic(
    path: &Path,
    profile: &InstrumentProfile,
    fa: &FrameAstrometry,
    refs: &[RefStar],
    solution: Option<&Solution>,
    guide_star: Option<i64>,
    hips: Option<&Hips2Fits>,
) -> Result<Background> {
    let tmp = crate::output::TempPath::for_png(path)?;
    let bg = write(&tmp, profile, fa, refs, solution, guide_star, hips)?;
    tmp.persist()?;
    Ok(bg)
}
