//! Layouts from a DBC file, by message and signal name, parsed with the
//! `can-dbc` crate. The names default to those of the shipped
//! `config/tbac.dbc`, so a DBC that follows it needs no names at all.
//!
//! A message with a signal named `<message>Crc` (8, 16 or 32 bits,
//! unsigned, little-endian, starting on a byte) is end-to-end protected
//! by that CRC: CRC-8 SAE J1850, CRC-16/CCITT-FALSE or CRC-32 P4 by its
//! width (see [`super::E2e`]).

use super::layout::{
    EncoderLayout, ForceLayout, ForcePart, Layouts, Message, ResetLayout, SplitForce, StatusLayout,
    TelemetryLayout, TorqueLayout,
};
use super::signal::{ByteOrder, Kind, Signal};
use super::{CrcKind, E2e, FrameId};
use can_dbc::{
    Dbc, MessageId, MultiplexIndicator, NumericValue, SignalExtendedValueType, ValueType,
};

/// The shipped DBC, describing [`Layouts::default_fd`].
pub const SHIPPED: &str = include_str!("../../config/tbac.dbc");

/// Which DBC message and signals carry each part of the protocol.
#[derive(Clone, Debug, PartialEq)]
pub struct Names {
    /// Encoder: message, position, velocity, status, counter.
    pub encoder: [Option<String>; 5],
    /// Force frame A: message, force, status, counter.
    pub force: [Option<String>; 4],
    /// Force frame B of a split sample: message, force, status, counter.
    pub force_b: Option<[Option<String>; 4]>,
    /// A force whose bits are split between frames A and B.
    pub force_split: Option<SplitNames>,
    /// Torque: message, torque, enable, counter.
    pub torque: [Option<String>; 4],
    /// Status: message, state, fault code, cycle.
    pub status: [Option<String>; 4],
    /// Telemetry: message, q_x, τ*, saturated; `None` for no telemetry.
    pub telemetry: Option<[Option<String>; 4]>,
    /// Reset request: message, counter; `None` for none.
    pub reset: Option<[Option<String>; 2]>,
}

fn names<const N: usize>(list: [&str; N]) -> [Option<String>; N] {
    list.map(|s| Some(s.to_owned()))
}

impl Default for Names {
    /// The names in `config/tbac.dbc`.
    fn default() -> Names {
        Names {
            encoder: names([
                "Encoder",
                "Position",
                "Velocity",
                "EncoderStatus",
                "EncoderCounter",
            ]),
            force: names(["Force", "Force", "ForceStatus", "ForceCounter"]),
            force_b: None,
            force_split: None,
            torque: names(["TorqueCommand", "Torque", "Enable", "TorqueCounter"]),
            status: names(["Status", "State", "FaultCode", "Cycle"]),
            telemetry: Some(names([
                "Telemetry",
                "ProxyPosition",
                "TauStar",
                "Saturated",
            ])),
            reset: Some(names(["ResetRequest", "ResetCounter"])),
        }
    }
}

/// A force split between the frames of a sample: the signal of its high
/// bits in frame A, of its low bits in B, and how the joined integer maps
/// to Nm.
#[derive(Clone, Debug, PartialEq)]
pub struct SplitNames {
    /// Frame A's signal.
    pub high: String,
    /// Frame B's signal.
    pub low: String,
    /// Two's complement.
    pub signed: bool,
    /// [Nm] per count.
    pub scale: f64,
    /// [Nm].
    pub offset: f64,
}

