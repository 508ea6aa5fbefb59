//! `weave-ag serve`: the AG as a running service (ag-service), until SIGTERM or SIGINT.

use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Where to listen (loopback unless told otherwise; port 0: any free port).
    #[arg(long, default_value = "127.0.0.1:8470")]
    pub listen: String,
    /// Simulated time runs this many times faster than real time (the simulator's own work,
    /// rendering frames, then costs K times its wall time in simulated time), or `max`: as fast
    /// as the work allows, simulated time moving only when a device waits (deterministic).
    #[arg(long, default_value = "1", value_parser = parse_speed)]
    pub speed: Speed,
    /// Seed of the simulated telescope's errors and noise.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = crate::parse_seed)]
    pub seed: u64,
    /// Simulated UTC at start (ISO 8601; default: now).
    #[arg(long)]
    pub start: Option<String>,
    /// A file holding the bearer token that changing endpoints then need.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Write each OB's telemetry.csv, ag.log and telemetry.fits to DIR/ob_N.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The noticeboard: redis://HOST:PORT (default: an in-process one). The AG goes on when it
    /// is unreachable and appends what it kept once it is back.
    #[arg(long)]
    pub redis: Option<String>,
}

/// A real-time multiple, or none (`max`).
#[derive(Debug, Clone, Copy)]
pub struct Speed(pub Option<f64>);

fn parse_speed(s: &str) -> Result<Speed, String> {
    if s == "max" {
        return Ok(Speed(None));
    }
    match s.parse::<f64>() {
        Ok(k) if k.is_finite() && k > 0.0 && k <= 10_000.0 => Ok(Speed(Some(k))),
        _ => Err(format!("{s:?}: a multiple of real time in (0, 10000], or max")),
    }
}

/// `serve`: start the service and run until killed.
pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    let start = match &a.start {
        Some(s) => ag_astrometry::UtcTime::parse_iso(s).with_context(|| format!("--start {s:?}"))?,
        None => ag_devices::Clock::now(&ag_devices::SystemClock),
    };
    let token = match &a.token_file {
        Some(p) => {
            let t = std::fs::read_to_string(p).with_context(|| format!("--token-file {}", p.display()))?;
            let t = t.trim().to_string();
            if t.is_empty() {
                anyhow::bail!("--token-file {}: the file is empty", p.display());
            }
            Some(t)
        }
        None => None,
    };
    let service = ag_service::Service::start(ag_service::ServiceConfig {
        listen: a.listen.clone(),
        token,
        sim: ag_service::SimSetup { start, speed: a.speed.0, seed: a.seed, out: a.out.clone() },
        event_history: 100_000,
        telemetry_history: 1_000_000,
        redis: a.redis.clone(),
    })?;
    crate::output::print_line(&format!("listening on http://{}", service.addr))?;
    // SIGTERM or SIGINT: the OB in flight is aborted (its current frame finishes and is
    // recorded, the loop opened), telemetry is flushed, and the process exits 0.
    let mut signals = signal_hook::iterator::Signals::new([signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT])
        .context("installing the signal handlers")?;
    let handle = service.shutdown_handle();
    std::thread::spawn(move || {
        if signals.forever().next().is_some() {
            handle.shutdown();
        }
    });
    service.wait();
    eprintln!("weave-ag: serve: stopped");
    Ok(())
}
