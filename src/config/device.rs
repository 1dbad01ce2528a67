//! What a joint says to its devices besides the torque, and what it
//! watches from them, as configured (`[drive.commands]`,
//! `[[drive.watch]]`, and the same under `[sensor]`): the frames sent at
//! the start (each with an optional reply to await), every cycle (a
//! request for a sample), at the stop, on a fault, and to tare a sensor;
//! and the status messages whose signals must say the device may be given
//! torque. Frames are a DBC message with signal values or a raw
//! identifier and bytes, remote (RTR) frames included: no code per
//! vendor.
//!
//! Raw serde structs first, then the validated [`Device`] the loop and
//! the start-up trust; every problem is reported at once, by key.

use super::daemon::Problems;
use crate::safety::StatusMasks;
use crate::safety::watch::{WATCHED_SIGNALS_MAX, Watch, Watched};
use crate::wire::dbc::{self, DbcMessage};
use crate::wire::{Frame, FrameId, Message, Signal};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt;

/// The most watched messages of one device.
pub const WATCHES_MAX: usize = 4;

/// A device's frame lists as written.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawCommands {
    /// Sent in order before the loop starts; each may await a reply.
    #[serde(default)]
    pub at_start: Vec<RawCommand>,
    /// Sent at each tick, before the samples are awaited (timer mode).
    #[serde(default)]
    pub each_cycle: Vec<RawCommand>,
    /// Sent at the daemon's stop, after the zero-torque frames.
    #[serde(default)]
    pub at_stop: Vec<RawCommand>,
    /// Sent once when the joint faults, after its first zero-torque frame.
    #[serde(default)]
    pub on_fault: Vec<RawCommand>,
    /// A sensor's bias (tare) command: sent after `at_start` and at each
    /// accepted reset.
    #[serde(default)]
    pub tare: Vec<RawCommand>,
}

/// One frame as written: `message` and its signals' values, or `id` and
/// `data`.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
pub struct RawCommand {
    /// A message of the joint's DBC.
    pub message: Option<String>,
    /// A raw identifier (`id_offset` is added, as to every identifier).
    pub id: Option<u32>,
    /// A 29-bit identifier (raw frames; a DBC message knows its own).
    pub extended: Option<bool>,
    /// The payload of a raw frame.
    pub data: Option<Vec<u8>>,
    /// A remote (RTR) frame: a request for the frame of this identifier.
    pub rtr: Option<bool>,
    /// A raw remote frame's length code (default 0).
    pub len: Option<u8>,
    /// The reply to await (`at_start` only): a message whose given
    /// signals have these values, or a raw frame whose payload starts so.
    pub expect: Option<Box<RawCommand>>,
    /// How long to await it [s].
    pub timeout_s: Option<f64>,
    /// The message's signals, by name: physical values.
    #[serde(flatten)]
    pub signals: BTreeMap<String, toml::Value>,
}

/// A watched status message as written: its name, how long it may be
/// missing, and what its signals' bits mean.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct RawWatch {
    /// A message of the joint's DBC.
    pub message: String,
    /// It may be missing this long [s].
    pub timeout_s: f64,
    /// Its signals, by name.
    #[serde(flatten)]
    pub signals: BTreeMap<String, RawBits>,
}

/// What one watched signal's raw value means.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawBits {
    /// Bits that are faults.
    pub fault: Option<u64>,
    /// Bits that are warnings.
    pub warning: Option<u64>,
    /// Bits that must be set.
    pub required: Option<u64>,
    /// The value it must have.
    pub equal: Option<u64>,
}

/// `[sensor]`: the force sensor's status bits, frames and watched
/// messages.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RawSensor {
    /// Status bits that are faults (default: bit 0, saturation).
    pub status_fault: Option<u64>,
    /// Status bits that are warnings (default: none).
    pub status_warning: Option<u64>,
    /// Status bits that must be set (default: none).
    pub status_required: Option<u64>,
    /// Its frames.
    #[serde(default)]
    pub commands: RawCommands,
    /// Its watched status messages.
    #[serde(default)]
    pub watch: Vec<RawWatch>,
}

