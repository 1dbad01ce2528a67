//! `tbac-sim`: the simulated servo drive and force sensor as a process on a
//! SocketCAN interface, speaking the daemon's frame layout, for
//! hardware-in-the-loop tests of `tbacd`.

use anyhow::Context;
use clap::Parser;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;
use tbac::bus::SocketCan;
use tbac::config::{load_daemon, load_scenario};
use tbac::sim::servo::Servo;

#[derive(Parser)]
#[command(version, about = "Simulated servo and force sensor on SocketCAN")]
struct Cli {
    /// The daemon's configuration (frame layout, period).
    #[arg(long)]
    config: PathBuf,
    /// The scenario to simulate.
    #[arg(long)]
    scenario: PathBuf,
    /// The interface.
    #[arg(long, default_value = "vcan0")]
    iface: String,
    /// Write the true plant state after each command here.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Give up after this long without a torque command [s].
    #[arg(long, default_value_t = 5.0)]
    timeout_s: f64,
}

fn run(cli: &Cli) -> anyhow::Result<u64> {
    let cfg = load_daemon(&cli.config)?;
    let scenario = load_scenario(&cli.scenario)?;
    let joint = &cfg.joints[0];
    let mut servo = Servo::new(&scenario, cfg.period_s, joint.layouts)?;
    let mut bus = SocketCan::open(&cli.iface, cfg.fd, &[joint.layouts.torque.msg.id])
        .with_context(|| format!("cannot open {}", cli.iface))?;
    let mut out = match &cli.csv {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?,
        )),
        None => None,
    };
    if let Some(o) = &mut out {
        writeln!(o, "t,torque,q_link,v_link,q_motor,tau_applied,f_contact")?;
    }
    let n = servo.serve_lockstep(
        &mut bus,
        Duration::from_secs_f64(cli.timeout_s),
        |cmd, world| {
            if let Some(o) = &mut out {
                let t = world.truth();
                let _ = writeln!(
                    o,
                    "{},{},{},{},{},{},{}",
                    world.time_s(),
                    cmd.torque_nm,
                    t.q_link,
                    t.v_link,
                    t.q_motor,
                    t.tau_applied,
                    t.f_contact
                );
            }
        },
    )?;
    if let Some(o) = &mut out {
        o.flush()?;
    }
    Ok(n)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(n) => {
            eprintln!("tbac-sim: {n} periods simulated");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("tbac-sim: {e:#}");
            ExitCode::FAILURE
        }
    }
}
