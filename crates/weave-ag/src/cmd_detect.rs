//! `weave-ag detect`: stars on AG frames, many frames in one call.

use std::path::Path;

use ag_astrometry::InstrumentProfile;
use ag_imaging::{measure_fibres, DetectConfig, Detector, FibreRegion, Image, Source};
use anyhow::{bail, Context, Result};

use crate::output::AtomicFile;

/// The CSV columns, in order.
pub const COLUMNS: [&str; 10] =
    ["frame", "x_px", "y_px", "x_err_px", "y_err_px", "flux", "peak", "fwhm_px", "snr", "flags"];

fn read(path: &Path) -> Result<Image> {
    ag_imaging::read_image_file(path).with_context(|| format!("{}", path.display()))
}

/// Run the command.
pub fn run(frames: &[std::path::PathBuf], mask: Option<&Path>, threshold: f64, fwhm: f64, output: &Path) -> Result<()> {
    if !(threshold.is_finite() && threshold > 0.0) {
        bail!("--threshold must be a positive number of sigma, got {threshold}");
    }
    if !(fwhm.is_finite() && fwhm > 0.5 && fwhm < 50.0) {
        bail!("--fwhm must be between 0.5 and 50 px, got {fwhm}");
    }
    let profile = InstrumentProfile::weave();
    let mask_img = mask.map(read).transpose()?;
    let mut out = AtomicFile::create(output)?;
    {
        let mut w = csv::Writer::from_writer(out.writer());
        w.write_record(COLUMNS)?;
        let base = DetectConfig { threshold_sigma: threshold, fwhm_px: fwhm, ..DetectConfig::default() };
        let mut detector = Detector::new(base.clone());
        for path in frames {
            let img = read(path)?;
            let name = path.to_string_lossy().to_string();
            let bad: Option<Vec<bool>> = match &mask_img {
                Some(m) if (m.nx, m.ny) != (img.nx, img.ny) => {
                    bail!("mask is {} x {} but {} is {} x {}", m.nx, m.ny, name, img.nx, img.ny)
                }
                Some(m) => Some(m.data.iter().map(|v| *v != 0.0 || !v.is_finite()).collect()),
                None => None,
            };
            let mode = img.header.get_str("AGMODE").unwrap_or("").trim().to_ascii_uppercase();
            let sources: Vec<Source> = if mode == "MOS" {
                let m = &profile.mos;
                if (img.nx, img.ny) != (m.nx, m.ny) {
                    bail!(
                        "{name}: AGMODE = 'MOS' but the frame is {} x {}, not the profile's {} x {}",
                        img.nx,
                        img.ny,
                        m.nx,
                        m.ny
                    );
                }
                let regions: Vec<FibreRegion> = m
                    .fibres
                    .iter()
                    .map(|f| FibreRegion { x: f.ccd_x_px, y: f.ccd_y_px, radius: m.fibre_diameter_px() / 2.0 })
                    .collect();
                match measure_fibres(&img.data, img.nx, img.ny, &regions, &base) {
                    Some((_, fibres)) => fibres.iter().filter_map(|f| f.source).collect(),
                    None => {
                        eprintln!(
                            "weave-ag: warning: {name}: no usable pixels outside the fibres for the bias; no sources"
                        );
                        Vec::new()
                    }
                }
            } else {
                let d = &profile.lifu.detector;
                detector.config.region = None;
                detector.config.overscan_columns.clear();
                if mode == "LIFU" && (img.nx, img.ny) == (d.nx, d.ny) {
                    // The imaging columns lie between the overscan ranges.
                    let (mut x0, mut x1) = (0, img.nx);
                    for r in &profile.lifu.overscan_columns {
                        if r[0] == 0 {
                            x0 = x0.max(r[1]);
                        } else if r[1] == img.nx {
                            x1 = x1.min(r[0]);
                        }
                    }
                    detector.config.region = Some([x0, x1, 0, img.ny]);
                    detector.config.overscan_columns = profile.lifu.overscan_columns.clone();
                }
                let det = detector.detect(&img.data, img.nx, img.ny, bad.as_deref());
                if let Some(reason) = det.empty {
                    eprintln!("weave-ag: warning: {name}: {}; no sources", reason.describe());
                }
                if let (Some(b), Some(sky)) = (det.bias, det.sky_level) {
                    eprintln!(
                        "weave-ag: {name}: bias {:.1} ADU (read noise {:.2}), sky {:.1} ADU/px",
                        b.level, b.sigma, sky
                    );
                }
                det.sources
            };
            for s in sources {
                w.write_record([
                    name.clone(),
                    format!("{:.4}", s.x),
                    format!("{:.4}", s.y),
                    format!("{:.4}", s.x_err),
                    format!("{:.4}", s.y_err),
                    format!("{:.2}", s.flux),
                    format!("{:.2}", s.peak),
                    format!("{:.3}", s.fwhm),
                    format!("{:.2}", s.snr),
                    format!("{}", s.flags),
                ])?;
            }
        }
        w.flush()?;
    }
    out.commit()
}