/// One frame to send, and what it is in words.
#[derive(Clone, Debug, PartialEq)]
pub struct Command {
    /// E.g. `Set_Axis_State (Axis_Requested_State = 8)` or `0x200 [02]`.
    pub what: String,
    /// The frame.
    pub frame: Frame,
}

impl fmt::Display for Command {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let f0 = &self.frame;
        let bytes: Vec<String> = f0.payload().iter().map(|b| format!("{b:02X}")).collect();
        if f0.is_remote() {
            write!(f, "{}: {} RTR, length {}", self.what, f0.id, f0.dlc())
        } else {
            write!(f, "{}: {} [{}]", self.what, f0.id, bytes.join(" "))
        }
    }
}

/// A reply awaited at the start: a frame of `msg` whose signals have the
/// raw values given.
#[derive(Clone, Debug, PartialEq)]
pub struct Expect {
    /// E.g. `Heartbeat with Axis_State = 8`.
    pub what: String,
    /// Its message (identifier and length).
    pub msg: Message,
    /// Signal names, where they are, and the raw values they must have.
    pub values: Vec<(String, Signal, u64)>,
    /// A raw reply (`id`, `data`): the payload need only start with the
    /// bytes given (`msg.len` of them), as documented; a DBC message's
    /// reply has the message's length (and CRC).
    pub prefix: bool,
}

impl Expect {
    /// Whether `frame` is the reply.
    pub fn matches(&self, frame: &Frame) -> bool {
        self.data(frame).is_some_and(|d| {
            self.values
                .iter()
                .all(|(_, s, raw)| s.decode_raw(d) == *raw)
        })
    }

    /// What `frame` (of the awaited message) says instead, e.g.
    /// `Axis_State = 1`; `None` for another frame.
    pub fn instead(&self, frame: &Frame) -> Option<String> {
        let d = self.data(frame)?;
        let said: Vec<String> = self
            .values
            .iter()
            .map(|(n, s, _)| format!("{n} = {}", s.decode_raw(d)))
            .collect();
        Some(said.join(", "))
    }

    /// The payload of `frame` if it is of the awaited message: a data
    /// frame of its identifier with its length (at least the bytes given,
    /// for a raw reply) and CRC.
    fn data<'a>(&self, frame: &'a Frame) -> Option<&'a [u8]> {
        if frame.is_remote() {
            return None;
        }
        if self.prefix {
            let d = frame.payload();
            (frame.id == self.msg.id && d.len() >= usize::from(self.msg.len)).then_some(d)
        } else {
            self.msg.payload(frame).ok()
        }
    }
}

/// One step of the start: a frame, and the reply to await.
#[derive(Clone, Debug, PartialEq)]
pub struct StartStep {
    /// The frame.
    pub command: Command,
    /// The reply and how long to await it [s].
    pub expect: Option<(Expect, f64)>,
}

/// A device's frames, validated.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Commands {
    /// At the start.
    pub at_start: Vec<StartStep>,
    /// At each tick.
    pub each_cycle: Vec<Command>,
    /// At the stop.
    pub at_stop: Vec<Command>,
    /// On a fault.
    pub on_fault: Vec<Command>,
    /// To tare a sensor.
    pub tare: Vec<Command>,
}

/// A device (the drive, the sensor) as the joint speaks to it beyond its
/// samples and torque.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Device {
    /// Its frames.
    pub commands: Commands,
    /// Its watched status messages.
    pub watch: Vec<Watch>,
}

impl Device {
    /// Whether it has nothing configured.
    pub fn is_empty(&self) -> bool {
        self.commands == Commands::default() && self.watch.is_empty()
    }

