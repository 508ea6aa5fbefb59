//! `weave-ag serve`: the AG as a running service (ag-service), until SIGTERM or SIGINT.

use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// A TOML file holding any of the options below (keys as their long names with `_` for
    /// `-`; e.g. examples/serve.toml); an option given on the command line wins.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where to listen (default 127.0.0.1:8470; loopback unless told otherwise; port 0: any
    /// free port).
    #[arg(long)]
    pub listen: Option<String>,
    /// Simulated time runs this many times faster than real time (default 1; the simulator's
    /// own work, rendering frames, then costs K times its wall time in simulated time), or
    /// `max`: as fast as the work allows, simulated time moving only when a device waits.
    #[arg(long, value_parser = parse_speed)]
    pub speed: Option<Speed>,
    /// Seed of the simulated telescope's errors and noise (default 1).
    #[arg(long, allow_negative_numbers = true, value_parser = crate::parse_seed)]
    pub seed: Option<u64>,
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
    /// Also serve PHD2's event-server protocol (JSON-RPC over TCP) here, so that PHD2 clients
    /// (N.I.N.A., Ekos, SGP, scripts) drive the AG; `--phd2` alone: 127.0.0.1:4400.
    #[arg(long, num_args = 0..=1, default_missing_value = ag_service::phd2::DEFAULT_ADDR)]
    pub phd2: Option<String>,
    /// The devices: sim (in-process, the default), remote (the `sim tcs` and `sim camera`
    /// servers given by --tcs and --camera; LIFU OBs) or indi (a CCD and a mount on the INDI
    /// server given by --indi, named by --camera and --mount, guided as an imaging guider in
    /// real time; LIFU OBs).
    #[arg(long, value_parser = ["sim", "remote", "indi"])]
    pub devices: Option<String>,
    /// INDI devices: the INDI server (host:port, usually 7624).
    #[arg(long)]
    pub indi: Option<String>,
    /// INDI devices: the mount's device name (e.g. "Telescope Simulator").
    #[arg(long)]
    pub mount: Option<String>,
    /// INDI devices: the pixel the target is brought to, X,Y (default the detector's centre).
    #[arg(long, value_parser = parse_pixel)]
    pub target_px: Option<(f64, f64)>,
    /// INDI devices: the air pressure for the refraction (hPa; INDI reports no weather; default
    /// a standard atmosphere at the site's height; 0 for INDI's simulators, which have no air).
    #[arg(long)]
    pub pressure_hpa: Option<f64>,
    /// INDI devices: solve the frames against this Gaia CSV (default: the synthetic sky, which
    /// `weave-ag sim gsc` gives INDI's CCD simulator).
    #[arg(long)]
    pub catalog: Option<PathBuf>,
    /// Remote devices: the TCS server (host:port).
    #[arg(long)]
    pub tcs: Option<String>,
    /// Remote devices: the camera server (host:port). INDI devices: the CCD's device name
    /// (e.g. "CCD Simulator").
    #[arg(long)]
    pub camera: Option<String>,
    /// Remote devices: send guide corrections as packets on this tty (`sim tcs --pty`'s guide
    /// link) instead of the TCS's line protocol.
    #[arg(long)]
    pub guide_link: Option<String>,
    /// Remote devices: a file holding the servers' shared secret (their `--token-file`).
    #[arg(long)]
    pub device_token_file: Option<PathBuf>,
}

/// The same options in a TOML file.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct ServeFile {
    listen: Option<String>,
    speed: Option<SpeedValue>,
    seed: Option<u64>,
    start: Option<String>,
    token_file: Option<PathBuf>,
    out: Option<PathBuf>,
    redis: Option<String>,
    phd2: Option<String>,
    devices: Option<String>,
    indi: Option<String>,
    mount: Option<String>,
    target_px: Option<[f64; 2]>,
    pressure_hpa: Option<f64>,
    catalog: Option<PathBuf>,
    tcs: Option<String>,
    camera: Option<String>,
    guide_link: Option<String>,
    device_token_file: Option<PathBuf>,
}

/// `speed = 50` or `speed = "max"`.
#[derive(Debug, serde::Deserialize)]
#[serde(untagged)]
enum SpeedValue {
    Number(f64),
    Word(String),
}

impl ServeArgs {
    /// The command line over the config file.
    fn merged(self) -> anyhow::Result<ServeArgs> {
        use anyhow::Context;
        let Some(path) = &self.config else { return Ok(self) };
        let text = std::fs::read_to_string(path).with_context(|| format!("--config {}", path.display()))?;
        let f: ServeFile = toml::from_str(&text).with_context(|| format!("--config {}", path.display()))?;
        let speed = match f.speed {
            None => None,
            Some(SpeedValue::Number(k)) => Some(parse_speed(&k.to_string())),
            Some(SpeedValue::Word(w)) => Some(parse_speed(&w)),
        }
        .transpose()
        .map_err(|e| anyhow::anyhow!("--config {}: speed {e}", path.display()))?;
        if let Some(d) = &f.devices {
            if !["sim", "remote", "indi"].contains(&d.as_str()) {
                anyhow::bail!("--config {}: devices {d:?}: sim, remote or indi", path.display());
            }
        }
        Ok(ServeArgs {
            config: self.config.clone(),
            listen: self.listen.or(f.listen),
            speed: self.speed.or(speed),
            seed: self.seed.or(f.seed),
            start: self.start.or(f.start),
            token_file: self.token_file.or(f.token_file),
            out: self.out.or(f.out),
            redis: self.redis.or(f.redis),
            phd2: self.phd2.or(f.phd2),
            devices: self.devices.or(f.devices),
            indi: self.indi.or(f.indi),
            mount: self.mount.or(f.mount),
            target_px: self.target_px.or(f.target_px.map(|[x, y]| (x, y))),
            pressure_hpa: self.pressure_hpa.or(f.pressure_hpa),
            catalog: self.catalog.or(f.catalog),
            tcs: self.tcs.or(f.tcs),
            camera: self.camera.or(f.camera),
            guide_link: self.guide_link.or(f.guide_link),
            device_token_file: self.device_token_file.or(f.device_token_file),
        })
    }

