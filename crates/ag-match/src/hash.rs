//! The four-star asterism hash of the paper (after Lang et al. 2010) and the blind matcher.
//!
//! For four stars, A and B are the most widely separated pair; the similarity that sends A to
//! (0, 0) and B to (1, 1) sends C and D to the hash `h = (xC, yC, xD, yD)`, invariant under
//! translation, rotation and scale. Labels are fixed by `xC <= xD` and `xC + xD <= 1` (swapping A
//! and B maps every point p to (1, 1) - p).
//!
//! Reference hashes are built once per acquisition ([`HashIndex::build`]) from the predicted
//! positions of catalogue stars: only the best stars by merit (magnitude, then distance to the
//! expected field centre), only pairs A-B within the scale range, and for each pair only the best
//! few stars inside the circle on A-B as diameter (so that A-B is the widest pair). They are kept
//! sorted by a cell key in hash space, so a query touches at most 16 cells instead of every hash.

use crate::matcher::{Candidate, Context, MatchMethod, Point};
use crate::rigid::{fit_rigid, PointPair, RigidConfig};
use crate::MatchError;

/// Hash settings. Distances in the caller's unit (defaults: arcsec).
#[derive(Debug, Clone, PartialEq)]
pub struct HashConfig {
    /// Tolerance on each of the four hash numbers, and on their rms.
    pub tolerance: f64,
    /// Smallest A-B separation (several pixels).
    pub min_separation: f64,
    /// Largest A-B separation (the longest detector side).
    pub max_separation: f64,
    /// Reference stars used, best by merit.
    pub max_reference_stars: usize,
    /// Measured stars used, brightest first.
    pub max_measured_stars: usize,
    /// For each A-B pair, at most this many (best) stars inside the A-B circle are combined.
    pub max_inside: usize,
    /// Candidate transforms must fit the four stars to this rms (same unit as points).
    pub max_quad_rms: f64,
}

impl Default for HashConfig {
    fn default() -> Self {
        HashConfig {
            tolerance: 0.02,
            min_separation: 5.0,
            max_separation: 250.0,
            max_reference_stars: 40,
            max_measured_stars: 14,
            max_inside: 6,
            max_quad_rms: 2.0,
        }
    }
}

impl HashConfig {
    pub(crate) fn validate(&self) -> Result<(), MatchError> {
        if !(self.tolerance > 0.0 && self.tolerance < 0.5) {
            return Err(MatchError::Config(format!("hash tolerance must be in (0, 0.5), got {}", self.tolerance)));
        }
        if !(self.min_separation >= 0.0 && self.max_separation > self.min_separation) {
            return Err(MatchError::Config(format!(
                "hash separations must satisfy 0 <= min < max, got {} and {}",
                self.min_separation, self.max_separation
            )));
        }
        Ok(())
    }
}

/// A hash with the indices of its stars, labelled A, B, C, D.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quad {
    /// (xC, yC, xD, yD).
    pub hash: [f64; 4],
    /// Star indices in the order A, B, C, D.
    pub stars: [u32; 4],
}

/// The hash of four points (indices given), or `None` if degenerate.
pub fn quad_hash(pts: [(f64, f64); 4], ids: [u32; 4]) -> Option<Quad> {
    // Most widely separated pair.
    let mut best = (0usize, 1usize, -1.0f64);
    for i in 0..4 {
        for j in i + 1..4 {
            let d = (pts[i].0 - pts[j].0).powi(2) + (pts[i].1 - pts[j].1).powi(2);
            if d > best.2 {
                best = (i, j, d);
            }
        }
    }
    let (ia, ib, d2) = best;
    if d2 <= 0.0 {
        return None;
    }
    let others: Vec<usize> = (0..4).filter(|&k| k != ia && k != ib).collect();
    let (a, b) = (pts[ia], pts[ib]);
    let (bx, by) = (b.0 - a.0, b.1 - a.1);
    // f(p) = (p - a) (1 + i) / (b - a), complex arithmetic.
    let map = |p: (f64, f64)| {
        let (px, py) = (p.0 - a.0, p.1 - a.1);
        let (u, v) = ((px * bx + py * by) / d2, (py * bx - px * by) / d2);
        (u - v, u + v)
    };
    let (mut c, mut d) = (map(pts[others[0]]), map(pts[others[1]]));
    let (mut ia, mut ib, mut ic, mut id) = (ia, ib, others[0], others[1]);
    if c.0 + d.0 > 1.0 {
        // Swap A and B: p -> (1, 1) - p.
        c = (1.0 - c.0, 1.0 - c.1);
        d = (1.0 - d.0, 1.0 - d.1);
        std::mem::swap(&mut ia, &mut ib);
    }
    if c.0 > d.0 {
        std::mem::swap(&mut c, &mut d);
        std::mem::swap(&mut ic, &mut id);
    }
    Some(Quad { hash: [c.0, c.1, d.0, d.1], stars: [ids[ia], ids[ib], ids[ic], ids[id]] })
}

