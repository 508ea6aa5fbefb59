//! Focal plane and plate: the telescope's focal length with its radial distortion, then the
//! rotation and translation between focal plane and plate (paper, Appendix B).
//!
//! `x_fp = f F(rho) xi`, `y_fp = f F(rho) eta`, with `rho = sqrt(xi^2 + eta^2)` and
//! `F(rho) = 1 + d2 rho^2 + d4 rho^4`, so that the radial mapping `f F(rho) rho` is an odd
//! polynomial of fifth order. Then `plate = R(r0 + PA) fp + (x0, y0)`, with `R(a)` the
//! counter-clockwise rotation of the paper's matrix.

use crate::tangent::Standard;

/// Focal-plane coordinates (mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocalPlaneXY {
    /// x (mm), along xi.
    pub x_mm: f64,
    /// y (mm), along eta.
    pub y_mm: f64,
}

/// Plate coordinates (mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlateXY {
    /// x (mm).
    pub x_mm: f64,
    /// y (mm).
    pub y_mm: f64,
}

/// Focal length and radial distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Optics {
    /// Focal length f (mm).
    pub focal_length_mm: f64,
    /// Distortion coefficient of rho^2 in F (per radian squared).
    pub d2: f64,
    /// Distortion coefficient of rho^4 in F (per radian to the fourth).
    pub d4: f64,
}

impl Optics {
    /// The factor F(rho), given rho squared.
    #[inline(always)]
    pub fn distortion_factor(&self, rho2: f64) -> f64 {
        1.0 + rho2 * (self.d2 + rho2 * self.d4)
    }

    /// Standard coordinates to the focal plane.
    #[inline(always)]
    pub fn focal_plane(&self, s: &Standard) -> FocalPlaneXY {
        let k = self.focal_length_mm * self.distortion_factor(s.xi * s.xi + s.eta * s.eta);
        FocalPlaneXY { x_mm: k * s.xi, y_mm: k * s.eta }
    }

    /// Focal plane to standard coordinates: solve `r = f F(rho) rho` for rho by Newton's method
    /// (monotonic for any distortion a real corrector has over its field).
    pub fn standard(&self, fp: &FocalPlaneXY) -> Standard {
        let r = (fp.x_mm * fp.x_mm + fp.y_mm * fp.y_mm).sqrt() / self.focal_length_mm;
        if r == 0.0 {
            return Standard { xi: 0.0, eta: 0.0 };
        }
        let mut rho = r;
        for _ in 0..30 {
            let rho2 = rho * rho;
            let g = rho * self.distortion_factor(rho2) - r;
            let dg = 1.0 + rho2 * (3.0 * self.d2 + 5.0 * self.d4 * rho2);
            let step = g / dg;
            rho -= step;
            if step.abs() <= 1e-17 * rho.max(1e-300) {
                break;
            }
        }
        let k = rho / r / self.focal_length_mm;
        Standard { xi: fp.x_mm * k, eta: fp.y_mm * k }
    }
}

/// Rotation by `r0 + PA` and translation by `(x0, y0)`: focal plane to plate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlateTransform {
    cos_a: f64,
    sin_a: f64,
    x0_mm: f64,
    y0_mm: f64,
}

impl PlateTransform {
    /// From the total rotation `r0 + PA` (radians) and the offset (mm).
    pub fn new(rotation_rad: f64, x0_mm: f64, y0_mm: f64) -> Self {
        let (sin_a, cos_a) = rotation_rad.sin_cos();
        PlateTransform { cos_a, sin_a, x0_mm, y0_mm }
    }

    /// Focal plane to plate.
    #[inline(always)]
    pub fn plate(&self, fp: &FocalPlaneXY) -> PlateXY {
        PlateXY {
            x_mm: self.cos_a * fp.x_mm - self.sin_a * fp.y_mm + self.x0_mm,
            y_mm: self.sin_a * fp.x_mm + self.cos_a * fp.y_mm + self.y0_mm,
        }
    }

    /// Plate to focal plane.
    pub fn focal_plane(&self, p: &PlateXY) -> FocalPlaneXY {
        let dx = p.x_mm - self.x0_mm;
        let dy = p.y_mm - self.y0_mm;
        FocalPlaneXY { x_mm: self.cos_a * dx + self.sin_a * dy, y_mm: -self.sin_a * dx + self.cos_a * dy }
    }
}

/// The pointing-independent geometry of one observing unit (LIFU or a MOS plate): optics, the
/// plate's rotation offset r0 and its translation (x0, y0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlateGeometry {
    /// Focal length and distortion.
    pub optics: Optics,
    /// Rotation offset between plate and focal plane, r0 (radians).
    pub r0_rad: f64,
    /// Translation x0 (mm).
    pub x0_mm: f64,
    /// Translation y0 (mm).
    pub y0_mm: f64,
}

impl PlateGeometry {
    /// The plate transform for a given sky position angle (radians).
    pub fn transform(&self, sky_pa_rad: f64) -> PlateTransform {
        PlateTransform::new(self.r0_rad + sky_pa_rad, self.x0_mm, self.y0_mm)
    }
}