    /// The identifiers the joint receives for it: its watched messages
    /// and the replies its start awaits.
    pub fn receives(&self) -> impl Iterator<Item = FrameId> + '_ {
        self.watch.iter().map(|w| w.msg.id).chain(
            self.commands
                .at_start
                .iter()
                .filter_map(|s| s.expect.as_ref().map(|(e, _)| e.msg.id)),
        )
    }

    /// Its frames, one list per line, for `--check-config`.
    pub fn describe(&self, device: &str, out: &mut impl fmt::Write) -> fmt::Result {
        let c = &self.commands;
        for (i, s) in c.at_start.iter().enumerate() {
            write!(out, "  {device} at_start[{i}]: {}", s.command)?;
            if let Some((e, t)) = &s.expect {
                write!(out, "; awaits {} within {t} s", e.what)?;
            }
            writeln!(out)?;
        }
        for (list, frames) in [
            ("each_cycle", &c.each_cycle),
            ("at_stop", &c.at_stop),
            ("on_fault", &c.on_fault),
            ("tare", &c.tare),
        ] {
            for (i, f) in frames.iter().enumerate() {
                writeln!(out, "  {device} {list}[{i}]: {f}")?;
            }
        }
        for w in &self.watch {
            let signals: Vec<String> = w
                .signals
                .iter()
                .map(|s| {
                    let m = &s.masks;
                    let equal = s.equal.map_or(String::new(), |v| format!(", = {v}"));
                    format!(
                        "{} fault {:#x} warning {:#x} required {:#x}{equal}",
                        s.name, m.fault, m.warning, m.required
                    )
                })
                .collect();
            writeln!(
                out,
                "  {device} watches {} ({}): at most {} cycles apart; {}",
                w.name,
                w.msg.id,
                w.timeout_cycles,
                if signals.is_empty() {
                    "no signal checked".to_owned()
                } else {
                    signals.join("; ")
                }
            )?;
        }
        Ok(())
    }
}

/// Where a device's frames are read: the joint's DBC and identifier
/// offset, the bus and the loop.
pub(super) struct Context<'a> {
    /// The joint's key prefix, e.g. `joint[1].`.
    pub prefix: &'a str,
    /// The DBC files' texts (the shipped one without `frames.dbc`).
    pub dbc: &'a [String],
    /// `frames.id_offset` and `frames.crc8`, applied to every message.
    pub framing: super::daemon::Framing,
    /// `bus.fd`.
    pub fd: bool,
    /// `realtime.period_s`.
    pub period_s: f64,
    /// Whether the loop runs on its own clock (`realtime.trigger = "timer"`).
    pub timer: bool,
}

/// Names a configuration gives for the process's life: a watched
/// message's and signal's, in its faults (a reload leaks a few bytes).
fn leak(s: &str) -> &'static str {
    Box::leak(s.to_owned().into_boxed_str())
}

