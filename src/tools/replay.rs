//! `tbac replay`: the daemon's per-joint cycle ([`JointLoop`], the code
//! `tbacd` runs) over a `candump -l` log of a run, to compare the torque
//! the daemon sent with the torque its cycle computes again from the
//! recorded measurements.
//!
//! The log is read by socketcan's `candump` reader and its frames become
//! the loop's events by the bus's own conversion
//! ([`crate::bus::socketcan_event`]); each record's time is the frame's
//! receive time. The log holds what the daemon sent as well as what it
//! received, and that is where its cycles are: every cycle sends each
//! joint's status frame (after its torque frame, when it sends one), so a
//! joint's status frame closes one of its cycles, fed with every frame
//! since the one before. Whether the joint stepped in it is whether its
//! trigger sample came since its previous cycle (in timer mode a joint
//! without a CiA 402 drive always steps), as [`BusLoop`](crate::daemon::run::BusLoop)
//! decides. What no frame of the joint carries is taken from the recorded
//! status frames: the stop (the state going to Stopped), a reset (Fault
//! to another state: SIGUSR1 or a reset frame) and another joint's fault
//! under `fault_scope = "arm"` (code 20).
//!
//! With the recording's configuration the recomputed torque frames equal
//! the recorded ones byte for byte, so their τ agree bit for bit. With
//! another variant or other gains the replay is open-loop: the recorded
//! measurements are those of the motion the recorded torques caused.

use crate::bus::{Event, socketcan_event};
use crate::config::daemon::{Trigger, TriggerSample};
use crate::config::{ConfigError, DaemonConfig, load_daemon};
use crate::daemon::{Accepted, JointLoop, Record, Refused};
use crate::safety::{BusFault, Fault};
use crate::tools::joints;
use crate::tools::plot::{self, Format, PlotError, Row, Series, SeriesPanel};
use crate::wire::{DaemonState, Frame, FrameId, Status, WireError};
use std::fmt;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

/// Why a replay failed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The daemon's configuration cannot be read or is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// `--joint` or `--variant`.
    #[error(transparent)]
    Pick(#[from] joints::PickError),
    /// A joint with a CiA 402 drive: its start-up and its RPDOs are not
    /// replayed yet.
    #[error("joint {0}: a CiA 402 drive's joint cannot be replayed yet")]
    Drive(String),
    /// The log cannot be opened.
    #[error("cannot read {}: {error}", path.display())]
    Open {
        /// The log.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// A line of the log is not a `candump -l` record, or one of the
    /// daemon's own frames on it cannot be decoded.
    #[error("{}: line {line}: {message}", path.display())]
    Line {
        /// The log.
        path: PathBuf,
        /// Counted from 1.
        line: u64,
        /// What is wrong with it.
        message: String,
    },
    /// None of the joint's frames is in the log.
    #[error("{}: no frame of joint {joint} in the log (expected the ids {ids})", path.display())]
    NoFrames {
        /// The log.
        path: PathBuf,
        /// The joint.
        joint: String,
        /// Its inputs', torque's and status frame's identifiers.
        ids: String,
    },
    /// The joint's inputs are there but not the daemon's status frames,
    /// which mark its cycles.
    #[error(
        "{}: no status frame ({id}) of joint {joint} in the log: the replay finds the daemon's cycles by them",
        path.display()
    )]
    NoCycles {
        /// The log.
        path: PathBuf,
        /// The joint.
        joint: String,
        /// Its status frame's identifier.
        id: FrameId,
    },
    /// A frame could not be encoded (a layout cannot hold a value).
    #[error("encoding: {0}")]
    Wire(#[from] WireError),
    /// The CSV cannot be created.
    #[error("cannot create {}: {error}", path.display())]
    Create {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// The CSV cannot be written.
    #[error("cannot write {}: {error}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// Writing a CSV row failed.
    #[error("csv: {0}")]
    Csv(#[from] csv::Error),
    /// The plot.
    #[error(transparent)]
    Plot(#[from] PlotError),
}

/// One cycle of one joint, as recorded and as recomputed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cycle {
    /// The recomputed cycle's record (its `joint` the configuration's
    /// index).
    pub record: Record,
    /// Whether the joint stepped (else a watchdog tick).
    pub stepped: bool,
    /// τ of the recorded torque frame [Nm], if the daemon sent one.
    pub tau_recorded: Option<f64>,
    /// τ of the recomputed torque frame [Nm], if the cycle sends one.
    pub tau_recomputed: Option<f64>,
    /// The recorded status frame.
    pub recorded: Status,
}

/// What the replay found for one joint.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct JointSummary {
    /// Its name.
    pub name: String,
    /// Cycles it stepped in.
    pub cycles: u64,
    /// Watchdog ticks (cycles without its trigger sample).
    pub ticks: u64,
    /// Frames its loop refused, by reason, and lost by counter jumps.
    pub refused: Refused,
    /// The largest |τ_recorded − τ_recomputed| over the cycles with both
    /// [Nm].
    pub max_diff_nm: f64,
    /// The first cycle (the status frame's number) where the torque
    /// frames differ: in τ, in their bytes, or one sent and not the other.
    pub first_difference: Option<u64>,
    /// Cycles whose torque frames differ so.
    pub differing: u64,
    /// The first cycle whose status frames (state, fault code) differ.
    pub first_status_difference: Option<u64>,
    /// The zero-torque frames after the stop, and those of them that
    /// differ from the loop's.
    pub zero_frames: (u64, u64),
}

/// A replayed log.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Replay {
    /// Records read.
    pub frames: u64,
    /// Error frames among them (bus faults for the next cycle).
    pub error_frames: u64,
    /// Each replayed joint, in the configuration's order.
    pub joints: Vec<JointSummary>,
    /// Every replayed joint's cycles, in the log's order.
    pub cycles: Vec<Cycle>,
}

