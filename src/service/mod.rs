//! The daemon as a process: what `tbacd` does between its arguments and
//! its exit status. It decides how the joints start ([`state`]), runs the
//! real-time loop on its own thread, and on this one turns requests
//! (signals) into the loop's atomics, the loop's events into the log, the
//! telemetry queue into CSV, and the loop's progress into systemd
//! notifications.
//!
//! Its effects sit behind small seams so that tests drive the whole
//! lifecycle in-process: the bus is any [`Bus`], notifications go to a
//! [`Notifier`], wall-clock time comes from a [`Clock`], and signals
//! arrive as [`Requests`] flags. [`main`] wires the real ones (SocketCAN,
//! `sd_notify`, the system clock, signal-hook) and is all the binary calls.
//!
//! The systemd watchdog watches the loop, not the joint: `WATCHDOG=1` is
//! sent while the loop advances (its tick count), whatever the monitor's
//! state, from a thread of its own (`WatchdogFeed`) that the main
//! thread's slow work (telemetry, state file, log) cannot hold up; the
//! same thread hands the stop, reset and tare requests to the loop. A faulted joint is a healthy loop doing its job; a
//! loop that stops advancing (hung, deadlocked, starved) stops the
//! notifications, and systemd's kill and restart is then the remedy, with
//! the restart coming up latched ([`crate::config::daemon::StartPolicy`]).

mod startup;
pub mod state;

use crate::bus::{Bus, BusError, Event, SocketCan};
use crate::canopen::SyncProducer;
use crate::config::daemon::{FaultScope, Trigger};
use crate::config::{ConfigError, DaemonConfig, load_daemon};
use crate::daemon::run::{BusLoop, Control, LoopEvent, Retune, RunError, RunStats, Timing};
use crate::daemon::{JointLoop, Record, rt, telemetry};
use crate::safety::{Fault, StartLatch};
use crate::wire::{DaemonState, Frame, FrameId, TorqueCommand};
use crossbeam::queue::ArrayQueue;
use sd_notify::NotifyState;
use state::{RunLock, StateFile, start_latch};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

/// Why the daemon could not run, or stopped on its own.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The configuration.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The bus could not be opened or set up.
    #[error("cannot open {interface}: {error}")]
    Open {
        /// The interface.
        interface: String,
        /// What the OS said.
        error: std::io::Error,
    },
    /// A file of the daemon's (state, telemetry).
    #[error("{what} {}: {error}", path.display())]
    File {
        /// Which file.
        what: &'static str,
        /// Where.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// `realtime.require_rt` and real time could not be had.
    #[error("real time is required (realtime.require_rt) but could not be had: {0}")]
    RealTime(String),
    /// The loop ended on an error (the joints were stopped first).
    #[error(transparent)]
    Loop(#[from] RunError),
    /// A zero-torque frame cannot be encoded (a layout that cannot say 0).
    #[error("cannot encode a zero-torque frame: {0}")]
    Encode(crate::wire::WireError),
    /// The loop panicked (a bug): it sent zero torque on its way out.
    #[error("the loop panicked")]
    Panicked,
    /// Writing the telemetry.
    #[error("telemetry: {0}")]
    Telemetry(#[from] csv::Error),
    /// Setting up the signal handlers or the loop's thread.
    #[error("process set-up: {0}")]
    Setup(std::io::Error),
    /// A CiA 402 drive's start-up failed: nothing was enabled.
    #[error("joint {joint}: start-up of the CiA 402 drive failed: {error}")]
    Startup {
        /// The joint.
        joint: String,
        /// Why.
        error: crate::canopen::startup::StartupError,
    },
    /// A device's start (`at_start`) did not get the reply it awaits: the
    /// frames after it were not sent, the devices were stood down (zero
    /// torque, every `at_stop`), nothing was enabled.
    #[error(transparent)]
    DeviceStart(Box<DeviceStartError>),
    /// The whole start-up took longer than its bound (the sum of its
    /// steps' bounds): the devices were stood down, nothing was enabled.
    #[error("the start-up did not finish within {within_s} s ({doing})")]
    StartTimeout {
        /// The bound [s].
        within_s: f64,
        /// What it was doing then.
        doing: String,
    },
    /// A tare at start was refused (no fresh force sample, or one over
    /// `safety.tare_force_max`): the devices were stood down, nothing was
    /// enabled.
    #[error("joint {joint}: the start's tare was refused: {why}")]
    StartTare {
        /// The joint.
        joint: String,
        /// Why.
        why: crate::safety::TareRefused,
    },
    /// The bus failed during a drive's start-up.
    #[error("joint {joint}: the bus failed during the drive's start-up: {error}")]
    StartupBus {
        /// The joint.
        joint: String,
        /// What failed.
        error: BusError,
    },
}

/// A device's start did not get its reply.
#[derive(Debug, thiserror::Error)]
#[error(
    "joint {joint}: {device} at_start[{step}] ({command}): no {expected} within {within_s} s{}",
    last.as_ref().map_or(String::new(), |l| format!("; the last one said {l}"))
)]
pub struct DeviceStartError {
    /// The joint.
    pub joint: String,
    /// `drive` or `sensor`.
    pub device: &'static str,
    /// The step's index.
    pub step: usize,
    /// The frame sent, in words.
    pub command: String,
    /// The reply awaited, in words.
    pub expected: String,
    /// How long [s].
    pub within_s: f64,
    /// What the awaited message said instead, if it came.
    pub last: Option<String>,
}

