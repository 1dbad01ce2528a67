//! The run's state file: how the previous run ended, read at start, and
//! what this run is doing, written as it goes. With it the start policy
//! ([`StartPolicy`]) tells a clean stop from a crash.
//!
//! Why a file under systemd's `StateDirectory=` (`/var/lib/tbac`), and not
//! a marker under `RuntimeDirectory=` or `$SERVICE_RESULT` in an
//! `ExecStopPost=` helper:
//! - a runtime directory is a tmpfs that systemd empties when the unit
//!   stops (also between `Restart=` attempts, unless preserved) and that a
//!   reboot loses: a power cut while a fault is latched would be forgotten;
//! - `$SERVICE_RESULT` exists only for the stop commands, needs a second
//!   program to hand its verdict to the next start, and is not there when
//!   the daemon runs by hand or under another supervisor.
//!
//! One rule covers every way a run can end (crash, SIGKILL, watchdog
//! abort, OOM kill, power loss, error exit): the file is written at start
//! saying "running", and only an orderly stop marks it `stopped`; anything
//! else found at the next start is an unclean end. The faults latched at
//! any moment are written too, so a stop while faulted is seen as such.
//! Each write is atomic (a temporary file, fsync, rename, fsync of the
//! directory): a power cut leaves the old content or the new, never half.
//! The file is keyed by the configuration's absolute path, symbolic
//! links not resolved (two
//! configurations of the same name in other directories keep apart), and
//! the `config` it records is compared at start: a file written by a run
//! of another configuration is an unknown history ([`Previous::Foreign`]).
//! Reading the previous run ([`StateFile::open`]) and marking this one
//! running ([`StateFile::begin`]) are two steps, so that the previous
//! record is logged before anything can overwrite it.
//!
//! The run's lock ([`RunLock`], an `flock` on the configuration file
//! itself and an abstract socket named by its path, held for the run,
//! with or without a state directory) keeps a second daemon with the same
//! configuration, a `--dry-run` beside the service say, off the bus; a
//! state directory adds one on `<key>.lock`, keyed like the state file.

use crate::config::daemon::StartPolicy;
use crate::safety::StartLatch;
use nix::fcntl::{Flock, FlockArg};
use serde::{Deserialize, Serialize};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What the file holds.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunState {
    /// The run's process id.
    pub pid: u32,
    /// When it started (RFC 3339, UTC).
    pub started: String,
    /// Its configuration file.
    pub config: PathBuf,
    /// Its telemetry file, if any.
    #[serde(default)]
    pub telemetry: Option<PathBuf>,
    /// The faults latched now, one sentence each (joint, reason, cycle,
    /// time); empty when every joint is healthy.
    #[serde(default)]
    pub faults: Vec<String>,
    /// When it stopped cleanly (RFC 3339); absent while it runs, and so
    /// after any unclean end.
    #[serde(default)]
    pub stopped: Option<String>,
}

/// How the previous run ended, as its state file tells.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Previous {
    /// No file: the first run with this state directory.
    None,
    /// Stopped cleanly with every joint healthy.
    Clean(RunState),
    /// Stopped cleanly with faults latched.
    FaultAtStop(RunState),
    /// Never marked stopped: crash, kill, watchdog abort, power loss.
    Unclean(RunState),
    /// A file that cannot be read or parsed (counted as unclean).
    Unreadable(String),
    /// A file written by a run of another configuration: how this
    /// configuration's previous run ended is not known.
    Foreign(RunState),
}

