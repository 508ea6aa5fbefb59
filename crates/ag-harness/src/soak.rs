//! A soak: a long simulated night of OBs one after another in one process, each with a seeded
//! random fault plan, and what must hold through it: every OB accounted for (a result, done or
//! failed with its reason; never an error or a panic), no correction beyond the gate, memory and
//! file descriptors flat. `examples/soak.rs` runs a night and prints the curve; `tests/soak.rs` a
//! short one.

use ag_telemetry::Phase;

use crate::{draw, run_scenario, Conditions, Result, SimulateOptions};

/// One OB of the soak, as measured after it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SoakOb {
    /// Its number (from 1).
    pub ob: usize,
    /// LIFU or MOS.
    pub mode: &'static str,
    /// The fault plan it met.
    pub faults: String,
    /// Done, or why it failed.
    pub outcome: String,
    /// Guide frames.
    pub guide_frames: usize,
    /// Warnings while guiding (faults ridden through, and their ends).
    pub warnings: usize,
    /// The largest guide correction sent (arcsec, per axis).
    pub max_correction_arcsec: f64,
    /// Resident memory after it (KiB; 0 where /proc is missing).
    pub rss_kib: u64,
    /// Open file descriptors after it.
    pub fds: usize,
}

fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

fn fds() -> usize {
    std::fs::read_dir("/proc/self/fd").map_or(0, |d| d.count())
}

/// Run `obs` OBs of `exposure_s` seconds each (LIFU and MOS in turn, nominal conditions, seeds
/// from `seed`), each with `faults_per_ob` random faults; `each` sees every OB as it ends.
pub fn soak(
    obs: usize,
    exposure_s: f64,
    faults_per_ob: usize,
    seed: u64,
    each: &mut dyn FnMut(&SoakOb),
) -> Result<Vec<SoakOb>> {
    let mut out = Vec::new();
    for k in 0..obs {
        let mos = k % 2 == 1;
        let s = seed + k as u64;
        let faults = ag_sim::faults::FaultPlan::random(s, exposure_s, faults_per_ob);
        let sc = draw(&SimulateOptions {
            conditions: Conditions::Nominal,
            seed: s,
            exposures: 1,
            exposure_time: exposure_s,
            mos,
            faults: faults.clone(),
            ..Default::default()
        })?;
        let o = run_scenario(&sc, k as u64 + 1, &mut |_| Ok(()))?;
        let guiding = o.summary.guiding.as_ref();
        let outcome = match (o.summary.acquisition.success, guiding.and_then(|g| g.failure.clone())) {
            (false, _) => format!("acquisition failed: {}", o.summary.acquisition.failure.clone().unwrap_or_default()),
            (true, Some(f)) => format!("guiding ended: {f}"),
            (true, None) => "done".into(),
        };
        let max_correction_arcsec = o
            .rows
            .iter()
            .filter(|r| r.phase == Phase::Guiding)
            .map(|r| r.applied_dx_arcsec.abs().max(r.applied_dy_arcsec.abs()))
            .fold(0.0, f64::max);
        let ob = SoakOb {
            ob: k + 1,
            mode: if mos { "MOS" } else { "LIFU" },
            faults: faults.to_string(),
            outcome,
            guide_frames: guiding.map_or(0, |g| g.n_frames),
            warnings: guiding.map_or(0, |g| g.warnings.len()),
            max_correction_arcsec,
            rss_kib: rss_kib(),
            fds: fds(),
        };
        each(&ob);
        out.push(ob);
    }
    Ok(out)
}
