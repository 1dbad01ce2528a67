//! Each joint's scenario for the tools that run or draw several joints
//! (`tbac demo`, `tbac plot`): `--scenario FILE` for every joint, or
//! `--scenario NAME=FILE` once per joint, read and validated (a shipped
//! scenario from its built-in copy where it is not there, so that the
//! tools run from any directory).

use crate::config::{ConfigError, DaemonConfig, load_scenario_or_example, warn_of};
use crate::control::UnknownVariant;
use crate::sim::Scenario;
use std::path::{Path, PathBuf};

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

/// Why `--joint` or `--variant` cannot be taken.
#[derive(Debug, thiserror::Error)]
pub enum PickError {
    /// `--joint` names no joint of the configuration.
    #[error("{}: {message}", config.display())]
    Joint {
        /// The configuration file.
        config: PathBuf,
        /// Which joints there are.
        message: String,
    },
    /// `--variant` is not a variant.
    #[error("--variant: {0}")]
    Variant(#[from] UnknownVariant),
}

/// Takes `--joint` and `--variant` on `cfg`, read from `path`: every
/// joint's variant becomes `variant`, and the index of joint `joint` is
/// returned, if one is named.
pub fn pick(
    cfg: &mut DaemonConfig,
    path: &Path,
    joint: Option<&str>,
    variant: Option<&str>,
) -> Result<Option<usize>, PickError> {
    if let Some(v) = variant {
        let v = v.parse()?;
        for j in &mut cfg.joints {
            j.gains = j.gains.with_variant(v);
        }
    }
    let Some(name) = joint else {
        return Ok(None);
    };
    let chosen = cfg.joint(Some(name)).map_err(|message| PickError::Joint {
        config: path.to_owned(),
        message,
    })?;
    Ok(cfg.joints.iter().position(|j| j.name == chosen.name))
}
