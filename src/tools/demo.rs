//! `tbac demo`: the daemon's loop, unchanged, for every joint of a
//! configuration (or the one chosen) against one simulated servo and
//! sensor per joint, each on its own scenario, in lock-step, over the
//! in-process bus or a SocketCAN interface; the telemetry goes to CSV
//! through the lock-free queue and a writer thread, as in the daemon, and
//! every joint is drawn.

use crate::bus::{Bus, SocketCan};
use crate::config::daemon::TriggerSample;
use crate::config::{ConfigError, DaemonConfig, load_daemon_or_example};
use crate::daemon::run::{BusLoop, Control, RunError, RunStats, Timing};
use crate::daemon::{JointLoop, telemetry};
use crate::safety::Fault;
use crate::sim::servo::{ServeError, Servo, serve_lockstep_all};
use crate::sim::{Scenario, WorldError};
use crate::tools::joints::{self, ScenarioError};
use crate::tools::plot::{self, Column, Format, PlotError, Row, Scales};
use crate::wire::DaemonState;
use crossbeam::queue::ArrayQueue;
use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Why the demo failed.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// The daemon's configuration cannot be read or is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// `--joint` or `--variant`.
    #[error(transparent)]
    Pick(#[from] joints::PickError),
    /// The joints' scenarios.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// Not one scenario per joint.
    #[error("{scenarios} scenarios for {joints} joints")]
    Scenarios {
        /// Scenarios given.
        scenarios: usize,
        /// Joints run.
        joints: usize,
    },
    /// A scenario cannot be simulated.
    #[error(transparent)]
    World(#[from] WorldError),
    /// The daemon's loop stopped.
    #[error("daemon: {0}")]
    Run(#[from] RunError),
    /// The servo stopped.
    #[error("servo: {0}")]
    Serve(#[from] ServeError),
    /// The telemetry file cannot be created.
    #[error("cannot create {}: {error}", path.display())]
    Create {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// The SocketCAN interface cannot be opened.
    #[error("cannot open {iface}: {error}")]
    Open {
        /// The interface.
        iface: String,
        /// What the OS said.
        error: std::io::Error,
    },
    /// Writing the telemetry failed.
    #[error("telemetry: {0}")]
    Telemetry(#[from] csv::Error),
    /// The plot.
    #[error(transparent)]
    Plot(#[from] PlotError),
}

/// How long either side waits for the other before giving up.
const PATIENCE: Duration = Duration::from_secs(5);

/// Records the queue holds: the writer thread drains it every few
/// milliseconds, and a lock-step cycle of a few joints takes some tens of
/// microseconds, so none is dropped.
const QUEUE: usize = 16_384;

/// What a demo run did.
#[derive(Debug)]
pub struct Outcome {
    /// The loop's counters.
    pub stats: RunStats,
    /// Its trigger-to-torque latency summary.
    pub latency: String,
    /// Each joint's telemetry rows, by the configuration's order.
    pub rows: Vec<Vec<Row>>,
    /// Each joint's cycles without its sample ([`JointLoop::missed`]).
    pub missed: Vec<u64>,
    /// Each joint's fault at the end, if it latched one.
    pub faults: Vec<Option<Fault>>,
}

/// Runs every joint of `config`, joint i against its own servo on
/// `scenarios[i]`, in one daemon loop and in lock-step (the servos
/// advance together once every joint's torque command of the period has
/// come) for the shortest scenario, writing telemetry CSV to `out`.
pub fn demo(
    config: &DaemonConfig,
    scenarios: &[Scenario],
    daemon_bus: impl Bus + Send,
    mut servo_bus: impl Bus + Send,
    out: impl Write + Send,
) -> Result<Outcome, DemoError> {
    if scenarios.len() != config.joints.len() {
        return Err(DemoError::Scenarios {
            scenarios: scenarios.len(),
            joints: config.joints.len(),
        });
    }
    let period = config.period_s;
    let mut servos = config
        .joints
        .iter()
        .zip(scenarios)
        .map(|(j, s)| Servo::new(s, period, j.layouts))
        .collect::<Result<Vec<_>, _>>()?;
    let steps = servos.iter().map(|s| s.world().steps()).min().unwrap_or(0);
    let queue = ArrayQueue::new(QUEUE);
    let (control, done) = (Control::default(), AtomicBool::new(false));
    let names: Vec<String> = config.joints.iter().map(|j| j.name.clone()).collect();
    let joints = config.joints.len();
    std::thread::scope(|s| {
        let writer = s.spawn(|| {
            let mut rows = vec![Vec::new(); joints];
            telemetry::drain(&queue, &done, out, period, &names, |r| {
                // The stop's record (zero torque, the run over) is in the
                // CSV, not in the plot: it is no torque drop of the run.
                if let Some(joint) = rows.get_mut(r.joint)
                    && r.state != DaemonState::Stopped
                {
                    joint.push(Row::of_record(r, period));
                }
            })
            .map(|_| rows)
        });
        // The servos' end outlives the loop: the loop's last status frames
        // go out after the servos have had their last commands.
        let servo_bus = &mut servo_bus;
        let served =
            s.spawn(move || serve_lockstep_all(&mut servos, servo_bus, PATIENCE, |_, _| {}));
        let loops = config
            .joints
            .iter()
            .map(|j| JointLoop::new(j, period))
            .collect();
        let mut l = BusLoop::new(daemon_bus, loops, &queue).configured(config);
        // The servos send each period's force sample, then the encoder's:
        // the encoder's completes a joint's period.
        let run = l.run(&control, PATIENCE, TriggerSample::Encoder, Some(steps));
        let latency = Timing::summary(&l.timing.latency_ns);
        done.store(true, Ordering::Release);
        let rows = writer
            .join()
            .unwrap_or_else(|p| std::panic::resume_unwind(p))?;
        served
            .join()
            .unwrap_or_else(|p| std::panic::resume_unwind(p))?;
        Ok(Outcome {
            stats: run?,
            latency,
            rows,
            missed: l.joints.iter().map(JointLoop::missed).collect(),
            faults: l.joints.iter().map(|j| j.monitor().fault()).collect(),
        })
    })
}

/// What `tbac demo` is asked to do.
#[derive(Clone, Debug)]
pub struct Request<'a> {
    /// The daemon's configuration.
    pub config: &'a Path,
    /// `--scenario`: one file for every joint, or `NAME=FILE` per joint
    /// run.
    pub scenarios: &'a [String],
    /// Run only this joint.
    pub joint: Option<&'a str>,
    /// Every joint run takes this variant.
    pub variant: Option<&'a str>,
    /// The telemetry CSV.
    pub csv: &'a Path,
    /// The plot (.svg or .png).
    pub plot: &'a Path,
    /// A SocketCAN interface instead of the in-process bus.
    pub iface: Option<&'a str>,
    /// The plot's axes.
    pub scales: Scales,
}

/// What `tbac demo` did, for its summary ([`fmt::Display`]: one line each).
#[derive(Debug)]
pub struct Report {
    /// The joints run.
    pub joints: Vec<String>,
    /// The joints whose scenario has a force command: the daemon takes
    /// no f_d yet (it runs with f_d = 0), so it is not applied.
    pub unapplied_force_command: Vec<String>,
    /// The run.
    pub outcome: Outcome,
    /// Where the telemetry went.
    pub csv: PathBuf,
    /// Where the plot went.
    pub plot: PathBuf,
}

/// `tbac demo`: reads the configuration and the scenarios, runs the
/// joints (all, or `joint`) over the in-process bus or `iface`, writes the
/// telemetry to `csv` and draws every joint into `plot`. A bad plot name
/// fails before any work.
pub fn run(req: &Request<'_>) -> Result<Report, DemoError> {
    Format::of(req.plot)?;
    let mut cfg = load_daemon_or_example(req.config)?;
    if let Some(i) = joints::pick(&mut cfg, req.config, req.joint, req.variant)? {
        cfg.joints = vec![cfg.joints.swap_remove(i)];
    }
    let names: Vec<&str> = cfg.joints.iter().map(|j| j.name.as_str()).collect();
    let scenarios = joints::scenarios(&names, req.scenarios)?;
    let file = std::fs::File::create(req.csv).map_err(|error| DemoError::Create {
        path: req.csv.to_owned(),
        error,
    })?;
    let out = std::io::BufWriter::new(file);
    let outcome = match req.iface {
        None => {
            let (a, b) = crate::bus::loopback();
            demo(&cfg, &scenarios, a, b, out)?
        }
        Some(iface) => {
            let open = |ids: &[_]| {
                SocketCan::open(iface, cfg.fd, ids).map_err(|error| DemoError::Open {
                    iface: iface.to_owned(),
                    error,
                })
            };
            // The daemon hears every joint's samples, the servos every
            // joint's torque commands.
            let inputs: Vec<_> = cfg.joints.iter().flat_map(|j| j.inputs()).collect();
            let torques: Vec<_> = cfg.joints.iter().map(|j| j.layouts.torque.msg.id).collect();
            demo(&cfg, &scenarios, open(&inputs)?, open(&torques)?, out)?
        }
    };
    let columns: Vec<Column<'_>> = cfg
        .joints
        .iter()
        .zip(&outcome.rows)
        .zip(&scenarios)
        .map(|((j, rows), scenario)| Column {
            label: format!("{} · {}", j.name, j.gains.variant().name()),
            rows: rows.clone(),
            bounds: j.gains.torque_bounds(),
            scenario,
        })
        .collect();
    plot::plot(req.plot, &columns, req.scales)?;
    Ok(Report {
        joints: cfg.joints.iter().map(|j| j.name.clone()).collect(),
        unapplied_force_command: cfg
            .joints
            .iter()
            .zip(&scenarios)
            .filter(|(_, s)| !s.get().force_command.is_empty())
            .map(|(j, _)| j.name.clone())
            .collect(),
        outcome,
        csv: req.csv.to_owned(),
        plot: req.plot.to_owned(),
    })
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let o = &self.outcome;
        let s = &o.stats;
        writeln!(
            f,
            "tbac demo: {} cycles ({} without their trigger), {} records dropped, {} foreign frames; joints {}; telemetry in {}, plot in {}",
            s.cycles,
            s.silent_cycles,
            s.dropped_records,
            s.foreign_frames,
            self.joints.join(", "),
            self.csv.display(),
            self.plot.display()
        )?;
        if o.missed.iter().any(|&m| m > 0) {
            let missed: Vec<String> = self
                .joints
                .iter()
                .zip(&o.missed)
                .map(|(name, m)| format!("{name} {m}"))
                .collect();
            writeln!(
                f,
                "tbac demo: cycles without the joint's sample: {}",
                missed.join(", ")
            )?;
        }
        for name in &self.unapplied_force_command {
            writeln!(
                f,
                "tbac demo: joint {name}: the scenario's force command is not applied (the daemon takes no f_d yet: f_d = 0)"
            )?;
        }
        for (name, fault) in self.joints.iter().zip(&o.faults) {
            if let Some(fault) = fault {
                writeln!(f, "tbac demo: joint {name} faulted: {fault}")?;
            }
        }
        write!(f, "tbac demo: trigger-to-torque latency {}", o.latency)
    }
}
