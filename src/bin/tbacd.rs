//! `tbacd`: the torque-bounded admittance control daemon.
//!
//! Threads: the loop (real time, owns the bus, allocates nothing once
//! running) and this main thread (signals, logging, telemetry file,
//! systemd notifications), joined by lock-free queues and atomics.

use anyhow::{Context, bail};
use clap::Parser;
use crossbeam::queue::ArrayQueue;
use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM, SIGUSR1};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tbac::bus::{Bus, BusError, Event, SocketCan};
use tbac::config::daemon::Trigger;
use tbac::config::{ConfigError, DaemonConfig, load_daemon};
use tbac::daemon::run::{BusLoop, Control, LoopEvent, RunStats, Timing};
use tbac::daemon::{JointLoop, Record, rt, telemetry};
use tbac::wire::{DaemonState, Frame, FrameId, TorqueCommand};

#[derive(Parser)]
#[command(version, about = "Torque-bounded admittance control daemon")]
struct Cli {
    /// Check a configuration file and print it, validated, with units.
    /// Exit status: 0 valid, 1 invalid, 2 unreadable or not TOML.
    #[arg(long, value_name = "FILE", conflicts_with = "config")]
    check_config: Option<PathBuf>,
    /// Run with this configuration.
    #[arg(long, value_name = "FILE", required_unless_present = "check_config")]
    config: Option<PathBuf>,
    /// Read the bus and compute, but send no torque command.
    #[arg(long)]
    dry_run: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(path) = cli.check_config {
        return check(&path);
    }
    let Some(path) = cli.config else {
        return ExitCode::from(2);
    };
    match run(&path, cli.dry_run) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tbacd: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn check(path: &Path) -> ExitCode {
    match load_daemon(path) {
        Ok(config) => {
            // A closed stdout (`| head`) is not this program's failure.
            let mut out = std::io::stdout().lock();
            let _ =
                write!(out, "{config}").and_then(|()| writeln!(out, "{}: valid", path.display()));
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("tbacd: {e}");
            match e {
                ConfigError::Invalid { .. } => ExitCode::from(1),
                ConfigError::Read { .. } | ConfigError::Parse { .. } => ExitCode::from(2),
            }
        }
    }
}

/// The bus, minus torque commands: `--dry-run`.
struct DryRun<B> {
    inner: B,
    torque_ids: Vec<FrameId>,
}

impl<B: Bus> Bus for DryRun<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        if self.torque_ids.contains(&frame.id) {
            return Ok(());
        }
        self.inner.send(frame)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        self.inner.recv(timeout)
    }
}

/// Zero-torque frames for every joint, encoded once at start so that a
/// panic or the shutdown path need not encode anything.
fn zero_frames(config: &DaemonConfig) -> anyhow::Result<Vec<Frame>> {
    config
        .joints
        .iter()
        .map(|j| {
            j.layouts
                .torque
                .encode(&TorqueCommand {
                    torque_nm: 0.0,
                    enable: false,
                    counter: 0,
                })
                .context("encoding a zero-torque frame")
        })
        .collect()
}

