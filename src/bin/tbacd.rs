//! `tbacd`: the torque-bounded admittance control daemon.
//!
//! This build checks configurations; the real-time loop itself is the
//! daemon issue's work and is not in it yet.

use clap::Parser;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use tbac::config::{ConfigError, load_daemon};

#[derive(Parser)]
#[command(version, about = "Torque-bounded admittance control daemon")]
struct Cli {
    /// Check a configuration file and print it, validated, with units.
    /// Exit status: 0 valid, 1 invalid, 2 unreadable or not TOML.
    #[arg(long, value_name = "FILE")]
    check_config: PathBuf,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match load_daemon(&cli.check_config) {
        Ok(config) => {
            // A closed stdout (`| head`) is not this program's failure.
            let mut out = std::io::stdout().lock();
            let _ = write!(out, "{config}")
                .and_then(|()| writeln!(out, "{}: valid", cli.check_config.display()));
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