/// Why a DBC could not give the layouts.
#[derive(Debug, thiserror::Error)]
pub enum DbcError {
    /// The file is not valid DBC.
    #[error("not a valid DBC file: {0}")]
    Parse(String),
    /// A named message is not in the file.
    #[error("no message {0:?} in the DBC")]
    NoMessage(String),
    /// A named signal is not in its message.
    #[error("no signal {signal:?} in message {message:?}")]
    NoSignal {
        /// Message.
        message: String,
        /// Signal.
        signal: String,
    },
    /// A required name is missing.
    #[error("{0}: a message or signal name is required")]
    Missing(&'static str),
    /// A CRC signal that is not a byte-aligned, little-endian, unsigned
    /// 8-, 16- or 32-bit field.
    #[error(
        "signal {0:?}: a CRC must be unsigned, little-endian, 8, 16 or 32 bits from a byte boundary"
    )]
    BadCrc(String),
    /// An identifier wider than its kind: a 29-bit id written without the
    /// extended flag (bit 31), which a reader would otherwise cut to 11
    /// bits. Worded as cantools words it.
    #[error("{kind} frame id {id:#x} is more than {bits} bits in message {message}")]
    IdTooWide {
        /// `Standard` or `Extended`.
        kind: &'static str,
        /// The identifier as written, without the extended flag.
        id: u64,
        /// 11 or 29.
        bits: u8,
        /// Message.
        message: String,
    },
    /// Two messages of one file share a name: readers disagree on which
    /// one the name means (cantools keeps the last).
    #[error(
        "message name {name:?} is used twice in one DBC file (ids {first} and {second}): rename one"
    )]
    DuplicateMessage {
        /// The name.
        name: String,
        /// The first message's identifier.
        first: FrameId,
        /// The second's.
        second: FrameId,
    },
    /// Two messages of one file share an identifier: a reader by
    /// identifier reads one as the other (cantools keeps the last).
    #[error(
        "message id {id} is used twice in one DBC file ({first} and {second}): a reader by id reads one as the other (cantools keeps the last); give each its own"
    )]
    DuplicateId {
        /// The identifier.
        id: FrameId,
        /// The first message's name.
        first: String,
        /// The second's.
        second: String,
    },
    /// A multiplexed signal for a role tbac reads or writes: it is valid
    /// only in frames whose multiplexer selects it, and tbac reads every
    /// frame of a message alike (a temperature page would become a
    /// position).
    #[error(
        "signal {signal:?} of message {message:?} is multiplexed (m…): tbac reads every frame of a message alike, so it cannot take a signal that only some pages carry; map a signal every frame carries"
    )]
    Multiplexed {
        /// Message.
        message: String,
        /// Signal.
        signal: String,
    },
    /// A signal reaching beyond its message's length. Worded as cantools
    /// words it.
    #[error("The signal {signal} does not fit in message {message}")]
    DoesNotFit {
        /// Message.
        message: String,
        /// Signal.
        signal: String,
    },
    /// Two signals of a message sharing bits (but two pages of a
    /// multiplexer). Worded as cantools words it.
    #[error("The signals {signal} and {other} are overlapping in message {message}")]
    Overlapping {
        /// Message.
        message: String,
        /// The later signal.
        signal: String,
        /// The earlier one it overlaps.
        other: String,
    },
    /// A value table (`VAL_`) of a signal tbac writes that contradicts
    /// what tbac writes: a reader of the bus would be told otherwise.
    #[error(
        "VAL_ of {message}.{signal} says {value} = {said:?}, but tbac means {meaning} by {value} ({codes})"
    )]
    ValueTable {
        /// Message.
        message: String,
        /// Signal.
        signal: String,
        /// The raw value.
        value: i64,
        /// The table's description.
        said: String,
        /// What tbac means by it.
        meaning: &'static str,
        /// Every code of the signal, in words.
        codes: &'static str,
    },
    /// A `SIG_VALTYPE_` or `VAL_` entry for no signal of a message the
    /// file defines (by its identifier as written). Worded as cantools
    /// words it.
    #[error(
        "unused {entry} entries in DBC: {entry} {id} {signal} (no message {id} with a signal {signal})"
    )]
    Unused {
        /// `SIG_VALTYPE_` or `VAL_`.
        entry: &'static str,
        /// The identifier as written.
        id: String,
        /// The signal.
        signal: String,
    },
    /// Two signals of one message share a name.
    #[error("signal name {signal:?} is used twice in message {message:?}: rename one")]
    DuplicateSignal {
        /// Message.
        message: String,
        /// Signal.
        signal: String,
    },
}