fn run(path: &Path, dry_run: bool) -> anyhow::Result<()> {
    let mut config = load_daemon(path)?;
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(&config.log_level))
        .with_writer(std::io::stderr)
        .init();
    for w in &config.warnings {
        tracing::warn!("{w}");
    }

    let inputs: Vec<FrameId> = config
        .joints
        .iter()
        .flat_map(|j| std::iter::once(j.layouts.encoder.msg.id).chain(j.layouts.force.ids()))
        .collect();
    let open = || {
        SocketCan::open(&config.interface, config.fd, &inputs)
            .with_context(|| format!("cannot open {}", config.interface))
    };
    let bus = open()?;
    if let Some(asked) = config.receive_buffer_bytes {
        let got = bus
            .set_receive_buffer(asked)
            .context("setting bus.receive_buffer_bytes")?;
        if got < asked {
            tracing::warn!(
                "receive buffer: {got} bytes, not the {asked} asked (without CAP_NET_ADMIN the kernel caps it at net.core.rmem_max)"
            );
        } else {
            tracing::info!("receive buffer: {got} bytes");
        }
    }
    // A second socket, only for the panic path: whatever the loop was doing,
    // a panic leaves zero torque on the bus.
    let zeros = zero_frames(&config)?;
    let panic_bus = std::sync::Mutex::new(open()?);
    let panic_zeros = zeros.clone();
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if let Ok(mut b) = panic_bus.try_lock() {
            for f in &panic_zeros {
                let _ = b.send(f);
            }
        }
        default_hook(info);
    }));

    let control = Arc::new(Control::default());
    let reload = Arc::new(AtomicBool::new(false));
    let stop_flag = Arc::new(AtomicBool::new(false));
    for sig in [SIGTERM, SIGINT] {
        signal_hook::flag::register(sig, Arc::clone(&stop_flag))?;
    }
    let reset_flag = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(SIGUSR1, Arc::clone(&reset_flag))?;
    signal_hook::flag::register(SIGHUP, Arc::clone(&reload))?;

    let records: Arc<ArrayQueue<Record>> = Arc::new(ArrayQueue::new(8192));
    let torque_ids = config
        .joints
        .iter()
        .map(|j| j.layouts.torque.msg.id)
        .collect();
    let loop_config = config.clone();
    let (loop_control, loop_records) = (Arc::clone(&control), Arc::clone(&records));
    let (rt_tx, rt_rx) = std::sync::mpsc::channel::<Vec<String>>();
    let rt_loop = std::thread::Builder::new().name("tbacd-rt".into()).spawn(
        move || -> anyhow::Result<(RunStats, String)> {
            let c = &loop_config;
            let report = rt::enter(c.priority, c.cpu, c.lock_memory);
            let failures = report.failures();
            let refuse = c.require_rt && !failures.is_empty();
            let _ = rt_tx.send(failures);
            if refuse {
                bail!("real time is required (realtime.require_rt) but could not be had");
            }
            let joints = c
                .joints
                .iter()
                .map(|j| JointLoop::new(j, c.period_s))
                .collect();
            let bus: Box<dyn Bus> = if dry_run {
                Box::new(DryRun {
                    inner: bus,
                    torque_ids,
                })
            } else {
                Box::new(bus)
            };
            let mut l = BusLoop::new(bus, joints, &loop_records);
            let period = Duration::from_secs_f64(c.period_s);
            let stats = match c.trigger {
                // A missing trigger becomes a watchdog tick after one period.
                Trigger::Frame { sample } => l.run(&loop_control, period, sample, None)?,
                Trigger::Timer { sample_deadline_s } => l.run_timer(
                    &loop_control,
                    period,
                    Duration::from_secs_f64(sample_deadline_s),
                    c.joints[0].layouts.sync,
                    None,
                )?,
            };
            let timing = format!(
                "latency {}; wake-up {}",
                Timing::summary(&l.timing.latency_ns),
                Timing::summary(&l.timing.wakeup_ns)
            );
            Ok((stats, timing))
        },
    )?;

    let failures = rt_rx.recv().unwrap_or_default();
    for f in &failures {
        if config.require_rt {
            tracing::error!("{f}");
        } else {
            tracing::warn!("running without real time: {f}");
        }
    }

    let mut writer = match &config.telemetry_file {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?,
        )),
        None => None,
    };
    let mut csv = writer.as_mut().map(csv::Writer::from_writer);
    if let Some(w) = &mut csv {
        w.write_record(telemetry::HEADER)?;
    }
    let mut ready = false;
    let mut last_cycles = 0;
    while !rt_loop.is_finished() {
        std::thread::sleep(Duration::from_millis(20));
        if stop_flag.load(Ordering::Relaxed) {
            control.stop.store(true, Ordering::Release);
        }
        if reset_flag.swap(false, Ordering::AcqRel) {
            tracing::info!("SIGUSR1: fault reset requested");
            control.reset.store(true, Ordering::Release);
        }
        if reload.swap(false, Ordering::AcqRel)
            && let Some(decimation) = reload_config(path, &config)
        {
            config.telemetry_decimation = decimation;
        }
        while let Some(e) = control.events.pop() {
            match e {
                LoopEvent::Fault { joint, fault } => {
                    tracing::error!("joint {}: fault: {fault}", config.joints[joint].name)
                }
                LoopEvent::Stats {
                    cycles,
                    missed_ticks,
                    latency_us: [p50, p99, p999, max],
                } => tracing::info!(
                    "{cycles} cycles, {missed_ticks} ticks missed; latency p50 {p50:.1} µs, p99 {p99:.1} µs, p99.9 {p999:.1} µs, max {max:.1} µs"
                ),
                LoopEvent::ResetDone { joint } => {
                    tracing::info!("joint {}: fault reset", config.joints[joint].name)
                }
                LoopEvent::ResetRefused { joint, why } => {
                    tracing::warn!(
                        "joint {}: reset refused: {why:?}",
                        config.joints[joint].name
                    )
                }
            }
        }
        write_records(&records, &mut csv, &config)?;
        let cycles = control.cycles.load(Ordering::Acquire);
        let state = control.state.load(Ordering::Acquire);
        let running = state == DaemonState::Running as u8;
        if running && !ready {
            ready = true;
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
            tracing::info!("inputs fresh: running");
        }
        // The watchdog is fed only while the loop advances and is healthy.
        if cycles > last_cycles && running {
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
        }
        last_cycles = cycles;
        let status = format!("state {state}, {cycles} cycles");
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Status(&status)]);
    }
    let (stats, timing) = rt_loop
        .join()
        .map_err(|_| anyhow::anyhow!("the loop panicked"))??;
    // The records of the last cycles, the stop cycle's among them.
    write_records(&records, &mut csv, &config)?;
    // The loop sent zero torque on its way out; repeat it.
    let mut bus = open()?;
    let repeat = config
        .joints
        .iter()
        .map(|j| j.safety.zero_repeat_cycles)
        .max()
        .unwrap_or(1);
    for _ in 0..repeat {
        for f in &zeros {
            let _ = bus.send(f);
        }
    }
    if let Some(w) = &mut csv {
        w.flush()?;
    }
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    tracing::info!("stopped: {stats:?}");
    tracing::info!("{timing}");
    Ok(())
}