/// The validated device of table `table` (`drive` or `sensor`); `None` if
/// it has problems (recorded in `p`).
pub(super) fn device(
    cx: &Context<'_>,
    table: &str,
    commands: &RawCommands,
    watch: &[RawWatch],
    p: &mut Problems,
) -> Option<Device> {
    let before = p.0.len();
    let key = |list: &str, i: usize| format!("{}{table}.commands.{list}[{i}]", cx.prefix);
    let list = |p: &mut Problems, name: &str, raw: &[RawCommand]| -> Vec<Command> {
        raw.iter()
            .enumerate()
            .filter_map(|(i, c)| {
                let k = key(name, i);
                p.check(
                    c.expect.is_none() && c.timeout_s.is_none(),
                    &k,
                    "expect",
                    "a reply is awaited only at_start",
                );
                command(cx, &k, c, p)
            })
            .collect()
    };
    let at_start = commands
        .at_start
        .iter()
        .enumerate()
        .filter_map(|(i, c)| {
            let k = key("at_start", i);
            let command = command(cx, &k, c, p)?;
            let expect = match (&c.expect, c.timeout_s) {
                (None, None) => None,
                (Some(e), Some(t)) => {
                    p.check(
                        t.is_finite() && t > 0.0 && t <= 600.0,
                        &format!("{k}.timeout_s"),
                        t,
                        "must be > 0 and <= 600 [s]",
                    );
                    Some((expect(cx, &format!("{k}.expect"), e, p)?, t))
                }
                (Some(_), None) => {
                    p.check(
                        false,
                        &format!("{k}.timeout_s"),
                        "none",
                        "required with expect",
                    );
                    None
                }
                (None, Some(t)) => {
                    p.check(false, &format!("{k}.timeout_s"), t, "only with expect");
                    None
                }
            };
            Some(StartStep { command, expect })
        })
        .collect();
    let each_cycle = list(p, "each_cycle", &commands.each_cycle);
    p.check(
        each_cycle.is_empty() || cx.timer,
        &format!("{}{table}.commands.each_cycle", cx.prefix),
        "frames",
        "are sent at the tick: they need realtime.trigger = \"timer\"",
    );
    p.check(
        table == "sensor" || commands.tare.is_empty(),
        &format!("{}{table}.commands.tare", cx.prefix),
        "frames",
        "a tare is a sensor's: [sensor.commands]",
    );
    p.check(
        watch.len() <= WATCHES_MAX,
        &format!("{}{table}.watch", cx.prefix),
        watch.len(),
        &format!("at most {WATCHES_MAX} watched messages per device"),
    );
    let device = Device {
        commands: Commands {
            at_start,
            each_cycle,
            at_stop: list(p, "at_stop", &commands.at_stop),
            on_fault: list(p, "on_fault", &commands.on_fault),
            tare: list(p, "tare", &commands.tare),
        },
        watch: watch
            .iter()
            .enumerate()
            .filter_map(|(i, w)| watched(cx, &format!("{}{table}.watch[{i}]", cx.prefix), w, p))
            .collect(),
    };
    (p.0.len() == before).then_some(device)
}

/// Warnings for a device's frames and watches: DBC messages that carry a
/// CRC-looking signal other than `<message>Crc` (neither sealed nor
/// checked), and watched signals whose value table contradicts their
/// bits ([`value_contradictions`]).
pub(super) fn warnings(
    cx: &Context<'_>,
    table: &str,
    commands: &RawCommands,
    watch: &[RawWatch],
    warnings: &mut Vec<String>,
) {
    let c = commands;
    let mut named: Vec<(String, &str)> = Vec::new();
    for (list, raw) in [
        ("at_start", &c.at_start),
        ("each_cycle", &c.each_cycle),
        ("at_stop", &c.at_stop),
        ("on_fault", &c.on_fault),
        ("tare", &c.tare),
    ] {
        for (i, r) in raw.iter().enumerate() {
            let key = format!("{}{table}.commands.{list}[{i}]", cx.prefix);
            if let Some(e) = r.expect.as_ref().and_then(|e| e.message.as_deref()) {
                named.push((format!("{key}.expect"), e));
            }
            if let Some(m) = r.message.as_deref() {
                named.push((key, m));
            }
        }
    }
    for (i, w) in watch.iter().enumerate() {
        let key = format!("{}{table}.watch[{i}]", cx.prefix);
        for (name, bits) in &w.signals {
            let masks = StatusMasks {
                fault: bits.fault.unwrap_or(0),
                warning: bits.warning.unwrap_or(0),
                required: bits.required.unwrap_or(0),
            };
            warnings.extend(value_contradictions(
                &format!("{key}.{name}"),
                cx.dbc,
                &w.message,
                name,
                masks,
                bits.equal,
            ));
        }
        named.push((key, &w.message));
    }
    for (key, message) in named {
        for signal in dbc::message_crc_lookalikes(cx.dbc, message) {
            warnings.push(crc_lookalike(&key, message, &signal));
        }
    }
}

