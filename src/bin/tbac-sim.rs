//! `tbac-sim`: the simulated servo drive and force sensor as a process on a
//! SocketCAN interface, for hardware-in-the-loop tests of `tbacd`; the
//! process itself is [`tbac::tools::simulator`].

use clap::{CommandFactory, Parser};
use std::path::PathBuf;
use std::process::ExitCode;
use tbac::tools::simulator::{self, Mode, Options, Profile};

#[derive(Parser)]
#[command(
    name = "tbac-sim",
    version,
    about = "Simulated servo and force sensor on SocketCAN"
)]
struct Cli {
    /// The daemon's configuration (frame layout, period).
    #[arg(long, required_unless_present = "manual")]
    config: Option<PathBuf>,
    /// The scenario to simulate (plant, drive, sensor faults): one for
    /// every joint, or NAME=FILE once per joint of a configuration with
    /// several.
    #[arg(long, required_unless_present = "manual")]
    scenario: Vec<String>,
    /// The interface.
    #[arg(long, default_value = "vcan0")]
    iface: String,
    /// How time advances.
    #[arg(long, value_enum, default_value_t = Mode::Lockstep)]
    mode: Mode,
    /// The drive to be; the daemon's configuration says which (its
    /// `[drive] profile`), and a different one here is an error.
    #[arg(long, value_enum)]
    profile: Option<Profile>,
    /// Write the true plant state and the drive's view after each period
    /// here.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Give up after this long without a torque command (a CiA 402
    /// drive: without any frame) [s].
    #[arg(long, default_value_t = 5.0)]
    timeout_s: f64,
    /// Write the man page and the bash, zsh and fish completions into DIR.
    #[arg(long, value_name = "DIR", hide = true, exclusive = true)]
    manual: Option<PathBuf>,
}

fn main() -> ExitCode {
    tbac::config::tool_log();
    let cli = Cli::parse();
    if let Some(dir) = cli.manual {
        return match tbac::tools::manual::write_all(Cli::command(), "1", &dir) {
            Ok(_) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("tbac-sim: {e}");
                ExitCode::FAILURE
            }
        };
    }
    let Some(config) = cli.config else {
        return ExitCode::from(2);
    };
    let options = Options {
        config,
        scenarios: cli.scenario,
        iface: cli.iface,
        mode: cli.mode,
        profile: cli.profile,
        csv: cli.csv,
        timeout_s: cli.timeout_s,
    };
    match simulator::run(&options) {
        Ok(n) => {
            eprintln!("tbac-sim: {n} periods simulated");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("tbac-sim: {e}");
            ExitCode::FAILURE
        }
    }
}