/// Quads from `pts` (already in merit order): every pair within the separation range, combined
/// with up to `max_inside` of the best points inside the circle on the pair as diameter.
fn build_quads(pts: &[(f64, f64)], ids: &[u32], min_sep: f64, max_sep: f64, max_inside: usize) -> Vec<Quad> {
    let mut quads = Vec::new();
    let mut inside = Vec::with_capacity(max_inside.min(pts.len()));
    for i in 0..pts.len() {
        for j in i + 1..pts.len() {
            let (a, b) = (pts[i], pts[j]);
            let d2 = (a.0 - b.0).powi(2) + (a.1 - b.1).powi(2);
            if d2 < min_sep * min_sep || d2 > max_sep * max_sep {
                continue;
            }
            let (mx, my) = ((a.0 + b.0) / 2.0, (a.1 + b.1) / 2.0);
            let r2 = d2 / 4.0;
            inside.clear();
            for (k, p) in pts.iter().enumerate() {
                if k != i && k != j && (p.0 - mx).powi(2) + (p.1 - my).powi(2) < r2 {
                    inside.push(k);
                    if inside.len() == max_inside {
                        break;
                    }
                }
            }
            for x in 0..inside.len() {
                for y in x + 1..inside.len() {
                    let (c, d) = (inside[x], inside[y]);
                    if let Some(q) = quad_hash([pts[i], pts[j], pts[c], pts[d]], [ids[i], ids[j], ids[c], ids[d]]) {
                        quads.push(q);
                    }
                }
            }
        }
    }
    quads
}

/// Reference hashes sorted by their cell in hash space.
#[derive(Debug, Clone)]
pub struct HashIndex {
    cell: f64,
    keys: Vec<u64>,
    quads: Vec<Quad>,
}

const CELLS_PER_DIM: f64 = 1024.0;
const HASH_ORIGIN: f64 = -1.0;

fn cell_of(v: f64, cell: f64) -> u64 {
    (((v - HASH_ORIGIN) / cell).floor().clamp(0.0, CELLS_PER_DIM - 1.0)) as u64
}

fn key_of(c: [u64; 4]) -> u64 {
    ((c[0] * 1024 + c[1]) * 1024 + c[2]) * 1024 + c[3]
}

impl HashIndex {
    /// Precompute reference hashes. `centre` is the expected field centre for the merit function
    /// (default: the reference centroid).
    pub fn build(reference: &[Point], centre: Option<(f64, f64)>, config: &HashConfig) -> Result<Self, MatchError> {
        config.validate()?;
        let n = reference.len().max(1) as f64;
        let centre = centre.unwrap_or((
            reference.iter().map(|p| p.x).sum::<f64>() / n,
            reference.iter().map(|p| p.y).sum::<f64>() / n,
        ));
        // Merit: magnitude (if known) plus one magnitude per max_separation of distance.
        let merit = |p: &Point| p.mag.unwrap_or(0.0) + (p.x - centre.0).hypot(p.y - centre.1) / config.max_separation;
        let mut order: Vec<usize> = (0..reference.len()).collect();
        order.sort_by(|&a, &b| merit(&reference[a]).total_cmp(&merit(&reference[b])));
        order.truncate(config.max_reference_stars);
        let pts: Vec<(f64, f64)> = order.iter().map(|&i| (reference[i].x, reference[i].y)).collect();
        let ids: Vec<u32> = order.iter().map(|&i| i as u32).collect();
        let mut quads = build_quads(&pts, &ids, config.min_separation, config.max_separation, config.max_inside);
        // Cells twice the tolerance: a query box of +-tolerance spans at most 2 cells a dimension.
        let cell = 2.0 * config.tolerance;
        let mut keyed: Vec<(u64, Quad)> =
            quads.drain(..).map(|q| (key_of(q.hash.map(|h| cell_of(h, cell))), q)).collect();
        keyed.sort_by_key(|k| k.0);
        Ok(HashIndex {
            cell,
            keys: keyed.iter().map(|k| k.0).collect(),
            quads: keyed.into_iter().map(|k| k.1).collect(),
        })
    }

    /// Number of reference hashes.
    pub fn len(&self) -> usize {
        self.quads.len()
    }

    /// Whether there are no hashes.
    pub fn is_empty(&self) -> bool {
        self.quads.is_empty()
    }