/// Where the service's notifications go: systemd's notify socket in
/// production ([`SdNotify`]), a recorder in tests.
pub trait Notifier {
    /// Sends one notification (several assignments in one datagram).
    fn notify(&mut self, states: &[NotifyState<'_>]);
}

/// A notifier shared by the service's thread and its watchdog thread.
struct Shared<N>(Arc<Mutex<N>>);

impl<N> Clone for Shared<N> {
    fn clone(&self) -> Self {
        Shared(Arc::clone(&self.0))
    }
}

impl<N: Notifier> Notifier for Shared<N> {
    fn notify(&mut self, states: &[NotifyState<'_>]) {
        // A thread that panicked while notifying left nothing half done.
        self.0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .notify(states);
    }
}

/// When `WATCHDOG=1` is due: the loop's tick count advanced since the last
/// one (the proof of its progress), and at least `every` has passed since
/// it. Fed the time; the watchdog thread asks it every [`WATCHDOG_POLL`].
#[derive(Clone, Copy, Debug, Default)]
struct WatchdogFeed {
    /// The loop's tick count at the last `WATCHDOG=1`.
    ticks: u64,
    /// When that was.
    at: Option<Instant>,
}

impl WatchdogFeed {
    /// Whether to send `WATCHDOG=1` now, the loop at `ticks`.
    fn due(&mut self, ticks: u64, now: Instant, every: Duration) -> bool {
        let due = ticks > self.ticks
            && self
                .at
                .is_none_or(|t| now.saturating_duration_since(t) >= every);
        if due {
            self.ticks = ticks;
            self.at = Some(now);
        }
        due
    }
}

/// How often the watchdog thread looks at the loop's tick count.
const WATCHDOG_POLL: Duration = Duration::from_millis(10);

/// The watchdog thread: `WATCHDOG=1` while the loop's tick count
/// advances ([`WatchdogFeed`]), until `done`; and the `requests` (stop,
/// reset, tare) handed to the loop as they come. It does nothing else
/// (the loop's events say what came of a reset or a tare), so that the
/// service thread's slow work (the telemetry file, the state file's
/// fsync, the log) can hold up neither the pings while the loop runs nor
/// a request: blocked there, the service thread would leave the joint
/// under torque until systemd's stop timeout kills the process (a way
/// out that sends no zero torque), and hand a reset over whenever the
/// disk came back, to be weighed on the inputs of then.
fn watchdog<N: Notifier + Send + 'static>(
    control: Arc<Control>,
    mut notifier: Shared<N>,
    every: Duration,
    done: Arc<AtomicBool>,
    requests: Requests,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("tbacd-watchdog".into())
        .spawn(move || {
            let mut feed = WatchdogFeed::default();
            while !done.load(Ordering::Acquire) {
                if requests.stop.load(Ordering::Acquire) {
                    control.stop.store(true, Ordering::Release);
                }
                if requests.reset.swap(false, Ordering::AcqRel) {
                    control.reset.store(true, Ordering::Release);
                }
                if requests.tare.swap(false, Ordering::AcqRel) {
                    control.tare.store(true, Ordering::Release);
                }
                std::thread::sleep(WATCHDOG_POLL);
                let ticks = control.ticks.load(Ordering::Acquire);
                if feed.due(ticks, Instant::now(), every) {
                    notifier.notify(&[NotifyState::Watchdog]);
                }
            }
        })
}

/// systemd's notify protocol (`$NOTIFY_SOCKET`); nothing without it.
#[derive(Clone, Copy, Debug, Default)]
pub struct SdNotify;

impl Notifier for SdNotify {
    fn notify(&mut self, states: &[NotifyState<'_>]) {
        // No manager listening is not the daemon's failure: it runs on.
        let _ = sd_notify::notify(states);
    }
}

/// Wall-clock time, for what people read: the state file, `STATUS=`, the
/// names of earlier telemetry files. The loop never reads it.
pub trait Clock {
    /// Now.
    fn now(&self) -> SystemTime;
}

/// The system's clock.
#[derive(Clone, Copy, Debug, Default)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now(&self) -> SystemTime {
        SystemTime::now()
    }
}

/// Requests from outside, set by signal handlers ([`Requests::register`])
/// or by a test; the service takes them from its main thread.
#[derive(Clone, Debug, Default)]
pub struct Requests {
    /// Stop (SIGTERM, SIGINT).
    pub stop: Arc<AtomicBool>,
    /// Reset the faults (SIGUSR1).
    pub reset: Arc<AtomicBool>,
    /// Re-read the configuration (SIGHUP).
    pub reload: Arc<AtomicBool>,
    /// Tare the faulted joints' sensors (SIGUSR2).
    pub tare: Arc<AtomicBool>,
}

impl Requests {
    /// Sets the flags from the process's signals.
    pub fn register(&self) -> std::io::Result<()> {
        use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM, SIGUSR1, SIGUSR2};
        for sig in [SIGTERM, SIGINT] {
            signal_hook::flag::register(sig, Arc::clone(&self.stop))?;
        }
        signal_hook::flag::register(SIGUSR1, Arc::clone(&self.reset))?;
        signal_hook::flag::register(SIGHUP, Arc::clone(&self.reload))?;
        signal_hook::flag::register(SIGUSR2, Arc::clone(&self.tare))?;
        Ok(())
    }
}

/// What a run ended with.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// The loop's counters.
    pub stats: RunStats,
    /// Latency and wake-up summaries.
    pub timing: String,
}

/// RFC 3339 in UTC, to the second, for any time the clock can say: a
/// year outside 0000–9999 (an RTC without its battery reads 1970 or
/// earlier, a bad one anything) is written with its sign (ISO 8601's
/// expanded years), never a panic.
fn rfc3339(t: SystemTime) -> String {
    // Seconds since the epoch, negative before it (floored).
    let secs: i128 = match t.duration_since(SystemTime::UNIX_EPOCH) {
        Ok(d) => i128::from(d.as_secs()),
        Err(e) => {
            let d = e.duration();
            let whole = i128::from(d.as_secs());
            -(whole + i128::from(d.subsec_nanos() > 0))
        }
    };
    let (days, day_s) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Howard Hinnant's days → civil date, in i128: no overflow for any
    // SystemTime.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i128::from(month <= 2);
    let year = if (0..=9999).contains(&year) {
        format!("{year:04}")
    } else {
        format!("{year:+05}")
    };
    format!(
        "{year}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        day_s / 3600,
        day_s / 60 % 60,
        day_s % 60
    )
}

/// `--check-config`: prints the validated configuration to `out`, or every
/// problem to stderr. The exit status: 0 valid, 1 invalid, 2 unreadable or
/// not TOML of the right shape.
pub fn check_config(path: &Path, mut out: impl Write) -> u8 {
    match load_daemon(path) {
        Ok(config) => {
            // A closed stdout (`| head`) is not this program's failure.
            let _ =
                write!(out, "{config}").and_then(|()| writeln!(out, "{}: valid", path.display()));
            0
        }
        Err(e) => {
            eprintln!("tbacd: {e}");
            match e {
                ConfigError::Invalid { .. } => 1,
                ConfigError::Read { .. } | ConfigError::Parse { .. } => 2,
            }
        }
    }
}

/// The process: reads `path`, sets up logging, signals, SocketCAN and a
/// panic hook that sends zero torque, and runs the [`Service`] with
/// systemd's notifications and the system clock. The state directory is
/// `realtime.state_dir`, else `$STATE_DIRECTORY`.
pub fn main(path: &Path, dry_run: bool) -> Result<Outcome, ServiceError> {
    let config = load_daemon(path)?;
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(&config.log_level))
        .with_writer(std::io::stderr)
        .init();
    let open_error = |error: std::io::Error| ServiceError::Open {
        interface: config.interface.clone(),
        error,
    };
    let inputs: Vec<FrameId> = config.joints.iter().flat_map(|j| j.inputs()).collect();
    let open = || {
        let mut bus = SocketCan::open(&config.interface, config.fd, &inputs).map_err(open_error)?;
        bus.set_bit_rate_switch(config.data_bitrate.is_some());
        Ok::<_, ServiceError>(bus)
    };
    let mut bus = open()?;
    if let Some(asked) = config.receive_buffer_bytes {
        let got = bus.set_receive_buffer(asked).map_err(open_error)?;
        if got < asked {
            tracing::warn!(
                "receive buffer: {got} bytes, not the {asked} asked (without CAP_NET_ADMIN the kernel caps it at net.core.rmem_max)"
            );
        } else {
            tracing::info!("receive buffer: {got} bytes");
        }
    }
    // A second socket, only for the panic path: whatever the loop was
    // doing, a panic leaves zero torque on the bus.
    let zeros = zero_frames(&config)?;
    let panic_bus = Mutex::new(open()?);
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if let Ok(mut b) = panic_bus.try_lock() {
            for f in &zeros {
                let _ = b.send(f);
            }
        }
        default_hook(info);
    }));
    let requests = Requests::default();
    requests.register().map_err(ServiceError::Setup)?;
    // systemd's StateDirectory= may list several, colon-separated.
    let state_dir = config.state_dir.clone().or_else(|| {
        std::env::var_os("STATE_DIRECTORY")
            .and_then(|d| std::env::split_paths(&d).next())
            .filter(|d| !d.as_os_str().is_empty())
    });
    // Twice per watchdog period at least; systemd says the period.
    let watchdog_every =
        sd_notify::watchdog_enabled().map_or(Duration::from_millis(250), |d| d / 4);
    let service = Service {
        config,
        path: path.to_owned(),
        dry_run,
        state_dir,
        watchdog_every,
    };
    let outcome = service.run(bus, &requests, SdNotify, SystemClock)?;
    tracing::info!("stopped: {:?}", outcome.stats);
    tracing::info!("{}", outcome.timing);
    Ok(outcome)
}