/// One joint's replay state.
struct Track {
    lp: JointLoop,
    name: String,
    /// Whether its cycles are reported (`--joint`).
    reported: bool,
    /// Its trigger sample came since its last cycle.
    triggered: bool,
    /// The recorded torque frame since its last status frame, and the
    /// line it is on.
    torque: Option<(Frame, u64)>,
    /// The last recorded status.
    status: Option<Status>,
    /// Any of its frames seen.
    seen: bool,
    summary: JointSummary,
}

/// What every joint's cycle of one loop cycle shares: fixed when the
/// cycle's first frame goes out.
#[derive(Clone, Copy, Debug)]
struct Shared {
    /// Cycle start: the time of its first frame out.
    now: Option<SystemTime>,
    /// A trigger sample superseded once every joint had its own.
    behind: bool,
    /// An error frame since the cycle before.
    bus: Option<BusFault>,
}

/// Replays the log `input` (named `path` in errors) through `cfg`'s
/// joints, reporting those of `reported` (indices; all when empty).
pub fn replay(
    cfg: &DaemonConfig,
    reported: &[usize],
    input: impl BufRead,
    path: &Path,
) -> Result<Replay, ReplayError> {
    if let Some(j) = cfg.joints.iter().find(|j| j.drive.is_some()) {
        return Err(ReplayError::Drive(j.name.clone()));
    }
    let (timer, trigger) = match cfg.trigger {
        Trigger::Timer { .. } => (true, TriggerSample::Encoder),
        Trigger::Frame { sample } => (false, sample),
    };
    let mut tracks: Vec<Track> = cfg
        .joints
        .iter()
        .enumerate()
        .map(|(i, j)| Track {
            lp: JointLoop::new(j, cfg.period_s),
            name: j.name.clone(),
            reported: reported.is_empty() || reported.contains(&i),
            triggered: false,
            torque: None,
            status: None,
            seen: false,
            summary: JointSummary {
                name: j.name.clone(),
                ..JointSummary::default()
            },
        })
        .collect();
    let mut out = Replay::default();
    let mut shared: Option<Shared> = None;
    // Inputs fed since the cycle's shared part was fixed; which joints'
    // status frames have gone out in it.
    let (mut fed, mut done) = (false, vec![false; tracks.len()]);
    let (mut behind, mut bus): (bool, Option<BusFault>) = (false, None);
    let line_error = |line: u64, message: String| ReplayError::Line {
        path: path.to_owned(),
        line,
        message,
    };
    let mut reader = socketcan::dump::Reader::from_reader(input);
    let mut line = 0u64;
    loop {
        line += 1;
        let rec = match reader.next_record() {
            Ok(Some(rec)) => rec,
            Ok(None) => break,
            Err(e) => {
                return Err(line_error(line, format!("not a candump -l record ({e})")));
            }
        };
        out.frames += 1;
        let at = SystemTime::UNIX_EPOCH + Duration::from_micros(rec.t_us);
        let (frame, at) = match socketcan_event(rec.frame, Some(at)) {
            Some(Event::Frame(f, at)) => (f, at),
            Some(Event::Fault(b)) => {
                out.error_frames += 1;
                bus = Some(b);
                continue;
            }
            // A remote frame: the loop's filters pass none.
            None => continue,
        };
        let torque_of = tracks
            .iter()
            .position(|t| t.lp.layouts().torque.msg.id == frame.id);
        let status_of = tracks
            .iter()
            .position(|t| t.lp.layouts().status.msg.id == frame.id);
        let Some(k) = status_of.or(torque_of) else {
            // A frame the daemon received: every joint hears it.
            let all_before = tracks.iter().all(|t| t.triggered);
            for t in &mut tracks {
                let accepted = t.lp.accept(&frame, at);
                if accepted == Ok(Accepted::NotMine) {
                    continue;
                }
                t.seen = true;
                fed = true;
                if let Ok(a) = accepted
                    && matches!(
                        (a, trigger),
                        (Accepted::Encoder, TriggerSample::Encoder)
                            | (Accepted::Force, TriggerSample::Force)
                    )
                {
                    // Superseded while the loop drained what was queued
                    // before its cycle: it is behind its inputs.
                    behind |= t.triggered && all_before;
                    t.triggered = true;
                }
            }
            continue;
        };
        // One of the daemon's frames: the first of a cycle fixes what its
        // joints share.
        if shared.is_none() || fed || done[k] {
            let any = tracks.iter().any(|t| t.triggered);
            shared = Some(Shared {
                now: at,
                behind: behind && any,
                bus: bus.take(),
            });
            behind = false;
            fed = false;
            done.iter_mut().for_each(|d| *d = false);
        }
        let t = &mut tracks[k];
        t.seen = true;
        if status_of.is_none() {
            if t.lp.monitor().state() == DaemonState::Stopped {
                // The stop's zero-torque frames, after its last cycle.
                let zero = t.lp.zero_frame()?;
                t.summary.zero_frames.0 += 1;
                t.summary.zero_frames.1 += u64::from(zero != frame);
            } else {
                t.torque = Some((frame, line));
            }
            continue;
        }
        done[k] = true;
        let layouts = *t.lp.layouts();
        let recorded = layouts
            .status
            .decode(&frame)
            .map_err(|e| line_error(line, format!("the status frame of joint {}: {e}", t.name)))?;
        let before = t.status.replace(recorded);
        let steps = std::mem::take(&mut t.triggered);
        let s = shared.unwrap_or(Shared {
            now: at,
            behind: false,
            bus: None,
        });
        // What the status says and no input frame does: the stop, a reset,
        // another joint's fault.
        let was = before.map(|b| b.state);
        let stop = recorded.state == DaemonState::Stopped && was != Some(DaemonState::Stopped);
        if stop {
            t.lp.stop();
        }
        if was == Some(DaemonState::Fault) && recorded.state != DaemonState::Fault {
            // Refused here only if the replay is not faulted: nothing to do.
            let _ = t.lp.reset();
        }
        let arm_code = Fault::Arm(0).code();
        if recorded.fault_code == arm_code && t.lp.monitor().state() != DaemonState::Fault {
            let first = arm_first(&tracks, arm_code);
            tracks[k].lp.latch(Fault::Arm(first));
        }
        let t = &mut tracks[k];
        let step = stop || steps || (timer && !t.lp.has_drive());
        let late = s.behind || (timer && !step);
        let o =
            t.lp.cycle(u64::from(recorded.cycle), s.now, late, s.bus, step)?;
        let mut record = o.record;
        record.joint = k;
        let tau_recorded = t
            .torque
            .take()
            .map(|(f, l)| {
                layouts
                    .torque
                    .decode(&f)
                    .map(|c| (f, c.torque_nm))
                    .map_err(|e| {
                        line_error(l, format!("the torque frame of joint {}: {e}", t.name))
                    })
            })
            .transpose()?;
        let tau_recomputed = o.torque.map(|_| record.tau);
        let sm = &mut t.summary;
        if step {
            sm.cycles += 1;
        } else {
            sm.ticks += 1;
        }
        let differs = match (tau_recorded, o.torque) {
            (Some((f, tau)), Some(g)) => {
                sm.max_diff_nm = sm.max_diff_nm.max((tau - record.tau).abs());
                f != g || tau.to_bits() != record.tau.to_bits()
            }
            (None, None) => false,
            _ => true,
        };
        if differs {
            sm.differing += 1;
            sm.first_difference = sm.first_difference.or(Some(record.cycle));
        }
        if o.status != frame {
            sm.first_status_difference = sm.first_status_difference.or(Some(record.cycle));
        }
        if t.reported {
            out.cycles.push(Cycle {
                record,
                stepped: step,
                tau_recorded: tau_recorded.map(|(_, tau)| tau),
                tau_recomputed,
                recorded,
            });
        }
    }
    for (t, j) in tracks.iter_mut().zip(&cfg.joints) {
        if !t.reported {
            continue;
        }
        if !t.seen {
            let ids: Vec<String> = j
                .inputs()
                .into_iter()
                .chain([j.layouts.torque.msg.id, j.layouts.status.msg.id])
                .map(|id| id.to_string())
                .collect();
            return Err(ReplayError::NoFrames {
                path: path.to_owned(),
                joint: t.name.clone(),
                ids: ids.join(", "),
            });
        }
        if t.status.is_none() {
            return Err(ReplayError::NoCycles {
                path: path.to_owned(),
                joint: t.name.clone(),
                id: j.layouts.status.msg.id,
            });
        }
        t.summary.refused = t.lp.refused();
        out.joints.push(std::mem::take(&mut t.summary));
    }
    Ok(out)
}

