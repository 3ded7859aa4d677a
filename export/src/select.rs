//! Which episodes an export takes, with the label and the task string each carries.

use std::collections::HashMap;

use recorder::{Dataset, EpisodeRow, EpisodeStatus, LabelOutcome};

use crate::{ExportError, Result};

/// Which episodes to export.
#[derive(Debug, Clone, Default)]
pub struct Selection {
    /// The preference whose labels and description the export carries; `None`: each episode's
    /// own (the one it was recorded for). When set, only garments with that preference count.
    pub pref: Option<String>,
    pub label: LabelFilter,
    /// Only these episode ids (all of them must be exportable); empty: every episode.
    pub episodes: Vec<String>,
}

/// Episodes by their label for the selection's preference.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum LabelFilter {
    Win,
    Lose,
    /// Labelled or not.
    #[default]
    All,
}

/// An episode the export takes.
#[derive(Debug, Clone)]
pub struct ChosenEpisode {
    pub row: EpisodeRow,
    /// The exported preference: the one its label is for.
    pub preference: Option<String>,
    /// Its label for the exported preference.
    pub label: Option<LabelOutcome>,
    /// A loss's lose-from mark, nanoseconds from the episode's start.
    pub lose_from_ns: Option<u64>,
    /// The preference's description ("legs first, then in half"), else the episode's task.
    pub task: String,
}

impl std::str::FromStr for LabelFilter {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        match text {
            "win" => Ok(LabelFilter::Win),
            "lose" => Ok(LabelFilter::Lose),
            "all" => Ok(LabelFilter::All),
            _ => Err(format!("`{text}` is not a label filter: win, lose or all")),
        }
    }
}

impl LabelFilter {
    fn keeps(self, label: Option<LabelOutcome>) -> bool {
        match self {
            LabelFilter::Win => label == Some(LabelOutcome::Win),
            LabelFilter::Lose => label == Some(LabelOutcome::Lose),
            LabelFilter::All => true,
        }
    }
}

/// The episodes of `dataset` that `selection` takes, in catalog (start time) order.
pub fn choose(dataset: &Dataset, selection: &Selection) -> Result<Vec<ChosenEpisode>> {
    let catalog = dataset.catalog();
    let rows = match selection.episodes.is_empty() {
        true => (catalog.episodes()?.into_iter())
            .filter(|row| exportable(row.status))
            .collect(),
        false => listed_episodes(dataset, &selection.episodes)?,
    };
    let labels: HashMap<(String, String), (LabelOutcome, Option<u64>)> =
        (catalog.current_labels()?.into_iter())
            .map(|l| ((l.episode_id, l.preference), (l.outcome, l.lose_from_ns)))
            .collect();
    let mut descriptions = HashMap::new();
    let mut chosen = Vec::new();
    for row in rows {
        if !descriptions.contains_key(&row.garment) {
            let known = catalog.preferences(&row.garment)?;
            descriptions.insert(row.garment.clone(), known);
        }
        let known = &descriptions[&row.garment];
        let Some(pref) = selection.pref.as_ref().or(row.preference.as_ref()) else {
            if selection.label.keeps(None) {
                let task = row.task.to_string();
                chosen.push(ChosenEpisode {
                    row,
                    preference: None,
                    label: None,
                    lose_from_ns: None,
                    task,
                });
            }
            continue;
        };
        let Some(preference) = known.iter().find(|p| &p.name == pref) else {
            // Other garments simply lack the preference; a listed episode must have it.
            if selection.episodes.is_empty() {
                continue;
            }
            return Err(ExportError::Episode {
                id: row.id,
                detail: format!("is of {}, which has no preference {pref}", row.garment),
            });
        };
        let labelled = labels.get(&(row.id.clone(), pref.clone())).copied();
        let label = labelled.map(|(outcome, _)| outcome);
        if selection.label.keeps(label) {
            chosen.push(ChosenEpisode {
                task: preference.description.clone(),
                preference: Some(pref.clone()),
                row,
                label,
                lose_from_ns: labelled.and_then(|(_, from)| from),
            });
        }
    }
    if chosen.is_empty() {
        return Err(ExportError::Empty(describe(selection)));
    }
    Ok(chosen)
}

fn exportable(status: EpisodeStatus) -> bool {
    matches!(status, EpisodeStatus::Complete | EpisodeStatus::Recovered)
}

/// The listed episodes, each checked to exist and to have a readable file.
fn listed_episodes(dataset: &Dataset, ids: &[String]) -> Result<Vec<EpisodeRow>> {
    let mut rows = Vec::new();
    for id in ids {
        let row = dataset.catalog().episode(id)?;
        if !exportable(row.status) {
            return Err(ExportError::Episode {
                id: id.clone(),
                detail: format!(
                    "is {}, only complete and recovered episodes can be exported",
                    row.status.name()
                ),
            });
        }
        rows.push(row);
    }
    Ok(rows)
}

fn describe(selection: &Selection) -> String {
    let label = match selection.label {
        LabelFilter::Win => " labelled win",
        LabelFilter::Lose => " labelled lose",
        LabelFilter::All => "",
    };
    let pref = match &selection.pref {
        Some(pref) => format!(" for {pref}"),
        None => " for its own preference".into(),
    };
    match (selection.label, &selection.pref) {
        (LabelFilter::All, None) => "the dataset has no complete or recovered episode".into(),
        (LabelFilter::All, Some(pref)) => {
            format!("no complete or recovered episode is of a garment with preference {pref}")
        }
        _ => format!("no complete or recovered episode is{label}{pref}"),
    }
}
