//! A uniform-grid spatial index over 2-D points (compressed rows: one offsets array, one index
//! array), for radius queries in the matchers.

/// Grid over a fixed set of points.
#[derive(Debug, Clone)]
pub(crate) struct Grid {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl Grid {
    /// Build over `pts` with the given cell size (> 0).
    pub(crate) fn new(pts: &[(f64, f64)], cell: f64) -> Grid {
        let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for &(x, y) in pts {
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
        if pts.is_empty() {
            (x0, y0, x1, y1) = (0.0, 0.0, 0.0, 0.0);
        }
        // Keep the grid to a sane size whatever the cell asked for.
        let mut cell = cell.max(1e-12);
        while ((x1 - x0) / cell + 1.0) * ((y1 - y0) / cell + 1.0) > 4.0e6 {
            cell *= 2.0;
        }
        let nx = ((x1 - x0) / cell) as usize + 1;
        let ny = ((y1 - y0) / cell) as usize + 1;
        let mut counts = vec![0u32; nx * ny + 1];
        let key = |x: f64, y: f64| ((y - y0) / cell) as usize * nx + ((x - x0) / cell) as usize;
        for &(x, y) in pts {
            counts[key(x, y) + 1] += 1;
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut fill = counts.clone();
        let mut items = vec![0u32; pts.len()];
        for (i, &(x, y)) in pts.iter().enumerate() {
            let k = key(x, y);
            items[fill[k] as usize] = i as u32;
            fill[k] += 1;
        }
        Grid { x0, y0, cell, nx, ny, starts: counts, items }
    }

    /// Call `f(index)` for every point whose cell overlaps the square of half-side `r` about
    /// (x, y); the caller checks the exact distance.
    #[inline]
    pub(crate) fn for_each_near(&self, x: f64, y: f64, r: f64, mut f: impl FnMut(usize)) {
        let cx0 = ((x - r - self.x0) / self.cell).floor().max(0.0) as usize;
        let cy0 = ((y - r - self.y0) / self.cell).floor().max(0.0) as usize;
        let cx1f = ((x + r - self.x0) / self.cell).floor();
        let cy1f = ((y + r - self.y0) / self.cell).floor();
        if cx1f < 0.0 || cy1f < 0.0 || !cx1f.is_finite() || !cy1f.is_finite() {
            return;
        }
        let cx1 = (cx1f as usize).min(self.nx - 1);
        let cy1 = (cy1f as usize).min(self.ny - 1);
        if cx0 > cx1 || cy0 > cy1 {
            return;
        }
        for cy in cy0..=cy1 {
            let row = cy * self.nx;
            let (a, b) = (self.starts[row + cx0] as usize, self.starts[row + cx1 + 1] as usize);
            for &i in &self.items[a..b] {
                f(i as usize);
            }
        }
    }
}
