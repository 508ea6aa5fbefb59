//! Standard coordinates: gnomonic projection of observed places about the OBSERVED field
//! centre (`slaDS2TP` / `iauTpxes`), xi towards East, eta towards North, in radians.
//!
//! The projection is done on vectors: with `c` the observed centre, `e` the East and `n` the
//! North unit vectors there, `xi = v.e / v.c` and `eta = v.n / v.c`, which equals `slaDS2TP`
//! applied to observed RA/Dec (tested against SOFA's `tpxes`).

use crate::linalg::{add_scaled, cross, dot, normalize, V3};
use crate::sky::{Observed, SkyFrame};

/// Standard coordinates (radians): xi towards East, eta towards North.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Standard {
    /// Towards East (radians).
    pub xi: f64,
    /// Towards North (radians).
    pub eta: f64,
}

/// The tangent plane at an observed field centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TangentPlane {
    c: V3,
    e: V3,
    n: V3,
}

impl TangentPlane {
    /// The plane touching the sphere at the observed place `centre`, with North taken towards the
    /// pole of the observed RA/Dec frame of `sky`. `None` only at the pole itself.
    pub fn new(sky: &SkyFrame, centre: &Observed) -> Option<Self> {
        let c = normalize(&centre.ae);
        let pole = sky.pole_ae();
        let e = cross(&pole, &c);
        if crate::linalg::norm(&e) < 1e-12 {
            return None;
        }
        let e = normalize(&e);
        let n = cross(&c, &e);
        Some(TangentPlane { c, e, n })
    }

    /// Project an observed place. `None` when it is 90 degrees or more from the centre.
    #[inline(always)]
    pub fn standard(&self, o: &Observed) -> Option<Standard> {
        self.standard_of_vector(&o.ae)
    }

    #[inline(always)]
    pub(crate) fn standard_of_vector(&self, v: &V3) -> Option<Standard> {
        let w = dot(v, &self.c);
        if w <= 1e-6 {
            return None;
        }
        Some(Standard { xi: dot(v, &self.e) / w, eta: dot(v, &self.n) / w })
    }

    /// De-project (`slaDTP2S`): the observed place at standard coordinates `s`.
    pub fn observed(&self, s: &Standard) -> Observed {
        let v = add_scaled(&add_scaled(&self.c, s.xi, &self.e), s.eta, &self.n);
        Observed { ae: normalize(&v) }
    }
}
