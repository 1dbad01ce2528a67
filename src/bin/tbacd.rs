//! `tbacd`: the torque-bounded admittance control daemon. This file only
//! reads the arguments; the process is [`tbac::service`].

use clap::{CommandFactory, Parser};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "tbacd",
    version,
    about = "Torque-bounded admittance control daemon"
)]
struct Cli {
    /// Check a configuration file and print it, validated, with units.
    /// Exit status: 0 valid, 1 invalid, 2 unreadable or not TOML.
    #[arg(long, value_name = "FILE", conflicts_with = "config")]
    check_config: Option<PathBuf>,
    /// Run with this configuration.
    #[arg(
        long,
        value_name = "FILE",
        required_unless_present_any = ["check_config", "manual"]
    )]
    config: Option<PathBuf>,
    /// Read the bus and compute, but send no torque command.
    #[arg(long)]
    dry_run: bool,
    /// Write the man page and the bash, zsh and fish completions into DIR.
    #[arg(long, value_name = "DIR", hide = true, exclusive = true)]
    manual: Option<PathBuf>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(dir) = cli.manual {
        return match tbac::tools::manual::write_all(Cli::command(), "8", &dir) {
            Ok(_) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("tbacd: {e}");
                ExitCode::FAILURE
            }
        };
    }
    if let Some(path) = cli.check_config {
        return ExitCode::from(tbac::service::check_config(&path, std::io::stdout().lock()));
    }
    let Some(path) = cli.config else {
        return ExitCode::from(2);
    };
    match tbac::service::main(&path, cli.dry_run) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            let e = anyhow::Error::from(e);
            eprintln!("tbacd: {e:#}");
            ExitCode::FAILURE
        }
    }
}
