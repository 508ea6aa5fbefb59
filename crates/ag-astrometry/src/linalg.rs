//! Tiny 3-vector and 3x3-matrix helpers, inlined on the hot path.

pub(crate) type V3 = [f64; 3];
pub(crate) type M3 = [[f64; 3]; 3];

#[inline(always)]
pub(crate) fn dot(a: &V3, b: &V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
pub(crate) fn cross(a: &V3, b: &V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[inline(always)]
pub(crate) fn norm(a: &V3) -> f64 {
    dot(a, a).sqrt()
}

#[inline(always)]
pub(crate) fn normalize(a: &V3) -> V3 {
    let r = norm(a);
    [a[0] / r, a[1] / r, a[2] / r]
}

#[inline(always)]
pub(crate) fn add_scaled(a: &V3, s: f64, b: &V3) -> V3 {
    [a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2]]
}

#[inline(always)]
pub(crate) fn sub(a: &V3, b: &V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Matrix times vector.
#[inline(always)]
pub(crate) fn mxv(m: &M3, v: &V3) -> V3 {
    [dot(&m[0], v), dot(&m[1], v), dot(&m[2], v)]
}

/// Transposed matrix times vector (the inverse, for a rotation).
#[inline(always)]
pub(crate) fn mtxv(m: &M3, v: &V3) -> V3 {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

/// Matrix product a * b.
pub(crate) fn mxm(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, cij) in row.iter_mut().enumerate() {
            *cij = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    c
}

/// Unit vector from longitude and latitude (radians).
#[inline]
pub(crate) fn s2c(lon: f64, lat: f64) -> V3 {
    let (sl, cl) = lon.sin_cos();
    let (sb, cb) = lat.sin_cos();
    [cl * cb, sl * cb, sb]
}

/// Longitude (-pi..pi) and latitude of a vector (need not be unit).
#[inline]
pub(crate) fn c2s(v: &V3) -> (f64, f64) {
    let d2 = v[0] * v[0] + v[1] * v[1];
    let lon = if d2 == 0.0 { 0.0 } else { v[1].atan2(v[0]) };
    let lat = if v[2] == 0.0 { 0.0 } else { v[2].atan2(d2.sqrt()) };
    (lon, lat)
}

/// Normalise an angle into 0..2pi.
#[inline]
pub(crate) fn anp(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w >= std::f64::consts::TAU {
        0.0
    } else {
        w
    }
}

/// Normalise an angle into -pi..pi.
#[inline]
pub(crate) fn anpm(a: f64) -> f64 {
    let w = anp(a);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}
