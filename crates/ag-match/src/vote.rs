//! Prior-driven matching: rotation hypotheses times translation votes.
//!
//! The guider knows its scale to better than 1 % and its pointing and rotation roughly, so the
//! transform is nearly a pure translation within `max_shift` and a rotation within
//! `max_rotation`. For each rotation hypothesis (steps small enough that the rotation error smears
//! the field by less than half the tolerance), every pair (measured i, reference j) close enough
//! to be the same star votes for the translation `t = m_i - R r_j`, binned at the tolerance. The
//! strongest peaks (2x2 bin sums, so a cluster split across bins is not lost) are confirmed on
//! all stars by [`Context::confirm`], and the significance accounts for the number of
//! hypotheses searched. Works from two stars; a single star matches only when a single
//! reference star lies in the window (and is then judged by the same false-alarm rule).

use crate::index::Grid;
use crate::matcher::{Candidate, Context, MatchMethod};

/// Candidate peaks kept per call.
const MAX_PEAKS: usize = 12;
/// Upper bound on the rotation hypotheses of one call.
const MAX_ROTATION_STEPS: usize = 721;
/// A translation cell (integer coordinates) and its votes (count, sum tx, sum ty).
type Cell = (i64, i64);
type Block = (u32, f64, f64);

/// Largest dense voting grid (cells); wider translation ranges are binned by sorting.
const MAX_GRID_CELLS: usize = 1 << 20;

