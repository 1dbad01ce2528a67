//! `tbac sim` and `tbac compare`: closed-loop runs of the simulator, as CSV,
//! a metrics table and plots in the layout of the paper's figures.

use crate::config::{ConfigError, load_controller, load_scenario, warn_of};
use crate::control::{GainParams, Gains, UnknownVariant, Variant};
use crate::sim::metrics::{Metrics, metrics};
use crate::sim::{Sample, Scenario, SimError, simulate};
use crate::tools::plot::{self, Column, Format, PlotError, Row, Scales};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The CSV columns: the fixed first six, then the rest of a sample.
pub const CSV_HEADER: [&str; 14] = [
    "t",
    "qs",
    "qx",
    "tau",
    "f",
    "fd",
    "tau_star",
    "saturated",
    "ux",
    "q_link",
    "v_link",
    "q_motor",
    "tau_applied",
    "f_contact",
];

/// Why a run could not be made or written.
#[derive(Debug, thiserror::Error)]
pub enum SimToolError {
    /// The controller's configuration or the scenario cannot be read or
    /// is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A variant name given with a flag is not one.
    #[error("{flag}: {error}")]
    Variant {
        /// `--variant` or `--variants`.
        flag: &'static str,
        /// The name and the valid ones.
        error: UnknownVariant,
    },
    /// The plot.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// The CSV file cannot be created.
    #[error("cannot create {}: {error}", path.display())]
    Create {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// The simulation stopped.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// Writing the CSV failed.
    #[error("cannot write the CSV: {0}")]
    Csv(#[from] csv::Error),
    /// Writing the table failed.
    #[error("cannot write: {0}")]
    Io(#[from] std::io::Error),
}

/// Writes `run` as CSV with [`CSV_HEADER`], numbers in shortest round-trip
/// form, `saturated` as 0 or 1.
pub fn write_csv(run: &[Sample], out: impl Write) -> Result<(), SimToolError> {
    let mut w = csv::Writer::from_writer(out);
    w.write_record(CSV_HEADER)?;
    for s in run {
        w.serialize((
            s.t,
            s.measured.q_s,
            s.q_x,
            s.tau,
            s.measured.f,
            s.measured.f_d,
            s.tau_star,
            u8::from(s.saturated),
            s.u_x,
            s.truth.q_link,
            s.truth.v_link,
            s.truth.q_motor,
            s.truth.tau_applied,
            s.truth.f_contact,
        ))?;
    }
    w.flush()?;
    Ok(())
}

/// One controller to run: a variant, or one of the paper's "o" members
/// (cOo, cPo, cPBo, cPABCo: the variant with M = `inertia_ff` = 0).
#[derive(Clone, Debug, PartialEq)]
pub struct Member {
    /// The name as the paper writes it.
    pub label: String,
    /// Its gains.
    pub gains: Gains,
}

/// The members named in `names` (any case), each with the parameters of
/// `base`; a trailing `o` sets M = 0 as in the paper.
pub fn members(base: &Gains, names: &[String]) -> Result<Vec<Member>, UnknownVariant> {
    names
        .iter()
        .map(|name| {
            if let Ok(v) = name.parse::<Variant>() {
                return Ok(Member {
                    label: v.name().to_owned(),
                    gains: base.with_variant(v),
                });
            }
            let unknown = || UnknownVariant {
                given: name.clone(),
            };
            let stem = name
                .strip_suffix('o')
                .or_else(|| name.strip_suffix('O'))
                .ok_or_else(unknown)?;
            let v = stem.parse::<Variant>().map_err(|_| unknown())?;
            let params = GainParams {
                inertia_ff: 0.0,
                ..*base.params()
            };
            // M = 0 breaks no rule that the base parameters passed.
            let gains = Gains::new(v, params).map_err(|_| unknown())?;
            Ok(Member {
                label: format!("{}o", v.name()),
                gains,
            })
        })
        .collect()
}

/// The gains of `config` (joint `joint` of several), as `variant` names
/// them if given (any of [`members`]' names, the paper's "o" ones too);
/// a bad name is blamed on `--variant`.
pub fn gains(
    config: &Path,
    variant: Option<&str>,
    joint: Option<&str>,
) -> Result<Gains, SimToolError> {
    let base = load_controller(config, None, joint)?;
    let Some(name) = variant else {
        return Ok(base);
    };
    let mut m = members(&base, &[name.to_owned()]).map_err(|error| SimToolError::Variant {
        flag: "--variant",
        error,
    })?;
    Ok(m.remove(0).gains)
}

/// A finished run, labelled.
pub type Run = (String, Vec<Sample>);

/// Runs every member on `scenario`.
pub fn run_members(members: &[Member], scenario: &Scenario) -> Result<Vec<Run>, SimError> {
    members
        .iter()
        .map(|m| Ok((m.label.clone(), simulate(&m.gains, scenario)?)))
        .collect()
}

/// Writes the metrics of each run as an aligned table.
pub fn write_table(
    runs: &[Run],
    scenario: &Scenario,
    mut out: impl Write,
) -> Result<(), SimToolError> {
    let all: Vec<(&str, Metrics)> = runs
        .iter()
        .map(|(label, r)| (label.as_str(), metrics(r, scenario)))
        .collect();
    let mut header = format!(
        "{:<7} {:>12} {:>10} {:>8} {:>18} {:>8} {:>7}",
        "variant", "peak|qx-qs|", "peak|tau|", "settle", "final f", "f rms", "losses"
    );
    let mut units = format!(
        "{:<7} {:>12} {:>10} {:>8} {:>18} {:>8} {:>7}",
        "", "[rad]", "[Nm]", "[s]", "[Nm]", "[Nm]", "contact"
    );
    if let Some((_, m)) = all.first() {
        for s in &m.snap_backs {
            let label = format!("snap {}", s.event);
            header.push_str(&format!(" {label:>19}"));
            units.push_str(&format!(" {:>19}", format!("[rad] @{}s", s.end_s)));
        }
    }
    writeln!(out, "{header}")?;
    writeln!(out, "{units}")?;
    for (label, m) in &all {
        let settle = m.settle.to_string();
        let (lo, hi) = m.final_force_nm;
        let mut line = format!(
            "{:<7} {:>12.5} {:>10.3} {:>8} {:>18} {:>8.4} {:>7}",
            label,
            m.peak_separation_rad,
            m.peak_torque_nm,
            settle,
            format!("[{lo:.3}, {hi:.3}]"),
            m.final_force_rms_nm,
            m.contact_losses
        );
        for s in &m.snap_backs {
            line.push_str(&format!(" {:>19.5}", s.distance_rad));
        }
        writeln!(out, "{line}")?;
    }
    writeln!(out)?;
    for legend in LEGEND {
        writeln!(out, "{legend}")?;
    }
    Ok(())
}

/// What the table's columns mean, printed under it.
const LEGEND: [&str; 5] = [
    "settle: time after the last event until q_s stays within 1 mrad of where it ends (moving: not by the end;",
    "        swinging: at rest, but the torque or the force has an RMS over 0.1 Nm in the last 0.5 s)",
    "final f: the measured force's range over the last 1 s; f rms: its RMS about its mean there (contact oscillation)",
    "losses: times the link left the surface after touching it (the plant's true contact, not the sensor): bounces",
    "snap E: how far the joint moved back within 2 s after event E ended (a push: against it; a hold: towards the proxy)",
];

/// What `tbac sim` and `tbac compare` are asked to run.
#[derive(Clone, Copy, Debug)]
pub struct Request<'a> {
    /// A file with a `[controller]` table, or the daemon's.
    pub config: &'a Path,
    /// On a file with several joints, the joint.
    pub joint: Option<&'a str>,
    /// The scenario.
    pub scenario: &'a Path,
    /// Where to draw the runs side by side, if anywhere.
    pub plot: Option<&'a Path>,
    /// The plot's axes.
    pub scales: Scales,
}

/// `tbac sim`: runs `variant` (the configuration's if `None`) and writes
/// the run as CSV to `csv` (and the plot). A bad plot name fails before
/// any work.
pub fn sim(req: &Request<'_>, variant: Option<&str>, csv: &Path) -> Result<(), SimToolError> {
    let names = variant.map(|v| [v.to_owned()]);
    let names = names.as_ref().map(|n| (&n[..], "--variant"));
    let (runs, _) = run_and_plot(req, names)?;
    let file = std::fs::File::create(csv).map_err(|error| SimToolError::Create {
        path: csv.to_owned(),
        error,
    })?;
    // One name, one run.
    let run = runs.first().map_or(&[][..], |(_, run)| run.as_slice());
    write_csv(run, std::io::BufWriter::new(file))
}

/// `tbac compare`: runs every member named in `variants` and writes their
/// metrics table to `out` (and the plot).
pub fn compare(
    req: &Request<'_>,
    variants: &[String],
    out: impl Write,
) -> Result<(), SimToolError> {
    let (runs, scenario) = run_and_plot(req, Some((variants, "--variants")))?;
    write_table(&runs, &scenario, out)
}

/// Runs the members named in `names` (the configuration's variant if
/// `None`) on the scenario and draws them side by side if asked.
fn run_and_plot(
    req: &Request<'_>,
    names: Option<(&[String], &'static str)>,
) -> Result<(Vec<Run>, Scenario), SimToolError> {
    if let Some(path) = req.plot {
        Format::of(path)?;
    }
    let gains = load_controller(req.config, None, req.joint)?;
    let scenario = load_scenario(req.scenario)?;
    warn_of(req.scenario, &scenario);
    let own = [gains.variant().name().to_owned()];
    let (names, flag) = names.unwrap_or((&own, "controller.variant"));
    let members = members(&gains, names).map_err(|error| SimToolError::Variant { flag, error })?;
    let runs = run_members(&members, &scenario)?;
    if let Some(path) = req.plot {
        let columns: Vec<Column<'_>> = runs
            .iter()
            .map(|(label, run)| Column {
                label: label.clone(),
                rows: run.iter().map(Row::from).collect(),
                bounds: gains.torque_bounds(),
                scenario: &scenario,
            })
            .collect();
        plot::plot(path, &columns, req.scales)?;
    }
    Ok((runs, scenario))
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_csv_starts_with_the_shared_columns() {
        assert!(super::CSV_HEADER.starts_with(&crate::tools::plot::LEADING_COLUMNS));
        assert!(crate::daemon::telemetry::HEADER.starts_with(&crate::tools::plot::LEADING_COLUMNS));
    }
}