/// Zero-torque frames for every joint, encoded once at start so that the
/// panic path need not encode anything.
fn zero_frames(config: &DaemonConfig) -> Result<Vec<Frame>, ServiceError> {
    config
        .joints
        .iter()
        .map(|j| match &j.drive {
            Some(d) => Ok(d.halt_frame()),
            None => j
                .layouts
                .torque
                .encode(&TorqueCommand {
                    torque_nm: 0.0,
                    enable: false,
                    counter: 0,
                })
                .map_err(ServiceError::Encode),
        })
        .chain(
            // Synchronous RPDOs act at the next SYNC (a counting one says
            // 1: the loop's count is not known here).
            config
                .joints
                .iter()
                .find_map(|j| j.drive.and(j.layouts.sync))
                .map(|id| {
                    let counter = match config.trigger {
                        Trigger::Timer { sync_counter, .. } => sync_counter,
                        Trigger::Frame { .. } => 0,
                    };
                    Ok(SyncProducer::new(id, counter).frame())
                }),
        )
        .collect()
}

/// The bus, minus every frame that acts on a device: `--dry-run`. Torque
/// commands (a CiA 402 drive's RPDO, a streaming drive's command) and
/// the devices' `at_start`, `at_stop`, `on_fault` and `tare` frames are
/// dropped; what goes out is what the loop needs to read its inputs (the
/// `each_cycle` requests, SYNC) and tbac's own status and telemetry. A
/// tare would make the force on the sensor its zero, a stop frame would
/// idle an axis another run drives: neither is a dry run's to send.
struct DryRun<B> {
    inner: B,
    torque_ids: Vec<FrameId>,
    device_frames: Vec<Frame>,
}

impl<B: Bus> DryRun<B> {
    fn new(inner: B, config: &DaemonConfig) -> Self {
        let torque_ids = config
            .joints
            .iter()
            .map(|j| match &j.drive {
                Some(d) => d.setup.node.rpdo(d.setup.rpdo),
                None => j.layouts.torque.msg.id,
            })
            .collect();
        let device_frames = config
            .joints
            .iter()
            .flat_map(|j| [&j.drive_device, &j.sensor_device])
            .flat_map(|d| {
                let c = &d.commands;
                c.at_start
                    .iter()
                    .map(|s| &s.command)
                    .chain(&c.at_stop)
                    .chain(&c.on_fault)
                    .chain(&c.tare)
                    .map(|c| c.frame)
            })
            .collect();
        Self {
            inner,
            torque_ids,
            device_frames,
        }
    }
}

impl<B: Bus> Bus for DryRun<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        if self.torque_ids.contains(&frame.id) || self.device_frames.contains(frame) {
            return Ok(());
        }
        self.inner.send(frame)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        self.inner.recv(timeout)
    }

    fn reopen(&mut self) -> Result<(), BusError> {
        self.inner.reopen()
    }
}

/// One run of the daemon over a bus, until a stop request or a fatal
/// error.
#[derive(Clone, Debug)]
pub struct Service {
    /// The validated configuration.
    pub config: DaemonConfig,
    /// Its file, re-read on a reload request and named in the state file.
    pub path: PathBuf,
    /// Send no torque command.
    pub dry_run: bool,
    /// Where the state file lives; `None`: nowhere, and the start policy
    /// cannot know how the previous run ended.
    pub state_dir: Option<PathBuf>,
    /// `WATCHDOG=1` at most this often, and only when the loop advanced
    /// since the previous one.
    pub watchdog_every: Duration,
}

/// A joint's fault as the main thread knows it, for `STATUS=` and the
/// state file.
#[derive(Clone, Debug)]
struct Latched {
    fault: Fault,
    since: String,
    cycle: Option<u64>,
}

impl Latched {
    /// `<joint>: <reason>[ at cycle N] since <time>`.
    fn describe(&self, joint: &str) -> String {
        let at = self
            .cycle
            .map_or(String::new(), |c| format!(" at cycle {c}"));
        format!("{joint}: {}{at} since {}", self.fault, self.since)
    }
}

/// How often `STATUS=` is refreshed when nothing but the cycle count
/// changed.
const STATUS_EVERY: Duration = Duration::from_secs(1);

/// How often the main thread looks at the loop.
const POLL: Duration = Duration::from_millis(20);

/// What the loop's thread ends with: its counters, its timing summary, and
/// each joint's fault still latched (the monitors' own word, which no lost
/// event can change).
type LoopEnd = (RunStats, String, Vec<Option<Fault>>);

/// The main thread's view of the joints: their faults and refused resets,
/// from the loop's events.
struct Joints<'a, C> {
    config: &'a DaemonConfig,
    clock: &'a C,
    latched: Vec<Option<Latched>>,
    refused: Vec<Option<String>>,
}