    /// Call `f` for every reference quad whose four hash numbers are within `tol` of `h` and whose
    /// rms error is within `tol` too.
    pub fn query(&self, h: &[f64; 4], tol: f64, mut f: impl FnMut(&Quad)) {
        let lo = h.map(|v| cell_of(v - tol, self.cell));
        let hi = h.map(|v| cell_of(v + tol, self.cell));
        for c0 in lo[0]..=hi[0] {
            for c1 in lo[1]..=hi[1] {
                for c2 in lo[2]..=hi[2] {
                    for c3 in lo[3]..=hi[3] {
                        let key = key_of([c0, c1, c2, c3]);
                        let start = self.keys.partition_point(|&k| k < key);
                        for (k, q) in self.keys[start..].iter().zip(&self.quads[start..]) {
                            if *k != key {
                                break;
                            }
                            let e = [q.hash[0] - h[0], q.hash[1] - h[1], q.hash[2] - h[2], q.hash[3] - h[3]];
                            if e.iter().all(|v| v.abs() <= tol) && e.iter().map(|v| v * v).sum::<f64>().sqrt() <= tol {
                                f(q);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Blind candidates: every measured quad looked up in the index, solved, confirmed.
pub(crate) fn candidates(ctx: &Context, index: &HashIndex) -> Vec<Candidate> {
    let cfg = &ctx.config.hash;
    let mut order: Vec<usize> = (0..ctx.measured.len()).collect();
    if ctx.measured.iter().all(|p| p.mag.is_some()) {
        order.sort_by(|&a, &b| ctx.measured[a].mag.unwrap_or(0.0).total_cmp(&ctx.measured[b].mag.unwrap_or(0.0)));
    }
    order.truncate(cfg.max_measured_stars);
    let pts: Vec<(f64, f64)> = order.iter().map(|&i| (ctx.measured[i].x, ctx.measured[i].y)).collect();
    let ids: Vec<u32> = order.iter().map(|&i| i as u32).collect();
    // All inside points for the measured side (few stars; tolerate missing and spurious ones).
    let quads = build_quads(&pts, &ids, cfg.min_separation, cfg.max_separation, usize::MAX);
    let mut tried: Vec<(u32, u32, u32, u32)> = Vec::new();
    let mut raw: Vec<(f64, f64, f64)> = Vec::new();
    let mut n_tested = 0usize;
    'outer: for q in &quads {
        if ctx.out_of_time() {
            break;
        }
        let mut hits: Vec<Quad> = Vec::new();
        index.query(&q.hash, cfg.tolerance, |r| hits.push(*r));
        for r in hits {
            n_tested += 1;
            let pp: Vec<PointPair> = (0..4)
                .map(|k| {
                    let (m, rf) = (&ctx.measured[q.stars[k] as usize], &ctx.reference[r.stars[k] as usize]);
                    PointPair::new(rf.x, rf.y, m.x, m.y)
                })
                .collect();
            let Ok(fit) = fit_rigid(&pp, &RigidConfig::default()) else { continue };
            if fit.rms > cfg.max_quad_rms {
                continue; // right shape, wrong scale
            }
            let key = (r.stars[0], r.stars[1], q.stars[0], q.stars[1]);
            if tried.contains(&key) {
                continue;
            }
            tried.push(key);
            raw.push((fit.rotation_rad, fit.tx, fit.ty));
            if raw.len() > 2000 {
                break 'outer;
            }
        }
    }
    // Each hash hit is one hypothesis; the four stars that define it match by construction, so
    // they are not counted as evidence: the test is on the other measured stars.
    let hypotheses = (n_tested.max(1) as f64) * 4.0;
    let mut out: Vec<Candidate> = Vec::new();
    for (phi, tx, ty) in raw {
        if ctx.out_of_time() {
            break;
        }
        if let Some(mut c) = ctx.confirm(phi, tx, ty, 1.0, MatchMethod::Hash) {
            let n = ctx.measured.len();
            c.fap = crate::significance::false_alarm(
                n.saturating_sub(4),
                c.pairs.len().saturating_sub(4),
                ctx.p_coincidence,
                hypotheses,
            );
            if c.pairs.len() <= 4 {
                c.fap = 1.0;
            }
            if !out.iter().any(|o| o.pairs == c.pairs) {
                let overwhelming = c.fap < 1e-12;
                out.push(c);
                if overwhelming && out.len() >= 3 {
                    break;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_is_invariant_under_translation_rotation_scale_and_relabelling() {
        let pts = [(0.0, 0.0), (10.0, 1.0), (3.0, 2.5), (6.0, -1.5)];
        let h0 = quad_hash(pts, [0, 1, 2, 3]).unwrap();
        let (s, c) = 0.7f64.sin_cos();
        let moved = pts.map(|(x, y)| (3.0 * (c * x - s * y) + 5.0, 3.0 * (s * x + c * y) - 2.0));
        // Relabel: shuffle the order.
        let shuffled = [moved[2], moved[0], moved[3], moved[1]];
        let h1 = quad_hash(shuffled, [2, 0, 3, 1]).unwrap();
        for k in 0..4 {
            assert!((h0.hash[k] - h1.hash[k]).abs() < 1e-12, "{:?} {:?}", h0, h1);
        }
        assert_eq!(h0.stars, h1.stars);
        assert!(h0.hash[0] <= h0.hash[2] && h0.hash[0] + h0.hash[2] <= 1.0);
    }
}