    /// The devices asked for.
    fn devices(&self) -> anyhow::Result<ag_service::devices::Devices> {
        use ag_service::devices::Devices;
        let indi_only =
            [self.indi.is_some(), self.mount.is_some(), self.target_px.is_some(), self.pressure_hpa.is_some()];
        let kind = self.devices.as_deref().unwrap_or("sim");
        if kind != "indi" && (indi_only.contains(&true) || self.catalog.is_some()) {
            anyhow::bail!("--indi, --mount, --target-px, --pressure-hpa and --catalog need --devices indi");
        }
        match kind {
            "indi" => {
                let (Some(server), Some(camera), Some(mount)) = (&self.indi, &self.camera, &self.mount) else {
                    anyhow::bail!("--devices indi needs --indi HOST:PORT, --camera NAME and --mount NAME");
                };
                if self.tcs.is_some() || self.guide_link.is_some() || self.device_token_file.is_some() {
                    anyhow::bail!("--tcs, --guide-link and --device-token-file are for --devices remote");
                }
                if self.speed.is_some_and(|s| s.0 != Some(1.0)) || self.start.is_some() {
                    anyhow::bail!("--devices indi runs in real time: no --speed or --start");
                }
                let names = (server.as_str(), camera.as_str(), mount.as_str());
                Ok(Devices::Indi(indi_options(names, self.target_px, self.pressure_hpa, self.catalog.as_ref())?))
            }
            "remote" => match (&self.tcs, &self.camera) {
                (Some(tcs), Some(camera)) => {
                    let token = crate::output::read_token("--device-token-file", self.device_token_file.as_deref())?;
                    Ok(Devices::Remote {
                        tcs: tcs.clone(),
                        camera: camera.clone(),
                        guide_link: self.guide_link.clone(),
                        token,
                    })
                }
                _ => anyhow::bail!("--devices remote needs --tcs HOST:PORT and --camera HOST:PORT"),
            },
            _ => {
                let remote_only = [self.tcs.is_some(), self.camera.is_some(), self.guide_link.is_some()];
                if remote_only.contains(&true) || self.device_token_file.is_some() {
                    anyhow::bail!("--tcs, --guide-link and --device-token-file need --devices remote; --camera needs remote or indi");
                }
                Ok(Devices::Sim)
            }
        }
    }
}

/// The INDI options `serve` and `simulate` share: the server, camera and mount names, and the
/// target pixel, air pressure and catalogue if given (each checked).
pub fn indi_options(
    (server, camera, mount): (&str, &str, &str),
    target_px: Option<(f64, f64)>,
    pressure_hpa: Option<f64>,
    catalog: Option<&PathBuf>,
) -> anyhow::Result<ag_service::indi::IndiOptions> {
    if let Some(p) = pressure_hpa {
        if !(0.0..=1100.0).contains(&p) {
            anyhow::bail!("--pressure-hpa {p}: not in [0, 1100] hPa");
        }
    }
    let mut o = ag_service::indi::IndiOptions::new(server, camera, mount);
    o.target_px = target_px;
    o.pressure_hpa = pressure_hpa;
    o.catalogue = catalog.cloned();
    Ok(o)
}

/// `X,Y` in pixels.
pub fn parse_pixel(s: &str) -> Result<(f64, f64), String> {
    let v: Vec<f64> =
        s.split(',').map(|t| t.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|e| format!("{s:?}: {e}"))?;
    match v[..] {
        [x, y] if x.is_finite() && y.is_finite() && x >= 0.0 && y >= 0.0 => Ok((x, y)),
        _ => Err(format!("{s:?}: two pixel coordinates X,Y, not negative")),
    }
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
    let a = a.merged()?;
    let devices = a.devices()?;
    let speed = a.speed.unwrap_or(Speed(Some(1.0)));
    let seed = a.seed.unwrap_or(1);
    let listen = a.listen.clone().unwrap_or_else(|| "127.0.0.1:8470".into());
    let start = match &a.start {
        Some(s) => ag_astrometry::UtcTime::parse_iso(s).with_context(|| format!("--start {s:?}"))?,
        None => ag_devices::Clock::now(&ag_devices::SystemClock),
    };
    let token = crate::output::read_token("--token-file", a.token_file.as_deref())?;
    let service = ag_service::Service::start(ag_service::ServiceConfig {
        listen,
        token,
        sim: ag_service::SimSetup { start, speed: speed.0, seed, out: a.out.clone(), devices },
        event_history: 100_000,
        telemetry_history: 1_000_000,
        redis: a.redis.clone(),
        phd2: a.phd2.clone(),
    })?;
    crate::output::print_line(&format!("listening on http://{}", service.addr))?;
    if let Some(p) = service.phd2_addr {
        crate::output::print_line(&format!("PHD2 event server on {p}"))?;
    }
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
    match service.wait() {
        ag_service::Undelivered::Nothing => {}
        ag_service::Undelivered::Rows(n) => {
            eprintln!("weave-ag: serve: warning: {n} telemetry rows did not reach the noticeboard (it is down)")
        }
        ag_service::Undelivered::NoAnswer => eprintln!(
            "weave-ag: serve: warning: the noticeboard did not take the last telemetry rows within {} s",
            ag_service::DRAIN_WAIT.as_secs()
        ),
    }
    eprintln!("weave-ag: serve: stopped");
    Ok(())
}
