//! Each joint's scenario for the tools that run or draw several joints
//! (`tbac demo`, `tbac plot`): `--scenario FILE` for every joint, or
//! `--scenario NAME=FILE` once per joint, read and validated (a shipped
//! scenario from its built-in copy where it is not there, so that the
//! tools run from any directory).

use crate::config::{ConfigError, load_scenario_or_example, warn_of};
use crate::sim::Scenario;

/// Why the joints' scenarios could not be had.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The `--scenario` arguments do not give each joint one file; the
    /// message names the argument and the joints there are.
    #[error("{0}")]
    Args(String),
    /// A scenario file cannot be read or is invalid.
    #[error(transparent)]
    Load(#[from] ConfigError),
}

/// The scenario of each of the joints `names`, in their order, as the
/// `--scenario` arguments `args` say (see
/// [`crate::sim::scenario::per_joint`]).
pub fn scenarios(names: &[&str], args: &[String]) -> Result<Vec<Scenario>, ScenarioError> {
    let paths = crate::sim::scenario::per_joint(names, args).map_err(ScenarioError::Args)?;
    Ok(paths
        .iter()
        .map(|p| {
            let s = load_scenario_or_example(p)?;
            warn_of(p, &s);
            Ok::<_, ConfigError>(s)
        })
        .collect::<Result<_, _>>()?)
}