impl<C: Clock> Joints<'_, C> {
    /// Logs the loop's events and follows the faults; whether the set of
    /// latched faults changed.
    fn take_events(&mut self, control: &Control) -> bool {
        let mut changed = false;
        while let Some(e) = control.events.pop() {
            let name = |j: usize| &self.config.joints[j].name;
            match e {
                LoopEvent::Fault {
                    joint,
                    fault,
                    cycle,
                    q_s,
                    f,
                    tau_before,
                } => {
                    tracing::error!(
                        "joint {}: fault: {fault} (code {}) at cycle {cycle} (t = {:.3} s); last inputs q_s = {q_s} rad, f = {f} Nm; torque before {tau_before} Nm, now zero",
                        name(joint),
                        fault.code(),
                        cycle as f64 * self.config.period_s
                    );
                    self.latched[joint] = Some(Latched {
                        fault,
                        since: rfc3339(self.clock.now()),
                        cycle: Some(cycle),
                    });
                    self.refused[joint] = None;
                    changed = true;
                }
                LoopEvent::Stats {
                    cycles,
                    missed_ticks,
                    latency_us: [p50, p99, p999, max],
                } => tracing::info!(
                    "{cycles} cycles, {missed_ticks} ticks missed; latency p50 {p50:.1} µs, p99 {p99:.1} µs, p99.9 {p999:.1} µs, max {max:.1} µs"
                ),
                LoopEvent::ResetDone { joint, by } => {
                    tracing::info!("joint {}: fault reset ({by})", name(joint));
                    self.latched[joint] = None;
                    self.refused[joint] = None;
                    changed = true;
                }
                LoopEvent::Warning {
                    joint,
                    from,
                    bits,
                    cycle,
                } => tracing::warn!(
                    "joint {}: {from} warns: bits {bits:#x} (their warning mask) at cycle {cycle}",
                    name(joint)
                ),
                LoopEvent::Retuned {
                    joint,
                    cycle,
                    refused: None,
                } => tracing::info!(
                    "joint {}: the reloaded gains and limits in effect from cycle {cycle}",
                    name(joint)
                ),
                LoopEvent::Retuned {
                    joint,
                    refused: Some(key),
                    ..
                } => tracing::error!(
                    "joint {}: the loop refused the reload ({key}); the running gains and limits stay",
                    name(joint)
                ),
                LoopEvent::Tare {
                    joint,
                    cycle,
                    refused: None,
                } => tracing::info!("joint {}: sensor tared at cycle {cycle}", name(joint)),
                LoopEvent::Tare {
                    joint,
                    refused: Some(why),
                    ..
                } => tracing::warn!("joint {}: tare refused: {why}", name(joint)),
                LoopEvent::ResetRefused { joint, why, by } => {
                    tracing::warn!("joint {}: reset refused: {why} ({by})", name(joint));
                    self.refused[joint] = Some(why.to_string());
                }
            }
        }
        changed
    }

    /// Takes the monitors' own word at the end: a fault whose event was
    /// lost is latched all the same, a reset whose event was lost cleared.
    fn settle(&mut self, faults: &[Option<Fault>]) {
        for (l, f) in self.latched.iter_mut().zip(faults) {
            match (f, &l) {
                (None, _) => *l = None,
                (Some(f), Some(known)) if known.fault == *f => {}
                (Some(f), _) => {
                    *l = Some(Latched {
                        fault: *f,
                        since: rfc3339(self.clock.now()),
                        cycle: None,
                    })
                }
            }
        }
    }

    /// The faults latched now, a sentence each, for the state file.
    fn fault_lines(&self) -> Vec<String> {
        self.config
            .joints
            .iter()
            .zip(&self.latched)
            .filter_map(|(j, l)| l.as_ref().map(|l| l.describe(&j.name)))
            .collect()
    }

    /// `STATUS=` in words a person reads in `systemctl status` (the cycle
    /// count is added by the caller).
    fn status_text(&self, state: Option<DaemonState>) -> String {
        match state {
            None | Some(DaemonState::Starting) => "starting: waiting for fresh inputs".to_owned(),
            Some(DaemonState::Running) => "running".to_owned(),
            Some(DaemonState::Stopped) => "stopping: zero torque".to_owned(),
            Some(DaemonState::Fault) => {
                let mut parts: Vec<String> = self
                    .config
                    .joints
                    .iter()
                    .zip(self.latched.iter().zip(&self.refused))
                    .filter_map(|(j, (l, r))| {
                        l.as_ref().map(|l| {
                            let mut s = l.describe(&j.name);
                            if let Some(r) = r {
                                s += &format!(" (reset refused: {r})");
                            }
                            s
                        })
                    })
                    .collect();
                if parts.is_empty() {
                    parts.push("latched".to_owned());
                }
                // Under fault_scope = "joint" the others may run on: say
                // which, so that nobody takes the arm for powerless.
                let running: Vec<&str> = self
                    .config
                    .joints
                    .iter()
                    .zip(&self.latched)
                    .filter(|(_, l)| l.is_none())
                    .map(|(j, _)| j.name.as_str())
                    .collect();
                let torque = match (self.config.fault_scope, running.is_empty()) {
                    (FaultScope::Joint, false) => format!(
                        "zero torque on the faulted; not stopped: {} (fault_scope = \"joint\")",
                        running.join(", ")
                    ),
                    _ => "zero torque".to_owned(),
                };
                let by_frame = self.config.joints.iter().any(|j| j.layouts.reset.is_some());
                format!(
                    "fault: {}; {torque}; send SIGUSR1{} to reset",
                    parts.join("; "),
                    if by_frame { " or a reset frame" } else { "" }
                )
            }
        }
    }
}