/// Writes the records waiting in the queue, one in `telemetry_decimation`.
fn write_records<W: Write>(
    records: &ArrayQueue<Record>,
    csv: &mut Option<csv::Writer<W>>,
    config: &DaemonConfig,
) -> anyhow::Result<()> {
    let decimation = u64::from(config.telemetry_decimation);
    while let Some(r) = records.pop() {
        if let Some(w) = csv
            && r.cycle % decimation == 0
        {
            w.serialize(telemetry::row(&r, config.period_s))?;
        }
    }
    Ok(())
}

/// SIGHUP: re-reads the configuration. Only `telemetry.decimation` is
/// safe to change while the joint moves; anything else (gains, limits,
/// layouts, timing, the bus) is refused, by name of what differs, until a
/// restart. Returns the new decimation when it is to be applied.
fn reload_config(path: &Path, running: &DaemonConfig) -> Option<u32> {
    let new = match load_daemon(path) {
        Ok(new) => new,
        Err(e) => {
            tracing::error!(
                "SIGHUP: the new configuration is not valid, keeping the running one: {e}"
            );
            return None;
        }
    };
    let mut rest = new.clone();
    rest.telemetry_decimation = running.telemetry_decimation;
    rest.warnings.clone_from(&running.warnings);
    if rest != *running {
        let mut differs = Vec::new();
        if (
            &rest.interface,
            rest.fd,
            rest.receive_timeout_s,
            rest.receive_buffer_bytes,
        ) != (
            &running.interface,
            running.fd,
            running.receive_timeout_s,
            running.receive_buffer_bytes,
        ) {
            differs.push("[bus]");
        }
        if (
            rest.period_s,
            rest.trigger,
            rest.priority,
            rest.cpu,
            rest.lock_memory,
            rest.require_rt,
        ) != (
            running.period_s,
            running.trigger,
            running.priority,
            running.cpu,
            running.lock_memory,
            running.require_rt,
        ) {
            differs.push("[realtime]");
        }
        if rest.joints != running.joints {
            differs.push("the joints ([controller], [safety], [frames], [plant])");
        }
        if (&rest.telemetry_file, rest.telemetry_bus, &rest.log_level)
            != (
                &running.telemetry_file,
                running.telemetry_bus,
                &running.log_level,
            )
        {
            differs.push("[telemetry] file or bus, [logging]");
        }
        tracing::warn!(
            "SIGHUP: refused, needs a restart: {}; nothing applied",
            differs.join(", ")
        );
        return None;
    }
    if new.telemetry_decimation == running.telemetry_decimation {
        tracing::info!("SIGHUP: configuration unchanged");
        return None;
    }
    tracing::info!(
        "SIGHUP: applied telemetry.decimation = {}",
        new.telemetry_decimation
    );
    Some(new.telemetry_decimation)
}