impl Previous {
    /// Reads the state file at `path`, written by a run of `config`
    /// (absolute) if it is this configuration's.
    fn read(path: &Path, config: &Path) -> Previous {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Previous::None,
            Err(e) => return Previous::Unreadable(format!("{}: {e}", path.display())),
        };
        match toml::from_str::<RunState>(&text) {
            Err(e) => Previous::Unreadable(format!("{}: {e}", path.display())),
            Ok(s) if s.config != config => Previous::Foreign(s),
            Ok(s) if s.stopped.is_none() => Previous::Unclean(s),
            Ok(s) if !s.faults.is_empty() => Previous::FaultAtStop(s),
            Ok(s) => Previous::Clean(s),
        }
    }

    /// A sentence for the log about what the previous run left behind
    /// (its telemetry now in `kept`, if this start moved it there);
    /// `None` after a clean stop or with no previous run.
    pub fn report(&self, kept: Option<&Path>) -> Option<String> {
        let about = |s: &RunState, how: &str| {
            let mut text = format!(
                "the previous run (pid {}, started {}, {}) {how}",
                s.pid,
                s.started,
                s.config.display()
            );
            if !s.faults.is_empty() {
                text += &format!("; latched then: {}", s.faults.join("; "));
            }
            if let Some(t) = kept.or(s.telemetry.as_deref()) {
                text += &format!("; its telemetry: {}", t.display());
            }
            text
        };
        match self {
            Previous::None | Previous::Clean(_) => None,
            Previous::FaultAtStop(s) => Some(about(
                s,
                &format!(
                    "stopped at {} with a fault latched",
                    s.stopped.as_deref().unwrap_or("?")
                ),
            )),
            Previous::Unclean(s) => Some(about(s, "did not stop cleanly")),
            Previous::Unreadable(why) => Some(format!(
                "the previous run's state file cannot be read ({why}): taken as an unclean end"
            )),
            Previous::Foreign(s) => Some(about(
                s,
                "wrote this state file for another configuration: how this one's previous run ended is not known",
            )),
        }
    }

    /// Its telemetry file, if it had one.
    pub fn telemetry(&self) -> Option<&Path> {
        match self {
            Previous::Clean(s) | Previous::FaultAtStop(s) | Previous::Unclean(s) => {
                s.telemetry.as_deref()
            }
            Previous::None | Previous::Unreadable(_) | Previous::Foreign(_) => None,
        }
    }
}

/// Whether the joints come up latched, and why: the start policy applied
/// to the previous run (`None`: no state directory to tell).
pub fn start_latch(policy: StartPolicy, previous: Option<&Previous>) -> Option<StartLatch> {
    match (policy, previous) {
        (StartPolicy::Enabled, _) => None,
        (StartPolicy::AlwaysReset, _) => Some(StartLatch::Policy),
        (StartPolicy::OnReset, None | Some(Previous::Foreign(_))) => Some(StartLatch::Unknown),
        (StartPolicy::OnReset, Some(Previous::None | Previous::Clean(_))) => None,
        (StartPolicy::OnReset, Some(Previous::FaultAtStop(_))) => Some(StartLatch::FaultAtStop),
        (StartPolicy::OnReset, Some(Previous::Unclean(_) | Previous::Unreadable(_))) => {
            Some(StartLatch::UncleanEnd)
        }
    }
}

/// The run's lock: an exclusive `flock` on the configuration file, and an
/// abstract Unix socket named by the configuration's absolute path, both
/// held while the run lasts (the kernel lets go when the process ends,
/// however it ends). Taken before anything is sent, with or without a
/// state directory. The name holds where the `flock` does not: an editor
/// that saves by renaming a new file over the old gives the path a new
/// inode, and a run of the edited file (a dry run by hand beside the
/// service, which has no `$STATE_DIRECTORY`) would lock that one.
#[derive(Debug)]
pub struct RunLock {
    _lock: Flock<File>,
    _name: std::os::unix::net::UnixDatagram,
}