impl Service {
    /// Runs the daemon on `bus` until `requests.stop`, notifying `notifier`
    /// and reading wall-clock time from `clock`.
    ///
    /// The order is the safety case's: the run's lock before anything is
    /// sent; the previous run's record read and logged before anything of
    /// it is overwritten; the start-up (bounded, and stood down on every
    /// way out but a finished start); a stop asked before the loop exists
    /// ends the run there, with nothing enabled. Once the loop's thread
    /// runs, every way out (an error included) stops the loop first (zero
    /// torque, `at_stop`, `STOPPING=1`); only the way out after a stop
    /// request marks the state file stopped.
    pub fn run<B: Bus + Send + 'static>(
        self,
        mut bus: B,
        requests: &Requests,
        notifier: impl Notifier + Send + 'static,
        clock: impl Clock,
    ) -> Result<Outcome, ServiceError> {
        for w in &self.config.warnings {
            tracing::warn!("{w}");
        }
        let file_error = |what, path: &Path| {
            let path = path.to_owned();
            move |error| ServiceError::File { what, path, error }
        };
        // One run per configuration on the bus, with or without a state
        // directory: a dry run beside the service is refused here.
        let _lock = RunLock::take(&self.path).map_err(file_error("cannot lock", &self.path))?;

        // How the previous run ended decides how this one starts; it is
        // logged before this run writes anything.
        let mut state = match &self.state_dir {
            Some(dir) => {
                Some(StateFile::open(dir, &self.path).map_err(file_error("state file in", dir))?)
            }
            None => None,
        };
        let previous = state.as_ref().map(|(_, p)| p.clone());
        match &previous {
            Some(p) => {
                if let Some(report) = p.report(None) {
                    tracing::warn!("{report}");
                }
            }
            None => tracing::warn!(
                "no state directory (realtime.state_dir, or systemd's StateDirectory=): how the previous run ended cannot be known"
            ),
        }
        // Telemetry: the previous run's file is kept under another name.
        let kept = match &self.config.telemetry_file {
            Some(p) => keep_previous(p, &clock).map_err(file_error("cannot keep", p))?,
            None => None,
        };
        if let Some(k) = &kept {
            tracing::info!("the previous telemetry is kept as {}", k.display());
        }
        let started = rfc3339(clock.now());
        if let Some((file, _)) = &mut state {
            file.begin(&started)
                .map_err(file_error("cannot write", file.path()))?;
        }
        let latch = start_latch(self.config.start, previous.as_ref());
        let mut joints = Joints {
            config: &self.config,
            clock: &clock,
            latched: self
                .config
                .joints
                .iter()
                .map(|_| {
                    latch.map(|why| Latched {
                        fault: Fault::Start(why),
                        since: started.clone(),
                        cycle: None,
                    })
                })
                .collect(),
            refused: vec![None; self.config.joints.len()],
        };
        if let Some(why) = latch {
            tracing::warn!(
                "every joint latched at start: {}; send SIGUSR1 to reset once the inputs are healthy",
                Fault::Start(why)
            );
        }
        let mut notifier = Shared(Arc::new(Mutex::new(notifier)));
        // The CiA 402 drives are configured and started (never enabled),
        // and the devices get their start frames, before the loop exists;
        // a dry run sends none of them.
        let begun = if self.dry_run {
            tracing::warn!(
                "--dry-run: no start-up frames (CiA 402 start-up, at_start, tare) and no torque command are sent"
            );
            startup::Begun::Started
        } else {
            startup::start(
                &mut bus,
                &self.config,
                requests,
                &mut notifier,
                &Instant::now,
            )?
        };
        if begun == startup::Begun::Stopped || requests.stop.load(Ordering::Acquire) {
            // Nothing was enabled: the state file says so, as after a
            // stop, with the start's latch kept for the next start.
            notifier.notify(&[NotifyState::Stopping]);
            if !self.dry_run && begun == startup::Begun::Started {
                startup::stand_down(&mut bus, &self.config);
            }
            if let Some((file, _)) = &mut state {
                file.set_faults(joints.fault_lines())
                    .and_then(|()| file.stopped(&rfc3339(clock.now())))
                    .map_err(file_error("cannot write", file.path()))?;
            }
            return Ok(Outcome {
                stats: RunStats::default(),
                timing: "stopped before the loop started".to_owned(),
            });
        }
        // A reset is weighed on the inputs of the moment it is asked, and
        // before the loop there were none (a SIGUSR1 meant for the run
        // before, or sent blind): dropped, never applied once the loop runs.
        if requests.reset.swap(false, Ordering::AcqRel) {
            tracing::warn!(
                "SIGUSR1 during the start-up: dropped (the joints' inputs were not read yet); send it again once the status says why a joint is latched"
            );
        }
        let control = Arc::new(Control::default());
        let records: Arc<ArrayQueue<Record>> = Arc::new(ArrayQueue::new(8192));
        let (rt_tx, rt_rx) = std::sync::mpsc::channel::<Vec<String>>();
        // The bus goes to the loop's thread through a slot, so that a
        // thread that cannot be spawned hands it back for the stand-down.
        let slot = Arc::new(Mutex::new(Some(bus)));
        let spawned = {
            let c = self.config.clone();
            let (control, records, slot) = (
                Arc::clone(&control),
                Arc::clone(&records),
                Arc::clone(&slot),
            );
            let dry_run = self.dry_run;
            std::thread::Builder::new()
                .name("tbacd-rt".into())
                .spawn(move || {
                    let bus = slot
                        .lock()
                        .unwrap_or_else(std::sync::PoisonError::into_inner)
                        .take();
                    match bus {
                        Some(bus) => run_loop(&c, bus, dry_run, latch, &control, &records, &rt_tx),
                        None => Err(ServiceError::Panicked),
                    }
                })
        };
        let rt_loop = match spawned {
            Ok(thread) => LoopGuard {
                control: Arc::clone(&control),
                thread: Some(thread),
            },
            Err(e) => {
                notifier.notify(&[NotifyState::Stopping]);
                let bus = slot
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .take();
                if let (Some(mut bus), false) = (bus, self.dry_run) {
                    startup::stand_down(&mut bus, &self.config);
                }
                return Err(ServiceError::Setup(e));
            }
        };
        // From here on an error must not leave the loop running: it is
        // kept, the loop stopped, and then it is returned.
        let mut failure: Option<ServiceError> = None;
        let done = Arc::new(AtomicBool::new(false));
        let pings = match watchdog(
            Arc::clone(&control),
            notifier.clone(),
            self.watchdog_every,
            Arc::clone(&done),
            requests.clone(),
        ) {
            Ok(h) => Some(h),
            Err(e) => {
                failure = Some(ServiceError::Setup(e));
                None
            }
        };
        let failures = rt_rx.recv().unwrap_or_default();
        for f in &failures {
            if self.config.require_rt {
                tracing::error!("{f}");
            } else {
                tracing::warn!("running without real time: {f}");
            }
        }

        // The telemetry file appears once the loop has entered real time
        // (mlockall may take a while): whoever waits for it finds a
        // running loop.
        let mut csv = None;
        if failure.is_none() {
            match open_telemetry(&self.config) {
                Ok(w) => csv = w,
                Err(e) => failure = Some(e),
            }
        }
        if failure.is_none()
            && let Some((file, _)) = &mut state
            && let Err(e) = file
                .set_telemetry(self.config.telemetry_file.clone())
                .and_then(|()| file.set_faults(joints.fault_lines()))
        {
            failure = Some(ServiceError::File {
                what: "cannot write",
                path: file.path().to_owned(),
                error: e,
            });
        }

        let mut writer = TelemetryWriter::default();
        // The configuration as reloads have changed it.
        let mut live = self.config.clone();
        let (mut ready, mut stopping, mut last_state) = (false, false, None);
        let mut last_status: Option<(String, Instant)> = None;
        while failure.is_none() && !rt_loop.is_finished() {
            if requests.stop.load(Ordering::Acquire) {
                control.stop.store(true, Ordering::Release);
                if !stopping {
                    stopping = true;
                    notifier.notify(&[NotifyState::Stopping]);
                }
            }
            std::thread::sleep(POLL);
            if requests.reload.swap(false, Ordering::AcqRel)
                && let Some(decimation) = reload(&self.path, &mut live, &control)
            {
                writer.decimation = Some(decimation);
            }
            if joints.take_events(&control)
                && let Some((file, _)) = &mut state
                && let Err(e) = file.set_faults(joints.fault_lines())
            {
                // The state file follows the faults: a stop or a crash now
                // leaves them for the next start to see.
                tracing::error!("state file {}: {e}", file.path().display());
            }
            // Flushed at every look: a crash loses at most one poll's rows.
            if let Err(e) = writer.write(&records, &mut csv, joints.config) {
                failure = Some(e);
                break;
            }

            let ticks = control.ticks.load(Ordering::Acquire);
            let cycles = control.cycles.load(Ordering::Acquire);
            let now = Instant::now();
            let st = DaemonState::from_raw(u64::from(control.state.load(Ordering::Acquire)));
            // Ready once the loop runs (its state is for STATUS= to
            // tell), never after STOPPING=1.
            if ticks > 0 && !ready && !stopping {
                ready = true;
                notifier.notify(&[NotifyState::Ready]);
            }
            if st != last_state && st == Some(DaemonState::Running) {
                tracing::info!("inputs fresh: running");
            }
            last_state = st;
            let text = joints.status_text(st);
            let due = last_status.as_ref().is_none_or(|(t, at)| {
                *t != text || now.saturating_duration_since(*at) >= STATUS_EVERY
            });
            if due {
                let full = format!("{text}; {cycles} cycles");
                notifier.notify(&[NotifyState::Status(&full)]);
                last_status = Some((text, now));
            }
        }
        if let Some(e) = &failure {
            tracing::error!("{e}: stopping the loop");
        }
        control.stop.store(true, Ordering::Release);
        if !stopping {
            notifier.notify(&[NotifyState::Stopping]);
        }
        let joined = rt_loop.join();
        done.store(true, Ordering::Release);
        if let Some(p) = pings {
            let _ = p.join();
        }
        // What the last cycles left: events, records.
        joints.take_events(&control);
        let written = writer.write(&records, &mut csv, joints.config);
        if let Some(e) = failure {
            return Err(e);
        }
        written?;
        let (stats, timing, faults) = joined??;
        joints.settle(&faults);
        if let Some((file, _)) = &mut state {
            file.set_faults(joints.fault_lines())
                .and_then(|()| file.stopped(&rfc3339(clock.now())))
                .map_err(file_error("cannot write", file.path()))?;
        }
        Ok(Outcome { stats, timing })
    }
}

/// The loop's thread, stopped and joined when dropped: on every way out
/// of the service thread, a panic's unwinding included, the loop takes
/// its orderly way out (zero torque, `at_stop`) before the service
/// thread goes on.
struct LoopGuard<T> {
    control: Arc<Control>,
    thread: Option<std::thread::JoinHandle<T>>,
}

