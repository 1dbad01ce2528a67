//! `tbac plot`: run CSVs (`tbac sim`'s, the daemon's and the demo's
//! telemetry) drawn one column per file and joint, each with its joint's
//! bounds of 𝓕 and its joint's scenario.

use crate::config::{ConfigError, load_controller};
use crate::tools::joints::{self, ScenarioError};
use crate::tools::plot::{self, Column, Format, JointRows, PlotError, ReadError, Row, Scales};
use std::path::{Path, PathBuf};

/// Why the files could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    /// A CSV cannot be opened.
    #[error("cannot open {}: {error}", path.display())]
    Open {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// A CSV is not a run's.
    #[error("{}: {error}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What is wrong, and on which line.
        error: ReadError,
    },
    /// `--joint` names no joint of a telemetry file.
    #[error("{}: --joint {joint:?}: no rows of that joint; the file has {found}", path.display())]
    NoJoint {
        /// The file.
        path: PathBuf,
        /// The joint asked for.
        joint: String,
        /// The joints it has, quoted.
        found: String,
    },
    /// A joint's controller (its bounds of 𝓕) cannot be had from the
    /// configuration.
    #[error("{}: joint {joint:?}: {error}", path.display())]
    Bounds {
        /// The CSV whose joint it is.
        path: PathBuf,
        /// The joint.
        joint: String,
        /// Why (boxed: it is large, and rare).
        error: Box<ConfigError>,
    },
    /// The joints' scenarios.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// The plot.
    #[error(transparent)]
    Plot(#[from] PlotError),
}

/// What `tbac plot` is asked to draw.
#[derive(Clone, Copy, Debug)]
pub struct Request<'a> {
    /// The CSV files.
    pub files: &'a [PathBuf],
    /// The controllers' configuration (a `[controller]` table or
    /// `[[joint]]` entries), for each joint's 𝓕.
    pub config: &'a Path,
    /// `--scenario`: one file for every joint, or `NAME=FILE` per joint
    /// drawn.
    pub scenarios: &'a [String],
    /// Draw only this joint; a CSV without a `joint` column is taken to
    /// be this joint's.
    pub joint: Option<&'a str>,
    /// Where to draw (.svg or .png).
    pub out: &'a Path,
    /// The plot's axes.
    pub scales: Scales,
}

/// The name a joint goes by in a configuration with a single
/// `[controller]` (as the daemon names it).
const SINGLE_JOINT: &str = "joint";

/// A column to draw, before the scenarios are read.
struct Drawn {
    label: String,
    /// The joint's index in the names the scenarios are resolved for.
    joint: usize,
    rows: Vec<Row>,
    /// 𝓕 [Nm].
    bounds: (f64, f64),
}

/// `tbac plot`: reads every file, splits each by joint, and draws one
/// column per file and joint, labelled `file · joint` (the file's stem
/// alone for a CSV without a `joint` column). A bad plot name fails before
/// any work.
pub fn plot_files(req: &Request<'_>) -> Result<(), FigureError> {
    Format::of(req.out)?;
    let mut drawn: Vec<Drawn> = Vec::new();
    let mut names: Vec<String> = Vec::new();
    for path in req.files {
        let file = std::fs::File::open(path).map_err(|error| FigureError::Open {
            path: path.clone(),
            error,
        })?;
        let joints = plot::read_joints(std::io::BufReader::new(file)).map_err(|error| {
            FigureError::Read {
                path: path.clone(),
                error,
            }
        })?;
        let stem = path
            .file_stem()
            .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
        let found: Vec<String> = joints
            .iter()
            .filter_map(|j| j.joint.as_ref().map(|n| format!("{n:?}")))
            .collect();
        let before = drawn.len();
        for JointRows { joint, rows } in joints {
            if let (Some(want), Some(name)) = (req.joint, &joint)
                && want != name
            {
                continue;
            }
            // A CSV without a joint column is the joint --joint names.
            let name = joint.as_deref().or(req.joint);
            let bounds = load_controller(req.config, None, name)
                .map_err(|error| FigureError::Bounds {
                    path: path.clone(),
                    joint: name.unwrap_or(SINGLE_JOINT).to_owned(),
                    error: Box::new(error),
                })?
                .torque_bounds();
            let label = match &joint {
                Some(j) => format!("{stem} · {j}"),
                None => stem.clone(),
            };
            let name = name.unwrap_or(SINGLE_JOINT);
            let k = names.iter().position(|n| n == name).unwrap_or_else(|| {
                names.push(name.to_owned());
                names.len() - 1
            });
            drawn.push(Drawn {
                label,
                joint: k,
                rows,
                bounds,
            });
        }
        if let Some(want) = req.joint
            && drawn.len() == before
        {
            return Err(FigureError::NoJoint {
                path: path.clone(),
                joint: want.to_owned(),
                found: found.join(", "),
            });
        }
    }
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    let scenarios = joints::scenarios(&names, req.scenarios)?;
    let columns: Vec<Column<'_>> = drawn
        .into_iter()
        .map(|d| Column {
            label: d.label,
            rows: d.rows,
            bounds: d.bounds,
            scenario: &scenarios[d.joint],
        })
        .collect();
    Ok(plot::plot(req.out, &columns, req.scales)?)
}