impl RunLock {
    /// Locks the configuration file `config`; refused (`WouldBlock`,
    /// naming the file) while another run holds it.
    pub fn take(config: &Path) -> std::io::Result<RunLock> {
        use std::os::linux::net::SocketAddrExt;
        use std::os::unix::ffi::OsStrExt;
        let lock = lock(File::open(config)?, config)?;
        // FNV-1a of the path: a name that fits any path into the socket
        // address, the same for every build.
        let hash = absolute(config)
            .as_os_str()
            .as_bytes()
            .iter()
            .fold(0xcbf2_9ce4_8422_2325_u64, |h, &b| {
                (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
            });
        let name =
            std::os::unix::net::SocketAddr::from_abstract_name(format!("tbacd/{hash:016x}"))?;
        let name = std::os::unix::net::UnixDatagram::bind_addr(&name).map_err(|e| {
            if e.kind() == std::io::ErrorKind::AddrInUse {
                held(config)
            } else {
                e
            }
        })?;
        Ok(RunLock {
            _lock: lock,
            _name: name,
        })
    }
}

/// The refusal while another run holds the lock of `path`.
fn held(path: &Path) -> std::io::Error {
    std::io::Error::new(
        std::io::ErrorKind::WouldBlock,
        format!(
            "{} is locked: another tbacd runs with this configuration",
            path.display()
        ),
    )
}

/// `file` locked exclusively, without waiting: `WouldBlock` naming `path`
/// while another run holds it.
fn lock(file: File, path: &Path) -> std::io::Result<Flock<File>> {
    Flock::lock(file, FlockArg::LockExclusiveNonblock).map_err(|(_, e)| {
        if e == nix::errno::Errno::EWOULDBLOCK {
            held(path)
        } else {
            e.into()
        }
    })
}

/// The configuration's absolute path, symbolic links not resolved (as
/// given if it cannot be made absolute): the name the unit gives it is the
/// daemon's, whatever file a link points at (a deployment that switches
/// the link to a new release is the same daemon, with the same history).
pub fn absolute(config: &Path) -> PathBuf {
    std::path::absolute(config).unwrap_or_else(|_| config.to_owned())
}

/// A file name for the absolute `config`: its path with `/` as `-` and
/// every byte but ASCII letters, digits, `.` and `_` as `%XX` (so two
/// paths never share a name): `/etc/tbac/left/tbacd.toml` is
/// `etc-tbac-left-tbacd.toml`.
fn key(config: &Path) -> String {
    use std::os::unix::ffi::OsStrExt;
    let mut key = String::new();
    let bytes = config.as_os_str().as_bytes();
    for &b in bytes.strip_prefix(b"/").unwrap_or(bytes) {
        match b {
            b'/' => key.push('-'),
            b'.' | b'_' => key.push(char::from(b)),
            b if b.is_ascii_alphanumeric() => key.push(char::from(b)),
            b => key += &format!("%{b:02X}"),
        }
    }
    key
}

/// This run's state file, kept up to date.
#[derive(Debug)]
pub struct StateFile {
    path: PathBuf,
    state: RunState,
    /// Held while the run lasts; the kernel lets go when the process ends,
    /// however it ends.
    _lock: Flock<File>,
}

impl StateFile {
    /// The file for configuration `config` in `dir`: `<dir>/<key>.state`,
    /// the key made of the configuration's absolute path, so that daemons
    /// sharing a directory (one per interface, `tbacd@.service`, or one
    /// configuration name in several directories) keep apart. Reads how
    /// the previous run ended (from `<stem>.state` as earlier versions
    /// named it, when there is no keyed file); writes nothing until
    /// [`StateFile::begin`].
    pub fn open(dir: &Path, config: &Path) -> std::io::Result<(StateFile, Previous)> {
        std::fs::create_dir_all(dir)?;
        let config = absolute(config);
        let key = key(&config);
        let path = dir.join(format!("{key}.state"));
        let lock_path = dir.join(format!("{key}.lock"));
        let lock_file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)?;
        let lock = lock(lock_file, &lock_path)?;
        let mut previous = Previous::read(&path, &config);
        if previous == Previous::None {
            let stem = config
                .file_stem()
                .map_or_else(|| "tbacd".into(), |s| s.to_string_lossy());
            previous = Previous::read(&dir.join(format!("{stem}.state")), &config);
        }
        let file = StateFile {
            _lock: lock,
            path,
            state: RunState {
                pid: std::process::id(),
                config,
                ..RunState::default()
            },
        };
        Ok((file, previous))
    }

