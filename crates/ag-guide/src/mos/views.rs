//! The MOS displays of paper section 3.1, as data: the remapped image (each fibre's crop side
//! by side, gaps filled with bias-like noise) and the North-up fibre panels of the fibre
//! representation. Drawing them is the caller's business (a PNG, a web page).

use ag_astrometry::{FrameAstrometry, InstrumentProfile, PixelXY, PlateXY, Standard, ARCSEC_PER_RAD};
use ag_imaging::stats::sigma_clipped_stats;
use ag_imaging::{Header, Image, Value};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

use super::FibreCalibration;

/// The bias level and its noise (ADU) from pixels at least `r + 6` px outside every fibre
/// (sampled every 6 px); `None` when no such pixel exists.
pub fn bias_outside_fibres(data: &[f32], nx: usize, ny: usize, cal: &[FibreCalibration], r: f64) -> Option<(f32, f32)> {
    let mut outside = Vec::new();
    for y in (0..ny).step_by(6) {
        for x in (0..nx).step_by(6) {
            if cal.iter().all(|c| (x as f64 - c.ccd.x).hypot(y as f64 - c.ccd.y) > r + 6.0) {
                outside.push(data[y * nx + x]);
            }
        }
    }
    sigma_clipped_stats(&mut outside, 3.0)
}

/// The remapped image: crops of (2r + 4) px in a row of tiles, in calibration order, 2 px gaps
/// filled with noise of the bias's mean and standard deviation (seeded: the same frame gives
/// the same image). Its header names the fibre of each tile (FIBRE1, FIBRE2, ...).
pub fn remapped_image(
    data: &[f32],
    nx: usize,
    ny: usize,
    cal: &[FibreCalibration],
    r: f64,
    (bias, sigma): (f32, f32),
    origin: &str,
) -> Image {
    let tile = (2.0 * r).ceil() as usize + 4;
    let gap = 2;
    let (w, h) = (cal.len() * (tile + gap) + gap, tile + 2 * gap);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x000F_1B5E);
    let noise = Normal::new(bias as f64, sigma.max(1e-3) as f64).ok();
    let mut raster: Vec<f32> = (0..w * h).map(|_| noise.as_ref().map_or(bias, |n| n.sample(&mut rng) as f32)).collect();
    for (k, c) in cal.iter().enumerate() {
        let (x0, y0) = (c.ccd.x.round() as i64 - tile as i64 / 2, c.ccd.y.round() as i64 - tile as i64 / 2);
        for j in 0..tile {
            for i in 0..tile {
                let (x, y) = (x0 + i as i64, y0 + j as i64);
                if x >= 0 && y >= 0 && (x as usize) < nx && (y as usize) < ny {
                    raster[(gap + j) * w + gap + k * (tile + gap) + i] = data[y as usize * nx + x as usize];
                }
            }
        }
    }
    let mut header = Header::new();
    header.set("AGMODE", Value::Str("MOS".into()), "remapped fibre view");
    header.set("ORIGFILE", Value::Str(origin.chars().take(60).collect()), "frame remapped");
    header.set("TILEPX", Value::Int(tile as i64), "tile size (px)");
    for (k, c) in cal.iter().enumerate() {
        header.set(&format!("FIBRE{}", k + 1), Value::Int(c.fibre_id as i64), "fibre in this tile (left to right)");
    }
    Image { nx: w, ny: h, data: raster, header }
}

fn bilinear(data: &[f32], nx: usize, ny: usize, x: f64, y: f64) -> Option<f64> {
    if !(x >= 0.0 && y >= 0.0 && x <= (nx - 1) as f64 && y <= (ny - 1) as f64) {
        return None;
    }
    let (i, j) = (x.floor() as usize, y.floor() as usize);
    let (i1, j1) = ((i + 1).min(nx - 1), (j + 1).min(ny - 1));
    let (fx, fy) = (x - i as f64, y - j as f64);
    let g = |a: usize, b: usize| data[b * nx + a] as f64;
    Some(
        g(i, j) * (1.0 - fx) * (1.0 - fy)
            + g(i1, j) * fx * (1.0 - fy)
            + g(i, j1) * (1.0 - fx) * fy
            + g(i1, j1) * fx * fy,
    )
}

/// One fibre's panel of the representation: `n x n` values spanning `span_arcsec`, resampled
/// North up and East left through the frame's astrometry (so sky PA, the relay's mirror and
/// the fibre's orientation are all undone), bias subtracted; NaN outside the fibre.
pub struct FibrePanel<'a> {
    /// The frame's astrometry (MOS plate geometry).
    pub fa: &'a FrameAstrometry,
    /// The fibre's plate-to-CCD mapping.
    pub map: ag_astrometry::FibreMapping,
    /// The fibre's plate position.
    pub plate: PlateXY,
    /// The fibre image's centre on the CCD (px).
    pub ccd: PixelXY,
}

impl FibrePanel<'_> {
    /// A fibre's panel for the profile's MOS AG.
    pub fn new<'a>(
        profile: &InstrumentProfile,
        fa: &'a FrameAstrometry,
        plate: PlateXY,
        cal: &FibreCalibration,
    ) -> FibrePanel<'a> {
        FibrePanel { fa, map: profile.mos.fibre_mapping(plate, 0.0, cal.ccd, cal.orientation_deg), plate, ccd: cal.ccd }
    }

    /// The resampled values, row by row from the North.
    #[allow(clippy::too_many_arguments)]
    pub fn resample(
        &self,
        data: &[f32],
        nx: usize,
        ny: usize,
        r: f64,
        bias: f64,
        n: usize,
        span_arcsec: f64,
    ) -> Vec<f64> {
        let s0 = self.fa.standard_of_plate(&self.plate);
        let mut vals = vec![f64::NAN; n * n];
        for j in 0..n {
            for i in 0..n {
                let east = -((i as f64 + 0.5) / n as f64 - 0.5) * span_arcsec;
                let north = (0.5 - (j as f64 + 0.5) / n as f64) * span_arcsec;
                let st = Standard { xi: s0.xi + east / ARCSEC_PER_RAD, eta: s0.eta + north / ARCSEC_PER_RAD };
                let p = self.map.pixel(self.fa.plate_of_standard(&st));
                if (p.x - self.ccd.x).hypot(p.y - self.ccd.y) <= r {
                    vals[j * n + i] = bilinear(data, nx, ny, p.x, p.y).unwrap_or(f64::NAN) - bias;
                }
            }
        }
        vals
    }

    /// Where a CCD position appears on the sky relative to the fibre's centre (arcsec East,
    /// North).
    pub fn sky_offset(&self, p: PixelXY) -> (f64, f64) {
        let s0 = self.fa.standard_of_plate(&self.plate);
        let s = self.fa.standard_of_plate(&self.map.plate(p));
        ((s.xi - s0.xi) * ARCSEC_PER_RAD, (s.eta - s0.eta) * ARCSEC_PER_RAD)
    }
}