/// The layouts `names` select from the DBC `text`; the SYNC id is left to
/// the caller (DBC files rarely describe it).
pub fn layouts(
    texts: &[String],
    names: &Names,
    sync: Option<FrameId>,
) -> Result<Layouts, DbcError> {
    let dbcs = parse(texts)?;
    let find = |what: &'static str,
                list: &[Option<String>]|
     -> Result<(Message, MessageId, Vec<Option<Signal>>), DbcError> {
        let name = list
            .first()
            .cloned()
            .flatten()
            .ok_or(DbcError::Missing(what))?;
        let (dbc, m, msg) = find_message(&dbcs, &name)?;
        let signals = list[1..]
            .iter()
            .map(|sig| sig.as_ref().map(|s| find_signal(dbc, m, s)).transpose())
            .collect::<Result<Vec<_>, DbcError>>()?;
        Ok((msg, m.id, signals))
    };
    let required = |what, s: Option<Signal>| s.ok_or(DbcError::Missing(what));

    let (msg, _, s) = find("encoder", &names.encoder)?;
    let encoder = EncoderLayout {
        msg,
        position: required("encoder.position", s[0])?,
        velocity: s[1],
        status: s[2],
        counter: s[3],
    };
    let part = |what, list: &[Option<String>]| -> Result<ForcePart, DbcError> {
        let (msg, _, s) = find(what, list)?;
        Ok(ForcePart {
            msg,
            force: s[0],
            status: s[1],
            counter: s[2],
        })
    };
    let a = part("force", &names.force)?;
    let b = names
        .force_b
        .as_ref()
        .map(|b| part("force_b", b))
        .transpose()?;
    // A force split between the frames: its high bits in A's message, its
    // low bits in B's.
    let split = match (&names.force_split, &b) {
        (Some(x), Some(_)) => {
            let in_part = |what: &'static str, list: &[Option<String>], name: &str| {
                let message = list
                    .first()
                    .cloned()
                    .flatten()
                    .ok_or(DbcError::Missing(what))?;
                let (dbc, m, _) = find_message(&dbcs, &message)?;
                find_signal(dbc, m, name)
            };
            let b_names = names.force_b.as_ref().map_or(&names.force[..], |n| &n[..]);
            Some(SplitForce {
                high: in_part("force", &names.force, &x.high)?,
                low: in_part("force_b", b_names, &x.low)?,
                signed: x.signed,
                scale: x.scale,
                offset: x.offset,
                min: f64::NEG_INFINITY,
                max: f64::INFINITY,
            })
        }
        (Some(_), None) => return Err(DbcError::Missing("force_b (for frames.force_split)")),
        (None, _) => None,
    };
    let force = ForceLayout { a, b, split };
    let (msg, _, s) = find("torque", &names.torque)?;
    let torque = TorqueLayout {
        msg,
        torque: required("torque.torque", s[0])?,
        enable: s[1],
        counter: s[2],
    };
    let (msg, _, s) = find("status", &names.status)?;
    let status = StatusLayout {
        msg,
        state: required("status.state", s[0])?,
        fault_code: required("status.fault_code", s[1])?,
        cycle: required("status.cycle", s[2])?,
    };
    let telemetry = names
        .telemetry
        .as_ref()
        .map(|t| -> Result<TelemetryLayout, DbcError> {
            let (msg, _, s) = find("telemetry", t)?;
            Ok(TelemetryLayout {
                msg,
                q_x: required("telemetry.q_x", s[0])?,
                tau_star: required("telemetry.tau_star", s[1])?,
                saturated: required("telemetry.saturated", s[2])?,
            })
        })
        .transpose()?;
    let reset = names
        .reset
        .as_ref()
        .map(|r| -> Result<ResetLayout, DbcError> {
            let (msg, _, s) = find("reset", r)?;
            Ok(ResetLayout { msg, counter: s[0] })
        })
        .transpose()?;
    written_values(&dbcs, names)?;
    Ok(Layouts {
        encoder,
        force,
        torque,
        status,
        telemetry,
        reset,
        sync,
        max_delta_counter: super::MAX_DELTA_COUNTER,
    })
}

/// What tbac writes in a signal of its own messages that a DBC may
/// describe with a value table: each code, a word its description must
/// contain, and its meaning; and all of them in words.
type Codes = (&'static [(i64, &'static str, &'static str)], &'static str);

/// The status frame's state ([`super::DaemonState`]).
const STATE_CODES: Codes = (
    &[
        (0, "start", "starting"),
        (1, "run", "running"),
        (2, "fault", "fault"),
        (3, "stop", "stopped"),
    ],
    "0 starting, 1 running, 2 fault, 3 stopped",
);

/// The torque command's enable bit.
const ENABLE_CODES: Codes = (
    &[(0, "disable", "disabled"), (1, "enable", "enabled")],
    "0 disabled, 1 enabled",
);

/// The value tables of the signals tbac writes agree with what it writes:
/// a code's description names its meaning (`2 = "running"` for the fault
/// state is refused), and no other value's names one of them.
fn written_values(dbcs: &[Dbc], names: &Names) -> Result<(), DbcError> {
    let roles = [
        (&names.status[0], &names.status[1], STATE_CODES),
        (&names.torque[0], &names.torque[2], ENABLE_CODES),
    ];
    for (message, signal, (codes, words)) in roles {
        let (Some(message), Some(signal)) = (message, signal) else {
            continue;
        };
        let table = dbcs.iter().find_map(|d| {
            let m = d.messages.iter().find(|m| &m.name == message)?;
            Some(d.value_descriptions_for_signal(m.id, signal))
        });
        for entry in table.flatten().unwrap_or_default() {
            let said = entry.description.to_lowercase();
            // "disabled" must not pass for "enable"'s code.
            let names_it =
                |word: &str| said.contains(word) && !(word == "enable" && said.contains("disable"));
            let own = codes.iter().find(|(c, _, _)| *c == entry.id);
            let ok = match own {
                Some((_, word, _)) => names_it(word),
                None => !codes.iter().any(|(_, w, _)| names_it(w)),
            };
            if !ok {
                return Err(DbcError::ValueTable {
                    message: message.clone(),
                    signal: signal.clone(),
                    value: entry.id,
                    said: entry.description.clone(),
                    meaning: own.map_or("nothing (it never writes it)", |(_, _, m)| m),
                    codes: words,
                });
            }
        }
    }
    Ok(())
}

