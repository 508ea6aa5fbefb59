//! The matcher: configuration, candidate confirmation, significance, ambiguity, and `auto`.

use std::time::{Duration, Instant};

use crate::hash::{HashConfig, HashIndex};
use crate::index::Grid;
use crate::rigid::{fit_rigid, PointPair, RigidConfig, RigidFit};
use crate::significance::false_alarm;
use crate::MatchError;

/// A point with an optional magnitude (brighter = smaller). Identity is its index in its list.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// Magnitude, if known (used to order stars by merit).
    pub mag: Option<f64>,
}

/// Which algorithm produced a result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatchMethod {
    /// Prior-driven rotation and translation voting.
    Vote,
    /// Four-star asterism hashing (blind).
    Hash,
    /// Voting with a widened prior (after the hash failed).
    WideVote,
}

impl MatchMethod {
    /// Lower-case name, as written in JSON.
    pub fn name(&self) -> &'static str {
        match self {
            MatchMethod::Vote => "vote",
            MatchMethod::Hash => "hash",
            MatchMethod::WideVote => "wide_vote",
        }
    }
}

/// Outcome class.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatchStatus {
    /// One significant solution.
    Matched,
    /// Two or more distinct significant solutions: the matcher refuses to guess.
    Ambiguous,
    /// No significant solution.
    NoMatch,
}

impl MatchStatus {
    /// Lower-case name, as written in JSON.
    pub fn name(&self) -> &'static str {
        match self {
            MatchStatus::Matched => "matched",
            MatchStatus::Ambiguous => "ambiguous",
            MatchStatus::NoMatch => "no_match",
        }
    }
}

/// Matcher settings. Distances are in the caller's unit; the defaults assume arcsec.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchConfig {
    /// Match radius: a measured star confirms a reference star within this distance.
    pub tolerance: f64,
    /// Prior: the largest displacement of the field (pointing error).
    pub max_shift: f64,
    /// Prior: the largest rotation (radians).
    pub max_rotation_rad: f64,
    /// Largest accepted false-alarm probability.
    pub max_false_alarm: f64,
    /// Time limit for one call (the paper: 10 s per frame).
    pub time_limit: Duration,
    /// Voting uses at most this many measured stars (the brightest, if magnitudes are given).
    pub vote_max_measured: usize,
    /// Widening factors for the last `auto` stage (shift, rotation).
    pub wide_factor: (f64, f64),
    /// Asterism-hash settings.
    pub hash: HashConfig,
}

impl Default for MatchConfig {
    fn default() -> Self {
        MatchConfig {
            tolerance: 1.0,
            max_shift: 30.0,
            max_rotation_rad: 1.0f64.to_radians(),
            max_false_alarm: 1e-3,
            time_limit: Duration::from_secs(10),
            vote_max_measured: 40,
            wide_factor: (4.0, 3.0),
            hash: HashConfig::default(),
        }
    }
}

impl MatchConfig {
    pub(crate) fn validate(&self) -> Result<(), MatchError> {
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(MatchError::Config(format!("{name} must be positive and finite, got {v}")))
            }
        };
        pos("tolerance", self.tolerance)?;
        pos("max_shift", self.max_shift)?;
        if !(self.max_rotation_rad.is_finite() && self.max_rotation_rad >= 0.0 && self.max_rotation_rad < 1.0) {
            return Err(MatchError::Config(format!(
                "max_rotation must be in [0, 57) deg, got {} rad",
                self.max_rotation_rad
            )));
        }
        if !(self.max_false_alarm > 0.0 && self.max_false_alarm < 1.0) {
            return Err(MatchError::Config(format!("max_false_alarm must be in (0, 1), got {}", self.max_false_alarm)));
        }
        self.hash.validate()
    }
}

/// The result of a match.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchResult {
    /// Outcome.
    pub status: MatchStatus,
    /// The method of the reported solution (the best candidate, also for `ambiguous`).
    pub method: Option<MatchMethod>,
    /// The rigid fit over all confirmed pairs.
    pub fit: Option<RigidFit>,
    /// Confirmed (measured index, reference index) pairs.
    pub pairs: Vec<(usize, usize)>,
    /// False-alarm probability of the reported solution.
    pub false_alarm_probability: f64,
    /// Time spent matching.
    pub elapsed: Duration,
    /// Why, in words (for operators).
    pub message: String,
}

