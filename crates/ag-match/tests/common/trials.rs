//! Seeded matching scenarios with known truth (issue 4's acceptance trials). Units: arcsec.
//! Used by the tests, the benchmark and `examples/trials.rs`.
#![allow(dead_code)]

use ag_match::Point;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, Normal};

/// The LIFU AG field: 1072 x 977 px at 0.229 arcsec/px.
pub const FIELD_W: f64 = 245.5;
pub const FIELD_H: f64 = 223.7;
/// Plate y of the LIFU AG centre, -74 mm at 56.7 um/arcsec, in arcsec.
pub const OFF_AXIS_Y: f64 = -74_000.0 / 56.7;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scenario {
    /// 30 detections against 300 reference stars.
    Typical,
    /// 300 detections against 5000 reference stars.
    Crowded,
    /// 3 to 5 detections, one spurious or one missing.
    Sparse,
    /// Typical, with the field at plate y = -74 mm and rotation about the plate origin.
    OffAxis,
    /// Exactly two genuine detections in a sparse field.
    TwoStars,
}

pub struct Trial {
    pub measured: Vec<Point>,
    pub reference: Vec<Point>,
    /// measured = R(phi) reference + t.
    pub phi: f64,
    pub tx: f64,
    pub ty: f64,
    /// For each measured star, the reference star it is (None = spurious).
    pub truth: Vec<Option<usize>>,
}

impl Trial {
    /// Where the true transform puts a reference point.
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let (s, c) = self.phi.sin_cos();
        (c * x - s * y + self.tx, s * x + c * y + self.ty)
    }
}

/// Magnitudes from a luminosity function rising 0.35 dex per magnitude (star counts at high
/// Galactic latitude), between 12 and 21.
fn magnitude(rng: &mut ChaCha20Rng) -> f64 {
    let k = 0.35 * std::f64::consts::LN_10;
    let (lo, hi) = (12.0, 21.0);
    let u: f64 = rng.gen();
    let a = (k * lo).exp();
    let b = (k * hi).exp();
    (a + u * (b - a)).ln() / k
}