/// The joint whose own fault the recording shows, for a code-20 latch
/// ([`Fault::Arm`] names it): the first whose last status has a fault
/// other than `arm_code`, else the first.
fn arm_first(tracks: &[Track], arm_code: u8) -> usize {
    tracks
        .iter()
        .position(|t| {
            t.status
                .is_some_and(|s| s.fault_code != 0 && s.fault_code != arm_code)
        })
        .unwrap_or(0)
}

/// What `tbac replay` is asked to do.
#[derive(Clone, Copy, Debug)]
pub struct Request<'a> {
    /// The `candump -l` log.
    pub log: &'a Path,
    /// The daemon's configuration.
    pub config: &'a Path,
    /// Every joint's controller takes this variant instead.
    pub variant: Option<&'a str>,
    /// Replay only this joint.
    pub joint: Option<&'a str>,
    /// Where to write the cycles.
    pub csv: Option<&'a Path>,
    /// Where to draw the recorded and recomputed τ (.svg or .png).
    pub plot: Option<&'a Path>,
}

/// The CSV's columns: the leading ones are those of `tbac sim` and the
/// daemon's telemetry (`tau` the recomputed τ), so `tbac plot` reads it.
pub const HEADER: [&str; 15] = [
    "t",
    "qs",
    "qx",
    "tau",
    "f",
    "fd",
    "tau_recorded",
    "tau_diff",
    "stepped",
    "state",
    "fault_code",
    "recorded_state",
    "recorded_fault_code",
    "cycle",
    "joint",
];

