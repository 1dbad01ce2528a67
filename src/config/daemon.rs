//! The daemon's configuration file: raw serde structs (unknown keys are
//! errors), then [`RawDaemon::validate`], which checks every semantic rule
//! at once and returns a [`DaemonConfig`] the daemon trusts.
//!
//! One joint is written with top-level `[controller]`, `[safety]`,
//! `[frames]` (and optionally `[plant]`) tables; several with `[[joint]]`
//! entries holding the same tables. Either way the validated form is a
//! list of joints run by one loop.

use super::RawController;
use super::device::{self, Device, RawCommands, RawSensor, RawWatch};
use crate::canopen::cia402::Stop;
use crate::canopen::drive::DriveConfig;
use crate::canopen::startup::{Boot, DriveSetup};
use crate::canopen::{NodeId, Pdo};
use crate::control::Gains;
use crate::safety::StatusMasks;
use crate::wire::dbc::{self, Names};
use crate::wire::{CrcKind, FrameId, Layouts, Message};
use serde::Deserialize;
use std::fmt;
use std::path::{Path, PathBuf};

/// The whole file as written.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawDaemon {
    /// `[bus]`.
    pub bus: RawBus,
    /// `[realtime]`.
    pub realtime: RawRealtime,
    /// `[telemetry]`.
    #[serde(default)]
    pub telemetry: RawTelemetry,
    /// `[logging]`.
    #[serde(default)]
    pub logging: RawLogging,
    /// One joint: its controller.
    pub controller: Option<RawController>,
    /// One joint: its safety limits.
    pub safety: Option<RawSafety>,
    /// One joint: its frames.
    pub frames: Option<RawFrames>,
    /// One joint: an estimate of the plant, for the stability check.
    pub plant: Option<RawPlant>,
    /// One joint: its drive's profile.
    pub drive: Option<RawDrive>,
    /// One joint: its force sensor's status bits and frames.
    pub sensor: Option<RawSensor>,
    /// Several joints.
    #[serde(default)]
    pub joint: Vec<RawJoint>,
}

/// `[[joint]]`.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawJoint {
    /// Name, for logs and errors.
    pub name: String,
    /// Its controller.
    pub controller: RawController,
    /// Its safety limits.
    pub safety: RawSafety,
    /// Its frames.
    #[serde(default)]
    pub frames: RawFrames,
    /// Plant estimate.
    pub plant: Option<RawPlant>,
    /// Its drive's profile.
    pub drive: Option<RawDrive>,
    /// Its force sensor's status bits and frames.
    pub sensor: Option<RawSensor>,
}

/// `[bus]`.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawBus {
    /// SocketCAN interface, e.g. `can0`.
    pub interface: String,
    /// CAN FD (payloads up to 64 bytes) or classic CAN (up to 8).
    pub fd: bool,
    /// The receive socket's buffer [bytes]; the kernel's default when
    /// absent.
    #[serde(default)]
    pub receive_buffer_bytes: Option<u64>,
    /// The nominal bit rate [bit/s], for the bus budget; unchecked when
    /// absent (vcan has none).
    #[serde(default)]
    pub bitrate: Option<u32>,
    /// CAN FD's data-phase bit rate [bit/s]: the daemon's FD frames switch
    /// to it (BRS); the nominal rate when absent.
    #[serde(default)]
    pub data_bitrate: Option<u32>,
    /// The most of the period one cycle's frames may take at worst [%]
    /// (default 80).
    #[serde(default)]
    pub load_max_percent: Option<f64>,
}

/// `[realtime]`.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawRealtime {
    /// Loop period [s]; must equal `controller.period_s`.
    pub period_s: f64,
    /// `timer` (own clock, optional SYNC) or `frame` (a sample triggers).
    pub trigger: String,
    /// In `frame` mode, which sample starts a cycle: `encoder` or `force`.
    #[serde(default = "default_trigger_sample")]
    pub trigger_sample: String,
    /// In `timer` mode, how long after the tick to wait for the samples [s].
    pub sample_deadline_s: f64,
    /// In `timer` mode, the SYNC's counter overflow (CiA 301's 0x1019):
    /// 0 (the default) sends empty SYNCs; 2 … 240 a counter 1 … n.
    #[serde(default)]
    pub sync_counter: Option<u8>,
    /// SCHED_FIFO priority, 1 … 99.
    pub priority: u32,
    /// CPU to pin the loop to.
    pub cpu: Option<usize>,
    /// mlockall(MCL_CURRENT | MCL_FUTURE).
    pub lock_memory: bool,
    /// Refuse to start without SCHED_FIFO and locked memory (else warn).
    pub require_rt: bool,
    /// Whether a start enables the joints by itself: `on_reset` (the
    /// default), `always_reset` or `enabled`; see [`StartPolicy`].
    #[serde(default)]
    pub start: Option<String>,
    /// Where the run's state file lives (relative paths start at the
    /// configuration file); `$STATE_DIRECTORY` (systemd's
    /// `StateDirectory=`) when absent.
    #[serde(default)]
    pub state_dir: Option<PathBuf>,
    /// Which joints a fault stops: `arm` (the default) or `joint`; see
    /// [`FaultScope`].
    #[serde(default)]
    pub fault_scope: Option<String>,
    /// Whether the loop takes reset requests from the bus (each joint's
    /// `reset` frame) besides SIGUSR1; off unless set.
    #[serde(default)]
    pub reset_by_frame: bool,
}

fn default_trigger_sample() -> String {
    "encoder".to_owned()
}

/// `[telemetry]`.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawTelemetry {
    /// CSV file for the telemetry stream; none if absent.
    pub file: Option<PathBuf>,
    /// One telemetry record every `decimation` cycles.
    pub decimation: Option<u32>,
    /// Also send telemetry frames on the bus.
    #[serde(default)]
    pub bus: bool,
}

/// `[logging]`.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawLogging {
    /// `error`, `warn`, `info`, `debug` or `trace`; `info` if absent.
    pub level: Option<String>,
}

/// `[safety]`: the independent monitor's limits.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawSafety {
    /// Hard lower torque limit [Nm]; must be ≤ controller.torque_min.
    pub torque_min: f64,
    /// Hard upper torque limit [Nm]; must be ≥ controller.torque_max.
    pub torque_max: f64,
    /// Largest |dτ/dt| [Nm/s].
    pub torque_rate_max: f64,
    /// Joint limits [rad].
    pub position_min: f64,
    /// Joint limits [rad].
    pub position_max: f64,
    /// Largest |q̇| implied by consecutive encoder samples [rad/s].
    pub velocity_max: f64,
    /// Force-sensor range |f| ≤ force_max [Nm].
    pub force_max: f64,
    /// An encoder sample older than this many cycles is a fault.
    pub encoder_stale_cycles: u32,
    /// A force sample older than this many cycles is a fault.
    pub force_stale_cycles: u32,
    /// Deadline misses in a row before a fault.
    pub deadline_misses_max: u32,
    /// `zero` (zero torque at once) or `ramp` (to zero over `ramp_s`).
    pub fault_reaction: String,
    /// Ramp time for `ramp` [s].
    pub ramp_s: Option<f64>,
    /// Zero-torque frames sent after a fault, at least.
    pub zero_repeat_cycles: u32,
    /// The largest |f| at which a reset or a start may enable the joint
    /// [Nm]; `controller.proxy_friction` (F_x) when absent.
    #[serde(default)]
    pub reset_force_max: Option<f64>,
    /// With a larger force: `refuse` (the default: "hands off the
    /// sensor") or `soft_start` (the force input ramped in).
    #[serde(default)]
    pub reset_with_force: Option<String>,
    /// The largest |f| a tare on request (SIGUSR2) may make the zero
    /// [Nm]; `reset_force_max` when absent.
    #[serde(default)]
    pub tare_force_max: Option<f64>,
    /// The ramp of `soft_start` [s].
    #[serde(default)]
    pub soft_start_s: Option<f64>,
    /// This many refused frames of one input (wrong length, bad counter,
    /// bad value) within `refused_window_cycles` fault the joint; 2 when
    /// absent, at most 16.
    #[serde(default)]
    pub refused_max: Option<u32>,
    /// The window of `refused_max` [cycles]; 1000 when absent.
    #[serde(default)]
    pub refused_window_cycles: Option<u32>,
    /// An encoder sample older than this, by the kernel's receive times,
    /// is a fault [s]; besides `encoder_stale_cycles`, when given.
    #[serde(default)]
    pub encoder_stale_s: Option<f64>,
    /// The same for the force sample [s].
    #[serde(default)]
    pub force_stale_s: Option<f64>,
    /// Largest |q̈| between consecutive speed estimates [rad/s²]; no
    /// check when absent.
    #[serde(default)]
    pub acceleration_max: Option<f64>,
    /// Largest difference between the drive's velocity and the one its
    /// positions imply [rad/s]; no check when absent (or no velocity).
    #[serde(default)]
    pub velocity_agreement: Option<f64>,
}

/// `frames.dbc`: one file or a list; a message is looked up in each, in
/// order.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum DbcFiles {
    /// One file.
    One(PathBuf),
    /// Several.
    Many(Vec<PathBuf>),
}

impl DbcFiles {
    /// The files, in order.
    pub fn paths(&self) -> Vec<&Path> {
        match self {
            DbcFiles::One(p) => vec![p.as_path()],
            DbcFiles::Many(list) => list.iter().map(PathBuf::as_path).collect(),
        }
    }
}

/// `[frames]`: the built-in layout, or a DBC file with names.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawFrames {
    /// A DBC file, or several (a device's own and tbac's), relative to
    /// the configuration file; the built-in layout (`config/tbac.dbc`) if
    /// absent.
    pub dbc: Option<DbcFiles>,
    /// Added to every identifier, as CANopen adds the node id.
    #[serde(default)]
    pub id_offset: u32,
    /// SYNC identifier to send in `timer` mode; none if absent.
    pub sync_id: Option<u32>,
    /// The largest counter step accepted as lost samples while a stream
    /// is live (AUTOSAR E2E's MaxDeltaCounter); 3 when absent.
    #[serde(default)]
    pub max_delta_counter: Option<u64>,
    /// The algorithm of 8-bit CRC signals: `sae_j1850` (E2E Profile 1,
    /// the default) or `h2f` (Profile 2).
    #[serde(default)]
    pub crc8: Option<String>,
    /// Message and signal names in the DBC, when they differ from the
    /// shipped file's.
    pub encoder: Option<RawEncoderNames>,
    /// Names of the force frame (A).
    pub force: Option<RawForceNames>,
    /// Names of the second force frame of a split sample.
    pub force_b: Option<RawForceNames>,
    /// A force whose bits are split between frames A and B.
    pub force_split: Option<RawForceSplit>,
    /// Names of the torque command.
    pub torque: Option<RawTorqueNames>,
    /// Names of the status frame.
    pub status: Option<RawStatusNames>,
    /// Names of the telemetry frame.
    pub telemetry: Option<RawTelemetryNames>,
    /// Names of the reset request (with `realtime.reset_by_frame`).
    pub reset: Option<RawResetNames>,
}