    /// Marks this run running, started at `now`: from here on the file is
    /// this run's (call it once the previous record has been reported).
    pub fn begin(&mut self, now: &str) -> std::io::Result<()> {
        now.clone_into(&mut self.state.started);
        self.write()
    }

    /// Where it is.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Records this run's telemetry file.
    pub fn set_telemetry(&mut self, telemetry: Option<PathBuf>) -> std::io::Result<()> {
        self.state.telemetry = telemetry;
        self.write()
    }

    /// Records the faults latched now (empty: all healthy).
    pub fn set_faults(&mut self, faults: Vec<String>) -> std::io::Result<()> {
        if faults == self.state.faults {
            return Ok(());
        }
        self.state.faults = faults;
        self.write()
    }

    /// Marks the run stopped cleanly at `now`.
    pub fn stopped(&mut self, now: &str) -> std::io::Result<()> {
        self.state.stopped = Some(now.to_owned());
        self.write()
    }

    fn write(&self) -> std::io::Result<()> {
        let text = toml::to_string(&self.state).map_err(std::io::Error::other)?;
        let tmp = self.path.with_extension("state.tmp");
        let mut f = File::create(&tmp)?;
        f.write_all(b"# tbacd's run state: how this run is doing, read by the next start.\n")?;
        f.write_all(text.as_bytes())?;
        f.sync_all()?;
        std::fs::rename(&tmp, &self.path)?;
        if let Some(dir) = self.path.parent() {
            File::open(dir)?.sync_all()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`StateFile::open`] then [`StateFile::begin`] at `now`.
    fn start(dir: &Path, config: &Path, now: &str) -> std::io::Result<(StateFile, Previous)> {
        let (mut file, previous) = StateFile::open(dir, config)?;
        file.begin(now)?;
        Ok((file, previous))
    }

    #[test]
    fn each_ending_is_read_back_and_decided() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = Path::new("/etc/tbac/arm.toml");
        let (f, prev) = start(dir.path(), cfg, "t0").unwrap();
        assert_eq!(prev, Previous::None);
        assert_eq!(f.path(), dir.path().join("etc-tbac-arm.toml.state"));
        // While it runs, a second daemon with this configuration is refused.
        let held = start(dir.path(), cfg, "t0").unwrap_err();
        assert!(held.to_string().contains("another tbacd"), "{held}");
        assert_eq!(held.kind(), std::io::ErrorKind::WouldBlock);
        drop(f);
        assert_eq!(start_latch(StartPolicy::OnReset, Some(&prev)), None);

        // Killed while running: unclean.
        let (mut g, prev) = start(dir.path(), cfg, "t1").unwrap();
        assert!(
            matches!(&prev, Previous::Unclean(s) if s.started == "t0"),
            "{prev:?}"
        );
        assert!(prev.report(None).unwrap().contains("did not stop cleanly"));
        assert_eq!(
            start_latch(StartPolicy::OnReset, Some(&prev)),
            Some(StartLatch::UncleanEnd)
        );
        assert_eq!(start_latch(StartPolicy::Enabled, Some(&prev)), None);

        // Stopped while faulted.
        g.set_telemetry(Some("/var/log/tbac/t.csv".into())).unwrap();
        g.set_faults(vec!["joint: bad".into()]).unwrap();
        g.stopped("t2").unwrap();
        drop(g);
        let (mut h, prev) = start(dir.path(), cfg, "t3").unwrap();
        assert!(matches!(prev, Previous::FaultAtStop(_)), "{prev:?}");
        let moved = prev.report(Some(Path::new("/k/t.2026.csv"))).unwrap();
        assert!(moved.contains("its telemetry: /k/t.2026.csv"), "{moved}");
        let report = prev.report(None).unwrap();
        assert!(
            report.contains("joint: bad") && report.contains("t.csv"),
            "{report}"
        );
        assert_eq!(prev.telemetry(), Some(Path::new("/var/log/tbac/t.csv")));
        assert_eq!(
            start_latch(StartPolicy::OnReset, Some(&prev)),
            Some(StartLatch::FaultAtStop)
        );

        // Stopped healthy: clean; only always_reset latches.
        h.stopped("t4").unwrap();
        drop(h);
        let (_, prev) = start(dir.path(), cfg, "t5").unwrap();
        assert!(matches!(prev, Previous::Clean(_)), "{prev:?}");
        assert_eq!(prev.report(None), None);
        assert_eq!(start_latch(StartPolicy::OnReset, Some(&prev)), None);
        assert_eq!(
            start_latch(StartPolicy::AlwaysReset, Some(&prev)),
            Some(StartLatch::Policy)
        );
        // Another configuration in the same directory is another file.
        let (_, other) = start(dir.path(), Path::new("can1.toml"), "t6").unwrap();
        assert_eq!(other, Previous::None);
    }

