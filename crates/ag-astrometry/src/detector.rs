//! Plate to detector: the LIFU AG CCD, and each MOS guide fibre imaged on the MOS AG CCD.
//!
//! Pixel convention (whole project): 0-based, the centre of the first pixel at (0.0, 0.0), x
//! along FITS NAXIS1.
//!
//! LIFU (paper: `px = s (plate - Delta)`): `pixel = centre_px + R(orientation) Flip s (plate - Delta)`,
//! where `s` is pixels per mm, `Delta` the plate position of the detector centre, `Flip`
//! optionally negates x, and `R` rotates counter-clockwise.
//!
//! MOS: each guide fibre is a coherent bundle whose plate end sits at `plate_centre` with
//! rotation `plate_rotation` (published by the positioner), and whose detector end is imaged
//! at `ccd_centre` with orientation `orientation` (calibrated from streaks):
//! `pixel = ccd_centre + R(orientation) Flip s R(-plate_rotation) (plate - plate_centre)`.
//! So a star displaced along the fibre's own x axis on the plate moves along the CCD direction
//! at angle `orientation` (mirrored first if `flip_x`).

use crate::optics::PlateXY;

/// Detector coordinates (pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelXY {
    /// x (px), along NAXIS1.
    pub x: f64,
    /// y (px), along NAXIS2.
    pub y: f64,
}

/// Rotation (and optional mirror) between a plate-aligned frame and detector pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Orientation {
    cos_o: f64,
    sin_o: f64,
    flip: f64,
}

impl Orientation {
    fn new(orientation_rad: f64, flip_x: bool) -> Self {
        let (sin_o, cos_o) = orientation_rad.sin_cos();
        Orientation { cos_o, sin_o, flip: if flip_x { -1.0 } else { 1.0 } }
    }

    #[inline(always)]
    fn forward(&self, u: f64, v: f64) -> (f64, f64) {
        let u = self.flip * u;
        (self.cos_o * u - self.sin_o * v, self.sin_o * u + self.cos_o * v)
    }

    #[inline(always)]
    fn inverse(&self, a: f64, b: f64) -> (f64, f64) {
        let u = self.cos_o * a + self.sin_o * b;
        let v = -self.sin_o * a + self.cos_o * b;
        (self.flip * u, v)
    }
}

/// The LIFU AG detector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LifuDetector {
    /// Columns (NAXIS1).
    pub nx: usize,
    /// Rows (NAXIS2).
    pub ny: usize,
    /// Pixels per mm on the plate.
    pub px_per_mm: f64,
    /// Plate position of the detector's reference pixel, Delta (mm).
    pub centre_plate: PlateXY,
    /// The reference pixel.
    pub centre_px: PixelXY,
    orientation: Orientation,
}

impl LifuDetector {
    /// A detector of `nx` x `ny` pixels of `pixel_size_mm`, whose pixel `centre_px` sits at plate
    /// position `centre_plate`, rotated by `orientation_rad` and mirrored in x if `flip_x`.
    pub fn new(
        nx: usize,
        ny: usize,
        pixel_size_mm: f64,
        centre_plate: PlateXY,
        centre_px: PixelXY,
        orientation_rad: f64,
        flip_x: bool,
    ) -> Self {
        LifuDetector {
            nx,
            ny,
            px_per_mm: 1.0 / pixel_size_mm,
            centre_plate,
            centre_px,
            orientation: Orientation::new(orientation_rad, flip_x),
        }
    }

    /// Plate to pixel.
    #[inline(always)]
    pub fn pixel(&self, p: PlateXY) -> PixelXY {
        let u = (p.x_mm - self.centre_plate.x_mm) * self.px_per_mm;
        let v = (p.y_mm - self.centre_plate.y_mm) * self.px_per_mm;
        let (a, b) = self.orientation.forward(u, v);
        PixelXY { x: self.centre_px.x + a, y: self.centre_px.y + b }
    }

    /// Pixel to plate.
    pub fn plate(&self, px: PixelXY) -> PlateXY {
        let (u, v) = self.orientation.inverse(px.x - self.centre_px.x, px.y - self.centre_px.y);
        PlateXY { x_mm: self.centre_plate.x_mm + u / self.px_per_mm, y_mm: self.centre_plate.y_mm + v / self.px_per_mm }
    }

    /// Whether a pixel position lies on the detector (within the outer pixel edges).
    pub fn contains(&self, px: PixelXY) -> bool {
        px.x >= -0.5 && px.y >= -0.5 && px.x <= self.nx as f64 - 0.5 && px.y <= self.ny as f64 - 0.5
    }
}

/// One MOS guide fibre: its plate end and its image on the MOS AG CCD.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FibreMapping {
    /// Plate position of the fibre centre (mm).
    pub plate_centre: PlateXY,
    /// Fibre centre on the CCD (px).
    pub ccd_centre: PixelXY,
    /// Pixels per mm of plate (relay magnification over pixel size).
    pub px_per_mm: f64,
    cos_pr: f64,
    sin_pr: f64,
    orientation: Orientation,
}

impl FibreMapping {
    /// A fibre at `plate_centre` with plate-end rotation `plate_rotation_rad`, imaged at
    /// `ccd_centre` with orientation `orientation_rad` (mirrored in x if `flip_x`).
    pub fn new(
        plate_centre: PlateXY,
        plate_rotation_rad: f64,
        ccd_centre: PixelXY,
        orientation_rad: f64,
        flip_x: bool,
        px_per_mm: f64,
    ) -> Self {
        let (sin_pr, cos_pr) = plate_rotation_rad.sin_cos();
        FibreMapping {
            plate_centre,
            ccd_centre,
            px_per_mm,
            cos_pr,
            sin_pr,
            orientation: Orientation::new(orientation_rad, flip_x),
        }
    }

    /// Plate to CCD pixel.
    #[inline(always)]
    pub fn pixel(&self, p: PlateXY) -> PixelXY {
        let dx = p.x_mm - self.plate_centre.x_mm;
        let dy = p.y_mm - self.plate_centre.y_mm;
        // Into the fibre's own frame (undo its plate rotation), then scale.
        let u = (self.cos_pr * dx + self.sin_pr * dy) * self.px_per_mm;
        let v = (-self.sin_pr * dx + self.cos_pr * dy) * self.px_per_mm;
        let (a, b) = self.orientation.forward(u, v);
        PixelXY { x: self.ccd_centre.x + a, y: self.ccd_centre.y + b }
    }

    /// CCD pixel to plate.
    pub fn plate(&self, px: PixelXY) -> PlateXY {
        let (u, v) = self.orientation.inverse(px.x - self.ccd_centre.x, px.y - self.ccd_centre.y);
        let (u, v) = (u / self.px_per_mm, v / self.px_per_mm);
        PlateXY {
            x_mm: self.plate_centre.x_mm + self.cos_pr * u - self.sin_pr * v,
            y_mm: self.plate_centre.y_mm + self.sin_pr * u + self.cos_pr * v,
        }
    }
}