/// Names of the encoder message and its signals.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawEncoderNames {
    /// Message.
    pub message: String,
    /// Signals.
    pub position: String,
    /// Signals.
    pub velocity: Option<String>,
    /// Signals.
    pub status: Option<String>,
    /// Signals.
    pub counter: Option<String>,
}

/// Names of a force message and its signals.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawForceNames {
    /// Message.
    pub message: String,
    /// Signals (the force lives in frame A or B).
    pub force: Option<String>,
    /// Signals.
    pub status: Option<String>,
    /// Signals.
    pub counter: Option<String>,
}

/// `[frames.force_split]`: a force whose bits lie in both frames of a
/// sample (a Robotous RFT's).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawForceSplit {
    /// The signal of its most significant bits, in `frames.force`'s message.
    pub high: String,
    /// The signal of its least significant bits, in `frames.force_b`'s.
    pub low: String,
    /// Whether the joined integer is two's complement (default true).
    pub signed: Option<bool>,
    /// [Nm] per count.
    pub scale: f64,
    /// [Nm] (default 0).
    pub offset: Option<f64>,
}

/// Names of the torque message and its signals.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawTorqueNames {
    /// Message.
    pub message: String,
    /// Signals.
    pub torque: String,
    /// Signals.
    pub enable: Option<String>,
    /// Signals.
    pub counter: Option<String>,
}

/// Names of the status message and its signals.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawStatusNames {
    /// Message.
    pub message: String,
    /// Signals.
    pub state: String,
    /// Signals.
    pub fault_code: String,
    /// Signals.
    pub cycle: String,
}

/// Names of the telemetry message and its signals.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawTelemetryNames {
    /// Message.
    pub message: String,
    /// Signals.
    pub q_x: String,
    /// Signals.
    pub tau_star: String,
    /// Signals.
    pub saturated: String,
}

/// Names of the reset request and its signal.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawResetNames {
    /// Message.
    pub message: String,
    /// Signals.
    pub counter: Option<String>,
}

/// `[plant]`: an estimate of the joint, for the paper's stability condition.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawPlant {
    /// M_r [kg m²].
    pub inertia: f64,
    /// B_r [Nm s/rad].
    pub damping: f64,
}

/// `[drive]`: how the joint's drive is reached. Every key but `profile`
/// belongs to `profile = "cia402"`.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawDrive {
    /// `"stream"` (the default: the drive streams the encoder frame and
    /// obeys the torque frame of `[frames]`) or `"cia402"`.
    pub profile: Option<String>,
    /// CANopen node id, 1 … 127.
    pub node_id: Option<u8>,
    /// The motor's rated torque [Nm] (0x6076, in mNm): the unit of the
    /// target torque is a per mille of it.
    pub rated_torque_nm: Option<f64>,
    /// Encoder increments per motor revolution.
    pub increments_per_rev: Option<u32>,
    /// Motor revolutions per joint revolution (default 1).
    pub gear_ratio: Option<f64>,
    /// The RPDO for controlword and target torque (default 1).
    pub rpdo: Option<u8>,
    /// The TPDOs for statusword, position and torque actual, then
    /// velocity actual (default [1, 2]).
    pub tpdo: Option<[u8; 2]>,
    /// PDO transmission type, 1 … 240: synchronous (default 1).
    pub transmission_type: Option<u8>,
    /// The drive's heartbeat producer time 0x1017 [ms] (default 100).
    pub heartbeat_ms: Option<u16>,
    /// Our consumer's timeout [s] (default 3 heartbeats).
    pub heartbeat_timeout_s: Option<f64>,
    /// `"reset_communication"` (default) or `"wait"`.
    pub boot: Option<String>,
    /// [s] (default 10).
    pub boot_timeout_s: Option<f64>,
    /// [s] per SDO reply (default 0.1).
    pub sdo_timeout_s: Option<f64>,
    /// Times an SDO request is sent again (default 2).
    pub sdo_retries: Option<u8>,
    /// [s] for 0x6061 to read 10 (default 1).
    pub mode_timeout_s: Option<f64>,
    /// [s] per power state transition (default 0.5).
    pub state_change_timeout_s: Option<f64>,
    /// `"quick_stop"` (default), `"disable_operation"`, `"shutdown"` or
    /// `"disable_voltage"`.
    pub on_fault: Option<String>,
    /// The same choice at the daemon's stop (default `"shutdown"`).
    pub at_stop: Option<String>,
    /// Status bits that are faults (both profiles; default: every bit of
    /// a streaming drive's status signal; none of a statusword, whose
    /// Fault state the power machine reads).
    pub status_fault: Option<u64>,
    /// Status bits that are warnings (default: none; statusword bit 7).
    pub status_warning: Option<u64>,
    /// Status bits that must be set while the drive may be given torque
    /// (default: none).
    pub status_required: Option<u64>,
    /// Frames sent to the drive besides the torque (stream profile).
    #[serde(default)]
    pub commands: RawCommands,
    /// Status messages watched from the drive (stream profile).
    #[serde(default)]
    pub watch: Vec<RawWatch>,
}

/// How the loop is started each cycle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Trigger {
    /// Own clock at the period; SYNC sent if configured; samples collected
    /// until the deadline.
    Timer {
        /// After the tick [s].
        sample_deadline_s: f64,
        /// The SYNC counter's overflow value; 0: no counter.
        sync_counter: u8,
    },
    /// The arrival of a sample starts the cycle.
    Frame {
        /// Which sample.
        sample: TriggerSample,
    },
}

/// The sample whose arrival starts a cycle in frame mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TriggerSample {
    /// The encoder's.
    Encoder,
    /// The force sensor's (the whole sample, when split over two frames).
    Force,
}

impl TriggerSample {
    /// Both, in the order the configuration lists them.
    pub const ALL: [TriggerSample; 2] = [TriggerSample::Encoder, TriggerSample::Force];

    /// Its name in the configuration (`realtime.trigger_sample`).
    pub fn name(self) -> &'static str {
        match self {
            TriggerSample::Encoder => "encoder",
            TriggerSample::Force => "force",
        }
    }
}

/// Whether a start of the daemon enables the joints by itself
/// (`realtime.start`). A latched fault is cleared by a reset, never by a
/// restart: the daemon reads what the previous run left in its state file
/// (see `service::state`) to tell a clean stop from a crash.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StartPolicy {
    /// The default: enabled only when the previous run stopped cleanly
    /// with no fault latched (or there was none); after a crash, a kill, a
    /// watchdog abort, a power loss, an error exit, a stop while faulted,
    /// or with no state directory to tell, every joint comes up latched
    /// in `fault: restarted …` until a reset with healthy inputs.
    OnReset,
    /// Every start waits for a reset, whatever the previous run did: an
    /// industrial servo after a power cycle.
    AlwaysReset,
    /// Every start enables the joints once their inputs are fresh,
    /// whatever the previous run did (the behaviour before this key
    /// existed); only where someone asks for it, with a warning.
    Enabled,
}

impl StartPolicy {
    /// Every policy, in the order the configuration lists them.
    pub const ALL: [StartPolicy; 3] = [
        StartPolicy::OnReset,
        StartPolicy::AlwaysReset,
        StartPolicy::Enabled,
    ];

    /// Its name in the configuration.
    pub fn name(self) -> &'static str {
        match self {
            StartPolicy::OnReset => "on_reset",
            StartPolicy::AlwaysReset => "always_reset",
            StartPolicy::Enabled => "enabled",
        }
    }
}

/// Which joints a fault stops (`realtime.fault_scope`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FaultScope {
    /// The default: a fault on any joint latches every joint (a
    /// half-powered arm under gravity or in contact is not safe to leave
    /// running), and a reset clears them all or none.
    #[default]
    Arm,
    /// Only the faulted joint stops: independent axes.
    Joint,
}

impl FaultScope {
    /// Every scope, in the order the configuration lists them.
    pub const ALL: [FaultScope; 2] = [FaultScope::Arm, FaultScope::Joint];

    /// Its name in the configuration.
    pub fn name(self) -> &'static str {
        match self {
            FaultScope::Arm => "arm",
            FaultScope::Joint => "joint",
        }
    }
}

/// What the monitor does on a fault.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FaultReaction {
    /// Zero torque at once.
    Zero,
    /// Ramp to zero over this time [s].
    Ramp(f64),
}

/// What a reset or a start does while a force acts on the sensor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ForceAtReset {
    /// Refused (a reset) or held back (a start) while |f| is larger than
    /// the bound [Nm]: "hands off the sensor".
    Refuse(f64),
    /// Enabled at once, the force input ramped from 0 to its full value
    /// over this time [s], so the torque starts at zero whatever pushes.
    SoftStart(f64),
}

/// Validated `[safety]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Safety {
    /// [Nm].
    pub torque_min: f64,
    /// [Nm].
    pub torque_max: f64,
    /// [Nm/s].
    pub torque_rate_max: f64,
    /// [rad].
    pub position_min: f64,
    /// [rad].
    pub position_max: f64,
    /// [rad/s].
    pub velocity_max: f64,
    /// [Nm].
    pub force_max: f64,
    /// Cycles.
    pub encoder_stale_cycles: u32,
    /// Cycles.
    pub force_stale_cycles: u32,
    /// Cycles in a row.
    pub deadline_misses_max: u32,
    /// Reaction.
    pub fault_reaction: FaultReaction,
    /// Cycles.
    pub zero_repeat_cycles: u32,
    /// A reset or start with a force acting.
    pub force_at_reset: ForceAtReset,
    /// The largest |f| a tare on request may make the zero [Nm].
    pub tare_force_max: f64,
    /// Refused frames of one input, within `refused_window_cycles`, that
    /// fault the joint (1 … [`REFUSED_MAX`]).
    pub refused_max: u32,
    /// Cycles.
    pub refused_window_cycles: u32,
    /// [s], if checked.
    pub encoder_stale_s: Option<f64>,
    /// [s], if checked.
    pub force_stale_s: Option<f64>,
    /// [rad/s²], if checked.
    pub acceleration_max: Option<f64>,
    /// [rad/s], if checked.
    pub velocity_agreement: Option<f64>,
    /// What the drive's status bits mean (`[drive]`'s `status_*`).
    pub drive_status: StatusMasks,
    /// What the force sensor's status bits mean (`[sensor]`'s
    /// `status_*`).
    pub sensor_status: StatusMasks,
}

impl DaemonConfig {
    /// How printed output names joint `j`: `joint NAME`, or just `joint`
    /// for the one joint of the top-level form.
    pub fn joint_label(&self, j: &Joint) -> String {
        if self.joints.len() == 1 && j.name == "joint" {
            "joint".to_owned()
        } else {
            format!("joint {}", j.name)
        }
    }
}

