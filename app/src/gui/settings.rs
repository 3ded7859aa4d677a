//! What the window remembers between runs (eframe storage; the window's size and position and
//! panel sizes are kept by eframe and egui themselves).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use drivers::RigChoice;

/// The storage key.
const KEY: &str = "crease.settings";

/// The jobs the window is for, one tab each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Tab {
    #[default]
    Record,
    Operate,
    Annotate,
    Retrain,
}

impl Tab {
    /// Every tab, in the order shown.
    pub const ALL: [Tab; 4] = [Tab::Record, Tab::Operate, Tab::Annotate, Tab::Retrain];

    /// The tab's title.
    pub fn title(self) -> &'static str {
        match self {
            Tab::Record => "Record",
            Tab::Operate => "Operate",
            Tab::Annotate => "Annotate",
            Tab::Retrain => "Retrain",
        }
    }

    /// Who the tab is for, shown under the title.
    pub fn role(self) -> &'static str {
        match self {
            Tab::Record => "demonstrator",
            Tab::Operate => "operator",
            Tab::Annotate => "annotator",
            Tab::Retrain => "operator",
        }
    }

    /// Parses a tab name (`record`, `operate`, `annotate`, `retrain`).
    pub fn parse(name: &str) -> Option<Tab> {
        Tab::ALL
            .into_iter()
            .find(|t| t.title().eq_ignore_ascii_case(name))
    }
}

/// The remembered settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Settings {
    pub tab: Tab,
    /// The rig configuration: simulated task or a hardware configuration file.
    pub rig: RigChoice,
    /// The last dataset folder.
    pub dataset: PathBuf,
    /// Recorded as the episode's operator.
    pub operator: String,
    /// Where the Quest2ROS endpoint listens.
    pub quest_listen: String,
    /// Keyboard jog speed, m/s.
    pub jog_speed: f64,
    /// The Quest frame's calibration measured in the window (the simulated rig has no
    /// configuration file to keep it in); `None`: the rig's own or the default.
    pub quest_calibration: Option<teleop::calibration::Calibration>,
    /// The number format checkpoints are loaded in for rollouts and deploys.
    pub inference_precision: policy::Precision,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            tab: Tab::Record,
            rig: RigChoice::default(),
            dataset: super::service::default_dataset(),
            operator: std::env::var("USER").unwrap_or_else(|_| "operator".into()),
            quest_listen: format!("0.0.0.0:{}", teleop::quest::server::DEFAULT_PORT),
            jog_speed: 0.08,
            quest_calibration: None,
            inference_precision: policy::Precision::F32,
        }
    }
}

impl Settings {
    /// The stored settings, or the defaults when there are none (or they no longer parse).
    pub fn load(storage: Option<&dyn eframe::Storage>) -> Settings {
        storage
            .and_then(|s| eframe::get_value(s, KEY))
            .unwrap_or_default()
    }

    /// Stores the settings.
    pub fn save(&self, storage: &mut dyn eframe::Storage) {
        eframe::set_value(storage, KEY, self);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tabs_parse_from_their_titles_in_any_case() {
        assert_eq!(Tab::parse("annotate"), Some(Tab::Annotate));
        assert_eq!(Tab::parse("RECORD"), Some(Tab::Record));
        assert_eq!(Tab::parse("nope"), None);
    }

    #[test]
    fn settings_round_trip_through_json_and_missing_fields_take_defaults() {
        let settings = Settings {
            dataset: "/data/lab".into(),
            tab: Tab::Annotate,
            ..Settings::default()
        };
        let text = serde_json::to_string(&settings).unwrap();
        assert_eq!(serde_json::from_str::<Settings>(&text).unwrap(), settings);
        let partial: Settings = serde_json::from_str(r#"{"operator":"ana"}"#).unwrap();
        assert_eq!(partial.operator, "ana");
        assert_eq!(partial.tab, Tab::Record);
    }
}