pub fn generate(scenario: Scenario, seed: u64) -> Trial {
    let mut rng = ChaCha20Rng::seed_from_u64(seed ^ (scenario as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    loop {
        if let Some(t) = try_generate(scenario, &mut rng) {
            return t;
        }
    }
}

fn try_generate(scenario: Scenario, rng: &mut ChaCha20Rng) -> Option<Trial> {
    let noise = Normal::new(0.0, 0.15).unwrap();
    let (n_ref, n_det, centre_y) = match scenario {
        Scenario::Typical => (300, 30, 0.0),
        Scenario::Crowded => (5000, 300, 0.0),
        Scenario::Sparse => (rng.gen_range(6..12), 0, 0.0),
        Scenario::OffAxis => (300, 30, OFF_AXIS_Y),
        Scenario::TwoStars => (rng.gen_range(4..12), 2, 0.0),
    };
    // The catalogue covers the detector plus a 60 arcsec margin (the prior's reach).
    let margin = 60.0;
    let (w, h) = (FIELD_W + 2.0 * margin, FIELD_H + 2.0 * margin);
    let reference: Vec<Point> = (0..n_ref)
        .map(|_| Point {
            x: rng.gen_range(-w / 2.0..w / 2.0),
            y: centre_y + rng.gen_range(-h / 2.0..h / 2.0),
            mag: Some(magnitude(rng)),
        })
        .collect();
    let phi = rng.gen_range(-1.0f64..1.0).to_radians();
    let (r, a) = (30.0 * rng.gen::<f64>().sqrt(), rng.gen_range(0.0..std::f64::consts::TAU));
    // The field moves by (r cos a, r sin a) at its centre, whatever the rotation about the origin.
    let (s, c) = phi.sin_cos();
    let (fcx, fcy) = (0.0, centre_y);
    let tx = fcx + r * a.cos() - (c * fcx - s * fcy);
    let ty = fcy + r * a.sin() - (s * fcx + c * fcy);
    let on_detector = |x: f64, y: f64| x.abs() <= FIELD_W / 2.0 && (y - centre_y).abs() <= FIELD_H / 2.0;
    let mut inside: Vec<(usize, f64, f64)> = Vec::new();
    for (j, p) in reference.iter().enumerate() {
        let (x, y) = (c * p.x - s * p.y + tx, s * p.x + c * p.y + ty);
        if on_detector(x, y) {
            inside.push((j, x, y));
        }
    }
    // Stars closer than 1.5 arcsec to another are blends on a real detector (and flagged as close
    // neighbours by the detection): they do not appear as separate, clean detections.
    // (A sweep in x: only stars within 1.5 arcsec in x can be within 1.5 arcsec.)
    let mut by_x = inside.clone();
    by_x.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mut blended = std::collections::HashSet::new();
    for (i, &(j, x, y)) in by_x.iter().enumerate() {
        for &(k, u, v) in by_x[i + 1..].iter().take_while(|s| s.1 - x < 1.5) {
            if (u - x).hypot(v - y) < 1.5 {
                blended.insert(j);
                blended.insert(k);
            }
        }
    }
    inside.retain(|s| !blended.contains(&s.0));
    inside.sort_by(|a, b| reference[a.0].mag.unwrap().total_cmp(&reference[b.0].mag.unwrap()));
    let mut measured = Vec::new();
    let mut truth = Vec::new();
    let add_genuine =
        |j: usize, x: f64, y: f64, rng: &mut ChaCha20Rng, measured: &mut Vec<Point>, truth: &mut Vec<Option<usize>>| {
            measured.push(Point {
                x: x + noise.sample(rng),
                y: y + noise.sample(rng),
                mag: Some(reference[j].mag.unwrap() + 0.3 * noise.sample(rng) / 0.15),
            });
            truth.push(Some(j));
        };
    let spurious = |rng: &mut ChaCha20Rng, measured: &mut Vec<Point>, truth: &mut Vec<Option<usize>>| {
        measured.push(Point {
            x: rng.gen_range(-FIELD_W / 2.0..FIELD_W / 2.0),
            y: centre_y + rng.gen_range(-FIELD_H / 2.0..FIELD_H / 2.0),
            mag: Some(rng.gen_range(14.0..21.0)),
        });
        truth.push(None);
    };
    match scenario {
        Scenario::Typical | Scenario::Crowded | Scenario::OffAxis => {
            let n_spurious = (n_det as f64 * 0.15).round() as usize;
            let n_true = n_det - n_spurious;
            for &(j, x, y) in &inside {
                if truth.len() == n_true {
                    break;
                }
                if rng.gen_bool(0.8) {
                    add_genuine(j, x, y, rng, &mut measured, &mut truth);
                }
            }
            if truth.len() < n_true {
                return None;
            }
            for _ in 0..n_spurious {
                spurious(rng, &mut measured, &mut truth);
            }
        }
        Scenario::Sparse => {
            if inside.len() < 3 || inside.len() > 5 {
                return None;
            }
            for &(j, x, y) in &inside {
                add_genuine(j, x, y, rng, &mut measured, &mut truth);
            }
            if rng.gen_bool(0.5) && measured.len() > 3 {
                let k = rng.gen_range(0..measured.len());
                measured.remove(k);
                truth.remove(k);
            } else if measured.len() < 5 {
                spurious(rng, &mut measured, &mut truth);
            } else {
                let k = rng.gen_range(0..measured.len());
                measured.remove(k);
                truth.remove(k);
            }
        }
        Scenario::TwoStars => {
            if inside.len() < 2 {
                return None;
            }
            for &(j, x, y) in inside.iter().take(2) {
                add_genuine(j, x, y, rng, &mut measured, &mut truth);
            }
        }
    }
    // Shuffle the measured list (detections are not sorted by truth).
    for i in (1..measured.len()).rev() {
        let k = rng.gen_range(0..=i);
        measured.swap(i, k);
        truth.swap(i, k);
    }
    Some(Trial { measured, reference, phi, tx, ty, truth })
}

/// Outcome of one trial.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Correct,
    /// Accepted, but wrong: the one outcome that must never happen.
    Wrong,
    Refused,
}

/// Judge a result: correct if at least 90 % of the confirmed pairs are true pairs (a spurious
/// detection may coincide with an unrelated catalogue star) and the transform reproduces the
/// matched stars: at their centroid it agrees with the truth to 0.5 arcsec. Accepted otherwise,
/// it is wrong. (How well rotation is known away from the matched stars is a matter of their
/// leverage, reported by the fit's covariance, not of the identification.)
pub fn judge(t: &Trial, r: &ag_match::MatchResult) -> Verdict {
    if r.status != ag_match::MatchStatus::Matched {
        return Verdict::Refused;
    }
    let Some(fit) = &r.fit else { return Verdict::Wrong };
    if r.pairs.is_empty() {
        return Verdict::Wrong;
    }
    let good = r.pairs.iter().filter(|&&(i, j)| t.truth[i] == Some(j)).count();
    let n = r.pairs.len() as f64;
    let (rx, ry) = (
        r.pairs.iter().map(|&(_, j)| t.reference[j].x).sum::<f64>() / n,
        r.pairs.iter().map(|&(_, j)| t.reference[j].y).sum::<f64>() / n,
    );
    let (ex, ey) = fit.apply(rx, ry);
    let (tx, ty) = t.apply(rx, ry);
    let err = (ex - tx).hypot(ey - ty);
    if err < 0.5 && good * 10 >= r.pairs.len() * 9 {
        Verdict::Correct
    } else {
        Verdict::Wrong
    }
}