impl Safety {
    /// The keys in which `new` is not at least as strict as these limits:
    /// a wider range, a larger maximum, a later staleness fault, fewer
    /// zero frames, a check dropped, or a change with no "stricter" (the
    /// fault reaction, what a reset does with a force, the status bits'
    /// meanings). A live reload takes tightened limits only.
    pub fn loosened_by(&self, new: &Safety) -> impl Iterator<Item = &'static str> + use<> {
        // An optional check: dropped, or its limit raised, is looser.
        let opt = |old: Option<f64>, new: Option<f64>| match (old, new) {
            (Some(o), Some(n)) => n > o,
            (Some(_), None) => true,
            (None, _) => false,
        };
        [
            ("torque_min", new.torque_min < self.torque_min),
            ("torque_max", new.torque_max > self.torque_max),
            (
                "torque_rate_max",
                new.torque_rate_max > self.torque_rate_max,
            ),
            ("position_min", new.position_min < self.position_min),
            ("position_max", new.position_max > self.position_max),
            ("velocity_max", new.velocity_max > self.velocity_max),
            ("force_max", new.force_max > self.force_max),
            (
                "encoder_stale_cycles",
                new.encoder_stale_cycles > self.encoder_stale_cycles,
            ),
            (
                "force_stale_cycles",
                new.force_stale_cycles > self.force_stale_cycles,
            ),
            (
                "deadline_misses_max",
                new.deadline_misses_max > self.deadline_misses_max,
            ),
            ("fault_reaction", new.fault_reaction != self.fault_reaction),
            (
                "zero_repeat_cycles",
                new.zero_repeat_cycles < self.zero_repeat_cycles,
            ),
            (
                "reset_with_force",
                new.force_at_reset != self.force_at_reset,
            ),
            ("tare_force_max", new.tare_force_max > self.tare_force_max),
            ("refused_max", new.refused_max > self.refused_max),
            (
                "refused_window_cycles",
                new.refused_window_cycles < self.refused_window_cycles,
            ),
            (
                "encoder_stale_s",
                opt(self.encoder_stale_s, new.encoder_stale_s),
            ),
            ("force_stale_s", opt(self.force_stale_s, new.force_stale_s)),
            (
                "acceleration_max",
                opt(self.acceleration_max, new.acceleration_max),
            ),
            (
                "velocity_agreement",
                opt(self.velocity_agreement, new.velocity_agreement),
            ),
            ("drive status bits", new.drive_status != self.drive_status),
            (
                "sensor status bits",
                new.sensor_status != self.sensor_status,
            ),
        ]
        .into_iter()
        .filter_map(|(key, looser)| looser.then_some(key))
    }
}

/// The most joints one loop serves (one interface).
pub const MAX_JOINTS: usize = 64;

/// The largest `safety.refused_max`: the loop keeps that many refusal
/// times per input in a fixed array.
pub const REFUSED_MAX: u32 = 16;

/// One validated joint.
#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    /// Name.
    pub name: String,
    /// Controller.
    pub gains: Gains,
    /// Safety limits.
    pub safety: Safety,
    /// Frames.
    pub layouts: Layouts,
    /// Plant estimate (M_r [kg m²], B_r [Nm s/rad]).
    pub plant: Option<(f64, f64)>,
    /// A CiA 402 drive; `None`: the stream profile of `layouts`.
    pub drive: Option<DriveConfig>,
    /// What is said to the drive besides the torque, and watched from it
    /// (`[drive.commands]`, `[[drive.watch]]`).
    pub drive_device: Device,
    /// The same for the force sensor (`[sensor]`).
    pub sensor_device: Device,
}

impl Joint {
    /// The frames of its layouts it uses: the encoder and torque frames
    /// are the drive's PDOs instead when it has a CiA 402 drive.
    pub fn messages(&self) -> Vec<crate::wire::NamedMessage> {
        let mut m = self.layouts.messages();
        if self.drive.is_some() {
            m.retain(|(name, ..)| !matches!(*name, "encoder" | "torque"));
        }
        m
    }

    /// The identifiers the loop receives: the encoder's (or the drive's
    /// PDOs, heartbeat, EMCY and SDO replies), the force sensor's, and the
    /// reset request's if it is heard.
    pub fn inputs(&self) -> Vec<FrameId> {
        let drive: Vec<FrameId> = match &self.drive {
            Some(d) => d
                .receives()
                .into_iter()
                .chain([d.setup.node.sdo_reply()])
                .collect(),
            None => vec![self.layouts.encoder.msg.id],
        };
        let reset = self.layouts.reset.map(|r| r.msg.id);
        let mut ids: Vec<FrameId> = drive
            .into_iter()
            .chain(self.layouts.force.ids())
            .chain(reset)
            .chain(self.drive_device.receives())
            .chain(self.sensor_device.receives())
            .collect();
        // A watched message may also be a start's awaited reply: each id
        // once, in order.
        let mut seen = Vec::with_capacity(ids.len());
        ids.retain(|id| {
            let new = !seen.contains(id);
            seen.push(*id);
            new
        });
        ids
    }
}

/// The validated configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct DaemonConfig {
    /// Interface.
    pub interface: String,
    /// CAN FD.
    pub fd: bool,
    /// [bytes]; `None`: the kernel's default.
    pub receive_buffer_bytes: Option<usize>,
    /// Nominal bit rate [bit/s], if given.
    pub bitrate: Option<u32>,
    /// CAN FD data-phase bit rate [bit/s], if given.
    pub data_bitrate: Option<u32>,
    /// The bus budget's limit [% of the period].
    pub load_max_percent: f64,
    /// [s].
    pub period_s: f64,
    /// Trigger.
    pub trigger: Trigger,
    /// 1 … 99.
    pub priority: u32,
    /// CPU.
    pub cpu: Option<usize>,
    /// mlockall.
    pub lock_memory: bool,
    /// Refuse to degrade.
    pub require_rt: bool,
    /// Whether a start enables the joints by itself.
    pub start: StartPolicy,
    /// Which joints a fault stops.
    pub fault_scope: FaultScope,
    /// The state file's directory, if configured; the service falls back
    /// on `$STATE_DIRECTORY`.
    pub state_dir: Option<PathBuf>,
    /// Telemetry file.
    pub telemetry_file: Option<PathBuf>,
    /// Cycles per telemetry record.
    pub telemetry_decimation: u32,
    /// Telemetry frames on the bus.
    pub telemetry_bus: bool,
    /// Log level.
    pub log_level: String,
    /// The joints, one loop for all.
    pub joints: Vec<Joint>,
    /// Things that are allowed but suspicious.
    pub warnings: Vec<String>,
}

/// Collects problems as `key = value: rule`.
#[derive(Default)]
pub(super) struct Problems(pub(super) Vec<String>);

impl Problems {
    pub(super) fn check(&mut self, ok: bool, key: &str, value: impl fmt::Display, rule: &str) {
        if !ok {
            self.0.push(format!("{key} = {value}: {rule}"));
        }
    }
}

/// Bounds of `bus.receive_buffer_bytes`: the kernel's minimum socket
/// buffer, and 1 GiB (the kernel keeps twice the size in an int).
const RECEIVE_BUFFER_MIN: u64 = 4096;
const RECEIVE_BUFFER_MAX: u64 = 1 << 30;

/// Valid CAN FD payload lengths.
const FD_LENGTHS: [u8; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];

/// Whether a data frame of `len` bytes can be sent on the bus (`bus.fd`),
/// else the rule it breaks: for every frame tbac sends or watches, the
/// layout's and the devices' alike.
pub(super) fn payload_length(fd: bool, len: usize) -> Result<(), &'static str> {
    let ok = if fd {
        FD_LENGTHS.iter().any(|&l| usize::from(l) == len)
    } else {
        len <= 8
    };
    match (ok, fd) {
        (true, _) => Ok(()),
        (false, true) => Err("not a CAN FD payload length (0-8, 12, 16, 20, 24, 32, 48, 64)"),
        (false, false) => Err("longer than 8 bytes: needs bus.fd = true"),
    }
}

impl RawDaemon {
    /// Parses a configuration document. A missing table is a matter of
    /// the file's shape, as a wrong type or an unknown key is: named, and
    /// without a position (there is none to point at).
    pub fn parse(text: &str) -> Result<RawDaemon, toml::de::Error> {
        let doc: toml::Table = toml::from_str(text)?;
        const KNOWN: [&str; 11] = [
            "bus",
            "realtime",
            "telemetry",
            "logging",
            "controller",
            "safety",
            "frames",
            "plant",
            "drive",
            "sensor",
            "joint",
        ];
        if !doc.keys().all(|k| KNOWN.contains(&k.as_str())) {
            // The parser names the unknown table, with its position.
            return toml::from_str(text);
        }
        let has = |t: &str| doc.contains_key(t);
        let one_joint = ["controller", "safety"];
        let mut missing: Vec<&str> = ["bus", "realtime"]
            .into_iter()
            .filter(|t| !has(t))
            .collect();
        if !has("joint") {
            missing.extend(one_joint.into_iter().filter(|t| !has(t)));
        }
        if !missing.is_empty() {
            let tables: Vec<String> = missing.iter().map(|t| format!("[{t}]")).collect();
            return Err(serde::de::Error::custom(format!(
                "no {} table: required{}",
                tables.join(" and no "),
                if missing.iter().any(|t| one_joint.contains(t)) {
                    " (one joint needs [controller] and [safety]; several, [[joint]] entries)"
                } else {
                    ""
                }
            )));
        }
        toml::from_str(text)
    }