    #[test]
    fn an_unreadable_file_or_no_directory_latches() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = Path::new("/etc/tbac/x.toml");
        std::fs::write(
            dir.path().join(format!("{}.state", key(cfg))),
            "pid = \"half a wr",
        )
        .unwrap();
        let (_, prev) = start(dir.path(), cfg, "t").unwrap();
        assert!(matches!(prev, Previous::Unreadable(_)), "{prev:?}");
        assert_eq!(
            start_latch(StartPolicy::OnReset, Some(&prev)),
            Some(StartLatch::UncleanEnd)
        );
        assert_eq!(
            start_latch(StartPolicy::OnReset, None),
            Some(StartLatch::Unknown)
        );
    }
}

#[cfg(test)]
mod keyed {
    use super::*;

    /// Two configurations of one name in two directories, one state
    /// directory (every unit's `StateDirectory=tbac`): each has its own
    /// file and lock, and a file that records another configuration is an
    /// unknown history, as no file at all would be under `on_reset`.
    #[test]
    fn two_configurations_of_one_name_keep_apart_and_a_foreign_record_latches() {
        let dir = tempfile::tempdir().unwrap();
        let state = dir.path().join("state");
        let (left, right) = (dir.path().join("left"), dir.path().join("right"));
        for d in [&left, &right] {
            std::fs::create_dir_all(d).unwrap();
            std::fs::write(d.join("tbacd.toml"), "").unwrap();
        }
        let (left, right) = (left.join("tbacd.toml"), right.join("tbacd.toml"));
        // Left is killed while running (never marked stopped).
        let (mut l, _) = StateFile::open(&state, &left).unwrap();
        l.begin("t0").unwrap();
        // Right runs beside it (its own lock) and stops cleanly.
        let (mut r, prev) = StateFile::open(&state, &right).unwrap();
        assert_eq!(prev, Previous::None);
        assert_ne!(r.path(), l.path());
        r.begin("t1").unwrap();
        r.stopped("t2").unwrap();
        drop((l, r));
        // Left's restart finds its own crash, not right's clean stop.
        let (_, prev) = StateFile::open(&state, &left).unwrap();
        assert!(
            matches!(&prev, Previous::Unclean(s) if s.config == absolute(&left)),
            "{prev:?}"
        );
        assert_eq!(
            start_latch(StartPolicy::OnReset, Some(&prev)),
            Some(StartLatch::UncleanEnd)
        );
        // A record of right's where left's should be: unknown.
        let (l, _) = StateFile::open(&state, &left).unwrap();
        let (r, _) = StateFile::open(&state, &right).unwrap();
        let (lp, rp) = (l.path().to_owned(), r.path().to_owned());
        drop((l, r));
        std::fs::copy(&rp, &lp).unwrap();
        let (_, prev) = StateFile::open(&state, &left).unwrap();
        assert!(matches!(prev, Previous::Foreign(_)), "{prev:?}");
        assert!(prev.report(None).unwrap().contains("another configuration"));
        assert_eq!(
            start_latch(StartPolicy::OnReset, Some(&prev)),
            Some(StartLatch::Unknown)
        );
    }

