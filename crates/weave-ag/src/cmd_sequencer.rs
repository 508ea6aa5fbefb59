//! `weave-ag sequencer`: the simulated OCS (ag-ocs) against a running `weave-ag serve`.

use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct SequencerArgs {
    /// The AG service (http://HOST:PORT, as `serve` prints it).
    #[arg(long)]
    pub server: String,
    /// The night's queue (TOML; see crates/ag-ocs/src/queue.rs and the sample NIGHT.toml).
    #[arg(long)]
    pub queue: PathBuf,
    /// A file holding the service's bearer token.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Give a step up after this many wall seconds without an event from the AG.
    #[arg(long, default_value_t = 120.0)]
    pub stall_s: f64,
    /// Write every step's report (JSON) here.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

/// `sequencer`: run the night, a line per step.
pub fn run(a: SequencerArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    let text = std::fs::read_to_string(&a.queue).with_context(|| format!("--queue {}", a.queue.display()))?;
    let night = ag_ocs::Night::parse(&text).with_context(|| format!("--queue {}", a.queue.display()))?;
    if !(a.stall_s.is_finite() && a.stall_s > 0.0) {
        anyhow::bail!("--stall-s {}: a positive number of seconds", a.stall_s);
    }
    let token = crate::output::read_token("--token-file", a.token_file.as_deref())?;
    let client = ag_ocs::Client::new(&a.server, token);
    let mut failed_line = None;
    let reports = ag_ocs::run_night(&client, &night, ag_ocs::sequencer::Patience { stall_s: a.stall_s }, &mut |l| {
        if let Err(e) = crate::output::print_line(l) {
            failed_line.get_or_insert(e);
        }
    })?;
    if let Some(e) = failed_line {
        return Err(e);
    }
    if let Some(p) = &a.report {
        let mut f = crate::output::AtomicFile::create(p)?;
        serde_json::to_writer_pretty(&mut *f.writer(), &reports)?;
        f.commit()?;
    }
    let failed = reports.iter().filter(|r| !r.ok).count();
    if failed > 0 {
        anyhow::bail!("{failed} of {} steps failed", reports.len());
    }
    Ok(())
}