    /// Checks every rule; `base` is the directory relative paths start from.
    pub fn validate(self, base: &Path) -> Result<DaemonConfig, Vec<String>> {
        let mut p = Problems::default();
        let mut warnings = Vec::new();

        let b = &self.bus;
        p.check(
            !b.interface.is_empty() && b.interface.len() < 16 && !b.interface.contains(['/', ' ']),
            "bus.interface",
            format!("{:?}", b.interface),
            "must be a network interface name (1 to 15 characters)",
        );
        let receive_buffer_bytes = b.receive_buffer_bytes.map(|n| {
            p.check(
                (RECEIVE_BUFFER_MIN..=RECEIVE_BUFFER_MAX).contains(&n),
                "bus.receive_buffer_bytes",
                n,
                &format!("must be {RECEIVE_BUFFER_MIN} … {RECEIVE_BUFFER_MAX} [bytes]"),
            );
            usize::try_from(n).unwrap_or(usize::MAX)
        });
        if let Some(bps) = b.bitrate {
            p.check(
                (10_000..=1_000_000).contains(&bps),
                "bus.bitrate",
                bps,
                "must be 10000 … 1000000 [bit/s]",
            );
        }
        if let Some(dbps) = b.data_bitrate {
            p.check(
                b.fd && b.bitrate.is_some_and(|n| dbps >= n) && dbps <= 12_000_000,
                "bus.data_bitrate",
                dbps,
                "CAN FD's data phase: needs bus.fd = true and bus.bitrate, and bitrate … 12000000 [bit/s]",
            );
        }
        let load_max_percent = b.load_max_percent.unwrap_or(80.0);
        p.check(
            load_max_percent > 0.0 && load_max_percent <= 100.0,
            "bus.load_max_percent",
            load_max_percent,
            "must be > 0 and <= 100 [%]",
        );

        let r = &self.realtime;
        p.check(
            r.period_s.is_finite() && r.period_s > 0.0,
            "realtime.period_s",
            r.period_s,
            "must be > 0 [s]",
        );
        p.check(
            (1..=99).contains(&r.priority),
            "realtime.priority",
            r.priority,
            "must be 1 … 99 (SCHED_FIFO)",
        );
        let trigger = match r.trigger.as_str() {
            "timer" => {
                p.check(
                    r.sample_deadline_s > 0.0 && r.sample_deadline_s < r.period_s,
                    "realtime.sample_deadline_s",
                    r.sample_deadline_s,
                    "must be > 0 and < realtime.period_s",
                );
                let sync_counter = r.sync_counter.unwrap_or(0);
                p.check(
                    sync_counter == 0 || (2..=240).contains(&sync_counter),
                    "realtime.sync_counter",
                    sync_counter,
                    "must be 0 (no counter) or 2 … 240 (CiA 301's 0x1019)",
                );
                Some(Trigger::Timer {
                    sample_deadline_s: r.sample_deadline_s,
                    sync_counter,
                })
            }
            "frame" => {
                let sample = TriggerSample::ALL
                    .into_iter()
                    .find(|s| s.name() == r.trigger_sample);
                p.check(
                    sample.is_some(),
                    "realtime.trigger_sample",
                    format!("{:?}", r.trigger_sample),
                    "must be \"encoder\" or \"force\"",
                );
                p.check(
                    r.sync_counter.is_none(),
                    "realtime.sync_counter",
                    format!("{:?}", r.sync_counter),
                    "only for trigger = \"timer\" (the SYNC producer)",
                );
                sample.map(|sample| Trigger::Frame { sample })
            }
            other => {
                p.check(
                    false,
                    "realtime.trigger",
                    format!("{other:?}"),
                    "must be \"timer\" or \"frame\"",
                );
                None
            }
        };

        let start_name = r.start.as_deref().unwrap_or("on_reset");
        let start = StartPolicy::ALL
            .into_iter()
            .find(|s| s.name() == start_name);
        p.check(
            start.is_some(),
            "realtime.start",
            format!("{start_name:?}"),
            "must be \"on_reset\", \"always_reset\" or \"enabled\"",
        );
        if start == Some(StartPolicy::Enabled) {
            warnings.push(
                "realtime.start = \"enabled\": a restart (after a crash, a watchdog abort or a fault) enables the joints by itself once their inputs are fresh".to_owned(),
            );
        }

        let scope_name = r.fault_scope.as_deref().unwrap_or("arm");
        let fault_scope = FaultScope::ALL.into_iter().find(|s| s.name() == scope_name);
        p.check(
            fault_scope.is_some(),
            "realtime.fault_scope",
            format!("{scope_name:?}"),
            "must be \"arm\" (a fault stops every joint) or \"joint\" (only its own)",
        );

        let decimation = self.telemetry.decimation.unwrap_or(10);
        p.check(
            decimation >= 1,
            "telemetry.decimation",
            decimation,
            "must be >= 1",
        );
        let level = self
            .logging
            .level
            .clone()
            .unwrap_or_else(|| "info".to_owned());
        p.check(
            ["error", "warn", "info", "debug", "trace"].contains(&level.as_str()),
            "logging.level",
            format!("{level:?}"),
            "must be error, warn, info, debug or trace",
        );

        // The joints, in either form.
        let single = self.controller.is_some()
            || self.safety.is_some()
            || self.frames.is_some()
            || self.drive.is_some()
            || self.sensor.is_some();
        let raw_joints: Vec<(String, RawJoint)> = match (single, self.joint.is_empty()) {
            (true, true) => match (self.controller.clone(), self.safety.clone()) {
                (Some(controller), Some(safety)) => vec![(
                    String::new(),
                    RawJoint {
                        name: "joint".to_owned(),
                        controller,
                        safety,
                        frames: self.frames.clone().unwrap_or_default(),
                        plant: self.plant.clone(),
                        drive: self.drive.clone(),
                        sensor: self.sensor.clone(),
                    },
                )],
                (c, _) => {
                    let missing = if c.is_none() { "controller" } else { "safety" };
                    p.0.push(format!(
                        "[{missing}]: required (one joint needs [controller] and [safety])"
                    ));
                    Vec::new()
                }
            },
            (false, true) => {
                p.0.push(
                    "no joint: give [controller] and [safety], or [[joint]] entries".to_owned(),
                );
                Vec::new()
            }
            (true, false) => {
                p.0.push("[[joint]] and top-level [controller]/[safety]/[frames]/[drive]: use one form, not both".to_owned());
                Vec::new()
            }
            (false, false) => self
                .joint
                .iter()
                .enumerate()
                .map(|(i, j)| (format!("joint[{i}]."), j.clone()))
                .collect(),
        };

        p.check(
            raw_joints.len() <= MAX_JOINTS,
            "joint",
            format!("{} entries", raw_joints.len()),
            &format!("at most {MAX_JOINTS} joints on one interface"),
        );
        let mut joints = Vec::new();
        for (prefix, j) in raw_joints {
            let shared = Shared {
                period: r.period_s,
                trigger,
                reset_by_frame: r.reset_by_frame,
                telemetry_bus: self.telemetry.bus,
                fd: b.fd,
            };
            if let Some(joint) = joint(&prefix, j, &shared, base, &mut p, &mut warnings) {
                joints.push(joint);
            }
        }
        let mut names: Vec<&str> = joints.iter().map(|j| j.name.as_str()).collect();
        names.sort_unstable();
        for w in names.windows(2) {
            p.check(
                w[0] != w[1],
                "joint.name",
                format!("{:?}", w[0]),
                "names must be distinct",
            );
        }
        // Every identifier on the bus, once.
        let mut ids: Vec<(FrameId, String)> = joints
            .iter()
            .flat_map(|j| {
                let sync = j.layouts.sync.map(|id| (id, format!("{}: sync", j.name)));
                let drive = j.drive.iter().flat_map(move |d| {
                    d.ids()
                        .into_iter()
                        .map(move |(what, id)| (id, format!("{}: drive {what}", j.name)))
                });
                let watched = [("drive", &j.drive_device), ("sensor", &j.sensor_device)]
                    .into_iter()
                    .flat_map(move |(device, d)| {
                        d.watch.iter().map(move |w| {
                            (w.msg.id, format!("{}: {device} watch {}", j.name, w.name))
                        })
                    });
                j.messages()
                    .into_iter()
                    .map(move |(m, msg, _)| (msg.id, format!("{}: {m}", j.name)))
                    .chain(sync)
                    .chain(drive)
                    .chain(watched)
            })
            .collect();
        ids.sort();
        ids.dedup();
        for w in ids.windows(2) {
            let same_sync = w[0].1.ends_with("sync") && w[1].1.ends_with("sync");
            p.check(
                w[0].0 != w[1].0 || same_sync,
                "frames",
                w[0].0,
                &format!(
                    "identifier used twice ({} and {}); ids must be distinct",
                    w[0].1, w[1].1
                ),
            );
        }
        for j in &joints {
            for (name, msg, _) in j.messages() {
                if let Err(rule) = payload_length(b.fd, usize::from(msg.len)) {
                    p.check(false, &format!("frames.{name}"), msg.len, rule);
                }
            }
        }

        // On its own clock the loop sends one SYNC, the first joint's: a
        // joint that awaits another (or one where the first has none)
        // would never be sent it, and its drive would never answer.
        let shown = |id: Option<FrameId>| id.map_or("none".to_owned(), |id| id.to_string());
        let timer = matches!(trigger, Some(Trigger::Timer { .. }));
        if let Some(first) = joints.first().filter(|_| timer) {
            for j in joints.iter().skip(1) {
                p.check(
                    j.layouts.sync == first.layouts.sync,
                    "frames.sync_id",
                    format!("joint {:?}: {}", j.name, shown(j.layouts.sync)),
                    &format!(
                        "differs from joint {:?}'s ({}): the daemon sends one SYNC for every joint, the first's",
                        first.name,
                        shown(first.layouts.sync)
                    ),
                );
            }
        }
        if let Some(Trigger::Timer { sync_counter, .. }) = trigger {
            p.check(
                sync_counter == 0 || joints.first().is_some_and(|j| j.layouts.sync.is_some()),
                "realtime.sync_counter",
                sync_counter,
                "counts SYNCs, and none is sent: set frames.sync_id",
            );
        }
        if !p.0.is_empty() {
            return Err(p.0);
        }
        let (Some(trigger), Some(start), Some(fault_scope)) = (trigger, start, fault_scope) else {
            return Err(vec!["realtime: invalid".to_owned()]);
        };
        let config = DaemonConfig {
            interface: b.interface.clone(),
            fd: b.fd,
            receive_buffer_bytes,
            bitrate: b.bitrate,
            data_bitrate: b.data_bitrate,
            load_max_percent,
            period_s: r.period_s,
            trigger,
            priority: r.priority,
            cpu: r.cpu,
            lock_memory: r.lock_memory,
            require_rt: r.require_rt,
            start,
            fault_scope,
            state_dir: r.state_dir.as_ref().map(|d| base.join(d)),
            telemetry_file: self.telemetry.file.as_ref().map(|f| base.join(f)),
            telemetry_decimation: decimation,
            telemetry_bus: self.telemetry.bus,
            log_level: level,
            joints,
            warnings,
        };
        // What crosses the bus each cycle must fit the period, at worst.
        if let Some(load) = super::budget::load(&config)
            && load.share * 100.0 > load_max_percent
        {
            return Err(vec![format!(
                "bus.load_max_percent = {load_max_percent}: one cycle's frames take {:.0} % of the {} s period at worst ({} frames; the longest: {})",
                load.share * 100.0,
                config.period_s,
                load.frames.len(),
                load.longest(3)
            )]);
        }
        Ok(config)
    }
}

/// Validates one joint; its keys are reported under `prefix`; `period` is
/// `realtime.period_s`, which the controller must share.
/// What every joint's validation needs of `[realtime]`.
struct Shared {
    /// [s].
    period: f64,
    /// `None` if invalid.
    trigger: Option<Trigger>,
    /// `realtime.reset_by_frame`.
    reset_by_frame: bool,
    /// `telemetry.bus`.
    telemetry_bus: bool,
    /// `bus.fd`.
    fd: bool,
}