/// Warnings where the DBC's value table of `signal` (in `message`)
/// contradicts the bits configured for it at `key`: a value the table
/// calls a fault or error that the bits let pass, or one it calls healthy
/// ("ok", "none", "no fault", …) that they make a fault. Words are only
/// words: a warning, not a refusal.
pub(super) fn value_contradictions(
    key: &str,
    texts: &[String],
    message: &str,
    signal: &str,
    masks: StatusMasks,
    equal: Option<u64>,
) -> Vec<String> {
    let mut out = Vec::new();
    for (value, said) in dbc::value_table(texts, message, signal) {
        let Ok(v) = u64::try_from(value) else {
            continue;
        };
        let words = said.to_lowercase().replace(['_', '-'], " ");
        let healthy = ["ok", "none", "normal", "no fault", "no error"].contains(&words.trim())
            || words.starts_with("no ");
        let faulty = !healthy && ["fault", "error", "fail"].iter().any(|w| words.contains(w));
        let passes = v & masks.fault == 0
            && v & masks.required == masks.required
            && equal.is_none_or(|e| e == v);
        let how = if faulty && passes {
            "the configured bits let it pass"
        } else if healthy && !passes {
            "the configured bits make it a fault"
        } else {
            continue;
        };
        let equal = equal.map_or(String::new(), |e| format!(", equal {e}"));
        out.push(format!(
            "{key}: the DBC's VAL_ calls {message}.{signal} = {v} {said:?}, but {how} (fault {:#x}, required {:#x}{equal})",
            masks.fault, masks.required
        ));
    }
    out
}

/// The warning for `signal`, CRC-looking in `message` (at `key`) but not
/// its `<message>Crc`.
pub(super) fn crc_lookalike(key: &str, message: &str, signal: &str) -> String {
    format!(
        "{key}: message {message:?} has a signal {signal:?} that looks like a CRC, but only a signal named \"{message}Crc\" is sealed and checked: the message is not end-to-end protected"
    )
}

/// The DBC message `name` as the joint's bus carries it (`frames.id_offset`
/// and `frames.crc8` applied).
fn dbc_message(cx: &Context<'_>, key: &str, name: &str, p: &mut Problems) -> Option<DbcMessage> {
    match dbc::message(cx.dbc, name) {
        Ok(mut m) => {
            cx.framing.apply(&mut m.msg);
            // Sent or watched on this bus: its id and length must be
            // possible there, as the layout's are (a frame the kernel
            // refuses to send would fault every joint).
            let k = format!("{key}.message");
            p.check(
                m.msg.id.is_valid(),
                &k,
                format!("{name:?} ({:#x})", m.msg.id.id),
                "its identifier (with frames.id_offset) does not fit its width (11 or 29 bits)",
            );
            if let Err(rule) = super::daemon::payload_length(cx.fd, usize::from(m.msg.len)) {
                p.check(false, &k, format!("{name:?} ({} bytes)", m.msg.len), rule);
            }
            Some(m)
        }
        Err(e) => {
            p.check(
                false,
                &format!("{key}.message"),
                format!("{name:?}"),
                &e.to_string(),
            );
            None
        }
    }
}

/// The signal `name` of `m`, or why it cannot be used (absent, or
/// multiplexed), in words.
fn signal_of(m: &DbcMessage, name: &str) -> Result<Signal, String> {
    m.signal(name).map_err(|e| match e {
        dbc::DbcError::NoSignal { .. } => {
            format!("message {:?} has no signal {name:?}", m.name)
        }
        other => other.to_string(),
    })
}

/// A signal value as a number; booleans are 0 and 1.
fn number(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Integer(i) => Some(*i as f64),
        toml::Value::Float(x) => Some(*x),
        toml::Value::Boolean(b) => Some(f64::from(u8::from(*b))),
        _ => None,
    }
}

/// The message's signals set to the values given, checked: each a signal
/// of the message, a number within its range; in words as
/// `A = 1, B = 2`.
fn values(
    key: &str,
    m: &DbcMessage,
    given: &BTreeMap<String, toml::Value>,
    p: &mut Problems,
) -> (Vec<(String, Signal, f64)>, String) {
    let mut out = Vec::new();
    for (name, v) in given {
        let k = format!("{key}.{name}");
        let signal = match signal_of(m, name) {
            Ok(s) => s,
            Err(e) => {
                p.check(false, &k, v, &e);
                continue;
            }
        };
        let Some(x) = number(v) else {
            p.check(false, &k, v, "must be a number");
            continue;
        };
        let (lo, hi) = signal.carries();
        p.check(
            x.is_finite() && x >= signal.min && x <= signal.max && x >= lo && x <= hi,
            &k,
            x,
            &format!(
                "outside what the signal carries, [{}, {}]",
                lo.max(signal.min),
                hi.min(signal.max)
            ),
        );
        out.push((name.clone(), signal, x));
    }
    let words: Vec<String> = out.iter().map(|(n, _, x)| format!("{n} = {x}")).collect();
    (out, words.join(", "))
}