impl<T> LoopGuard<T> {
    /// Whether the loop's thread has ended.
    fn is_finished(&self) -> bool {
        self.thread
            .as_ref()
            .is_none_or(std::thread::JoinHandle::is_finished)
    }

    /// Stops the loop and waits for its end; what it returned, or
    /// [`ServiceError::Panicked`].
    fn join(mut self) -> Result<T, ServiceError> {
        self.control.stop.store(true, Ordering::Release);
        self.thread
            .take()
            .map(std::thread::JoinHandle::join)
            .and_then(Result::ok)
            .ok_or(ServiceError::Panicked)
    }
}

impl<T> Drop for LoopGuard<T> {
    fn drop(&mut self) {
        self.control.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The telemetry CSV of `config`, created with its header written and
/// flushed; `None` without `telemetry.file`.
fn open_telemetry(
    config: &DaemonConfig,
) -> Result<Option<csv::Writer<std::io::BufWriter<std::fs::File>>>, ServiceError> {
    let Some(p) = &config.telemetry_file else {
        return Ok(None);
    };
    let file_error = |what| {
        let path = p.clone();
        move |error| ServiceError::File { what, path, error }
    };
    let file = std::fs::File::create(p).map_err(file_error("cannot create"))?;
    let mut w = csv::Writer::from_writer(std::io::BufWriter::new(file));
    w.write_record(telemetry::HEADER)?;
    w.flush().map_err(file_error("cannot write"))?;
    Ok(Some(w))
}

/// The real-time thread: enters real time, builds the joints (latched if
/// the start policy says so) and runs the loop until stopped.
fn run_loop<B: Bus>(
    c: &DaemonConfig,
    mut bus: B,
    dry_run: bool,
    latch: Option<StartLatch>,
    control: &Control,
    records: &ArrayQueue<Record>,
    rt_tx: &std::sync::mpsc::Sender<Vec<String>>,
) -> Result<LoopEnd, ServiceError> {
    let report = rt::enter(c.priority, c.cpu, c.lock_memory);
    let failures = report.failures();
    let refuse = c.require_rt && !failures.is_empty();
    let _ = rt_tx.send(failures.clone());
    if refuse {
        // The start's frames (an ODrive's closed loop) are in effect: the
        // devices are stood down as after a start that did not finish.
        if !dry_run {
            startup::stand_down(&mut bus, c);
        }
        return Err(ServiceError::RealTime(failures.join("; ")));
    }
    let joints = c
        .joints
        .iter()
        .map(|j| {
            let mut l = JointLoop::new(j, c.period_s);
            if let Some(why) = latch {
                l.latch(Fault::Start(why));
            }
            l
        })
        .collect();
    let bus: Box<dyn Bus> = if dry_run {
        Box::new(DryRun::new(bus, c))
    } else {
        Box::new(bus)
    };
    let mut l = BusLoop::new(bus, joints, records).configured(c);
    let period = Duration::from_secs_f64(c.period_s);
    // A panic in the loop (a bug) is caught here, and zero torque goes out
    // on the loop's own bus with its counters going on, before the error
    // is reported: the process's panic hook sends zero frames too, but
    // without the counters a checking drive wants.
    let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match c.trigger {
        // A missing trigger becomes a watchdog tick after one period.
        Trigger::Frame { sample } => l.run(control, period, sample, None),
        Trigger::Timer {
            sample_deadline_s,
            sync_counter,
        } => l.run_timer(
            control,
            period,
            Duration::from_secs_f64(sample_deadline_s),
            c.joints[0]
                .layouts
                .sync
                .map(|id| SyncProducer::new(id, sync_counter)),
            None,
        ),
    }));
    let stats = match ran {
        Ok(stats) => stats?,
        Err(_) => {
            for j in &mut l.joints {
                j.stop();
            }
            let _ = l.zeros(0);
            return Err(ServiceError::Panicked);
        }
    };
    let t = &l.timing;
    let mut timing = format!(
        "latency {}; wake-up {}",
        Timing::summary(&t.latency_ns),
        Timing::summary(&t.wakeup_ns)
    );
    if !t.answer_ns.is_empty() {
        let (ask, answer) = if c.joints.iter().any(|j| j.drive.is_some()) {
            ("SYNC", "TPDO")
        } else {
            ("tick", "samples")
        };
        timing += &format!(
            "; {ask} → {answer} {}; {answer} → torque sent {}",
            Timing::summary(&t.answer_ns),
            Timing::summary(&t.turnaround_ns)
        );
    }
    // Which joints went without their sample, and how often.
    let missed: Vec<String> = c
        .joints
        .iter()
        .zip(&l.joints)
        .map(|(cfg, j)| format!("{} {}", cfg.name, j.missed()))
        .collect();
    timing += &format!("; cycles without the joint's sample: {}", missed.join(", "));
    let faults = l.joints.iter().map(|j| j.monitor().fault()).collect();
    Ok((stats, timing, faults))
}

/// Renames an existing, non-empty telemetry file `path` to
/// `<stem>.<time of its last write>.<ext>` (a suffix `-N` if that is
/// taken), so that a restart never truncates the record of the run before;
/// the new name, if it did.
fn keep_previous(path: &Path, clock: &impl Clock) -> std::io::Result<Option<PathBuf>> {
    let meta = match std::fs::metadata(path) {
        Ok(m) if m.len() > 0 => m,
        Ok(_) => return Ok(None),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e),
    };
    let when = rfc3339(meta.modified().unwrap_or_else(|_| clock.now()));
    let stem = path
        .file_stem()
        .map_or_else(|| "telemetry".into(), |s| s.to_string_lossy());
    let ext = path
        .extension()
        .map_or_else(String::new, |e| format!(".{}", e.to_string_lossy()));
    let name = |n: u32| {
        let suffix = if n == 0 {
            String::new()
        } else {
            format!("-{n}")
        };
        path.with_file_name(format!("{stem}.{when}{suffix}{ext}"))
    };
    let mut n: u32 = 0;
    while name(n).exists() {
        n = n
            .checked_add(1)
            .ok_or_else(|| std::io::Error::other("every suffix of the kept name is taken"))?;
    }
    std::fs::rename(path, name(n))?;
    Ok(Some(name(n)))
}

/// Writes the loop's records to the CSV: one in `telemetry.decimation`,
/// and always the records where a joint's state or fault changes, with
/// that joint's record before (the inputs that led to it). Flushes after
/// each batch.
#[derive(Debug, Default)]
struct TelemetryWriter {
    /// Each joint's record before, and whether it was written.
    previous: Vec<Option<(Record, bool)>>,
    /// `telemetry.decimation` as a reload changed it.
    decimation: Option<u32>,
    /// The joints' names, for the CSV's `joint` column.
    names: Vec<String>,
}