/// A CSV row of [`HEADER`].
type CsvRow<'a> = (
    f64,
    f64,
    f64,
    f64,
    f64,
    f64,
    Option<f64>,
    Option<f64>,
    u8,
    u8,
    u8,
    u8,
    u8,
    u64,
    &'a str,
);

/// What `tbac replay` did: the replay, and whether it was asked to run
/// other gains than the file's ([`fmt::Display`]: the summary).
#[derive(Debug)]
pub struct Report {
    /// The log.
    pub log: PathBuf,
    /// The replay.
    pub replay: Replay,
    /// `--variant`, when given: the replay is open-loop.
    pub variant: Option<String>,
    /// The period [s].
    pub period_s: f64,
}

/// `tbac replay`: reads the configuration and the log, replays the joints
/// (all, or `joint`), writes the CSV and the plot if asked. A bad plot
/// name fails before any work.
pub fn run(req: &Request<'_>) -> Result<Report, ReplayError> {
    if let Some(p) = req.plot {
        Format::of(p)?;
    }
    let mut cfg = load_daemon(req.config)?;
    let reported: Vec<usize> = joints::pick(&mut cfg, req.config, req.joint, req.variant)?
        .into_iter()
        .collect();
    let file = std::fs::File::open(req.log).map_err(|error| ReplayError::Open {
        path: req.log.to_owned(),
        error,
    })?;
    let replay = replay(&cfg, &reported, std::io::BufReader::new(file), req.log)?;
    let names: Vec<&str> = cfg.joints.iter().map(|j| j.name.as_str()).collect();
    if let Some(path) = req.csv {
        let file = std::fs::File::create(path).map_err(|error| ReplayError::Create {
            path: path.to_owned(),
            error,
        })?;
        let mut w = csv::Writer::from_writer(std::io::BufWriter::new(file));
        w.write_record(HEADER)?;
        for c in &replay.cycles {
            let r = &c.record;
            let row: CsvRow<'_> = (
                r.cycle as f64 * cfg.period_s,
                r.q_s,
                r.q_x,
                r.tau,
                r.f,
                r.f_d,
                c.tau_recorded,
                c.tau_recorded.zip(c.tau_recomputed).map(|(a, b)| b - a),
                u8::from(c.stepped),
                r.state as u8,
                r.fault_code,
                c.recorded.state as u8,
                c.recorded.fault_code,
                r.cycle,
                names.get(r.joint).copied().unwrap_or(""),
            );
            w.serialize(row)?;
        }
        w.flush().map_err(|error| ReplayError::Write {
            path: path.to_owned(),
            error,
        })?;
    }
    if let Some(path) = req.plot {
        let panels: Vec<SeriesPanel> = replay
            .joints
            .iter()
            .map(|j| {
                let k = names.iter().position(|n| *n == j.name);
                let of = |pick: fn(&Cycle) -> Option<f64>| -> Vec<Row> {
                    replay
                        .cycles
                        .iter()
                        .filter(|c| Some(c.record.joint) == k)
                        .filter_map(|c| {
                            pick(c).map(|tau| Row {
                                tau,
                                ..Row::of_record(&c.record, cfg.period_s)
                            })
                        })
                        .collect()
                };
                SeriesPanel {
                    title: format!("joint {} · τ", j.name),
                    y_label: "torque [Nm]",
                    lines: vec![
                        Series {
                            label: "recorded".to_owned(),
                            rows: of(|c| c.tau_recorded),
                            value: |r| r.tau,
                        },
                        Series {
                            label: "recomputed".to_owned(),
                            rows: of(|c| c.tau_recomputed),
                            value: |r| r.tau,
                        },
                    ],
                }
            })
            .collect();
        plot::series(path, &panels)?;
    }
    Ok(Report {
        log: req.log.to_owned(),
        replay,
        variant: req.variant.map(str::to_owned),
        period_s: cfg.period_s,
    })
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let r = &self.replay;
        if let Some(v) = &self.variant {
            writeln!(
                f,
                "tbac replay: open-loop with --variant {v}: the recorded measurements are those of the motion the recorded torques caused, and with other torques the robot would have moved differently; only the first divergence and the torque differences up to it mean anything"
            )?;
        }
        writeln!(
            f,
            "tbac replay: {}: {} frames read ({} error frames)",
            self.log.display(),
            r.frames,
            r.error_frames
        )?;
        for j in &r.joints {
            let x = &j.refused;
            write!(
                f,
                "tbac replay: joint {}: {} cycles, {} watchdog ticks; refused: length {}, counter {}, value {}, CRC {}; lost {}; max |τ_recorded − τ_recomputed| {:e} Nm; ",
                j.name,
                j.cycles,
                j.ticks,
                x.length,
                x.counter,
                x.value,
                x.crc,
                x.lost,
                j.max_diff_nm
            )?;
            match j.first_difference {
                None => write!(f, "the torque frames agree bit for bit on every cycle")?,
                Some(c) => write!(
                    f,
                    "the torque frames differ in {} cycles, first in cycle {c} (t = {:.3} s)",
                    j.differing,
                    c as f64 * self.period_s
                )?,
            }
            if let Some(c) = j.first_status_difference {
                write!(f, "; the state or fault code differs first in cycle {c}")?;
            }
            if j.zero_frames.1 > 0 {
                write!(
                    f,
                    "; {} of the {} zero-torque frames after the stop differ",
                    j.zero_frames.1, j.zero_frames.0
                )?;
            }
            writeln!(f)?;
            if self.variant.is_none() && j.first_difference.is_some() {
                let x = &j.refused;
                let why = if x.length + x.counter + x.value + x.crc + x.lost > 0 {
                    "the log is not what the daemon took (frames refused or lost here), or this is not the recording's configuration"
                } else {
                    "this is not the recording's configuration (or not the daemon's code)"
                };
                writeln!(
                    f,
                    "tbac replay: joint {}: the recomputed torque differs from the recorded one: {why}; from the first difference on the replay is open-loop",
                    j.name
                )?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RawDaemon;
    use crate::wire::{EncoderSample, ForceSample};
    use std::fmt::Write as _;

    /// A record of `frame` at `t_us` [µs], as the tracer writes it on FD.
    fn line(log: &mut String, t_us: u64, f: &Frame) {
        let data: String = f.payload().iter().map(|b| format!("{b:02X}")).collect();
        let _ = writeln!(
            log,
            "({}.{:06}) vcan0 {:03X}##0{data}",
            t_us / 1_000_000,
            t_us % 1_000_000,
            f.id.id
        );
    }

    #[test]
    fn a_status_frame_closes_a_cycle_and_one_without_a_sample_is_a_watchdog_tick() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/vcan.toml")).unwrap();
        let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
        // The "daemon": a loop whose frames make the log.
        let mut daemon = JointLoop::new(&cfg.joints[0], cfg.period_s);
        let l = *daemon.layouts();
        let mut log = String::new();
        let mut t = 1_000_000u64;
        for k in 1..=3u64 {
            let (force, _) = l
                .force
                .encode(&ForceSample {
                    force_nm: 0.1,
                    status: 0,
                    counter: Some(k),
                })
                .unwrap();
            let enc = l
                .encoder
                .encode(&EncoderSample {
                    position_rad: 1e-4 * k as f64,
                    velocity_rad_s: Some(0.0),
                    status: 0,
                    counter: Some(k),
                })
                .unwrap();
            for f in [force, enc] {
                let at = SystemTime::UNIX_EPOCH + Duration::from_micros(t);
                daemon.accept(&f, Some(at)).unwrap();
                line(&mut log, t, &f);
                t += 250;
            }
            let at = SystemTime::UNIX_EPOCH + Duration::from_micros(t);
            let out = daemon.cycle(k, Some(at), false, None, true).unwrap();
            for f in out.torque.iter().chain([&out.status]) {
                line(&mut log, t, f);
                t += 250;
            }
            // A watchdog tick after each: the status alone.
            let at = SystemTime::UNIX_EPOCH + Duration::from_micros(t);
            let tick = daemon.cycle(k, Some(at), false, None, false).unwrap();
            assert_eq!(tick.torque, None);
            line(&mut log, t, &tick.status);
            t += 250;
        }
        let r = replay(&cfg, &[], log.as_bytes(), Path::new("mem.log")).unwrap();
        let j = &r.joints[0];
        assert_eq!((r.frames, j.cycles, j.ticks), (15, 3, 3), "{r:?}");
        assert_eq!(
            (j.first_difference, j.first_status_difference),
            (None, None)
        );
        assert_eq!(
            r.cycles.iter().filter(|c| c.tau_recorded.is_some()).count(),
            3
        );
    }
}