/// A raw frame's identifier at `key`: `id_offset` added, checked to fit
/// its width (sent or awaited, a frame of another width is no frame of
/// the bus).
fn raw_id_of(
    cx: &Context<'_>,
    key: &str,
    raw_id: u32,
    extended: Option<bool>,
    p: &mut Problems,
) -> FrameId {
    let id = FrameId {
        id: raw_id.saturating_add(cx.framing.id_offset),
        extended: extended.unwrap_or(false),
    };
    p.check(
        id.is_valid(),
        &format!("{key}.id"),
        format!("{:#x}", id.id),
        "does not fit its width (11 or 29 bits)",
    );
    id
}

/// One frame to send.
fn command(cx: &Context<'_>, key: &str, c: &RawCommand, p: &mut Problems) -> Option<Command> {
    let rtr = c.rtr.unwrap_or(false);
    let before = p.0.len();
    match (&c.message, c.id) {
        (Some(name), None) => {
            for (k, given) in [
                ("data", c.data.is_some()),
                ("extended", c.extended.is_some()),
                ("len", c.len.is_some()),
            ] {
                p.check(
                    !given,
                    &format!("{key}.{k}"),
                    "given",
                    "belongs to a raw frame (id = …); a DBC message has its own",
                );
            }
            let m = dbc_message(cx, key, name, p)?;
            if rtr {
                p.check(
                    c.signals.is_empty(),
                    key,
                    "signal values",
                    "a remote frame carries no data",
                );
                p.check(
                    m.msg.len <= 8,
                    &format!("{key}.message"),
                    m.msg.len,
                    "a remote frame is classic CAN: at most 8 bytes",
                );
                let frame = Frame::remote(m.msg.id, m.msg.len.min(8))?;
                return (p.0.len() == before).then(|| Command {
                    what: format!("{name} (RTR)"),
                    frame,
                });
            }
            let (vals, words) = values(key, &m, &c.signals, p);
            let list: Vec<(Signal, f64)> = vals.iter().map(|(_, s, x)| (*s, *x)).collect();
            let frame = match m.msg.frame_with(&list) {
                Ok(f) => f,
                Err(e) => {
                    // Never a command dropped without a word.
                    p.check(
                        false,
                        &format!("{key}.message"),
                        format!("{name:?}"),
                        &e.to_string(),
                    );
                    return None;
                }
            };
            (p.0.len() == before).then(|| Command {
                what: if words.is_empty() {
                    name.clone()
                } else {
                    format!("{name} ({words})")
                },
                frame,
            })
        }
        (None, Some(raw_id)) => {
            for name in c.signals.keys() {
                p.check(
                    false,
                    &format!("{key}.{name}"),
                    "given",
                    "not a key of a raw frame (id, data, extended, rtr, len); signal values need message = …",
                );
            }
            let id = raw_id_of(cx, key, raw_id, c.extended, p);
            let frame = if rtr {
                p.check(
                    c.data.is_none(),
                    &format!("{key}.data"),
                    "given",
                    "a remote frame carries no data (len gives its length code)",
                );
                let len = c.len.unwrap_or(0);
                p.check(len <= 8, &format!("{key}.len"), len, "must be 0 … 8");
                Frame::remote(id, len.min(8))
            } else {
                p.check(
                    c.len.is_none(),
                    &format!("{key}.len"),
                    "given",
                    "only for a remote frame: a data frame's length is its data's",
                );
                let data = c.data.clone().unwrap_or_default();
                if let Err(rule) = super::daemon::payload_length(cx.fd, data.len()) {
                    p.check(
                        false,
                        &format!("{key}.data"),
                        format!("{} bytes", data.len()),
                        rule,
                    );
                }
                Frame::new(id, &data)
            }?;
            (p.0.len() == before).then(|| Command {
                what: format!("raw frame {id}"),
                frame,
            })
        }
        _ => {
            p.check(
                false,
                key,
                "a frame",
                "needs either message = \"…\" (a DBC message) or id = … (a raw frame)",
            );
            None
        }
    }
}