fn joint(
    prefix: &str,
    j: RawJoint,
    shared: &Shared,
    base: &Path,
    p: &mut Problems,
    warnings: &mut Vec<String>,
) -> Option<Joint> {
    let gains = match j.controller.clone().validate() {
        Ok(g) => Some(g),
        Err(list) => {
            p.0.extend(list.into_iter().map(|e| format!("{prefix}{e}")));
            None
        }
    };
    let c = &j.controller;
    p.check(
        c.period_s == shared.period,
        &format!("{prefix}controller.period_s"),
        c.period_s,
        &format!("must equal realtime.period_s ({})", shared.period),
    );

    let s = &j.safety;
    let key = |k: &str| format!("{prefix}safety.{k}");
    p.check(
        s.torque_min.is_finite() && s.torque_min <= c.torque_min.min(0.0),
        &key("torque_min"),
        s.torque_min,
        &format!(
            "must be <= controller.torque_min ({}) and <= 0: the hard limits must contain F",
            c.torque_min
        ),
    );
    p.check(
        s.torque_max.is_finite() && s.torque_max >= c.torque_max.max(0.0),
        &key("torque_max"),
        s.torque_max,
        &format!(
            "must be >= controller.torque_max ({}) and >= 0: the hard limits must contain F",
            c.torque_max
        ),
    );
    let positive = |p: &mut Problems, k: &str, v: f64| {
        p.check(
            v.is_finite() && v > 0.0,
            &key(k),
            v,
            "must be finite and > 0",
        )
    };
    positive(p, "torque_rate_max", s.torque_rate_max);
    positive(p, "velocity_max", s.velocity_max);
    positive(p, "force_max", s.force_max);
    p.check(
        s.position_min.is_finite() && s.position_max.is_finite() && s.position_min < s.position_max,
        &key("position_max"),
        s.position_max,
        &format!(
            "must be finite and > safety.position_min ({})",
            s.position_min
        ),
    );
    for (k, v) in [
        ("encoder_stale_cycles", s.encoder_stale_cycles),
        ("force_stale_cycles", s.force_stale_cycles),
        ("deadline_misses_max", s.deadline_misses_max),
        ("zero_repeat_cycles", s.zero_repeat_cycles),
    ] {
        p.check(v >= 1, &key(k), v, "must be >= 1 [cycles]");
    }
    let reaction = match (s.fault_reaction.as_str(), s.ramp_s) {
        ("zero", None) => Some(FaultReaction::Zero),
        ("ramp", Some(t)) if t.is_finite() && t > 0.0 && t <= 1.0 => Some(FaultReaction::Ramp(t)),
        ("ramp", t) => {
            p.check(
                false,
                &key("ramp_s"),
                format!("{t:?}"),
                "fault_reaction = \"ramp\" needs ramp_s in (0, 1] [s]",
            );
            None
        }
        ("zero", Some(t)) => {
            p.check(
                false,
                &key("ramp_s"),
                t,
                "only for fault_reaction = \"ramp\"",
            );
            None
        }
        (other, _) => {
            p.check(
                false,
                &key("fault_reaction"),
                format!("{other:?}"),
                "must be \"zero\" or \"ramp\"",
            );
            None
        }
    };

    for (k, v) in [
        ("encoder_stale_s", s.encoder_stale_s),
        ("force_stale_s", s.force_stale_s),
        ("acceleration_max", s.acceleration_max),
        ("velocity_agreement", s.velocity_agreement),
    ] {
        if let Some(v) = v {
            positive(p, k, v);
        }
    }
    let refused_max = s.refused_max.unwrap_or(2);
    p.check(
        (1..=REFUSED_MAX).contains(&refused_max),
        &key("refused_max"),
        refused_max,
        &format!("must be 1 … {REFUSED_MAX} [frames]"),
    );
    let refused_window_cycles = s.refused_window_cycles.unwrap_or(1000);
    p.check(
        refused_window_cycles >= 1,
        &key("refused_window_cycles"),
        refused_window_cycles,
        "must be >= 1 [cycles]",
    );
    let reset_force_max = s.reset_force_max.unwrap_or(c.proxy_friction);
    p.check(
        reset_force_max.is_finite() && reset_force_max >= 0.0,
        &key("reset_force_max"),
        reset_force_max,
        "must be finite and >= 0 [Nm]",
    );
    let tare_force_max = s.tare_force_max.unwrap_or(reset_force_max);
    p.check(
        tare_force_max.is_finite() && tare_force_max >= 0.0 && tare_force_max <= s.force_max,
        &key("tare_force_max"),
        tare_force_max,
        "must be finite, >= 0 and <= safety.force_max [Nm]",
    );
    let force_at_reset = match (
        s.reset_with_force.as_deref().unwrap_or("refuse"),
        s.soft_start_s,
    ) {
        ("refuse", None) => Some(ForceAtReset::Refuse(reset_force_max)),
        ("soft_start", Some(t)) if t.is_finite() && t > 0.0 && t <= 10.0 => {
            Some(ForceAtReset::SoftStart(t))
        }
        ("soft_start", t) => {
            p.check(
                false,
                &key("soft_start_s"),
                format!("{t:?}"),
                "reset_with_force = \"soft_start\" needs soft_start_s in (0, 10] [s]",
            );
            None
        }
        ("refuse", Some(t)) => {
            p.check(
                false,
                &key("soft_start_s"),
                t,
                "only for reset_with_force = \"soft_start\"",
            );
            None
        }
        (other, _) => {
            p.check(
                false,
                &key("reset_with_force"),
                format!("{other:?}"),
                "must be \"refuse\" or \"soft_start\"",
            );
            None
        }
    };

    let framed = frames(prefix, &j.frames, shared, base, p, warnings);
    let (mut layouts, dbc_text) = match framed {
        Some((l, t, framing)) => (Some(l), Some((t, framing))),
        None => (None, None),
    };
    let drive = drive(
        prefix,
        &j.drive.clone().unwrap_or_default(),
        shared.period,
        shared.trigger,
        p,
    );
    if let (Some(l), Some(Some(_))) = (&mut layouts, &drive) {
        // The CANopen SYNC.
        let key = format!("{prefix}frames.sync_id");
        match l.sync {
            None => l.sync = Some(crate::canopen::SYNC),
            Some(id) => p.check(
                id == crate::canopen::SYNC,
                &key,
                id,
                "a CiA 402 drive takes CANopen's SYNC: 0x080 (or leave it out)",
            ),
        }
    }
    if let Some(l) = &layouts {
        check_layouts(prefix, l, p);
        // What is checked must be what is sent: the torque signal must
        // carry every torque the monitor may let out.
        let ((lo, hi), what, why) = match &drive {
            Some(Some(d)) => (
                d.torque_range(),
                "the drive's target torque",
                "int16 per mille of drive.rated_torque_nm, through drive.gear_ratio",
            ),
            _ => (
                l.torque.torque.carries(),
                "frames.torque's torque signal",
                "its raw type, scale and range",
            ),
        };
        let carried = format!("beyond what {what} carries, [{lo}, {hi}] Nm ({why})");
        p.check(
            s.torque_min >= lo,
            &key("torque_min"),
            s.torque_min,
            &carried,
        );
        p.check(
            s.torque_max <= hi,
            &key("torque_max"),
            s.torque_max,
            &carried,
        );
    }

    let raw_drive = j.drive.clone().unwrap_or_default();
    let raw_sensor = j.sensor.clone().unwrap_or_default();
    let drive_status = match (&layouts, &drive) {
        (Some(l), Some(d)) => {
            let cia402 = d.is_some();
            // A statusword's Fault state is the power machine's to read;
            // any bit of a streaming drive's status is a fault unless
            // told otherwise.
            let width = if cia402 {
                Some(16)
            } else {
                l.encoder.status.map(|s| s.length)
            };
            status_masks(
                &format!("{prefix}drive"),
                [
                    raw_drive.status_fault,
                    raw_drive.status_warning,
                    raw_drive.status_required,
                ],
                StatusMasks {
                    fault: if cia402 { 0 } else { u64::MAX },
                    warning: if cia402 { STATUSWORD_WARNING } else { 0 },
                    required: 0,
                },
                width,
                "the encoder frame has no status signal",
                p,
            )
        }
        _ => None,
    };
    let force_status_width = layouts.as_ref().and_then(|l| {
        [Some(l.force.a), l.force.b]
            .into_iter()
            .flatten()
            .filter_map(|part| part.status.map(|s| s.length))
            .max()
    });
    let sensor_status = status_masks(
        &format!("{prefix}sensor"),
        [
            raw_sensor.status_fault,
            raw_sensor.status_warning,
            raw_sensor.status_required,
        ],
        StatusMasks {
            fault: 1,
            warning: 0,
            required: 0,
        },
        force_status_width,
        "the force frames have no status signal",
        p,
    );
    // The status signals' value tables against the bits configured for
    // them (a CiA 402 statusword's bits are the standard's, not a DBC's).
    if let Some((texts, _)) = &dbc_text {
        let n = names(&j.frames, shared);
        let stream = matches!(drive, Some(None));
        let checked = [
            ("drive", stream.then_some(&n.encoder[..]), 3, drive_status),
            ("sensor", Some(&n.force[..]), 2, sensor_status),
            (
                "sensor",
                n.force_b.as_ref().map(|b| &b[..]),
                2,
                sensor_status,
            ),
        ];
        for (table, list, at, masks) in checked {
            let (Some(list), Some(masks)) = (list, masks) else {
                continue;
            };
            if let (Some(Some(message)), Some(Some(signal))) = (list.first(), list.get(at)) {
                warnings.extend(device::value_contradictions(
                    &format!("{prefix}{table}.status_fault"),
                    texts,
                    message,
                    signal,
                    masks,
                    None,
                ));
            }
        }
    }
    let timer = matches!(shared.trigger, Some(Trigger::Timer { .. }));
    let devices = dbc_text.as_ref().and_then(|(text, framing)| {
        let cx = device::Context {
            prefix,
            dbc: text,
            framing: *framing,
            fd: shared.fd,
            period_s: shared.period,
            timer,
        };
        let d = device::device(&cx, "drive", &raw_drive.commands, &raw_drive.watch, p);
        let s = device::device(&cx, "sensor", &raw_sensor.commands, &raw_sensor.watch, p);
        for (table, commands, watch) in [
            ("drive", &raw_drive.commands, &raw_drive.watch),
            ("sensor", &raw_sensor.commands, &raw_sensor.watch),
        ] {
            device::warnings(&cx, table, commands, watch, warnings);
        }
        Some((d?, s?))
    });

    let plant = j.plant.as_ref().map(|pl| (pl.inertia, pl.damping));
    if let Some((m_r, b_r)) = plant {
        p.check(
            m_r.is_finite() && m_r > 0.0,
            &format!("{prefix}plant.inertia"),
            m_r,
            "must be > 0 [kg m^2]",
        );
        p.check(
            b_r.is_finite() && b_r >= 0.0,
            &format!("{prefix}plant.damping"),
            b_r,
            "must be >= 0 [Nm s/rad]",
        );
        let stable = c.kp * (c.kd + b_r) > c.ki * m_r;
        if !stable {
            warnings.push(format!(
                "{prefix}controller: K (B + B_r) = {} <= L M_r = {}: the paper's stability condition K(B + B_r) > L M_r fails",
                c.kp * (c.kd + b_r),
                c.ki * m_r
            ));
        }
    }
    let name = if prefix.is_empty() {
        "joint".to_owned()
    } else {
        j.name.clone()
    };
    Some(Joint {
        name,
        gains: gains?,
        safety: Safety {
            torque_min: s.torque_min,
            torque_max: s.torque_max,
            torque_rate_max: s.torque_rate_max,
            position_min: s.position_min,
            position_max: s.position_max,
            velocity_max: s.velocity_max,
            force_max: s.force_max,
            encoder_stale_cycles: s.encoder_stale_cycles,
            force_stale_cycles: s.force_stale_cycles,
            deadline_misses_max: s.deadline_misses_max,
            fault_reaction: reaction?,
            zero_repeat_cycles: s.zero_repeat_cycles,
            force_at_reset: force_at_reset?,
            tare_force_max,
            refused_max,
            refused_window_cycles,
            encoder_stale_s: s.encoder_stale_s,
            force_stale_s: s.force_stale_s,
            acceleration_max: s.acceleration_max,
            velocity_agreement: s.velocity_agreement,
            drive_status: drive_status?,
            sensor_status: sensor_status?,
        },
        layouts: layouts?,
        plant,
        drive: drive?,
        drive_device: devices.clone()?.0,
        sensor_device: devices?.1,
    })
}