impl TelemetryWriter {
    fn write<W: Write>(
        &mut self,
        records: &ArrayQueue<Record>,
        csv: &mut Option<csv::Writer<W>>,
        config: &DaemonConfig,
    ) -> Result<(), ServiceError> {
        let decimation = u64::from(self.decimation.unwrap_or(config.telemetry_decimation));
        self.previous.resize(config.joints.len(), None);
        if self.names.len() != config.joints.len() {
            self.names = config.joints.iter().map(|j| j.name.clone()).collect();
        }
        let Some(w) = csv else {
            while records.pop().is_some() {}
            return Ok(());
        };
        while let Some(r) = records.pop() {
            let Some(previous) = self.previous.get_mut(r.joint) else {
                continue;
            };
            let changed =
                previous.is_some_and(|(p, _)| (p.state, p.fault_code) != (r.state, r.fault_code));
            if changed && let Some((p, false)) = *previous {
                w.serialize(telemetry::row(&p, config.period_s, &self.names))?;
            }
            let write = changed || r.cycle.is_multiple_of(decimation);
            if write {
                w.serialize(telemetry::row(&r, config.period_s, &self.names))?;
            }
            *previous = Some((r, write));
        }
        w.flush().map_err(|e| ServiceError::Telemetry(e.into()))?;
        Ok(())
    }
}

/// What a reload changes in the running daemon, as decided by
/// [`plan_reload`].
#[derive(Debug, Default, PartialEq)]
struct ReloadPlan {
    /// A new `telemetry.decimation`.
    decimation: Option<u32>,
    /// New gains and limits, one per joint whose `[controller]` or
    /// `[safety]` changed.
    retunes: Vec<Retune>,
    /// What changed, a line each, for the log.
    changes: Vec<String>,
}

/// `key old → new` for each of `pairs` that differs.
fn changed<T: PartialEq + std::fmt::Display>(pairs: &[(&str, T, T)]) -> Vec<String> {
    pairs
        .iter()
        .filter(|(_, old, new)| old != new)
        .map(|(key, old, new)| format!("{key} {old} → {new}"))
        .collect()
}

/// Decides a reload of `new` over the `live` configuration. Safe to change
/// while the joints move, and applied at a cycle boundary: each joint's
/// `[controller]` (gains, 𝓕, variant; bumplessly, [`State::reseated`])
/// and `[safety]` limits made stricter, and `telemetry.decimation`.
/// Everything else (the bus, the loop's timing and policies, the joints'
/// names, frames, plants and drives, looser limits, the telemetry sinks
/// and logging) needs a restart: then nothing is applied, and the
/// refusal names each part.
///
/// [`State::reseated`]: crate::control::State::reseated
fn plan_reload(live: &DaemonConfig, new: &DaemonConfig) -> Result<ReloadPlan, Vec<String>> {
    let mut refused = Vec::new();
    if (
        &new.interface,
        new.fd,
        new.receive_buffer_bytes,
        new.bitrate,
        new.data_bitrate,
        new.load_max_percent,
    ) != (
        &live.interface,
        live.fd,
        live.receive_buffer_bytes,
        live.bitrate,
        live.data_bitrate,
        live.load_max_percent,
    ) {
        refused.push("[bus]".to_owned());
    }
    if (
        new.period_s,
        new.trigger,
        new.priority,
        new.cpu,
        new.lock_memory,
        new.require_rt,
        new.start,
        new.fault_scope,
        &new.state_dir,
    ) != (
        live.period_s,
        live.trigger,
        live.priority,
        live.cpu,
        live.lock_memory,
        live.require_rt,
        live.start,
        live.fault_scope,
        &live.state_dir,
    ) {
        refused.push("[realtime]".to_owned());
    }
    if (&new.telemetry_file, new.telemetry_bus, &new.log_level)
        != (&live.telemetry_file, live.telemetry_bus, &live.log_level)
    {
        refused.push("[telemetry] file or bus, [logging]".to_owned());
    }
    let names = |c: &DaemonConfig| c.joints.iter().map(|j| j.name.clone()).collect::<Vec<_>>();
    if names(new) != names(live) {
        refused.push("the joints' names or number".to_owned());
    }
    let mut plan = ReloadPlan::default();
    for (i, (old, j)) in live.joints.iter().zip(&new.joints).enumerate() {
        if (
            &j.layouts,
            j.plant,
            &j.drive,
            &j.drive_device,
            &j.sensor_device,
        ) != (
            &old.layouts,
            old.plant,
            &old.drive,
            &old.drive_device,
            &old.sensor_device,
        ) {
            refused.push(format!(
                "joint {}: [frames], [plant], [drive] or [sensor]",
                j.name
            ));
        }
        let looser: Vec<&str> = old.safety.loosened_by(&j.safety).collect();
        if !looser.is_empty() {
            refused.push(format!(
                "joint {}: safety.{} looser than running (limits are only tightened live)",
                j.name,
                looser.join(", safety.")
            ));
        }
        if (j.gains, j.safety) == (old.gains, old.safety) {
            continue;
        }
        let (p, q) = (old.gains.params(), j.gains.params());
        let mut what = changed(&[(
            "variant",
            old.gains.variant().name(),
            j.gains.variant().name(),
        )]);
        what.extend(changed(&[
            ("kp", p.kp, q.kp),
            ("kd", p.kd, q.kd),
            ("ki", p.ki, q.ki),
            ("inertia_ff", p.inertia_ff, q.inertia_ff),
            ("proxy_inertia", p.proxy_inertia, q.proxy_inertia),
            ("proxy_damping", p.proxy_damping, q.proxy_damping),
            ("proxy_friction", p.proxy_friction, q.proxy_friction),
            ("torque_min", p.torque_min, q.torque_min),
            ("torque_max", p.torque_max, q.torque_max),
        ]));
        let (a, b) = (&old.safety, &j.safety);
        let limits = changed(&[
            ("torque_min", a.torque_min, b.torque_min),
            ("torque_max", a.torque_max, b.torque_max),
            ("torque_rate_max", a.torque_rate_max, b.torque_rate_max),
            ("position_min", a.position_min, b.position_min),
            ("position_max", a.position_max, b.position_max),
            ("velocity_max", a.velocity_max, b.velocity_max),
            ("force_max", a.force_max, b.force_max),
        ]);
        let mut line = format!("joint {}:", j.name);
        if !what.is_empty() {
            line += &format!(" controller {}", what.join(", "));
        }
        if !limits.is_empty() || a != b {
            line += &format!(
                " safety {}",
                if limits.is_empty() {
                    "tightened".to_owned()
                } else {
                    limits.join(", ")
                }
            );
        }
        plan.changes.push(line);
        plan.retunes.push(Retune {
            joint: i,
            gains: j.gains,
            safety: j.safety,
        });
    }
    if new.telemetry_decimation != live.telemetry_decimation {
        plan.decimation = Some(new.telemetry_decimation);
        plan.changes.push(format!(
            "telemetry.decimation {} → {}",
            live.telemetry_decimation, new.telemetry_decimation
        ));
    }
    if refused.is_empty() {
        Ok(plan)
    } else {
        Err(refused)
    }
}