    /// Review: the configuration the unit names is a symbolic link (NixOS's
    /// /etc, a deployment that switches releases) and is pointed at a new
    /// file after a crash: the restart is the same daemon, and finds its
    /// crash, not "no history" (under `on_reset`: enabled).
    #[test]
    fn a_configuration_link_pointed_elsewhere_keeps_its_history() {
        let dir = tempfile::tempdir().unwrap();
        let state = dir.path().join("state");
        let (v1, v2) = (dir.path().join("v1.toml"), dir.path().join("v2.toml"));
        for v in [&v1, &v2] {
            std::fs::write(v, "").unwrap();
        }
        let link = dir.path().join("tbacd.toml");
        std::os::unix::fs::symlink(&v1, &link).unwrap();
        let (mut f, _) = StateFile::open(&state, &link).unwrap();
        f.begin("t0").unwrap();
        drop(f);
        std::fs::remove_file(&link).unwrap();
        std::os::unix::fs::symlink(&v2, &link).unwrap();
        let (_, prev) = StateFile::open(&state, &link).unwrap();
        assert!(matches!(prev, Previous::Unclean(_)), "{prev:?}");
        assert_eq!(
            start_latch(StartPolicy::OnReset, Some(&prev)),
            Some(StartLatch::UncleanEnd)
        );
    }

    /// Nothing is written before `begin`: the previous record is there to
    /// be read and logged until then.
    #[test]
    fn opening_writes_nothing_before_begin() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("a.toml");
        std::fs::write(&cfg, "").unwrap();
        let (mut f, _) = StateFile::open(dir.path(), &cfg).unwrap();
        f.begin("t0").unwrap();
        f.set_faults(vec!["a: bad".into()]).unwrap();
        let before = std::fs::read_to_string(f.path()).unwrap();
        drop(f);
        let (f, prev) = StateFile::open(dir.path(), &cfg).unwrap();
        assert!(matches!(prev, Previous::Unclean(_)), "{prev:?}");
        assert_eq!(std::fs::read_to_string(f.path()).unwrap(), before);
    }

    /// The configuration file's lock, held by one run, refuses a second,
    /// without any state directory.
    #[test]
    fn the_run_lock_needs_no_state_directory() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("a.toml");
        std::fs::write(&cfg, "").unwrap();
        let held = RunLock::take(&cfg).unwrap();
        let second = RunLock::take(&cfg).unwrap_err();
        assert_eq!(second.kind(), std::io::ErrorKind::WouldBlock);
        assert!(second.to_string().contains("a.toml"), "{second}");
        drop(held);
        assert!(RunLock::take(&cfg).is_ok());
    }

    /// Review: an editor that saves by writing a new file and renaming it
    /// over the old (a new inode), then a dry run by hand of the edited
    /// file beside the service, without a state directory (no
    /// `$STATE_DIRECTORY` by hand): still refused.
    #[test]
    fn the_run_lock_holds_when_an_editor_replaces_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("a.toml");
        std::fs::write(&cfg, "").unwrap();
        let held = RunLock::take(&cfg).unwrap();
        let new = dir.path().join("a.toml~");
        std::fs::write(&new, "# edited").unwrap();
        std::fs::rename(&new, &cfg).unwrap();
        let second = RunLock::take(&cfg).unwrap_err();
        assert_eq!(second.kind(), std::io::ErrorKind::WouldBlock);
        assert!(second.to_string().contains("a.toml"), "{second}");
        drop(held);
        assert!(RunLock::take(&cfg).is_ok());
    }
}