/// The names of [`Stop`]s in the configuration.
const STOPS: [(&str, Stop); 4] = [
    ("quick_stop", Stop::QuickStop),
    ("disable_operation", Stop::DisableOperation),
    ("shutdown", Stop::Shutdown),
    ("disable_voltage", Stop::DisableVoltage),
];

/// The joint's `[drive]`: `Some(None)` for the stream profile, `None` if
/// it has problems (recorded in `p`).
fn drive(
    prefix: &str,
    d: &RawDrive,
    period: f64,
    trigger: Option<Trigger>,
    p: &mut Problems,
) -> Option<Option<DriveConfig>> {
    let key = |k: &str| format!("{prefix}drive.{k}");
    let before = p.0.len();
    match d.profile.as_deref().unwrap_or("stream") {
        "stream" => {
            let given = RawDrive {
                profile: None,
                status_fault: None,
                status_warning: None,
                status_required: None,
                commands: RawCommands::default(),
                watch: Vec::new(),
                ..d.clone()
            };
            p.check(
                given == RawDrive::default(),
                &key("profile"),
                "\"stream\"",
                "the other drive keys are for profile = \"cia402\"",
            );
            return (p.0.len() == before).then_some(None);
        }
        "cia402" => {
            p.check(
                d.commands == RawCommands::default() && d.watch.is_empty(),
                &key("commands"),
                "frames",
                "drive.commands and drive.watch are the stream profile's: a CiA 402 drive's start-up, heartbeat and stop are its own",
            );
        }
        other => {
            p.check(
                false,
                &key("profile"),
                format!("{other:?}"),
                "must be \"stream\" or \"cia402\"",
            );
            return None;
        }
    }
    p.check(
        matches!(trigger, Some(Trigger::Timer { .. }) | None),
        "realtime.trigger",
        "\"frame\"",
        "a CiA 402 drive needs \"timer\": the daemon produces the SYNC its PDOs answer",
    );
    let period_ms = period * 1000.0;
    p.check(
        (period_ms - period_ms.round()).abs() < 1e-9 && (1.0..=255.0).contains(&period_ms.round()),
        "realtime.period_s",
        period,
        "a CiA 402 drive needs a whole number of ms, 1 … 255 (0x60C2 in ms)",
    );
    let node = d.node_id.and_then(NodeId::new);
    p.check(
        node.is_some(),
        &key("node_id"),
        format!("{:?}", d.node_id),
        "required: 1 … 127",
    );
    let rated = d.rated_torque_nm.unwrap_or(f64::NAN);
    let rated_mnm = (rated * 1000.0).round();
    p.check(
        rated.is_finite()
            && rated > 0.0
            && (rated * 1000.0 - rated_mnm).abs() < 1e-6
            && rated_mnm <= f64::from(u32::MAX),
        &key("rated_torque_nm"),
        format!("{:?}", d.rated_torque_nm),
        "required: > 0 [Nm], whole mNm (0x6076 is in mNm)",
    );
    p.check(
        d.increments_per_rev.is_some_and(|n| n >= 1),
        &key("increments_per_rev"),
        format!("{:?}", d.increments_per_rev),
        "required: >= 1 [increments per motor revolution]",
    );
    let gear = d.gear_ratio.unwrap_or(1.0);
    p.check(
        gear.is_finite() && gear > 0.0,
        &key("gear_ratio"),
        gear,
        "must be finite and > 0 [motor revolutions per joint revolution]",
    );
    let rpdo = Pdo::new(d.rpdo.unwrap_or(1));
    p.check(
        rpdo.is_some(),
        &key("rpdo"),
        d.rpdo.unwrap_or(1),
        "must be 1 … 4",
    );
    let tpdo = d.tpdo.unwrap_or([1, 2]);
    let tpdos = (Pdo::new(tpdo[0]), Pdo::new(tpdo[1]));
    p.check(
        tpdos.0.is_some() && tpdos.1.is_some() && tpdo[0] != tpdo[1],
        &key("tpdo"),
        format!("{tpdo:?}"),
        "must be two distinct PDOs, 1 … 4",
    );
    let transmission = d.transmission_type.unwrap_or(1);
    p.check(
        (1..=240).contains(&transmission),
        &key("transmission_type"),
        transmission,
        "must be 1 … 240 (synchronous, every n-th SYNC)",
    );
    let heartbeat_ms = d.heartbeat_ms.unwrap_or(100);
    let timeout_s = d
        .heartbeat_timeout_s
        .unwrap_or(3.0 * f64::from(heartbeat_ms) / 1000.0);
    if heartbeat_ms == 0 {
        p.check(
            d.heartbeat_timeout_s.is_none(),
            &key("heartbeat_timeout_s"),
            timeout_s,
            "only with a heartbeat (drive.heartbeat_ms > 0)",
        );
    } else {
        p.check(
            timeout_s.is_finite() && timeout_s > f64::from(heartbeat_ms) / 1000.0,
            &key("heartbeat_timeout_s"),
            timeout_s,
            "must be longer than one heartbeat (drive.heartbeat_ms) [s]",
        );
    }
    let boot = match d.boot.as_deref().unwrap_or("reset_communication") {
        "reset_communication" => Some(Boot::ResetCommunication),
        "wait" => Some(Boot::Wait),
        other => {
            p.check(
                false,
                &key("boot"),
                format!("{other:?}"),
                "must be \"reset_communication\" or \"wait\"",
            );
            None
        }
    };
    let mut seconds = |k: &str, v: Option<f64>, default: f64| {
        let v = v.unwrap_or(default);
        p.check(
            v.is_finite() && v > 0.0 && v <= 600.0,
            &key(k),
            v,
            "must be > 0 and <= 600 [s]",
        );
        v
    };
    let boot_timeout_s = seconds("boot_timeout_s", d.boot_timeout_s, 10.0);
    let sdo_timeout_s = seconds("sdo_timeout_s", d.sdo_timeout_s, 0.1);
    let mode_timeout_s = seconds("mode_timeout_s", d.mode_timeout_s, 1.0);
    let state_change_s = seconds("state_change_timeout_s", d.state_change_timeout_s, 0.5);
    let sdo_retries = d.sdo_retries.unwrap_or(2);
    p.check(
        sdo_retries <= 10,
        &key("sdo_retries"),
        sdo_retries,
        "must be 0 … 10",
    );
    let mut stop = |k: &str, v: &Option<String>, default: Stop| {
        let name = v.as_deref().unwrap_or(match default {
            Stop::QuickStop => "quick_stop",
            _ => "shutdown",
        });
        let found = STOPS.iter().find(|(n, _)| *n == name).map(|&(_, s)| s);
        p.check(
            found.is_some(),
            &key(k),
            format!("{name:?}"),
            "must be \"quick_stop\", \"disable_operation\", \"shutdown\" or \"disable_voltage\"",
        );
        found
    };
    let on_fault = stop("on_fault", &d.on_fault, Stop::QuickStop);
    let at_stop = stop("at_stop", &d.at_stop, Stop::Shutdown);
    if p.0.len() != before {
        return None;
    }
    let cycles = |s: f64| (s / period).ceil().clamp(1.0, f64::from(u32::MAX)) as u32;
    Some(Some(DriveConfig {
        setup: DriveSetup {
            node: node?,
            boot: boot?,
            rpdo: rpdo?,
            tpdo_state: tpdos.0?,
            tpdo_velocity: tpdos.1?,
            transmission,
            period_ms: period_ms.round() as u8,
            heartbeat_ms,
            rated_torque_mnm: rated_mnm as u32,
        },
        increments_per_rev: d.increments_per_rev?,
        gear_ratio: gear,
        heartbeat_timeout_cycles: if heartbeat_ms == 0 {
            0
        } else {
            cycles(timeout_s)
        },
        state_change_cycles: cycles(state_change_s),
        on_fault: on_fault?,
        at_stop: at_stop?,
        boot_timeout_s,
        sdo_timeout_s,
        sdo_retries,
        mode_timeout_s,
    }))
}

/// A device's `status_*` masks (`table` is e.g. `joint[1].drive`): the
/// given ones (fault, warning, required), else `defaults`, over a status of
/// `width` bits (`none` says why there is no status). Each must fit the
/// status, and a bit has one meaning.
fn status_masks(
    table: &str,
    given: [Option<u64>; 3],
    defaults: StatusMasks,
    width: Option<u8>,
    none: &str,
    p: &mut Problems,
) -> Option<StatusMasks> {
    let key = |k: &str| format!("{table}.{k}");
    let all = width.map_or(0, |w| u64::MAX >> (64 - u32::from(w.clamp(1, 64))));
    let masks = StatusMasks {
        fault: given[0].unwrap_or(defaults.fault & all),
        warning: given[1].unwrap_or(defaults.warning & all),
        required: given[2].unwrap_or(defaults.required & all),
    };
    let before = p.0.len();
    let given = [
        ("status_fault", given[0]),
        ("status_warning", given[1]),
        ("status_required", given[2]),
    ];
    for (k, v) in given {
        if let Some(v) = v {
            p.check(
                v & !all == 0,
                &key(k),
                format!("{v:#x}"),
                &match width {
                    Some(w) => format!("must fit the {w}-bit status (mask {all:#x})"),
                    None => none.to_owned(),
                },
            );
        }
    }
    p.check(
        masks.fault & masks.warning == 0,
        &key("status_warning"),
        format!("{:#x}", masks.warning),
        &format!(
            "shares bits {:#x} with status_fault {:#x}: a bit is a fault or a warning",
            masks.fault & masks.warning,
            masks.fault
        ),
    );
    p.check(
        masks.fault & masks.required == 0,
        &key("status_required"),
        format!("{:#x}", masks.required),
        &format!(
            "shares bits {:#x} with status_fault {:#x}: a required bit would always fault",
            masks.fault & masks.required,
            masks.fault
        ),
    );
    (p.0.len() == before).then_some(masks)
}

/// Statusword bit 7, Warning (CiA 402-2): a warning by default.
const STATUSWORD_WARNING: u64 = 0x0080;