/// The signals of each message in `names` that look like a rolling
/// counter (the name has "counter" or "alive" in it, any case) but are not
/// the one `names` maps as its counter: `(part, message, signal)`. A
/// counter left out turns the check of that input's sequence off.
pub fn unmapped_counters(texts: &[String], names: &Names) -> Vec<(&'static str, String, String)> {
    let parts = [
        ("encoder", Some(&names.encoder[..])),
        ("force", Some(&names.force[..])),
        ("force_b", names.force_b.as_ref().map(|n| &n[..])),
        ("torque", Some(&names.torque[..])),
    ];
    lookalikes(
        texts,
        &parts,
        |n| n.contains("counter") || n.contains("alive"),
        |_, list| list.last().cloned().flatten(),
    )
}

/// Whether a signal's name says it is a CRC or checksum (any case).
fn looks_like_crc(name: &str) -> bool {
    name.contains("crc") || name.contains("checksum")
}

/// The signals of each message in `names` that look like a CRC (the name
/// has "crc" or "checksum" in it, any case) but are not named
/// `<message>Crc`, the only name that makes tbac seal and check one:
/// `(part, message, signal)`. Such a message is not end-to-end protected.
pub fn unmapped_crcs(texts: &[String], names: &Names) -> Vec<(&'static str, String, String)> {
    let parts = [
        ("encoder", Some(&names.encoder[..])),
        ("force", Some(&names.force[..])),
        ("force_b", names.force_b.as_ref().map(|n| &n[..])),
        ("torque", Some(&names.torque[..])),
        ("status", Some(&names.status[..])),
        ("telemetry", names.telemetry.as_ref().map(|n| &n[..])),
        ("reset", names.reset.as_ref().map(|n| &n[..])),
    ];
    lookalikes(texts, &parts, looks_like_crc, |message, _| {
        Some(format!("{message}Crc"))
    })
}

/// The value table (`VAL_`) of `signal` in message `message` (of the
/// first file that has the message): raw value and description; empty if
/// it has none.
pub fn value_table(texts: &[String], message: &str, signal: &str) -> Vec<(i64, String)> {
    let Ok(dbcs) = parse(texts) else {
        return Vec::new();
    };
    dbcs.iter()
        .find_map(|d| {
            let m = d.messages.iter().find(|m| m.name == message)?;
            Some(d.value_descriptions_for_signal(m.id, signal))
        })
        .flatten()
        .unwrap_or_default()
        .iter()
        .map(|v| (v.id, v.description.clone()))
        .collect()
}

/// The CRC look-alikes ([`unmapped_crcs`]) of the message `name`, for the
/// device frames a configuration sends or watches.
pub fn message_crc_lookalikes(texts: &[String], name: &str) -> Vec<String> {
    let list = [Some(name.to_owned())];
    lookalikes(texts, &[("", Some(&list[..]))], looks_like_crc, |m, _| {
        Some(format!("{m}Crc"))
    })
    .into_iter()
    .map(|(_, _, signal)| signal)
    .collect()
}

