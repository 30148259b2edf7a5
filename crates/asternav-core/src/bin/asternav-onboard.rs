//! `asternav-onboard -c FILE`: the onboard runtime as a program (and a systemd service).
//!
//! Loads the config, applies the command-line overrides, starts the loop and runs until
//! SIGINT or SIGTERM (or `--duration`), then sends zero velocity and exits. Start-up
//! failures print one line naming what is wrong and exit with status 1. Under systemd it
//! reports readiness and feeds the watchdog through `NOTIFY_SOCKET` while the control loop
//! ticks.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use asternav_core::onboard::config::{CameraSource, OnboardConfig, Overrides};
use asternav_core::onboard::pipeline::Runtime;
use clap::Parser;

/// AsterNav onboard runtime: coded-aperture depth → potential-field planner → MAVLink.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// The TOML config (see config/onboard.toml for every key).
    #[arg(short = 'c', long = "config")]
    config: PathBuf,
    /// Frame source: synthetic, replay:DIR, zenoh:KEYEXPR or v4l2:DEVICE.
    #[arg(long)]
    camera: Option<CameraSource>,
    /// The exported AsterNet ONNX model.
    #[arg(long)]
    model: Option<PathBuf>,
    /// The flight controller, e.g. udpout:127.0.0.1:14550 or serial:/dev/ttyTHS1:921600.
    #[arg(long)]
    mavlink: Option<String>,
    /// A Zenoh endpoint to connect to, e.g. tcp/192.168.1.10:7447.
    #[arg(long)]
    zenoh_connect: Option<String>,
    /// Telemetry key prefix.
    #[arg(long)]
    prefix: Option<String>,
    /// Stop after this many seconds (benchmarks and tests).
    #[arg(long)]
    duration: Option<f64>,
    /// Write the final stats report (JSON) here on exit.
    #[arg(long)]
    stats_out: Option<PathBuf>,
    /// Check the config, model and camera, then exit without flying.
    #[arg(long)]
    check: bool,
    /// Log filter: error, warn, info (operators), debug (developers) or a tracing filter;
    /// `ASTERNAV_LOG` overrides it.
    #[arg(long, default_value = "info")]
    log_level: String,
}

fn init_logging(level: &str) {
    // Zenoh's own info lines (session ids, gossip notes) are for Zenoh's developers.
    let filter = std::env::var("ASTERNAV_LOG").unwrap_or_else(|_| format!("{level},zenoh=error"));
    let filter = tracing_subscriber::EnvFilter::try_new(&filter)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // journald stamps each line itself and shows no colours.
    let journald = std::env::var_os("JOURNAL_STREAM").is_some();
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(!journald && std::io::stderr().is_terminal())
        .with_target(false);
    if journald {
        builder.without_time().init();
    } else {
        builder.init();
    }
}

/// systemd's notify protocol: one datagram to `NOTIFY_SOCKET` (a path, or `@name` for the
/// abstract namespace). Silent when not under systemd.
fn sd_notify(state: &str) {
    use std::os::linux::net::SocketAddrExt;
    use std::os::unix::net::{SocketAddr, UnixDatagram};
    let Some(target) = std::env::var_os("NOTIFY_SOCKET") else {
        return;
    };
    let target = target.to_string_lossy().into_owned();
    let address = match target.strip_prefix('@') {
        Some(name) => SocketAddr::from_abstract_name(name.as_bytes()),
        None => SocketAddr::from_pathname(&target),
    };
    let sent =
        UnixDatagram::unbound().and_then(|socket| socket.send_to_addr(state.as_bytes(), &address?));
    if let Err(e) = sent {
        tracing::warn!("sd_notify {state:?} to {target}: {e}");
    }
}

fn watchdog_period() -> Option<Duration> {
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
    Some(Duration::from_micros(usec) / 2)
}

fn run(args: Args) -> anyhow::Result<()> {
    let mut config = OnboardConfig::load(&args.config)?;
    config.apply(Overrides {
        camera: args.camera,
        model: args.model,
        mavlink: args.mavlink,
        zenoh_connect: args.zenoh_connect,
        prefix: args.prefix,
    })?;
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, stop.clone())
            .context("installing the signal handlers")?;
    }
    let runtime = Runtime::start(&config)?;
    tracing::info!(
        camera = %config.camera.source,
        backend = runtime.backend(),
        mavlink = %config.mavlink.url,
        prefix = %config.telemetry.prefix,
        "asternav-onboard running"
    );
    if args.check {
        stop.store(true, Ordering::Release);
    }
    sd_notify("READY=1");
    let started = Instant::now();
    let deadline = args
        .duration
        .map(|s| started + Duration::from_secs_f64(s.max(0.0)));
    let watchdog = watchdog_period();
    let mut last_watchdog = Instant::now();
    let mut stuck = false;
    while !stop.load(Ordering::Acquire) && deadline.is_none_or(|d| Instant::now() < d) {
        std::thread::sleep(Duration::from_millis(50));
        let alive = runtime.is_alive();
        if let Some(period) = watchdog
            && alive
            && last_watchdog.elapsed() >= period
        {
            sd_notify("WATCHDOG=1");
            last_watchdog = Instant::now();
        }
        if !alive && started.elapsed() > Duration::from_secs(5) {
            stuck = true;
            break;
        }
    }
    sd_notify("STOPPING=1");
    tracing::info!("stopping");
    let stats = runtime.shutdown();
    tracing::info!(
        frames = stats.frames_inferred,
        p50_ms = stats.latency_ms.frame_to_setpoint.p50,
        p99_ms = stats.latency_ms.frame_to_setpoint.p99,
        "stopped"
    );
    if let Some(path) = &args.stats_out {
        let text = serde_json::to_string_pretty(&stats)?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    anyhow::ensure!(!stuck, "the control loop stopped ticking");
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    init_logging(&args.log_level);
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line, every cause, for journald and for people.
            eprintln!("asternav-onboard: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