/// The joint's layouts: from its DBC, or the built-in default; shifted by
/// `id_offset`. The reset request is looked up only if
/// `realtime.reset_by_frame`, the telemetry frame only if `telemetry.bus`.
fn frames(
    prefix: &str,
    f: &RawFrames,
    shared: &Shared,
    base: &Path,
    p: &mut Problems,
    warnings: &mut Vec<String>,
) -> Option<(Layouts, Vec<String>, Framing)> {
    let sync = f.sync_id.map(FrameId::standard);
    if let Some(id) = sync {
        p.check(
            id.is_valid(),
            &format!("{prefix}frames.sync_id"),
            format!("{:#x}", id.id),
            "does not fit its width (11 bits: SYNC is a standard frame)",
        );
    }
    p.check(
        shared.reset_by_frame || f.reset.is_none(),
        &format!("{prefix}frames.reset"),
        "a table",
        "names the reset request, which is heard only with realtime.reset_by_frame = true",
    );
    p.check(
        f.force_split.is_none() || f.dbc.is_some(),
        &format!("{prefix}frames.force_split"),
        "a table",
        "names signals of a DBC: needs frames.dbc",
    );
    p.check(
        shared.telemetry_bus || f.telemetry.is_none(),
        &format!("{prefix}frames.telemetry"),
        "a table",
        "names the telemetry frame, which is sent only with telemetry.bus = true",
    );
    let mut texts = vec![dbc::SHIPPED.to_owned()];
    let mut layouts = match &f.dbc {
        None => {
            let mut l = Layouts::default_fd();
            l.sync = sync;
            if !shared.reset_by_frame {
                l.reset = None;
            }
            if !shared.telemetry_bus {
                l.telemetry = None;
            }
            l
        }
        Some(files) => {
            let paths = files.paths();
            let key = format!("{prefix}frames.dbc");
            let shown = || {
                let list: Vec<String> = paths
                    .iter()
                    .map(|p| format!("{:?}", p.display().to_string()))
                    .collect();
                list.join(", ")
            };
            texts.clear();
            for path in &paths {
                let full = base.join(path);
                match std::fs::read_to_string(&full) {
                    Ok(t) => texts.push(t),
                    Err(e) => {
                        p.check(
                            false,
                            &key,
                            format!("{:?}", path.display().to_string()),
                            &format!("cannot read {}: {e}", full.display()),
                        );
                        return None;
                    }
                }
            }
            let names = names(f, shared);
            for (part, message, signal) in dbc::unmapped_counters(&texts, &names) {
                let cost = if part == "torque" {
                    "the daemon writes no counter there (a drive that checks one refuses the commands)"
                } else {
                    "the sequence of these frames is not checked"
                };
                warnings.push(format!(
                    "{prefix}frames.{part}: message {message:?} has a signal {signal:?} that looks like a counter, but frames.{part}.counter does not name it: {cost}"
                ));
            }
            for (part, message, signal) in dbc::unmapped_crcs(&texts, &names) {
                warnings.push(device::crc_lookalike(
                    &format!("{prefix}frames.{part}"),
                    &message,
                    &signal,
                ));
            }
            match dbc::layouts(&texts, &names, sync) {
                Ok(l) => l,
                Err(e) => {
                    p.check(false, &key, shown(), &e.to_string());
                    return None;
                }
            }
        }
    };
    let max_delta = f
        .max_delta_counter
        .unwrap_or(crate::wire::MAX_DELTA_COUNTER);
    // Every counter a Sequence checks: the encoder's, and the force
    // sample's from either of its frames (ATI's sample number is in its
    // second). The narrowest bounds the step, else a frame a whole wrap
    // old would pass as fresh.
    let (counter_bits, narrowest) = [
        ("encoder", layouts.encoder.counter),
        ("force", layouts.force.a.counter),
        ("force_b", layouts.force.b.and_then(|b| b.counter)),
    ]
    .into_iter()
    .filter_map(|(part, c)| Some((c?.length.clamp(1, 64), part)))
    .min()
    .unwrap_or((64, "none"));
    let half = 1u64 << (counter_bits - 1);
    p.check(
        max_delta >= 1 && max_delta < half,
        &format!("{prefix}frames.max_delta_counter"),
        max_delta,
        &format!(
            "must be 1 … {} (below half the range of frames.{narrowest}'s {counter_bits}-bit counter)",
            half - 1
        ),
    );
    layouts.max_delta_counter = max_delta;
    let crc8 = match f.crc8.as_deref() {
        None | Some("sae_j1850") => CrcKind::Crc8SaeJ1850,
        Some("h2f") => CrcKind::Crc8H2f,
        Some(other) => {
            p.check(
                false,
                &format!("{prefix}frames.crc8"),
                format!("{other:?}"),
                "must be \"sae_j1850\" or \"h2f\"",
            );
            CrcKind::Crc8SaeJ1850
        }
    };
    let framing = Framing {
        id_offset: f.id_offset,
        crc8,
    };
    layouts.each_message(|m: &mut Message| framing.apply(m));
    Some((layouts, texts, framing))
}

/// What `[frames]` changes in every message of a joint's DBC, the
/// layout's and the device frames' alike (one path, so a command or a
/// watched message is sealed and checked as the samples are).
#[derive(Clone, Copy, Debug)]
pub(super) struct Framing {
    /// `frames.id_offset`, added to every identifier.
    pub id_offset: u32,
    /// `frames.crc8`: the algorithm of 8-bit CRC signals.
    pub crc8: CrcKind,
}

impl Framing {
    /// `m` as the joint's bus carries it.
    pub(super) fn apply(&self, m: &mut Message) {
        m.id.id = m.id.id.saturating_add(self.id_offset);
        if let Some(e) = &mut m.e2e
            && e.kind.width() == 1
        {
            e.kind = self.crc8;
        }
    }
}

/// DBC names from the `[frames.*]` tables, the shipped file's elsewhere;
/// no reset request unless `realtime.reset_by_frame`, no telemetry frame
/// unless `telemetry.bus`.
fn names(f: &RawFrames, shared: &Shared) -> Names {
    let mut n = Names::default();
    if !shared.telemetry_bus {
        n.telemetry = None;
    }
    if !shared.reset_by_frame {
        n.reset = None;
    } else if let Some(r) = &f.reset {
        n.reset = Some([Some(r.message.clone()), r.counter.clone()]);
    }
    if let Some(e) = &f.encoder {
        n.encoder = [
            Some(e.message.clone()),
            Some(e.position.clone()),
            e.velocity.clone(),
            e.status.clone(),
            e.counter.clone(),
        ];
    }
    let force = |x: &RawForceNames| {
        [
            Some(x.message.clone()),
            x.force.clone(),
            x.status.clone(),
            x.counter.clone(),
        ]
    };
    if let Some(x) = &f.force {
        n.force = force(x);
    }
    n.force_b = f.force_b.as_ref().map(force);
    n.force_split = f.force_split.as_ref().map(|x| dbc::SplitNames {
        high: x.high.clone(),
        low: x.low.clone(),
        signed: x.signed.unwrap_or(true),
        scale: x.scale,
        offset: x.offset.unwrap_or(0.0),
    });
    if let Some(t) = &f.torque {
        n.torque = [
            Some(t.message.clone()),
            Some(t.torque.clone()),
            t.enable.clone(),
            t.counter.clone(),
        ];
    }
    if let Some(s) = &f.status {
        n.status = [
            Some(s.message.clone()),
            Some(s.state.clone()),
            Some(s.fault_code.clone()),
            Some(s.cycle.clone()),
        ];
    }
    if let Some(t) = &f.telemetry {
        n.telemetry = Some([
            Some(t.message.clone()),
            Some(t.q_x.clone()),
            Some(t.tau_star.clone()),
            Some(t.saturated.clone()),
        ]);
    }
    n
}

/// Signals fit their payload and do not overlap; identifiers fit their
/// width; a split force sample has counters in both frames and one force.
fn check_layouts(prefix: &str, l: &Layouts, p: &mut Problems) {
    for (name, msg, signals) in l.messages() {
        let key = format!("{prefix}frames.{name}");
        p.check(
            msg.id.is_valid(),
            &format!("{key}.id"),
            msg.id,
            "does not fit its width (11 or 29 bits)",
        );
        p.check(
            usize::from(msg.len) <= crate::wire::MAX_PAYLOAD,
            &format!("{key}.length"),
            msg.len,
            "must be <= 64 bytes",
        );
        let mut placed: Vec<(&str, [u64; 8])> = Vec::new();
        for (sig, s) in &signals {
            let fits = s.fits(usize::from(msg.len));
            p.check(
                fits,
                &format!("{key}.{sig}"),
                format!("{}|{}", s.start_bit, s.length),
                &format!(
                    "does not fit the {}-byte payload (or its kind and length disagree)",
                    msg.len
                ),
            );
            let mask = s.mask(usize::from(msg.len));
            for (other, m) in &placed {
                let overlap = m.iter().zip(&mask).any(|(a, b)| a & b != 0);
                p.check(
                    !overlap,
                    &format!("{key}.{sig}"),
                    format!("{}|{}", s.start_bit, s.length),
                    &format!("overlaps {key}.{other}"),
                );
            }
            placed.push((sig, mask));
            p.check(
                s.scale != 0.0 && s.scale.is_finite() && s.offset.is_finite() && s.min <= s.max,
                &format!("{key}.{sig}"),
                format!(
                    "scale {} offset {} [{}, {}]",
                    s.scale, s.offset, s.min, s.max
                ),
                "needs a finite non-zero scale, a finite offset and min <= max",
            );
        }
    }
    // The status frame's codes and the enable bit are written raw: a
    // reader must read each back as itself (a 1-bit state says 0,
    // "starting", for the fault; a 4-bit fault code 4 for 20).
    let largest = (1..=u8::MAX)
        .filter(|&c| crate::safety::Fault::meaning(c).is_some())
        .max()
        .unwrap_or(u8::MAX);
    let written = [
        (
            "status.state",
            Some(l.status.state),
            crate::wire::DaemonState::Stopped as u64,
            "the state codes",
        ),
        (
            "status.fault_code",
            Some(l.status.fault_code),
            u64::from(largest),
            "the fault codes",
        ),
        // Read with an offset, 0 (disabled) would be a drive's "enabled".
        ("torque.enable", l.torque.enable, 1, "the enable values"),
    ];
    for (sig, s, most, codes) in written {
        let Some(s) = s else { continue };
        let bits = u64::BITS - most.leading_zeros();
        p.check(
            s.kind == crate::wire::Kind::Unsigned
                && u32::from(s.length) >= bits
                && s.scale == 1.0
                && s.offset == 0.0,
            &format!("{prefix}frames.{sig}"),
            s,
            &format!(
                "must be unsigned, scale 1, offset 0, at least {bits} bits: {codes} 0 … {most} are written raw, and a reader must read them as they are"
            ),
        );
    }
    let f = &l.force;
    let forces = usize::from(f.a.force.is_some())
        + usize::from(f.b.is_some_and(|b| b.force.is_some()))
        + usize::from(f.split.is_some());
    if let Some(x) = &f.split {
        p.check(
            x.scale.is_finite() && x.scale != 0.0 && x.offset.is_finite(),
            &format!("{prefix}frames.force_split.scale"),
            x.scale,
            "needs a finite non-zero scale and a finite offset",
        );
        p.check(
            u32::from(x.high.length) + u32::from(x.low.length) <= 64,
            &format!("{prefix}frames.force_split"),
            format!("{} + {} bits", x.high.length, x.low.length),
            "the two parts must make at most 64 bits",
        );
    }
    // Halves with a counter each pair by equal counters (ForceAssembler):
    // counters of two widths stop being equal once the narrower wraps,
    // and every sample after would be refused.
    if let (Some(a), Some(b)) = (f.a.counter, f.b.and_then(|b| b.counter)) {
        p.check(
            a.length == b.length,
            &format!("{prefix}frames.force_b.counter"),
            format!("{} bits", b.length),
            &format!(
                "differs from frames.force.counter's {} bits: the halves pair by equal counters, which two widths are not once the narrower wraps",
                a.length
            ),
        );
    }
    p.check(
        forces == 1,
        &format!("{prefix}frames.force"),
        forces,
        "exactly one force signal is needed (frames.force's, frames.force_b's or frames.force_split)",
    );
    // A split sample's halves pair by counter when both have one, else in
    // order within a period (ForceAssembler).
}

