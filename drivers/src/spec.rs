//! Which rig to open, written one way everywhere a rig is named (`crease`, `crease teleop`,
//! `crease rollout`): `sim:GARMENT/PREFERENCE` for the simulated rig on one task, or the path
//! of a rig file (`.toml`) for hardware. Parsed once, with an error that says what was wrong.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use rig::task::TaskKey;

/// A rig, as `--rig` names it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RigSpec {
    /// The built-in simulated rig with one garment and folding preference on the table.
    Simulated(TaskKey),
    /// Real arms and cameras described by a rig file.
    File(PathBuf),
}

/// Why a `--rig` value names no rig.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RigSpecError {
    #[error(
        "`{0}`: the simulated rig needs a task, written sim:GARMENT/PREFERENCE \
         (e.g. sim:trousers/pref_1)"
    )]
    NoTask(String),
    #[error(
        "`{0}`: a rig is sim:GARMENT/PREFERENCE (e.g. sim:trousers/pref_1) or a rig file ending \
         in .toml"
    )]
    Unknown(String),
}

impl FromStr for RigSpec {
    type Err = RigSpecError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        if let Some(task) = text.strip_prefix("sim:") {
            return task
                .parse()
                .map(RigSpec::Simulated)
                .map_err(|_| RigSpecError::NoTask(text.into()));
        }
        if text == "sim" {
            return Err(RigSpecError::NoTask(text.into()));
        }
        if text.ends_with(".toml") {
            return Ok(RigSpec::File(text.into()));
        }
        Err(RigSpecError::Unknown(text.into()))
    }
}

impl fmt::Display for RigSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RigSpec::Simulated(task) => write!(f, "sim:{task}"),
            RigSpec::File(path) => write!(f, "{}", path.display()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rig_is_a_simulated_task_or_a_rig_file() {
        let sim: RigSpec = "sim:trousers/pref_1".parse().unwrap();
        assert_eq!(sim, RigSpec::Simulated(TaskKey::new("trousers", "pref_1")));
        assert_eq!(sim.to_string(), "sim:trousers/pref_1");
        let file: RigSpec = "assets/rigs/paper.toml".parse().unwrap();
        assert_eq!(file, RigSpec::File("assets/rigs/paper.toml".into()));
    }

    #[test]
    fn anything_else_is_refused_with_how_to_write_it() {
        for text in ["sim", "sim:", "sim:trousers", "sim:/pref_1", "sim:a/b/c"] {
            let error = text.parse::<RigSpec>().unwrap_err();
            assert_eq!(error, RigSpecError::NoTask(text.into()));
            assert!(error.to_string().contains("sim:trousers/pref_1"), "{error}");
        }
        let error = "lite6".parse::<RigSpec>().unwrap_err();
        assert_eq!(error, RigSpecError::Unknown("lite6".into()));
    }
}
