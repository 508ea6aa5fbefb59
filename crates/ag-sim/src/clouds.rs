//! Transparency as a time series: clouds that come and go during an OB.
//!
//! A [`Clouds`] is a list of nodes (seconds since the OB's start, transparency), interpolated
//! linearly in magnitudes (extinction) between them and held constant beyond the first and the
//! last. Its text form, `t:transparency,t:transparency,...` (e.g. `0:0.01,420:0.01,480:0.6`), is
//! what a scenario's replay line carries. The camera renders each exposure with the series'
//! mean over the exposure.

use std::fmt;
use std::str::FromStr;

/// A transparency time series (see the module).
#[derive(Debug, Clone, PartialEq)]
pub struct Clouds {
    nodes: Vec<(f64, f64)>,
}

/// The faintest transparency a series may hold (10 magnitudes of extinction).
pub const MIN_TRANSPARENCY: f64 = 1e-4;

/// The longest series (s after the OB's start): a night.
pub const MAX_SECONDS: f64 = 86_400.0;

/// A series that cannot be: the reason names the node at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("clouds: {0}")]
pub struct CloudsError(String);

impl Clouds {
    /// A series from its nodes: at least one, times from 0 to [`MAX_SECONDS`] strictly
    /// increasing, transparencies in [`MIN_TRANSPARENCY`]..1.
    pub fn new(nodes: Vec<(f64, f64)>) -> Result<Self, CloudsError> {
        if nodes.is_empty() {
            return Err(CloudsError("no nodes".into()));
        }
        for (k, &(t, v)) in nodes.iter().enumerate() {
            if !(t.is_finite() && (0.0..=MAX_SECONDS).contains(&t)) {
                return Err(CloudsError(format!("node {k}: time {t} s is not in 0..{MAX_SECONDS} s")));
            }
            if !(v.is_finite() && (MIN_TRANSPARENCY..=1.0).contains(&v)) {
                return Err(CloudsError(format!("node {k}: transparency {v} is not in {MIN_TRANSPARENCY}..1")));
            }
            if k > 0 && t <= nodes[k - 1].0 {
                return Err(CloudsError(format!("node {k}: time {t} s does not follow {} s", nodes[k - 1].0)));
            }
        }
        Ok(Clouds { nodes })
    }

    /// The same transparency all along.
    pub fn constant(transparency: f64) -> Result<Self, CloudsError> {
        Clouds::new(vec![(0.0, transparency)])
    }

    /// The nodes.
    pub fn nodes(&self) -> &[(f64, f64)] {
        &self.nodes
    }

    /// The transparency `t` seconds after the OB's start.
    pub fn at(&self, t: f64) -> f64 {
        let n = &self.nodes;
        let k = n.partition_point(|&(tk, _)| tk <= t);
        if k == 0 {
            return n[0].1;
        }
        if k == n.len() {
            return n[k - 1].1;
        }
        let ((t0, v0), (t1, v1)) = (n[k - 1], n[k]);
        let f = (t - t0) / (t1 - t0);
        (v0.ln() + f * (v1.ln() - v0.ln())).exp()
    }

    /// The mean transparency over `t0..t1` seconds (the light an exposure collects), by the
    /// midpoint rule on 32 steps; the value at `t0` for an empty interval.
    pub fn mean(&self, t0: f64, t1: f64) -> f64 {
        if t1.partial_cmp(&t0) != Some(std::cmp::Ordering::Greater) {
            return self.at(t0);
        }
        let steps = 32;
        let dt = (t1 - t0) / steps as f64;
        (0..steps).map(|k| self.at(t0 + (k as f64 + 0.5) * dt)).sum::<f64>() / steps as f64
    }

    /// The first time from `t` on at which the transparency is at least `level` (s), if any:
    /// for reports ("the cloud cleared after ...").
    pub fn clears_at(&self, t: f64, level: f64) -> Option<f64> {
        if self.at(t) >= level {
            return Some(t);
        }
        let mut prev = (t, self.at(t));
        for &(tk, vk) in self.nodes.iter().filter(|&&(tk, _)| tk > t) {
            if vk >= level {
                // Between prev and this node, in magnitudes.
                let f = (level.ln() - prev.1.ln()) / (vk.ln() - prev.1.ln());
                return Some(prev.0 + f * (tk - prev.0));
            }
            prev = (tk, vk);
        }
        None
    }
}

impl fmt::Display for Clouds {
    /// `t:transparency,...` in the numbers' shortest exact forms, so that a replay is exact.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (k, (t, v)) in self.nodes.iter().enumerate() {
            if k > 0 {
                write!(f, ",")?;
            }
            write!(f, "{t}:{v}")?;
        }
        Ok(())
    }
}

impl FromStr for Clouds {
    type Err = CloudsError;

    fn from_str(s: &str) -> Result<Self, CloudsError> {
        let mut nodes = Vec::new();
        for (k, part) in s.split(',').enumerate() {
            let (t, v) = part
                .trim()
                .split_once(':')
                .ok_or_else(|| CloudsError(format!("node {k} {part:?} is not seconds:transparency")))?;
            let num = |x: &str, what: &str| {
                x.trim().parse::<f64>().map_err(|_| CloudsError(format!("node {k}: {what} {x:?} is not a number")))
            };
            nodes.push((num(t, "time")?, num(v, "transparency")?));
        }
        Clouds::new(nodes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_in_magnitudes_and_holds_beyond_the_ends() {
        let c: Clouds = "0:0.01,100:1".parse().unwrap();
        assert_eq!(c.at(-5.0), 0.01);
        assert_eq!(c.at(500.0), 1.0);
        // Halfway in time is halfway in magnitudes: 2.5 of 5 mag, a transparency of 0.1.
        assert!((c.at(50.0) - 0.1).abs() < 1e-12);
        // The mean over the ramp is the integral of 10^(-2 + t/50) / 100 = (1 - 0.01) / ln(100).
        let exact = 0.99 / 100f64.ln();
        assert!((c.mean(0.0, 100.0) - exact).abs() < 1e-3 * exact, "{}", c.mean(0.0, 100.0));
        assert!((c.clears_at(0.0, 0.1).unwrap() - 50.0).abs() < 1e-9);
        assert_eq!(c.clears_at(0.0, 1.5), None);
        assert_eq!(c.to_string().parse::<Clouds>().unwrap(), c);
    }

    #[test]
    fn refuses_series_that_cannot_be_naming_the_node() {
        for (bad, says) in [
            ("", "node 0"),
            ("0:0.5,0:0.6", "node 1: time 0 s does not follow 0 s"),
            ("0:1.5", "transparency 1.5"),
            ("0:NaN", "transparency NaN"),
            ("-1:0.5", "time -1 s"),
            ("0:0.5,1e9:0.5", "time 1000000000 s"),
            ("5", "is not seconds:transparency"),
            ("a:0.5", "time \"a\" is not a number"),
        ] {
            let e = bad.parse::<Clouds>().unwrap_err().to_string();
            assert!(e.contains(says), "{bad:?}: {e}");
        }
    }
}