impl DaemonConfig {
    /// The joint named `name`, or the only one; which joints there are
    /// when that does not say.
    pub fn joint(&self, name: Option<&str>) -> Result<Joint, String> {
        let names: Vec<String> = self
            .joints
            .iter()
            .map(|j| format!("{:?}", j.name))
            .collect();
        match (name, self.joints.as_slice()) {
            (None, [only]) => Ok(only.clone()),
            (None, _) => Err(format!(
                "the configuration has the joints {}: choose one with --joint",
                names.join(", ")
            )),
            (Some(name), joints) => {
                joints
                    .iter()
                    .find(|j| j.name == name)
                    .cloned()
                    .ok_or_else(|| {
                        format!(
                            "--joint {name:?}: no such joint; the configuration has {}",
                            names.join(", ")
                        )
                    })
            }
        }
    }
}

impl fmt::Display for DaemonConfig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "bus: {} ({}), receive buffer {}",
            self.interface,
            if self.fd { "CAN FD" } else { "classic CAN" },
            self.receive_buffer_bytes
                .map_or("the kernel's default".to_owned(), |n| format!("{n} bytes"))
        )?;
        match super::budget::load(self) {
            Some(load) => {
                let rates = match (self.bitrate, self.data_bitrate) {
                    (Some(n), Some(d)) => {
                        format!("{} / {} Mbit/s", f64::from(n) / 1e6, f64::from(d) / 1e6)
                    }
                    (Some(n), None) => format!("{} Mbit/s", f64::from(n) / 1e6),
                    _ => String::new(),
                };
                writeln!(
                    f,
                    "bus load: {:.0} % of {rates} at {} Hz, worst case (limit {} %; {} frames a cycle, the longest: {})",
                    load.share * 100.0,
                    1.0 / self.period_s,
                    self.load_max_percent,
                    load.frames.len(),
                    load.longest(3)
                )?;
            }
            None => writeln!(f, "bus load: not checked (no bus.bitrate)")?,
        }
        let trigger = match self.trigger {
            Trigger::Timer {
                sample_deadline_s,
                sync_counter,
            } => format!(
                "timer, samples awaited {sample_deadline_s} s{}",
                if sync_counter > 0 {
                    format!(", SYNC counter 1 … {sync_counter}")
                } else {
                    String::new()
                }
            ),
            Trigger::Frame { sample } => format!("frame ({} sample)", sample.name()),
        };
        writeln!(
            f,
            "realtime: period {} s, trigger {trigger}, SCHED_FIFO {}, cpu {}, lock memory {}, {}",
            self.period_s,
            self.priority,
            self.cpu.map_or("any".to_owned(), |c| c.to_string()),
            self.lock_memory,
            if self.require_rt {
                "RT required"
            } else {
                "may degrade without RT"
            }
        )?;
        writeln!(
            f,
            "start: {} ({}); state file in {}",
            self.start.name(),
            match self.start {
                StartPolicy::OnReset =>
                    "enabled only after a clean stop with no fault latched, else a reset is needed",
                StartPolicy::AlwaysReset => "every start needs a reset",
                StartPolicy::Enabled => "enabled once the inputs are fresh, whatever came before",
            },
            self.state_dir.as_ref().map_or(
                "$STATE_DIRECTORY (systemd's StateDirectory=)".to_owned(),
                |d| d.display().to_string()
            )
        )?;
        writeln!(
            f,
            "fault scope: {} ({})",
            self.fault_scope.name(),
            match self.fault_scope {
                FaultScope::Arm =>
                    "a fault on any joint stops every joint; a reset clears all or none",
                FaultScope::Joint => "a fault stops its own joint only",
            }
        )?;
        let by_frame = self.joints.iter().any(|j| j.layouts.reset.is_some());
        writeln!(
            f,
            "resets: {}",
            match (by_frame, self.fault_scope) {
                (false, _) => "SIGUSR1 (realtime.reset_by_frame = false)",
                (true, FaultScope::Arm) => "SIGUSR1, or any joint's reset frame, for the arm",
                (true, FaultScope::Joint) =>
                    "SIGUSR1 for every joint, a joint's reset frame for that joint",
            }
        )?;
        let sinks: Vec<String> = self
            .telemetry_file
            .iter()
            .map(|p| p.display().to_string())
            .chain(self.telemetry_bus.then(|| "the bus".to_owned()))
            .collect();
        if sinks.is_empty() {
            writeln!(f, "telemetry: none; log level {}", self.log_level)?;
        } else {
            writeln!(
                f,
                "telemetry: to {} every {} cycles; log level {}",
                sinks.join(" and "),
                self.telemetry_decimation,
                self.log_level
            )?;
        }
        for j in &self.joints {
            let s = &j.safety;
            writeln!(f, "{}:", self.joint_label(j))?;
            writeln!(f, "  controller: {}", j.gains)?;
            writeln!(
                f,
                "  safety: torque [{}, {}] Nm, rate {} Nm/s, position [{}, {}] rad, velocity {} rad/s, force {} Nm",
                s.torque_min,
                s.torque_max,
                s.torque_rate_max,
                s.position_min,
                s.position_max,
                s.velocity_max,
                s.force_max
            )?;
            writeln!(
                f,
                "  staleness: encoder {} cycles{}, force {} cycles{}; deadline misses {}; on fault {}, zero torque sent {} cycles",
                s.encoder_stale_cycles,
                s.encoder_stale_s
                    .map_or(String::new(), |t| format!(" or {t} s")),
                s.force_stale_cycles,
                s.force_stale_s
                    .map_or(String::new(), |t| format!(" or {t} s")),
                s.deadline_misses_max,
                match s.fault_reaction {
                    FaultReaction::Zero => "\"zero\"".to_owned(),
                    FaultReaction::Ramp(t) => format!("\"ramp\" over {t} s"),
                },
                s.zero_repeat_cycles
            )?;
            writeln!(
                f,
                "  an input faults after {} refused frames within {} cycles; acceleration {}; velocity agreement {}",
                s.refused_max,
                s.refused_window_cycles,
                s.acceleration_max
                    .map_or("not checked".to_owned(), |a| format!("{a} rad/s^2")),
                s.velocity_agreement
                    .map_or("not checked".to_owned(), |v| format!("{v} rad/s"))
            )?;
            let d = &s.drive_status;
            writeln!(
                f,
                "  drive status bits: fault {:#x}, warning {:#x}, required {:#x}",
                d.fault, d.warning, d.required
            )?;
            let d = &s.sensor_status;
            writeln!(
                f,
                "  sensor status bits: fault {:#x}, warning {:#x}, required {:#x}",
                d.fault, d.warning, d.required
            )?;
            j.drive_device.describe("drive", f)?;
            j.sensor_device.describe("sensor", f)?;
            writeln!(
                f,
                "  reset or start with a force acting: {}",
                match s.force_at_reset {
                    ForceAtReset::Refuse(n) => format!("refused while |f| > {n} Nm"),
                    ForceAtReset::SoftStart(t) =>
                        format!("soft start, the force ramped in over {t} s"),
                }
            )?;
            if !j.sensor_device.commands.tare.is_empty() {
                writeln!(
                    f,
                    "  tare on request (SIGUSR2): faulted, torque off, force fresh and |f| <= {} Nm",
                    s.tare_force_max
                )?;
            }
            for (name, msg, signals) in j.messages() {
                let sigs: Vec<String> = signals.iter().map(|(n, s)| format!("{n} {s}")).collect();
                let e2e = msg.e2e.map_or(String::new(), |e| {
                    format!(
                        ", {} over payload and id",
                        match e.kind {
                            CrcKind::Crc8SaeJ1850 => "CRC-8 SAE J1850",
                            CrcKind::Crc8H2f => "CRC-8H2F",
                            CrcKind::Crc16 => "CRC-16/CCITT-FALSE",
                            CrcKind::Crc32 => "CRC-32 P4",
                        }
                    )
                });
                writeln!(
                    f,
                    "  frame {name}: id {} {} bytes [{}]{e2e}",
                    msg.id,
                    msg.len,
                    sigs.join(", ")
                )?;
            }
            writeln!(
                f,
                "  counters: steps of 1 to {} taken while a stream is live, a new sequence after 3 frames in a row",
                j.layouts.max_delta_counter
            )?;
            if let Some(id) = j.layouts.sync {
                writeln!(f, "  sync: id {id}")?;
            }
            if let Some(d) = &j.drive {
                let s = &d.setup;
                writeln!(
                    f,
                    "  drive: CiA 402 {}, cyclic synchronous torque, SYNC every {} ms, PDO transmission type {}",
                    s.node, s.period_ms, s.transmission
                )?;
                for (what, id) in d.ids() {
                    writeln!(f, "    {what}: id {id}")?;
                }
                let (lo, hi) = d.torque_range();
                writeln!(
                    f,
                    "    torque: 1 per mille of {} Nm rated, through a gear of {}: {} Nm at the joint, [{lo}, {hi}] Nm",
                    f64::from(s.rated_torque_mnm) / 1000.0,
                    d.gear_ratio,
                    d.nm_per_unit()
                )?;
                writeln!(
                    f,
                    "    position: {} increments per motor revolution: {} rad per increment at the joint",
                    d.increments_per_rev,
                    d.rad_per_increment()
                )?;
                writeln!(
                    f,
                    "    start-up: {}, boot within {} s, SDO replies within {} s ({} retries), mode within {} s; heartbeat every {} ms{}; each power transition within {} cycles; on a fault {}, at the stop {}",
                    match s.boot {
                        Boot::ResetCommunication => "NMT reset communication",
                        Boot::Wait => "the drive's boot-up or heartbeat awaited",
                    },
                    d.boot_timeout_s,
                    d.sdo_timeout_s,
                    d.sdo_retries,
                    d.mode_timeout_s,
                    s.heartbeat_ms,
                    if d.heartbeat_timeout_cycles > 0 {
                        format!(", lost after {} cycles", d.heartbeat_timeout_cycles)
                    } else {
                        String::new()
                    },
                    d.state_change_cycles,
                    d.on_fault,
                    d.at_stop
                )?;
            }
            if let Some((m, b)) = j.plant {
                writeln!(f, "  plant estimate: M_r {m} kg m^2, B_r {b} Nm s/rad")?;
            }
        }
        for w in &self.warnings {
            writeln!(f, "warning: {w}")?;
        }
        Ok(())
    }
}
