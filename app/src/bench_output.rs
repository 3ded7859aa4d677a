//! What every benchmark prints besides its figures: the build profile it ran in, because the
//! same code runs several times slower unoptimised and a figure without it cannot be compared.

use anyhow::Result;
use serde::Serialize;

/// `dev` (what `bash scripts/run` and the tests build: dependencies at opt-level 3, crease's
/// own crates as `[profile.dev.package]` in Cargo.toml sets them) or `release`.
pub const BUILD_PROFILE: &str = if cfg!(debug_assertions) {
    "dev"
} else {
    "release"
};

/// The report as pretty JSON with a `build_profile` field added.
pub fn json(report: &impl Serialize) -> Result<String> {
    let mut value = serde_json::to_value(report)?;
    if let serde_json::Value::Object(fields) = &mut value {
        fields.insert("build_profile".into(), BUILD_PROFILE.into());
    }
    Ok(serde_json::to_string_pretty(&value)?)
}

/// The line a human-readable benchmark report ends with.
pub fn profile_line() -> String {
    format!("build profile: {BUILD_PROFILE}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_json_report_names_the_build_profile_next_to_its_figures() {
        #[derive(Serialize)]
        struct Figures {
            samples_per_s: f64,
        }
        let value: serde_json::Value =
            serde_json::from_str(&json(&Figures { samples_per_s: 2.5 }).unwrap()).unwrap();
        assert_eq!(value["samples_per_s"], 2.5);
        assert_eq!(value["build_profile"], BUILD_PROFILE);
    }
}