/// Confirmed candidates for the prior (max_shift, max_rotation).
pub(crate) fn candidates(ctx: &Context, max_shift: f64, max_rot: f64, method: MatchMethod) -> Vec<Candidate> {
    let tol = ctx.config.tolerance;
    // Voting subset: the brightest measured stars (by magnitude if given, else as listed).
    let mut order: Vec<usize> = (0..ctx.measured.len()).collect();
    if ctx.measured.iter().all(|p| p.mag.is_some()) {
        order.sort_by(|&a, &b| ctx.measured[a].mag.unwrap_or(0.0).total_cmp(&ctx.measured[b].mag.unwrap_or(0.0)));
    }
    order.truncate(ctx.config.vote_max_measured.max(1));
    let sub: Vec<(f64, f64)> = order.iter().map(|&i| (ctx.measured[i].x, ctx.measured[i].y)).collect();
    let n = sub.len() as f64;
    let (cx, cy) = (sub.iter().map(|p| p.0).sum::<f64>() / n, sub.iter().map(|p| p.1).sum::<f64>() / n);
    let spread = sub.iter().map(|p| ((p.0 - cx).powi(2) + (p.1 - cy).powi(2)).sqrt()).fold(0.0f64, f64::max);
    let far = sub.iter().map(|p| p.0.hypot(p.1)).fold(0.0f64, f64::max);
    // A star moves by at most the shift plus the rotation about the origin.
    let window = max_shift + far * max_rot + tol;
    let step = if spread > tol { tol / spread } else { max_rot.max(1e-9) };
    // At most 721 rotation steps: a field thousands of tolerances wide is not an AG field, and
    // the search must stay bounded whatever it is given.
    let n_rot = if max_rot > 0.0 { (2 * (max_rot / step).ceil() as usize + 1).min(MAX_ROTATION_STEPS) } else { 1 };
    let coarse = Grid::new(&ctx.ref_xy, (window / 2.0).max(tol));

    // Candidate pairs once (rotation only moves the vote, not the candidate set).
    let mut pairs: Vec<(usize, usize)> = Vec::new();
    for (k, &(mx, my)) in sub.iter().enumerate() {
        coarse.for_each_near(mx, my, window, |j| {
            let (rx, ry) = ctx.ref_xy[j];
            if (rx - mx).powi(2) + (ry - my).powi(2) <= window * window {
                pairs.push((k, j));
            }
        });
    }
    if pairs.is_empty() {
        return Vec::new();
    }
    // Peaks over all rotations: (votes, phi, tx, ty).
    let mut peaks: Vec<(u32, f64, f64, f64)> = Vec::new();
    // Votes land in a dense grid of tolerance-sized cells over the translations of this
    // rotation step (a few thousand cells), cleared between steps.
    let mut ts: Vec<(f64, f64)> = Vec::with_capacity(pairs.len());
    let mut grid: Vec<(u32, f64, f64)> = Vec::new();
    let mut occupied: Vec<usize> = Vec::new();
    let mut blocks: Vec<(u32, f64, f64)> = Vec::new();
    for r in 0..n_rot {
        if ctx.out_of_time() {
            break;
        }
        let phi = if n_rot == 1 { 0.0 } else { -max_rot + 2.0 * max_rot * r as f64 / (n_rot - 1) as f64 };
        let (s, c) = phi.sin_cos();
        ts.clear();
        let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for &(k, j) in &pairs {
            let (mx, my) = sub[k];
            let (rx, ry) = ctx.ref_xy[j];
            let t = (mx - (c * rx - s * ry), my - (s * rx + c * ry));
            (x0, y0, x1, y1) = (x0.min(t.0), y0.min(t.1), x1.max(t.0), y1.max(t.1));
            ts.push(t);
        }
        let gx = ((x1 - x0) / tol) as usize + 2;
        let gy = ((y1 - y0) / tol) as usize + 2;
        // Block sums (votes, sum tx, sum ty) of the 2x2 cells anchored at each occupied cell.
        blocks.clear();
        if gx.saturating_mul(gy) <= MAX_GRID_CELLS {
            grid.clear();
            grid.resize(gx * gy, (0, 0.0, 0.0));
            occupied.clear();
            for &(tx, ty) in &ts {
                let idx = ((ty - y0) / tol) as usize * gx + ((tx - x0) / tol) as usize;
                let e = &mut grid[idx];
                if e.0 == 0 {
                    occupied.push(idx);
                }
                e.0 += 1;
                e.1 += tx;
                e.2 += ty;
            }
            // The padding keeps +1 and +gx in range.
            for &idx in &occupied {
                let mut b = (0u32, 0.0, 0.0);
                for d in [0, 1, gx, gx + 1] {
                    let (cnt, a, c2) = grid[idx + d];
                    b = (b.0 + cnt, b.1 + a, b.2 + c2);
                }
                blocks.push(b);
            }
        } else {
            // A translation range too wide for a dense grid (an enormous field for the
            // tolerance): the same cells, found by sorting their keys.
            let mut keyed: Vec<((i64, i64), f64, f64)> =
                ts.iter().map(|&(tx, ty)| ((((tx - x0) / tol) as i64, ((ty - y0) / tol) as i64), tx, ty)).collect();
            keyed.sort_by_key(|k| k.0);
            let mut cells: Vec<(Cell, Block)> = Vec::new();
            for (k, tx, ty) in keyed {
                match cells.last_mut() {
                    Some((last, c)) if *last == k => *c = (c.0 + 1, c.1 + tx, c.2 + ty),
                    _ => cells.push((k, (1, tx, ty))),
                }
            }
            let find = |k: (i64, i64)| cells.binary_search_by(|c| c.0.cmp(&k)).ok().map(|i| cells[i].1);
            for &((ix, iy), _) in &cells {
                let mut b = (0u32, 0.0, 0.0);
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    if let Some((cnt, a, c2)) = find((ix + dx, iy + dy)) {
                        b = (b.0 + cnt, b.1 + a, b.2 + c2);
                    }
                }
                blocks.push(b);
            }
        }
        for &(v, sx, sy) in &blocks {
            if peaks.len() < MAX_PEAKS || v > peaks[peaks.len() - 1].0 {
                let cand = (v, phi, sx / v as f64, sy / v as f64);
                // Skip near-duplicates of a stronger peak (same rotation step, adjacent cells).
                if peaks.iter().any(|p| {
                    p.1 == phi && (p.2 - cand.2).abs() < 2.0 * tol && (p.3 - cand.3).abs() < 2.0 * tol && p.0 >= v
                }) {
                    continue;
                }
                peaks.push(cand);
                peaks.sort_by_key(|p| std::cmp::Reverse(p.0));
                peaks.truncate(MAX_PEAKS);
            }
        }
    }
    // Independent hypotheses searched: rotation steps times translation cells in the window.
    let hypotheses = n_rot as f64 * (window / tol).powi(2);
    // The fewest confirmed stars that could be significant: peaks that cannot reach it (allowing
    // a factor of two, and scaling from the voting subset to all measured stars) are skipped.
    let n_all = ctx.measured.len();
    let k_min = (1..=n_all)
        .find(|&k| {
            crate::significance::false_alarm(n_all, k, ctx.p_coincidence, hypotheses) <= ctx.config.max_false_alarm
        })
        .unwrap_or(n_all + 1);
    let scale = n_all as f64 / sub.len() as f64;
    let mut out: Vec<Candidate> = Vec::new();
    // Solutions already confirmed: two hypotheses are the same solution when they put every
    // voting star within the tolerance of the same place in the reference frame.
    let mut seen: Vec<(f64, f64, f64)> = Vec::new();
    let same = |a: &(f64, f64, f64), b: &(f64, f64, f64)| {
        let (sa, ca) = a.0.sin_cos();
        let (sb, cb) = b.0.sin_cos();
        sub.iter().all(|&(mx, my)| {
            let (ax, ay) = (mx - a.1, my - a.2);
            let (bx, by) = (mx - b.1, my - b.2);
            let (ux, uy) = (ca * ax + sa * ay, -sa * ax + ca * ay);
            let (vx, vy) = (cb * bx + sb * by, -sb * bx + cb * by);
            (ux - vx).hypot(uy - vy) < tol
        })
    };
    for (votes, phi, tx, ty) in peaks {
        if 2.0 * votes as f64 * scale < k_min as f64 {
            continue;
        }
        // The same solution seen at a neighbouring rotation step: confirmed once is enough.
        let here = (phi, tx, ty);
        if seen.iter().any(|s| same(s, &here)) {
            continue;
        }
        if let Some(c) = ctx.confirm(phi, tx, ty, hypotheses, method) {
            seen.push(here);
            // A confirmation that drifted to a better solution also covers that solution's peak;
            // one that found less than its votes promised does not.
            if c.pairs.len() >= votes as usize {
                seen.push((c.fit.rotation_rad, c.fit.tx, c.fit.ty));
            }
            // Drop candidates that reproduce one already confirmed (same pairs).
            if !out.iter().any(|o| o.pairs == c.pairs) {
                out.push(c);
            }
        }
    }
    out
}
