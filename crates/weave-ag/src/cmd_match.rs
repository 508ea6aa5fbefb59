//! `weave-ag match`: identify measured stars among reference stars and solve the rigid transform.

use std::path::Path;
use std::time::Duration;

use ag_match::{MatchConfig, MatchResult, Matcher, Point};
use anyhow::{bail, Context, Result};
use serde_json::json;

use crate::output::AtomicFile;

/// Options of the command, validated.
pub struct MatchOptions<'a> {
    pub measured: &'a Path,
    pub reference: &'a Path,
    pub method: &'a str,
    pub tolerance: f64,
    pub max_shift: f64,
    pub max_rotation_deg: f64,
    pub output: Option<&'a Path>,
}

/// Read a CSV with columns id, x, y and optionally mag.
fn read_points(path: &Path) -> Result<(Vec<String>, Vec<Point>)> {
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("opening {}", path.display()))?;
    let headers = reader.headers().with_context(|| format!("reading the header of {}", path.display()))?.clone();
    let col = |name: &str| headers.iter().position(|h| h == name);
    let (Some(ci), Some(cx), Some(cy)) = (col("id"), col("x"), col("y")) else {
        bail!("{}: the header must have the columns id, x, y (and optionally mag)", path.display());
    };
    let cm = col("mag");
    let (mut ids, mut pts) = (Vec::new(), Vec::new());
    for record in reader.records() {
        let record = record.with_context(|| format!("reading {}", path.display()))?;
        let line = record.position().map(|p| p.line()).unwrap_or(0);
        let num = |c: usize, name: &str| -> Result<f64> {
            let t = record.get(c).unwrap_or("");
            let v: f64 = t
                .parse()
                .map_err(|_| anyhow::anyhow!("{} line {line}, column {name}: {t:?} is not a number", path.display()))?;
            if !v.is_finite() {
                bail!("{} line {line}, column {name}: {t:?} is not finite", path.display());
            }
            Ok(v)
        };
        let mag = match cm {
            Some(c) if !record.get(c).unwrap_or("").is_empty() => Some(num(c, "mag")?),
            _ => None,
        };
        ids.push(record.get(ci).unwrap_or("").to_string());
        pts.push(Point { x: num(cx, "x")?, y: num(cy, "y")?, mag });
    }
    Ok((ids, pts))
}

/// Run the command.
pub fn run(o: &MatchOptions) -> Result<()> {
    if !(o.tolerance.is_finite() && o.tolerance > 0.0) {
        bail!("--tolerance must be a positive number, got {}", o.tolerance);
    }
    if !(o.max_shift.is_finite() && o.max_shift > 0.0) {
        bail!("--max-shift must be a positive number, got {}", o.max_shift);
    }
    if !(o.max_rotation_deg.is_finite() && (0.0..45.0).contains(&o.max_rotation_deg)) {
        bail!("--max-rotation must be in [0, 45) deg, got {}", o.max_rotation_deg);
    }
    let (mids, measured) = read_points(o.measured)?;
    let (rids, reference) = read_points(o.reference)?;
    let mut config = MatchConfig {
        tolerance: o.tolerance,
        max_shift: o.max_shift,
        max_rotation_rad: o.max_rotation_deg.to_radians(),
        time_limit: Duration::from_secs(10),
        ..MatchConfig::default()
    };
    // The hash's scale range follows the data, so any unit works: A-B separations from five
    // tolerances to the diagonal of the measured field.
    let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
    for p in &measured {
        (x0, y0, x1, y1) = (x0.min(p.x), y0.min(p.y), x1.max(p.x), y1.max(p.y));
    }
    config.hash.min_separation = 5.0 * o.tolerance;
    config.hash.max_separation = ((x1 - x0).hypot(y1 - y0) + 2.0 * o.tolerance).max(10.0 * o.tolerance);
    config.hash.max_quad_rms = 2.0 * o.tolerance;
    let matcher = Matcher::new(config);
    let result = match o.method {
        "auto" => matcher.auto(&measured, &reference, None),
        "vote" => matcher.vote(&measured, &reference),
        "hash" => matcher.hash(&measured, &reference),
        other => bail!("--method must be auto, hash or vote, got {other:?}"),
    }
    .map_err(|e| anyhow::anyhow!("matching: {e}"))?;
    let text = serde_json::to_string_pretty(&to_json(&result, &mids, &rids))? + "\n";
    match o.output {
        Some(path) => {
            let mut f = AtomicFile::create(path)?;
            std::io::Write::write_all(f.writer(), text.as_bytes())?;
            f.commit()
        }
        None => {
            print!("{text}");
            Ok(())
        }
    }
}

fn finite_or_null(v: f64) -> serde_json::Value {
    if v.is_finite() {
        json!(v)
    } else {
        serde_json::Value::Null
    }
}

fn to_json(r: &MatchResult, mids: &[String], rids: &[String]) -> serde_json::Value {
    let fit = r.fit.as_ref();
    json!({
        "status": r.status.name(),
        "method": r.method.map(|m| m.name()),
        "rotation_deg": fit.map(|f| f.rotation_rad.to_degrees()),
        "tx": fit.map(|f| f.tx),
        "ty": fit.map(|f| f.ty),
        "covariance": fit.map(|f| f.covariance.iter().map(|row| row.iter().map(|v| finite_or_null(*v)).collect::<Vec<_>>()).collect::<Vec<_>>()),
        "rms": fit.map(|f| finite_or_null(f.rms)),
        "n_matched": r.pairs.len(),
        "pairs": r.pairs.iter().map(|&(i, j)| json!([mids[i], rids[j]])).collect::<Vec<_>>(),
        "false_alarm_probability": r.false_alarm_probability,
        "elapsed_ms": r.elapsed.as_secs_f64() * 1e3,
        "rotation_vif": fit.map(|f| finite_or_null(f.rotation_vif)),
        "message": r.message,
    })
}