/// The signals of the parts' messages (each list's first name) whose
/// lower-case name `looks` like a role, other than the one `mapped` says
/// has it.
fn lookalikes(
    texts: &[String],
    parts: &[(&'static str, Option<&[Option<String>]>)],
    looks: impl Fn(&str) -> bool,
    mapped: impl Fn(&str, &[Option<String>]) -> Option<String>,
) -> Vec<(&'static str, String, String)> {
    let Ok(dbcs) = parse(texts) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for &(part, list) in parts {
        let Some(list) = list else { continue };
        let message = list.first().cloned().flatten().unwrap_or_default();
        let mapped = mapped(&message, list);
        // The first file that has the message, as find_message reads it.
        let Some(m) = dbcs
            .iter()
            .find_map(|d| d.messages.iter().find(|m| m.name == message))
        else {
            continue;
        };
        for sig in &m.signals {
            if looks(&sig.name.to_lowercase()) && mapped.as_deref() != Some(sig.name.as_str()) {
                out.push((part, message.clone(), sig.name.clone()));
            }
        }
    }
    out
}

/// One message of a DBC with every signal it has, by name: for the
/// frames a configuration sends to a device or watches from it.
#[derive(Clone, Debug, PartialEq)]
pub struct DbcMessage {
    /// Its name.
    pub name: String,
    /// Identifier, length and CRC.
    pub msg: Message,
    /// Its signals (the CRC among them, if it has one), each with
    /// whether it is multiplexed (carried by some pages only).
    pub signals: Vec<(String, Signal, bool)>,
}

impl DbcMessage {
    /// The signal `name`; a multiplexed one is refused
    /// ([`DbcError::Multiplexed`]).
    pub fn signal(&self, name: &str) -> Result<Signal, DbcError> {
        let (_, s, multiplexed) =
            self.signals
                .iter()
                .find(|(n, _, _)| n == name)
                .ok_or_else(|| DbcError::NoSignal {
                    message: self.name.clone(),
                    signal: name.to_owned(),
                })?;
        if *multiplexed {
            return Err(DbcError::Multiplexed {
                message: self.name.clone(),
                signal: name.to_owned(),
            });
        }
        Ok(*s)
    }
}

/// Each DBC text parsed and checked as a whole file ([`check_ids`],
/// [`check_names`]): a file another reader refuses, or reads otherwise,
/// is refused here too.
fn parse(texts: &[String]) -> Result<Vec<Dbc>, DbcError> {
    texts
        .iter()
        .map(|t| {
            check_ids(t)?;
            let dbc = Dbc::try_from(t.as_str()).map_err(|e| DbcError::Parse(format!("{e:?}")))?;
            check_names(&dbc)?;
            check_references(t, &dbc)?;
            Ok(dbc)
        })
        .collect()
}

/// The file `text` parses and passes every whole-file check: for
/// `--check-config` and the tools, which refuse a DBC before any name in
/// it is looked up.
pub fn check(text: &str) -> Result<(), DbcError> {
    parse(&[text.to_owned()]).map(|_| ())
}

/// The file's words outside its strings (`"…"`, with `\"` inside) and
/// `//` comments, as the parser's grammar reads them: statements may
/// follow one another on a line, so a check of the text cannot go by
/// lines.
fn words(text: &str) -> Vec<&str> {
    let bytes = text.as_bytes();
    // The byte ranges outside strings and comments.
    let (mut plain, mut from, mut i) = (Vec::new(), 0, 0);
    while let Some(&b) = bytes.get(i) {
        let skip_to = match (b, bytes.get(i + 1)) {
            (b'"', _) => {
                // To the closing quote; `\"` does not close.
                let mut j = i + 1;
                while let Some(&c) = bytes.get(j) {
                    match (c, bytes.get(j + 1)) {
                        (b'\\', Some(b'"')) => j += 2,
                        (b'"', _) => break,
                        _ => j += 1,
                    }
                }
                Some(j + 1)
            }
            (b'/', Some(b'/')) => Some(
                text.get(i..)
                    .and_then(|t| t.find('\n'))
                    .map_or(text.len(), |n| i + n),
            ),
            _ => None,
        };
        match skip_to {
            Some(end) => {
                plain.push(from..i);
                (from, i) = (end, end);
            }
            None => i += 1,
        }
    }
    plain.push(from..text.len());
    plain
        .into_iter()
        .flat_map(|r| text.get(r).unwrap_or_default().split_whitespace())
        .collect()
}

/// The identifiers of the file's message definitions (`BO_ <id>
/// <name>:`, not a comment's or attribute's `BO_ <id>`), as written:
/// with the extended flag (bit 31), and the message's name.
fn defined_ids(text: &str) -> Vec<(u64, String)> {
    let w = words(text);
    let mut out = Vec::new();
    for (i, word) in w.iter().enumerate() {
        let at = |k: usize| w.get(i + k).copied().unwrap_or_default();
        let digits = !at(1).is_empty() && at(1).bytes().all(|b| b.is_ascii_digit());
        if *word != "BO_" || !digits || !(at(2).contains(':') || at(3).starts_with(':')) {
            continue;
        }
        let Ok(raw) = at(1).parse::<u64>() else {
            continue; // too long: the parser reports it
        };
        let name = at(2).split(':').next().unwrap_or_default().to_owned();
        out.push((raw, name));
    }
    out
}

/// Every `BO_` identifier fits its kind. Read from the text, since the
/// parser cuts a standard id to 16 bits: `BO_ 217056256` (0x0CF00400
/// without the extended flag) would become 0x400, another device's frame
/// (wherever the statement stands: after another on the same line too).
fn check_ids(text: &str) -> Result<(), DbcError> {
    const EXTENDED: u64 = 1 << 31;
    for (raw, message) in defined_ids(text) {
        let (kind, id, bits) = if raw & EXTENDED != 0 {
            ("Extended", raw & !EXTENDED, 29)
        } else {
            ("Standard", raw, 11)
        };
        if id >> bits != 0 {
            return Err(DbcError::IdTooWide {
                kind,
                id,
                bits,
                message,
            });
        }
    }
    Ok(())
}

/// Every `SIG_VALTYPE_` and `VAL_` entry names a signal of a message
/// the file defines, by its identifier as written. Read from the text:
/// the parser cuts an id to 16 bits here too, so `SIG_VALTYPE_ 65808
/// Position : 2;` (0x10110, no such message) would make 0x110's Position
/// a float64, which cantools refuses as an unused entry.
fn check_references(text: &str, dbc: &Dbc) -> Result<(), DbcError> {
    let w = words(text);
    for (i, word) in w.iter().enumerate() {
        let at = |k: usize| w.get(i + k).copied().unwrap_or_default();
        let entry = match *word {
            "SIG_VALTYPE_" => "SIG_VALTYPE_",
            "VAL_" => "VAL_",
            _ => continue,
        };
        // `VAL_ <variable> …` describes an environment variable.
        if at(1).is_empty() || !at(1).bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        let signal = at(2).trim_end_matches([':', ';']);
        let used = at(1).parse::<u64>().is_ok_and(|raw| {
            dbc.messages
                .iter()
                .any(|m| u64::from(m.id.raw()) == raw && m.signals.iter().any(|s| s.name == signal))
        });
        if !used {
            return Err(DbcError::Unused {
                entry,
                id: at(1).to_owned(),
                signal: signal.to_owned(),
            });
        }
    }
    Ok(())
}

/// Message names and identifiers are distinct in the file, and signal
/// names in each message; every signal fits its message, and no two share a bit (but
/// two multiplexed ones, carried by pages).
fn check_names(dbc: &Dbc) -> Result<(), DbcError> {
    let mut seen = std::collections::BTreeMap::new();
    let mut ids = std::collections::BTreeMap::new();
    for m in &dbc.messages {
        if let Some(first) = seen.insert(m.name.as_str(), m.id) {
            return Err(DbcError::DuplicateMessage {
                name: m.name.clone(),
                first: frame_id(first),
                second: frame_id(m.id),
            });
        }
        // A reader by identifier (a bus analyser, cantools' decode) takes
        // one of them for every frame of the id: the other's frames would
        // be read as it.
        if let Some(first) = ids.insert(frame_id(m.id), m.name.as_str()) {
            return Err(DbcError::DuplicateId {
                id: frame_id(m.id),
                first: first.to_owned(),
                second: m.name.clone(),
            });
        }
        let mut signals = std::collections::BTreeSet::new();
        let mut placed: Vec<(&str, [u64; 8], bool)> = Vec::new();
        for s in &m.signals {
            if !signals.insert(s.name.as_str()) {
                return Err(DbcError::DuplicateSignal {
                    message: m.name.clone(),
                    signal: s.name.clone(),
                });
            }
            // A signal past the payload could never be read (a watched
            // fault bit that never fires).
            let len = usize::try_from(m.size).unwrap_or(usize::MAX);
            let signal = convert(dbc, m.id, s);
            if !signal.fits(len) {
                return Err(DbcError::DoesNotFit {
                    message: m.name.clone(),
                    signal: s.name.clone(),
                });
            }
            // Bits two signals share are read as both (a fault bit inside
            // a position); only the pages of a multiplexer may share them.
            let (mask, paged) = (signal.mask(len), multiplexed(s));
            let other = placed
                .iter()
                .find(|(_, m, p)| !(paged && *p) && m.iter().zip(&mask).any(|(a, b)| a & b != 0));
            if let Some((other, _, _)) = other {
                return Err(DbcError::Overlapping {
                    message: m.name.clone(),
                    signal: s.name.clone(),
                    other: (*other).to_owned(),
                });
            }
            placed.push((s.name.as_str(), mask, paged));
        }
    }
    Ok(())
}

/// The message `name` of the DBC files `texts`, with all its signals.
pub fn message(texts: &[String], name: &str) -> Result<DbcMessage, DbcError> {
    let dbcs = parse(texts)?;
    let (dbc, m, msg) = find_message(&dbcs, name)?;
    Ok(DbcMessage {
        name: name.to_owned(),
        msg,
        signals: m
            .signals
            .iter()
            .map(|s| (s.name.clone(), convert(dbc, m.id, s), multiplexed(s)))
            .collect(),
    })
}

/// The message `name` in the first of the files that has it, that file,
/// and it as a [`Message`] (with its CRC, if a signal `<name>Crc` says it
/// has one).
fn find_message<'a>(
    dbcs: &'a [Dbc],
    name: &str,
) -> Result<(&'a Dbc, &'a can_dbc::Message, Message), DbcError> {
    let (dbc, m) = dbcs
        .iter()
        .find_map(|d| Some((d, d.messages.iter().find(|m| m.name == name)?)))
        .ok_or_else(|| DbcError::NoMessage(name.to_owned()))?;
    let id = frame_id(m.id);
    let crc_name = format!("{name}Crc");
    let e2e = m
        .signals
        .iter()
        .find(|x| x.name == crc_name)
        .map(|c| {
            if multiplexed(c) {
                return Err(DbcError::Multiplexed {
                    message: name.to_owned(),
                    signal: crc_name.clone(),
                });
            }
            let kind = match c.size {
                8 => Some(CrcKind::Crc8SaeJ1850),
                16 => Some(CrcKind::Crc16),
                32 => Some(CrcKind::Crc32),
                _ => None,
            };
            match (kind, &c.byte_order, &c.value_type) {
                (Some(kind), can_dbc::ByteOrder::LittleEndian, ValueType::Unsigned)
                    if c.start_bit % 8 == 0 =>
                {
                    Ok(E2e {
                        kind,
                        offset: u8::try_from(c.start_bit / 8).unwrap_or(u8::MAX),
                    })
                }
                _ => Err(DbcError::BadCrc(crc_name.clone())),
            }
        })
        .transpose()?;
    let msg = Message {
        id,
        len: u8::try_from(m.size).unwrap_or(u8::MAX),
        e2e,
    };
    Ok((dbc, m, msg))
}

/// A DBC identifier as the bus's.
fn frame_id(id: MessageId) -> FrameId {
    match id {
        MessageId::Standard(id) => FrameId::standard(u32::from(id)),
        MessageId::Extended(id) => FrameId { id, extended: true },
    }
}

/// The signal `name` of message `m`.
fn find_signal(dbc: &Dbc, m: &can_dbc::Message, name: &str) -> Result<Signal, DbcError> {
    let found = m
        .signals
        .iter()
        .find(|x| x.name == name)
        .ok_or_else(|| DbcError::NoSignal {
            message: m.name.clone(),
            signal: name.to_owned(),
        })?;
    if multiplexed(found) {
        return Err(DbcError::Multiplexed {
            message: m.name.clone(),
            signal: name.to_owned(),
        });
    }
    Ok(convert(dbc, m.id, found))
}

/// Whether `s` is carried only by the frames whose multiplexer selects it
/// (`m<n>` or `m<n>M`; extended multiplexing's `SG_MUL_VAL_` only narrows
/// which pages those are).
fn multiplexed(s: &can_dbc::Signal) -> bool {
    matches!(
        s.multiplexer_indicator,
        MultiplexIndicator::MultiplexedSignal(_)
            | MultiplexIndicator::MultiplexorAndMultiplexedSignal(_)
    )
}

fn number(v: &NumericValue) -> f64 {
    match v {
        NumericValue::Uint(u) => *u as f64,
        NumericValue::Int(i) => *i as f64,
        NumericValue::Double(d) => *d,
    }
}

/// A DBC signal as a [`Signal`]. DBC writes "no range" as [0|0].
fn convert(dbc: &Dbc, id: MessageId, s: &can_dbc::Signal) -> Signal {
    let kind = match (
        dbc.extended_value_type_for_signal(id, &s.name),
        &s.value_type,
    ) {
        (Some(SignalExtendedValueType::IEEEfloat32Bit), _) => Kind::Float32,
        (Some(SignalExtendedValueType::IEEEdouble64bit), _) => Kind::Float64,
        (_, ValueType::Signed) => Kind::Signed,
        (_, ValueType::Unsigned) => Kind::Unsigned,
    };
    let (min, max) = (number(&s.min), number(&s.max));
    let (min, max) = if min == 0.0 && max == 0.0 {
        (f64::NEG_INFINITY, f64::INFINITY)
    } else {
        (min, max)
    };
    Signal {
        start_bit: u16::try_from(s.start_bit).unwrap_or(u16::MAX),
        length: u8::try_from(s.size).unwrap_or(u8::MAX),
        order: match s.byte_order {
            can_dbc::ByteOrder::LittleEndian => ByteOrder::Intel,
            can_dbc::ByteOrder::BigEndian => ByteOrder::Motorola,
        },
        kind,
        scale: s.factor,
        offset: s.offset,
        min,
        max,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_dbc_is_the_built_in_default() {
        let default = Layouts::default_fd();
        let from_dbc = layouts(&[SHIPPED.to_owned()], &Names::default(), default.sync).unwrap();
        assert_eq!(from_dbc, default);
    }

    #[test]
    fn missing_names_are_reported() {
        let mut n = Names::default();
        n.torque[0] = Some("Nope".into());
        assert!(
            matches!(layouts(&[SHIPPED.to_owned()], &n, None), Err(DbcError::NoMessage(m)) if m == "Nope")
        );
        let mut n = Names::default();
        n.encoder[1] = Some("Pos".into());
        assert!(matches!(
            layouts(&[SHIPPED.to_owned()], &n, None),
            Err(DbcError::NoSignal { .. })
        ));
        assert!(matches!(
            layouts(&["garbage".to_owned()], &Names::default(), None),
            Err(DbcError::Parse(_))
        ));
    }

    /// A DBC of `messages` (`BO_` blocks) after a minimal header.
    fn file(messages: &str) -> String {
        format!("VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n{messages}")
    }

    #[test]
    fn a_29_bit_id_without_the_extended_flag_is_refused_as_cantools_does() {
        // 0x0CF00400 without bit 31: the parser alone would read 0x400.
        let text = file("BO_ 217056256 Big: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n");
        let e = check(&text).unwrap_err();
        assert_eq!(
            e.to_string(),
            "Standard frame id 0xcf00400 is more than 11 bits in message Big"
        );
        assert!(message(&[text], "Big").is_err());
        let wide = file("BO_ 2415919104 Wide: 8 A\n"); // 0x10000000 | flag: fine
        assert!(check(&wide).is_ok());
        let wider = file("BO_ 4294967295 Wider: 8 A\n"); // 0x7FFFFFFF | flag
        assert_eq!(
            check(&wider).unwrap_err().to_string(),
            "Extended frame id 0x7fffffff is more than 29 bits in message Wider"
        );
    }

    #[test]
    fn repeated_message_or_signal_names_are_refused_naming_both() {
        let twice = file(
            "BO_ 272 Encoder: 8 A\n SG_ P : 0|8@1+ (1,0) [0|0] \"\" A\n\n\
             BO_ 273 Encoder: 8 A\n SG_ P : 0|8@1+ (1,0) [0|0] \"\" A\n",
        );
        assert_eq!(
            check(&twice).unwrap_err().to_string(),
            "message name \"Encoder\" is used twice in one DBC file (ids 0x110 and 0x111): rename one"
        );
        let signals = file(
            "BO_ 272 Encoder: 8 A\n SG_ P : 0|8@1+ (1,0) [0|0] \"\" A\n SG_ P : 8|8@1+ (1,0) [0|0] \"\" A\n",
        );
        assert_eq!(
            check(&signals).unwrap_err().to_string(),
            "signal name \"P\" is used twice in message \"Encoder\": rename one"
        );
    }

    #[test]
    fn multiplexed_signals_are_refused_for_every_role_by_name() {
        // The review's MuxEncoder: page 1's temperature would have been
        // read as the position.
        let mux = file(
            "BO_ 273 MuxEncoder: 8 A\n SG_ Page M : 0|8@1+ (1,0) [0|0] \"\" A\n \
             SG_ Position m0 : 8|32@1- (5e-07,0) [0|0] \"rad\" A\n \
             SG_ Temperature m1 : 8|32@1- (5e-07,0) [0|0] \"degC\" A\n \
             SG_ Counter : 40|8@1+ (1,0) [0|0] \"\" A\n",
        );
        let n = Names {
            encoder: [
                Some("MuxEncoder".into()),
                Some("Position".into()),
                None,
                None,
                Some("Counter".into()),
            ],
            ..Names::default()
        };
        let texts = [mux.clone(), SHIPPED.to_owned()];
        let e = layouts(&texts, &n, None).unwrap_err();
        assert!(
            matches!(&e, DbcError::Multiplexed { message, signal } if message == "MuxEncoder" && signal == "Position"),
            "{e}"
        );
        let m = message(&texts, "MuxEncoder").unwrap();
        assert!(matches!(
            m.signal("Temperature"),
            Err(DbcError::Multiplexed { .. })
        ));
        // The multiplexer and the plain signals every page carries are
        // taken.
        assert!(m.signal("Page").is_ok() && m.signal("Counter").is_ok());
    }

    #[test]
    fn a_signal_beyond_its_message_is_refused_as_cantools_does() {
        // Issue 21.8: a watched `Fault 32|8` in a 4-byte message never fires.
        let text = file("BO_ 771 Hb3: 4 A\n SG_ Fault : 32|8@1+ (1,0) [0|0] \"\" A\n");
        assert_eq!(
            check(&text).unwrap_err().to_string(),
            "The signal Fault does not fit in message Hb3"
        );
        let motorola = file("BO_ 771 Hb3: 4 A\n SG_ Fault : 39|8@0+ (1,0) [0|0] \"\" A\n");
        assert!(check(&motorola).is_err());
        let fits = file("BO_ 771 Hb3: 4 A\n SG_ Fault : 24|8@1+ (1,0) [0|0] \"\" A\n");
        assert!(check(&fits).is_ok());
    }

    #[test]
    fn value_tables_of_written_signals_must_agree_with_the_codes() {
        // Issue 21.10: 2 = "running" would make a reader see the fault
        // status 02 0F … as running.
        let wrong = SHIPPED.replace("2 \"fault\"", "2 \"running\"");
        assert_ne!(wrong, SHIPPED);
        let e = layouts(&[wrong], &Names::default(), None).unwrap_err();
        assert_eq!(
            e.to_string(),
            "VAL_ of Status.State says 2 = \"running\", but tbac means fault by 2 (0 starting, 1 running, 2 fault, 3 stopped)"
        );
        let extra = SHIPPED.replace("3 \"stopped\" ;", "3 \"stopped\" 4 \"running again\" ;");
        assert_ne!(extra, SHIPPED);
        assert!(matches!(
            layouts(&[extra], &Names::default(), None),
            Err(DbcError::ValueTable { value: 4, .. })
        ));
        // Other words for the same codes, and the enable bit's table.
        let words = SHIPPED.replace(
            "VAL_ 320 State 0 \"starting\" 1 \"running\" 2 \"fault\" 3 \"stopped\" ;",
            "VAL_ 320 State 0 \"STARTING\" 1 \"Running\" 2 \"FAULTED\" 3 \"stopped\" 7 \"reserved\" ;\nVAL_ 304 Enable 0 \"disabled\" 1 \"enabled\" ;",
        );
        assert!(layouts(std::slice::from_ref(&words), &Names::default(), None).is_ok());
        let flipped = words.replace(
            "0 \"disabled\" 1 \"enabled\"",
            "0 \"enabled\" 1 \"disabled\"",
        );
        assert!(matches!(
            layouts(&[flipped], &Names::default(), None),
            Err(DbcError::ValueTable { value: 0, .. })
        ));
    }
}