/// The reply a start step awaits.
fn expect(cx: &Context<'_>, key: &str, e: &RawCommand, p: &mut Problems) -> Option<Expect> {
    p.check(
        e.expect.is_none() && e.timeout_s.is_none() && e.rtr.is_none() && e.len.is_none(),
        key,
        "a table",
        "a reply has message and signal values, or id and data",
    );
    match (&e.message, e.id) {
        (Some(name), None) => {
            let m = dbc_message(cx, key, name, p)?;
            let before = p.0.len();
            let (vals, words) = values(key, &m, &e.signals, p);
            // The raw value each physical one is on the wire.
            let values = vals
                .into_iter()
                .map(|(n, s, x)| {
                    let mut d = [0u8; crate::wire::MAX_PAYLOAD];
                    let _ = s.encode("expect", &mut d, x);
                    (n, s, s.decode_raw(&d))
                })
                .collect();
            (p.0.len() == before).then(|| Expect {
                what: if words.is_empty() {
                    name.clone()
                } else {
                    format!("{name} with {words}")
                },
                msg: m.msg,
                values,
                prefix: false,
            })
        }
        (None, Some(raw_id)) => {
            let id = raw_id_of(cx, key, raw_id, e.extended, p);
            let data = e.data.clone().unwrap_or_default();
            p.check(
                data.len() <= 8,
                &format!("{key}.data"),
                format!("{} bytes", data.len()),
                "at most 8 bytes: the start of the reply's payload",
            );
            let values = data
                .iter()
                .enumerate()
                .map(|(i, b)| {
                    let s = Signal::plain(8 * i as u16, 8, crate::wire::Kind::Unsigned);
                    (format!("byte {i}"), s, u64::from(*b))
                })
                .collect();
            let bytes: Vec<String> = data.iter().map(|b| format!("{b:02X}")).collect();
            Some(Expect {
                what: format!("a frame {id} starting [{}]", bytes.join(" ")),
                msg: Message {
                    id,
                    len: u8::try_from(data.len()).unwrap_or(u8::MAX),
                    e2e: None,
                },
                values,
                prefix: true,
            })
        }
        _ => {
            p.check(
                false,
                key,
                "a reply",
                "needs either message = \"…\" or id = …",
            );
            None
        }
    }
}