/// A confirmed candidate.
#[derive(Debug, Clone)]
pub(crate) struct Candidate {
    pub fit: RigidFit,
    pub pairs: Vec<(usize, usize)>,
    pub fap: f64,
    pub method: MatchMethod,
}

/// Shared state of one match call: inputs, indexes and the significance model.
pub(crate) struct Context<'a> {
    pub measured: &'a [Point],
    pub reference: &'a [Point],
    pub ref_xy: Vec<(f64, f64)>,
    pub fine: Grid,
    pub config: &'a MatchConfig,
    /// Chance of a coincidence within the tolerance, per measured star.
    pub p_coincidence: f64,
    pub start: Instant,
}

impl<'a> Context<'a> {
    pub(crate) fn new(measured: &'a [Point], reference: &'a [Point], config: &'a MatchConfig) -> Self {
        let ref_xy: Vec<(f64, f64)> = reference.iter().map(|p| (p.x, p.y)).collect();
        let fine = Grid::new(&ref_xy, 2.0 * config.tolerance);
        // Reference density over the catalogue's bounding box (at least a tolerance wide).
        let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for &(x, y) in &ref_xy {
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
        let t = config.tolerance;
        let area = ((x1 - x0).max(0.0) + 2.0 * t) * ((y1 - y0).max(0.0) + 2.0 * t);
        let rho = if reference.is_empty() { 0.0 } else { reference.len() as f64 / area };
        let p_coincidence = -(-rho * std::f64::consts::PI * t * t).exp_m1();
        Context { measured, reference, ref_xy, fine, config, p_coincidence, start: Instant::now() }
    }

    pub(crate) fn out_of_time(&self) -> bool {
        self.start.elapsed() > self.config.time_limit
    }

    /// One-to-one pairs within the tolerance under transform (phi, tx, ty): greedy by distance.
    pub(crate) fn associate(&self, phi: f64, tx: f64, ty: f64, tol: f64) -> Vec<(usize, usize, f64)> {
        let (s, c) = phi.sin_cos();
        let mut cand = Vec::new();
        for (i, m) in self.measured.iter().enumerate() {
            // Measured point taken back into the reference frame.
            let (dx, dy) = (m.x - tx, m.y - ty);
            let (rx, ry) = (c * dx + s * dy, -s * dx + c * dy);
            self.fine.for_each_near(rx, ry, tol, |j| {
                let (x, y) = self.ref_xy[j];
                let d = ((x - rx).powi(2) + (y - ry).powi(2)).sqrt();
                if d <= tol {
                    cand.push((i, j, d));
                }
            });
        }
        cand.sort_by(|a, b| a.2.total_cmp(&b.2));
        let mut used_m = vec![false; self.measured.len()];
        let mut used_r = vec![false; self.reference.len()];
        let mut out = Vec::new();
        for (i, j, d) in cand {
            if !used_m[i] && !used_r[j] {
                used_m[i] = true;
                used_r[j] = true;
                out.push((i, j, d));
            }
        }
        out
    }

    /// From a rough transform, confirm: associate, refit on the pairs, associate again, refit.
    pub(crate) fn confirm(
        &self,
        phi: f64,
        tx: f64,
        ty: f64,
        hypotheses: f64,
        method: MatchMethod,
    ) -> Option<Candidate> {
        let tol = self.config.tolerance;
        let (mut phi, mut tx, mut ty) = (phi, tx, ty);
        let mut fit = None;
        let mut pairs = Vec::new();
        for _ in 0..3 {
            let assoc = self.associate(phi, tx, ty, tol);
            if assoc.is_empty() {
                return None;
            }
            let pp: Vec<PointPair> = assoc
                .iter()
                .map(|&(i, j, _)| {
                    PointPair::new(self.reference[j].x, self.reference[j].y, self.measured[i].x, self.measured[i].y)
                })
                .collect();
            let mut cfg = RigidConfig::default();
            // Rotation from fewer than three stars is only as good as the prior: keep the prior's.
            if pp.len() < 2 {
                cfg.max_iterations = 1;
            }
            let f = fit_rigid(&pp, &cfg).ok()?;
            let same = pairs.len() == assoc.len()
                && pairs
                    .iter()
                    .zip(&assoc)
                    .all(|(a, b): (&(usize, usize), &(usize, usize, f64))| a.0 == b.0 && a.1 == b.1);
            pairs = assoc.iter().map(|&(i, j, _)| (i, j)).collect();
            if f.rotation_solved {
                phi = f.rotation_rad;
            }
            tx = f.tx;
            ty = f.ty;
            if !f.rotation_solved {
                // Translation-only fit about the origin with the prior rotation kept.
                let (s, c) = phi.sin_cos();
                let n = pp.len() as f64;
                tx = pp.iter().map(|p| p.mx - (c * p.rx - s * p.ry)).sum::<f64>() / n;
                ty = pp.iter().map(|p| p.my - (s * p.rx + c * p.ry)).sum::<f64>() / n;
            }
            fit = Some(f);
            if same {
                break;
            }
            // Hopeless candidates (not significant even if refinement found two more pairs) are
            // not refined further.
            if false_alarm(self.measured.len(), pairs.len() + 2, self.p_coincidence, hypotheses)
                > self.config.max_false_alarm
            {
                break;
            }
        }
        let mut fit = fit?;
        // With enough pairs, tighten the association radius to four times the Rayleigh sigma
        // of the residuals (median / 1.177), so chance coincidences of spurious detections with
        // unrelated reference stars within the tolerance are dropped.
        if pairs.len() >= 6 && fit.rotation_solved {
            let mut r: Vec<f64> = fit.residuals.iter().copied().filter(|v| v.is_finite()).collect();
            r.sort_by(|a, b| a.total_cmp(b));
            let radius = (4.0 * r[r.len() / 2] / 1.177).clamp(0.25 * tol, tol);
            if radius < tol {
                let assoc = self.associate(phi, tx, ty, radius);
                if assoc.len() >= 3 {
                    let pp: Vec<PointPair> = assoc
                        .iter()
                        .map(|&(i, j, _)| {
                            PointPair::new(
                                self.reference[j].x,
                                self.reference[j].y,
                                self.measured[i].x,
                                self.measured[i].y,
                            )
                        })
                        .collect();
                    if let Ok(f) = fit_rigid(&pp, &RigidConfig::default()) {
                        pairs = assoc.iter().map(|&(i, j, _)| (i, j)).collect();
                        phi = f.rotation_rad;
                        tx = f.tx;
                        ty = f.ty;
                        fit = f;
                    }
                }
            }
        }
        // Too little leverage for the data to say more about rotation than the prior does (a
        // compact group of matched stars): keep the prior's centre, zero, and fit translation.
        if fit.rotation_solved {
            let n = pairs.len() as f64;
            let sigma_phi = fit.rms.max(0.1 * tol) / (fit.lever_arm * n.sqrt()).max(1e-300);
            if sigma_phi > 0.5 * self.config.max_rotation_rad.max(1e-6) {
                phi = 0.0;
                let (s, c) = (0.0f64, 1.0f64);
                tx = pairs
                    .iter()
                    .map(|&(i, j)| self.measured[i].x - (c * self.reference[j].x - s * self.reference[j].y))
                    .sum::<f64>()
                    / n;
                ty = pairs
                    .iter()
                    .map(|&(i, j)| self.measured[i].y - (s * self.reference[j].x + c * self.reference[j].y))
                    .sum::<f64>()
                    / n;
                fit.rotation_solved = false;
            }
        }
        fit.rotation_rad = phi;
        fit.tx = tx;
        fit.ty = ty;
        let fap = false_alarm(self.measured.len(), pairs.len(), self.p_coincidence, hypotheses);
        Some(Candidate { fit, pairs, fap, method })
    }

    /// Where a transform puts the measured centroid back in the reference frame.
    pub(crate) fn centroid_image(&self, c: &Candidate) -> (f64, f64) {
        let n = self.measured.len().max(1) as f64;
        let (mx, my) =
            (self.measured.iter().map(|p| p.x).sum::<f64>() / n, self.measured.iter().map(|p| p.y).sum::<f64>() / n);
        let (s, co) = c.fit.rotation_rad.sin_cos();
        let (dx, dy) = (mx - c.fit.tx, my - c.fit.ty);
        (co * dx + s * dy, -s * dx + co * dy)
    }
}

/// Pick the best candidate and decide: matched, ambiguous or no match.
pub(crate) fn decide(ctx: &Context, mut cands: Vec<Candidate>) -> MatchResult {
    let elapsed = ctx.start.elapsed();
    cands.sort_by(|a, b| b.pairs.len().cmp(&a.pairs.len()).then(a.fit.rms.total_cmp(&b.fit.rms)));
    let Some(best) = cands.first().cloned() else {
        return MatchResult {
            status: MatchStatus::NoMatch,
            method: None,
            fit: None,
            pairs: vec![],
            false_alarm_probability: 1.0,
            elapsed,
            message: "no candidate transform".into(),
        };
    };
    let with_best = |status: MatchStatus, message: String| MatchResult {
        status,
        method: Some(best.method),
        fit: Some(best.fit.clone()),
        pairs: best.pairs.clone(),
        false_alarm_probability: best.fap,
        elapsed,
        message,
    };
    let significant = best.fap <= ctx.config.max_false_alarm;
    if !significant {
        let message = format!(
            "best candidate confirms {} of {} stars; false-alarm probability {:.2e} above {:.0e}",
            best.pairs.len(),
            ctx.measured.len(),
            best.fap,
            ctx.config.max_false_alarm
        );
        return with_best(MatchStatus::NoMatch, message);
    }
    // A second significant solution that puts the field somewhere else: refuse to guess.
    let here = ctx.centroid_image(&best);
    let rival = cands.iter().skip(1).find(|c| {
        let there = ctx.centroid_image(c);
        // Distinct: it moves the field elsewhere and rests mostly on other measured stars (a
        // partial copy of the best solution, right near its pivot only, is not a rival).
        // Or it identifies a good part of the same stars differently (two reference stars a
        // couple of tolerances apart, with rotation taking up the difference).
        let shared = c.pairs.iter().filter(|p| best.pairs.iter().any(|q| q.0 == p.0)).count();
        let reassigned = c.pairs.iter().filter(|p| best.pairs.iter().any(|q| q.0 == p.0 && q.1 != p.1)).count();
        let far = ((here.0 - there.0).powi(2) + (here.1 - there.1).powi(2)).sqrt() > 2.0 * ctx.config.tolerance;
        let competitive = c.pairs.len() + 1 >= best.pairs.len();
        c.fap <= ctx.config.max_false_alarm
            && ((far && 2 * shared < c.pairs.len()) || (competitive && 4 * reassigned >= c.pairs.len()))
    });
    if let Some(r) = rival {
        let message = format!(
            "two distinct solutions are significant ({} pairs, FAP {:.1e}; {} pairs, FAP {:.1e})",
            best.pairs.len(),
            best.fap,
            r.pairs.len(),
            r.fap
        );
        return with_best(MatchStatus::Ambiguous, message);
    }
    let message = format!("{} of {} measured stars confirmed", best.pairs.len(), ctx.measured.len());
    with_best(MatchStatus::Matched, message)
}

/// The matcher front end.
#[derive(Debug, Clone, Default)]
pub struct Matcher {
    /// Settings.
    pub config: MatchConfig,
}

fn check_points(points: &[Point], what: &'static str) -> Result<(), MatchError> {
    for (i, p) in points.iter().enumerate() {
        if !(p.x.is_finite() && p.y.is_finite()) || p.mag.is_some_and(|m| !m.is_finite()) {
            return Err(MatchError::NonFinite { what, index: i });
        }
    }
    Ok(())
}

impl Matcher {
    /// A matcher with these settings.
    pub fn new(config: MatchConfig) -> Self {
        Matcher { config }
    }