/// A reload request: re-reads the file at `path` and applies what
/// [`plan_reload`] allows over `live`, which then follows: the new gains
/// and limits go to the loop, to be taken at its next cycle. Returns the
/// new decimation if it changed.
fn reload(path: &Path, live: &mut DaemonConfig, control: &Control) -> Option<u32> {
    let new = match load_daemon(path) {
        Ok(new) => new,
        Err(e) => {
            tracing::error!(
                "SIGHUP: the new configuration is not valid, keeping the running one: {e}"
            );
            return None;
        }
    };
    let plan = match plan_reload(live, &new) {
        Ok(plan) => plan,
        Err(refused) => {
            tracing::warn!(
                "SIGHUP: refused, needs a restart: {}; nothing applied",
                refused.join("; ")
            );
            return None;
        }
    };
    if plan.changes.is_empty() {
        tracing::info!("SIGHUP: configuration unchanged");
        return None;
    }
    // The queue holds a retune per joint: full only while the loop has
    // not taken the previous reload (it is stalled): refuse this one.
    if control
        .retune
        .capacity()
        .saturating_sub(control.retune.len())
        < plan.retunes.len()
    {
        tracing::warn!("SIGHUP: refused: the loop has not taken the previous reload yet");
        return None;
    }
    for r in &plan.retunes {
        let _ = control.retune.push(*r);
    }
    tracing::info!("SIGHUP: applied {}", plan.changes.join("; "));
    *live = new;
    plan.decimation
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_before_1970_and_after_9999_are_written_without_a_panic() {
        let at = |s: i64| match u64::try_from(s) {
            Ok(s) => SystemTime::UNIX_EPOCH + Duration::from_secs(s),
            Err(_) => SystemTime::UNIX_EPOCH - Duration::from_secs(s.unsigned_abs()),
        };
        assert_eq!(rfc3339(at(0)), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339(at(1_798_000_000)), "2026-12-23T04:26:40Z");
        assert_eq!(rfc3339(at(-1)), "1969-12-31T23:59:59Z");
        assert_eq!(
            rfc3339(SystemTime::UNIX_EPOCH - Duration::from_millis(500)),
            "1969-12-31T23:59:59Z"
        );
        assert_eq!(rfc3339(at(-62_135_596_800)), "0001-01-01T00:00:00Z");
        assert_eq!(rfc3339(at(253_402_300_799)), "9999-12-31T23:59:59Z");
        assert_eq!(rfc3339(at(253_402_300_800)), "+10000-01-01T00:00:00Z");
        assert_eq!(rfc3339(at(-62_167_219_201)), "-0001-12-31T23:59:59Z");
        // The kept telemetry of a file dated before 1970 gets a name.
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let p = dir.path().join("t.csv");
        std::fs::write(&p, "x").unwrap_or_else(|e| panic!("{e}"));
        let f = std::fs::File::options()
            .write(true)
            .open(&p)
            .unwrap_or_else(|e| panic!("{e}"));
        f.set_modified(at(-86_400))
            .unwrap_or_else(|e| panic!("{e}"));
        drop(f);
        let kept = keep_previous(&p, &SystemClock).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(kept, Some(dir.path().join("t.1969-12-31T00:00:00Z.csv")));
    }

    #[test]
    fn the_watchdog_is_fed_by_the_loops_ticks_only() {
        let every = Duration::from_millis(250);
        let t0 = Instant::now();
        let mut feed = WatchdogFeed::default();
        // No tick yet: nothing.
        assert!(!feed.due(0, t0, every));
        assert!(feed.due(1, t0, every));
        // Ticks, but too soon; then due.
        assert!(!feed.due(50, t0 + Duration::from_millis(100), every));
        assert!(feed.due(250, t0 + every, every));
        // A stuck loop (the count stands still): never again, however long.
        for s in 1..100 {
            assert!(!feed.due(250, t0 + every * s, every));
        }
        assert!(feed.due(251, t0 + every * 100, every));
    }

    /// config/arm3.toml under `scope`, reset frames heard if `by_frame`,
    /// elbow latched: the `STATUS=` text of the arm in fault.
    fn status_with_elbow_latched(scope: &str, by_frame: bool) -> String {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/arm3.toml"))
            .unwrap_or_default()
            .replacen(
                "fault_scope = \"arm\"",
                &format!("fault_scope = {scope:?}"),
                1,
            )
            .replacen(
                "reset_by_frame = false",
                &format!("reset_by_frame = {by_frame}"),
                1,
            );
        let config = crate::config::RawDaemon::parse(&text)
            .ok()
            .and_then(|r| r.validate(root).ok())
            .unwrap_or_else(|| panic!("arm3.toml under {scope}"));
        let mut latched = vec![None; 3];
        latched[1] = Some(Latched {
            fault: Fault::PositionLimit(3.0),
            since: "2026-12-13T12:00:00Z".to_owned(),
            cycle: Some(500),
        });
        let joints = Joints {
            config: &config,
            clock: &SystemClock,
            latched,
            refused: vec![None; 3],
        };
        joints.status_text(Some(DaemonState::Fault))
    }

    #[test]
    fn the_status_says_which_joints_still_have_torque() {
        let arm = status_with_elbow_latched("arm", false);
        assert!(arm.starts_with("fault: elbow: "), "{arm}");
        assert!(
            arm.ends_with("; zero torque; send SIGUSR1 to reset"),
            "{arm}"
        );
        let joint = status_with_elbow_latched("joint", true);
        assert!(
            joint.ends_with(
                "; zero torque on the faulted; not stopped: shoulder, wrist (fault_scope = \"joint\"); send SIGUSR1 or a reset frame to reset"
            ),
            "{joint}"
        );
    }

    /// config/arm3.toml with each `(from, to)` replaced once.
    fn arm3_with(edits: &[(&str, &str)]) -> DaemonConfig {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut text = std::fs::read_to_string(root.join("config/arm3.toml")).unwrap_or_default();
        for (from, to) in edits {
            assert!(text.contains(from), "{from}");
            text = text.replacen(from, to, 1);
        }
        crate::config::RawDaemon::parse(&text)
            .ok()
            .and_then(|r| r.validate(root).ok())
            .unwrap_or_else(|| panic!("arm3.toml with {edits:?}"))
    }

    #[test]
    fn a_reload_retunes_gains_and_tightens_limits_only() {
        let live = arm3_with(&[]);
        assert_eq!(plan_reload(&live, &live), Ok(ReloadPlan::default()));
        // The shoulder stiffer, the wrist's hard limit tighter.
        let new = arm3_with(&[
            ("kp = 20000.0", "kp = 25000.0"),
            ("torque_max = 3.5", "torque_max = 3.2"),
        ]);
        let plan = plan_reload(&live, &new).unwrap_or_default();
        assert_eq!(
            plan.changes,
            [
                "joint shoulder: controller kp 20000 → 25000",
                "joint wrist: safety torque_max 3.5 → 3.2"
            ]
        );
        let joints: Vec<usize> = plan.retunes.iter().map(|r| r.joint).collect();
        assert_eq!(joints, [0, 2]);
        assert_eq!(plan.retunes[0].gains, new.joints[0].gains);
        // Looser limits, other frames, another period: refused, each named.
        let refused = plan_reload(
            &live,
            &arm3_with(&[
                ("torque_max = 5.5", "torque_max = 6.0"),
                ("id_offset = 0x200", "id_offset = 0x280"),
                ("decimation = 10", "decimation = 5"),
            ]),
        );
        assert_eq!(
            refused,
            Err(vec![
                "joint elbow: safety.torque_max looser than running (limits are only tightened live)".to_owned(),
                "joint wrist: [frames], [plant], [drive] or [sensor]".to_owned(),
            ])
        );
        let refused = plan_reload(&live, &arm3_with(&[("priority = 80", "priority = 70")]));
        assert_eq!(refused, Err(vec!["[realtime]".to_owned()]));
        // The decimation alone.
        let plan = plan_reload(&live, &arm3_with(&[("decimation = 10", "decimation = 5")]));
        assert_eq!(
            plan.map(|p| (p.decimation, p.changes)),
            Ok((Some(5), vec!["telemetry.decimation 10 → 5".to_owned()]))
        );
    }
}
