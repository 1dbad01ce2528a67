//! What the benchmarks share: reading criterion's saved estimates, so that
//! each can print its figures as ratios measured in the same run.

use std::path::{Path, PathBuf};

/// Mean time of one iteration of `group/name` in this run [ns], from
/// criterion's `estimates.json`; `None` when it did not run (`--test`, a
/// filter).
pub fn mean_ns(group: &str, name: &str) -> Option<f64> {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("target"));
    let path = target
        .join("criterion")
        .join(group)
        .join(name)
        .join("new/estimates.json");
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(path).ok()?).ok()?;
    json["mean"]["point_estimate"].as_f64()
}