    fn prepare<'a>(&'a self, measured: &'a [Point], reference: &'a [Point]) -> Result<Context<'a>, MatchError> {
        self.config.validate()?;
        check_points(measured, "measured point")?;
        check_points(reference, "reference point")?;
        Ok(Context::new(measured, reference, &self.config))
    }

    fn empty(measured: &[Point], reference: &[Point]) -> Option<MatchResult> {
        if measured.is_empty() || reference.is_empty() {
            let what = if measured.is_empty() { "no measured stars" } else { "no reference stars" };
            return Some(MatchResult {
                status: MatchStatus::NoMatch,
                method: None,
                fit: None,
                pairs: vec![],
                false_alarm_probability: 1.0,
                elapsed: Duration::ZERO,
                message: what.into(),
            });
        }
        None
    }

    /// Prior-driven voting only.
    pub fn vote(&self, measured: &[Point], reference: &[Point]) -> Result<MatchResult, MatchError> {
        if let Some(r) = Self::empty(measured, reference) {
            return Ok(r);
        }
        let ctx = self.prepare(measured, reference)?;
        let cands =
            crate::vote::candidates(&ctx, self.config.max_shift, self.config.max_rotation_rad, MatchMethod::Vote);
        Ok(decide(&ctx, cands))
    }

    /// Blind asterism hashing only, with a reference index built on the spot.
    pub fn hash(&self, measured: &[Point], reference: &[Point]) -> Result<MatchResult, MatchError> {
        if let Some(r) = Self::empty(measured, reference) {
            return Ok(r);
        }
        let ctx = self.prepare(measured, reference)?;
        let index = HashIndex::build(reference, None, &self.config.hash)?;
        let cands = crate::hash::candidates(&ctx, &index);
        Ok(decide(&ctx, cands))
    }

    /// Blind asterism hashing against a precomputed reference index.
    pub fn hash_with_index(
        &self,
        measured: &[Point],
        reference: &[Point],
        index: &HashIndex,
    ) -> Result<MatchResult, MatchError> {
        if let Some(r) = Self::empty(measured, reference) {
            return Ok(r);
        }
        let ctx = self.prepare(measured, reference)?;
        Ok(decide(&ctx, crate::hash::candidates(&ctx, index)))
    }

    /// `auto`: prior voting; if that finds nothing significant, hashes; then a wider prior.
    /// An ambiguous vote is final (a wider search cannot make it less ambiguous).
    pub fn auto(
        &self,
        measured: &[Point],
        reference: &[Point],
        index: Option<&HashIndex>,
    ) -> Result<MatchResult, MatchError> {
        if let Some(r) = Self::empty(measured, reference) {
            return Ok(r);
        }
        let ctx = self.prepare(measured, reference)?;
        let first = decide(
            &ctx,
            crate::vote::candidates(&ctx, self.config.max_shift, self.config.max_rotation_rad, MatchMethod::Vote),
        );
        if first.status != MatchStatus::NoMatch || ctx.out_of_time() {
            return Ok(first);
        }
        if measured.len() >= 4 {
            let built;
            let index = match index {
                Some(i) => i,
                None => {
                    built = HashIndex::build(reference, None, &self.config.hash)?;
                    &built
                }
            };
            let second = decide(&ctx, crate::hash::candidates(&ctx, index));
            if second.status != MatchStatus::NoMatch || ctx.out_of_time() {
                return Ok(MatchResult { elapsed: ctx.start.elapsed(), ..second });
            }
        }
        let (fs, fr) = self.config.wide_factor;
        let third = decide(
            &ctx,
            crate::vote::candidates(
                &ctx,
                self.config.max_shift * fs,
                (self.config.max_rotation_rad * fr).min(0.9),
                MatchMethod::WideVote,
            ),
        );
        if third.status == MatchStatus::NoMatch {
            return Ok(MatchResult { elapsed: ctx.start.elapsed(), ..first });
        }
        Ok(MatchResult { elapsed: ctx.start.elapsed(), ..third })
    }
}