/// One watched message.
fn watched(cx: &Context<'_>, key: &str, w: &RawWatch, p: &mut Problems) -> Option<Watch> {
    let m = dbc_message(cx, key, &w.message, p)?;
    let before = p.0.len();
    p.check(
        w.timeout_s.is_finite() && w.timeout_s > 0.0 && w.timeout_s <= 600.0,
        &format!("{key}.timeout_s"),
        w.timeout_s,
        "must be > 0 and <= 600 [s]",
    );
    p.check(
        w.signals.len() <= WATCHED_SIGNALS_MAX,
        key,
        w.signals.len(),
        &format!("at most {WATCHED_SIGNALS_MAX} signals are watched in one message"),
    );
    let signals = w
        .signals
        .iter()
        .filter_map(|(name, bits)| {
            let k = format!("{key}.{name}");
            let signal = match signal_of(&m, name) {
                Ok(s) => s,
                Err(e) => {
                    p.check(false, &k, "a table", &e);
                    return None;
                }
            };
            let all = u64::MAX >> (64 - u32::from(signal.length.clamp(1, 64)));
            for (what, v) in [
                ("fault", bits.fault),
                ("warning", bits.warning),
                ("required", bits.required),
                ("equal", bits.equal),
            ] {
                if let Some(v) = v {
                    p.check(
                        v & !all == 0,
                        &format!("{k}.{what}"),
                        format!("{v:#x}"),
                        &format!("must fit the {}-bit signal (mask {all:#x})", signal.length),
                    );
                }
            }
            let masks = StatusMasks {
                fault: bits.fault.unwrap_or(0),
                warning: bits.warning.unwrap_or(0),
                required: bits.required.unwrap_or(0),
            };
            p.check(
                masks.fault & (masks.warning | masks.required) == 0,
                &k,
                format!("fault {:#x}", masks.fault),
                "shares bits with warning or required: a bit has one meaning",
            );
            p.check(
                *bits != RawBits::default(),
                &k,
                "{}",
                "says nothing: give fault, warning, required or equal",
            );
            Some(Watched {
                name: leak(name),
                signal,
                masks,
                equal: bits.equal,
            })
        })
        .collect();
    let timeout_cycles = (w.timeout_s / cx.period_s)
        .ceil()
        .clamp(1.0, f64::from(u32::MAX)) as u32;
    (p.0.len() == before).then(|| Watch::new(leak(&w.message), m.msg, timeout_cycles, signals))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::daemon::Framing;
    use crate::wire::CrcKind;

    fn cx() -> Context<'static> {
        Context {
            prefix: "",
            dbc: &[],
            framing: Framing {
                id_offset: 0,
                crc8: CrcKind::Crc8SaeJ1850,
            },
            fd: false,
            period_s: 0.001,
            timer: true,
        }
    }

    #[test]
    fn a_raw_expect_whose_id_does_not_fit_its_width_is_refused() {
        // As a raw command's: 0x900 is no standard identifier (the kernel's
        // filter would pass 0x100 for it, and no reply ever matches).
        for (id, extended, ok) in [
            (0x900, None, false),
            (0x2000_0000, Some(true), false),
            (0x7FF, None, true),
            (0x1FFF_FFFF, Some(true), true),
        ] {
            let raw = RawCommand {
                id: Some(id),
                extended,
                data: Some(vec![0x60]),
                ..RawCommand::default()
            };
            let mut p = Problems::default();
            let key = "drive.commands.at_start[0].expect";
            let _ = expect(&cx(), key, &raw, &mut p);
            assert_eq!(p.0.is_empty(), ok, "{id:#x}: {:?}", p.0);
            if !ok {
                assert!(
                    p.0.iter()
                        .any(|e| e.contains(&format!("{key}.id")) && e.contains("width")),
                    "{:?}",
                    p.0
                );
            }
        }
    }

    #[test]
    fn a_raw_expect_matches_the_first_bytes_of_a_longer_reply() -> Result<(), String> {
        // Issue 21.7: `data = [0x60]` awaits an 8-byte SDO reply starting
        // 60, as docs/configuration.md promises.
        let raw = RawCommand {
            id: Some(0x581),
            data: Some(vec![0x60]),
            ..RawCommand::default()
        };
        let mut p = Problems::default();
        let e =
            expect(&cx(), "drive.commands.at_start[0].expect", &raw, &mut p).ok_or("no expect")?;
        assert!(p.0.is_empty(), "{:?}", p.0);
        let id = FrameId::standard(0x581);
        let frame = |d: &[u8]| Frame::new(id, d).ok_or("frame");
        assert!(e.matches(&frame(&[0x60, 0x40, 0x60, 0, 0, 0, 0, 0])?));
        assert!(e.matches(&frame(&[0x60])?));
        assert!(!e.matches(&frame(&[0x80, 0x40, 0x60, 0, 0, 0, 0, 0])?));
        assert!(!e.matches(&frame(&[])?), "shorter than the bytes given");
        let other = Frame::new(FrameId::standard(0x582), &[0x60]).ok_or("frame")?;
        assert!(!e.matches(&other));
        assert!(!e.matches(&Frame::remote(id, 1).ok_or("rtr")?));
        assert_eq!(
            e.instead(&frame(&[0x80, 0, 0, 0, 0, 0, 0, 0])?).as_deref(),
            Some("byte 0 = 128")
        );
        Ok(())
    }
}
