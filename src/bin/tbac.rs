//! `tbac`: offline tools for the torque-bounded admittance controller.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    version,
    about = "Offline tools for the torque-bounded admittance controller"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the controller over a CSV trace on stdin (header `qs,f,fd`) and
    /// write `tau,qx,ux,a` on stdout, one row per input row.
    Step {
        /// A TOML file with a [controller] table.
        #[arg(long)]
        config: PathBuf,
        /// Override controller.variant (cO, cP, cPA, cPB, cPBC, cPABC).
        #[arg(long)]
        variant: Option<String>,
    },
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Step { config, variant } => {
            let gains = tbac::config::load_controller(&config, variant.as_deref())?;
            tbac::tools::step::run(&gains, std::io::stdin().lock(), std::io::stdout().lock())?;
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // The errors say what and where; a backtrace would only bury it.
            eprintln!("tbac: {e:#}");
            ExitCode::FAILURE
        }
    }
}
