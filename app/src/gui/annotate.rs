//! The annotator's tab: the episode browser, playback of an episode from its MCAP file with the
//! takeover segments on the timeline, win / lose labels for the active preference with undo and
//! history (a loss can be marked from the playhead on: where the episode went wrong), and the
//! preference manager. Everything goes through the recorder's catalog and
//! reader; files are read on worker threads, never on the GUI thread.

use std::collections::{BTreeSet, HashMap};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use eframe::egui::{self, Color32, Key, RichText, Sense, Stroke, TextureHandle, Vec2};
use recorder::{
    Catalog, ControlSource, EpisodeReader, EpisodeRow, EpisodeStatus, Label, LabelChange,
    LabelOutcome, Preference,
};
use rig::{CameraFrame, FramePixels};

use super::app::CreaseApp;
use super::views::{self, CameraTextures};

/// Label keys, shown on the buttons.
pub const WIN_KEY: Key = Key::Y;
pub const LOSE_KEY: Key = Key::L;
/// Labels the selected episode a loss from the playhead on: what came before is neither win
/// nor lose in training.
pub const LOSE_FROM_KEY: Key = Key::M;
pub const UNDO_KEY: Key = Key::U;
/// Takes the selected episode's label back.
pub const RETRACT_KEY: Key = Key::Backspace;
pub const PLAY_KEY: Key = Key::P;

/// How often the episode list is re-read from the catalog (other recorders write to it too).
const REFRESH_EVERY: Duration = Duration::from_secs(2);

/// How the episode list is ordered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SortOrder {
    #[default]
    Newest,
    Oldest,
    Longest,
    /// The simulator's step-wise score, highest first; episodes without one last.
    HighestScore,
    MostTakeovers,
}

impl SortOrder {
    const ALL: [SortOrder; 5] = [
        SortOrder::Newest,
        SortOrder::Oldest,
        SortOrder::Longest,
        SortOrder::HighestScore,
        SortOrder::MostTakeovers,
    ];

    fn name(self) -> &'static str {
        match self {
            SortOrder::Newest => "newest first",
            SortOrder::Oldest => "oldest first",
            SortOrder::Longest => "longest first",
            SortOrder::HighestScore => "highest score first",
            SortOrder::MostTakeovers => "most takeovers first",
        }
    }
}

/// Which episodes the list shows by their label for the active preference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LabelFilter {
    Win,
    Lose,
    Unlabelled,
}

impl LabelFilter {
    const ALL: [LabelFilter; 3] = [LabelFilter::Win, LabelFilter::Lose, LabelFilter::Unlabelled];

    fn name(filter: Option<LabelFilter>) -> &'static str {
        match filter {
            None => "any label",
            Some(LabelFilter::Win) => "win",
            Some(LabelFilter::Lose) => "lose",
            Some(LabelFilter::Unlabelled) => "unlabelled",
        }
    }

    fn admits(self, label: Option<LabelOutcome>) -> bool {
        match self {
            LabelFilter::Win => label == Some(LabelOutcome::Win),
            LabelFilter::Lose => label == Some(LabelOutcome::Lose),
            LabelFilter::Unlabelled => label.is_none(),
        }
    }
}

/// Bounds on one numeric column of the browser; an unset bound admits everything.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Bounds {
    pub min: Option<f64>,
    pub max: Option<f64>,
}

impl Bounds {
    /// Whether `value` lies within the bounds; a missing value (no score off the simulator)
    /// only while no bound is set.
    fn admits(self, value: Option<f64>) -> bool {
        match value {
            None => self.min.is_none() && self.max.is_none(),
            Some(v) => self.min.is_none_or(|min| v >= min) && self.max.is_none_or(|max| v <= max),
        }
    }
}

/// The browser's range filters.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RangeFilters {
    pub score: Bounds,
    pub duration_s: Bounds,
    pub takeovers: Bounds,
}

impl RangeFilters {
    fn admits(&self, row: &EpisodeRow) -> bool {
        self.score.admits(row.score)
            && self.duration_s.admits(row.duration_s)
            && self.takeovers.admits(Some(row.takeovers as f64))
    }
}

/// An episode file being opened for playback on a worker thread.
type Loading = (String, Receiver<Result<EpisodeReader, String>>);

/// The Annotate tab's own state.
#[derive(Default)]
pub struct AnnotateTab {
    catalog: Option<(PathBuf, Catalog)>,
    rows: Vec<EpisodeRow>,
    labels: Vec<Label>,
    refreshed: Option<Instant>,
    /// The preference labels are given for, per garment.
    active_preference: HashMap<String, String>,
    pub search: String,
    pub unlabelled_first: bool,
    pub sort: SortOrder,
    /// Only episodes of this status; `None`: every one but the discarded takes.
    pub status: Option<EpisodeStatus>,
    /// Only episodes with this label for their garment's active preference.
    pub label_filter: Option<LabelFilter>,
    /// Only episodes whose score, duration and takeover count lie within these.
    pub ranges: RangeFilters,
    selected: Option<String>,
    /// Episodes ctrl-clicked into a batch: a label goes to them and the selected one at once.
    marked: BTreeSet<String>,
    playback: Option<Playback>,
    loading: Option<Loading>,
    thumbnails: Thumbnails,
    /// Label changes of this session, newest last; a batch is one entry.
    undo: Vec<Vec<UndoEntry>>,
    new_preference: (String, String),
    error: Option<String>,
    textures: CameraTextures,
    /// What sending an episode to the Rerun viewer did, as its worker last said.
    rerun: Arc<Mutex<Option<String>>>,
}

/// A label change of one episode and the label it replaced (`None`: there was none), with
/// the replaced loss's lose-from mark.
struct UndoEntry {
    episode_id: String,
    preference: String,
    previous: Option<(LabelOutcome, Option<u64>)>,
}

struct Playback {
    reader: Arc<EpisodeReader>,
    time_ns: u64,
    playing: bool,
    last_frame: Instant,
    /// The frames shown, kept so their textures are not re-uploaded while time stands still.
    shown: Vec<(u64, Arc<CameraFrame>)>,
}

/// Draws the tab.
pub fn show(app: &mut CreaseApp, ui: &mut egui::Ui) {
    let dataset = app.settings.dataset.clone();
    let viewer = app.rerun_viewer();
    let tab = &mut app.annotate;
    tab.refresh(&dataset);
    tab.poll_loading();
    tab.thumbnails.poll(ui.ctx());
    let annotator = app.settings.operator.clone();
    label_keys(tab, ui.ctx(), &annotator);

    // An annotator opening the tab wants the next episode to label: the first unlabelled one.
    if tab.selected.is_none() {
        let first = tab
            .rows
            .iter()
            .find(|r| {
                tab.label_of(r).is_none()
                    && matches!(r.status, EpisodeStatus::Complete | EpisodeStatus::Recovered)
            })
            .map(|r| r.id.clone());
        if let Some(id) = first {
            tab.select(&id, &dataset);
        }
    }
    egui::Panel::left("episode_browser")
        .resizable(true)
        .default_size(470.0)
        .show(ui, |ui| browser(tab, ui, &dataset));
    egui::Panel::right("labels")
        .resizable(true)
        .default_size(300.0)
        .show(ui, |ui| {
            egui::ScrollArea::vertical().show(ui, |ui| {
                label_panel(tab, ui, &annotator);
                ui.separator();
                preference_manager(tab, ui);
            })
        });
    egui::CentralPanel::default_margins().show(ui, |ui| playback(tab, ui, viewer));
}

impl AnnotateTab {
    /// Opens the catalog of `dataset` (again, when the folder changed) and re-reads the list now
    /// and then.
    fn refresh(&mut self, dataset: &Path) {
        let stale = self.refreshed.is_none_or(|t| t.elapsed() > REFRESH_EVERY);
        if self
            .catalog
            .as_ref()
            .is_none_or(|(root, _)| root != dataset)
        {
            self.catalog = None;
            self.rows.clear();
            let file = dataset.join(recorder::dataset::CATALOG_FILE);
            if !file.is_file() {
                self.error = Some(format!(
                    "{} has no dataset yet: record an episode in the Record tab, or choose another \
                     dataset folder there.",
                    dataset.display()
                ));
                return;
            }
            match Catalog::open(&file) {
                Ok(catalog) => {
                    self.catalog = Some((dataset.to_path_buf(), catalog));
                    self.error = None;
                }
                Err(error) => {
                    self.error = Some(format!(
                        "{error}. Check the dataset folder in the Record tab."
                    ));
                    return;
                }
            }
        } else if !stale {
            return;
        }
        self.reload();
    }

    fn reload(&mut self) {
        let Some((root, catalog)) = &self.catalog else {
            return;
        };
        match catalog
            .episodes()
            .and_then(|rows| Ok((rows, catalog.current_labels()?)))
        {
            Ok((rows, labels)) => {
                self.rows = rows;
                self.labels = labels;
                for row in &self.rows {
                    if matches!(
                        row.status,
                        EpisodeStatus::Complete | EpisodeStatus::Recovered
                    ) {
                        self.thumbnails.want(&row.id, root.join(&row.file));
                    }
                }
            }
            Err(error) => self.error = Some(format!("{error}")),
        }
        self.refreshed = Some(Instant::now());
    }

    fn active_preference(&self, garment: &str) -> Option<String> {
        self.active_preference.get(garment).cloned().or_else(|| {
            let (_, catalog) = self.catalog.as_ref()?;
            catalog
                .preferences(garment)
                .ok()?
                .first()
                .map(|p| p.name.clone())
        })
    }

    /// The current label of `id` for the active preference of its garment.
    fn label_of(&self, row: &EpisodeRow) -> Option<&Label> {
        let preference = self.active_preference(&row.garment)?;
        self.labels
            .iter()
            .find(|l| l.episode_id == row.id && l.preference == preference)
    }

    fn select(&mut self, id: &str, dataset: &Path) {
        if self.selected.as_deref() == Some(id) {
            return;
        }
        self.selected = Some(id.to_string());
        self.playback = None;
        let Some(row) = self.rows.iter().find(|r| r.id == id) else {
            return;
        };
        let path = dataset.join(&row.file);
        let (done, result) = channel();
        std::thread::spawn(move || {
            let _ = done.send(EpisodeReader::open(&path).map_err(|e| e.to_string()));
        });
        self.loading = Some((id.to_string(), result));
    }

    fn poll_loading(&mut self) {
        let Some((id, result)) = &self.loading else {
            return;
        };
        match result.try_recv() {
            Ok(Ok(reader)) => {
                if self.selected.as_ref() == Some(id) {
                    let start = reader.time_range().0;
                    self.playback = Some(Playback {
                        reader: Arc::new(reader),
                        time_ns: start,
                        playing: false,
                        last_frame: Instant::now(),
                        shown: Vec::new(),
                    });
                }
                self.loading = None;
            }
            Ok(Err(error)) => {
                self.error = Some(format!(
                    "cannot play episode {id}: {error}. Run `crease dataset recover DIR` on the \
                     dataset, then select it again."
                ));
                self.loading = None;
            }
            Err(_) => {}
        }
    }

    /// Labels the selected episode and the marked ones for their garment's active preference
    /// (or retracts their labels), remembering the batch as one undo step.
    fn change_label(&mut self, change: LabelChange, annotator: &str) {
        let targets = self.label_targets();
        if targets.is_empty() {
            self.error = Some("Select an episode in the list first.".into());
            return;
        }
        let mut done = Vec::new();
        self.error = None;
        for row in targets {
            // A batch retraction passes over the episodes that have no label to take back.
            if change == LabelChange::Retracted && self.label_of(&row).is_none() {
                continue;
            }
            match self.change_one(&row, change, annotator) {
                Ok(entry) => done.push(entry),
                Err(error) => {
                    self.error = Some(error);
                    break;
                }
            }
        }
        if !done.is_empty() {
            self.undo.push(done);
        }
        self.reload();
    }

    /// One episode's label change, and what undoes it.
    fn change_one(
        &self,
        row: &EpisodeRow,
        change: LabelChange,
        annotator: &str,
    ) -> Result<UndoEntry, String> {
        let Some(preference) = self.active_preference(&row.garment) else {
            return Err(format!(
                "{} has no preferences yet: create one in the preference manager on the right.",
                row.garment
            ));
        };
        let previous = self.label_of(row).map(|l| (l.outcome, l.lose_from_ns));
        let Some((_, catalog)) = &self.catalog else {
            return Err("no dataset is open".into());
        };
        let result = match change {
            LabelChange::Labelled(outcome) => catalog
                .label(&row.id, &preference, outcome, annotator)
                .map(drop),
            LabelChange::Retracted => catalog
                .retract_label(&row.id, &preference, annotator)
                .map(drop),
        };
        result.map_err(|e| format!("{}: {e}", row.id))?;
        Ok(UndoEntry {
            episode_id: row.id.clone(),
            preference,
            previous,
        })
    }

    /// Undoes the newest label change of this session (a whole batch at once): restores the
    /// labels it replaced, or retracts them where there were none.
    fn undo_label(&mut self, annotator: &str) {
        let Some(batch) = self.undo.pop() else {
            self.error = Some("Nothing to undo in this session.".into());
            return;
        };
        let Some((_, catalog)) = &self.catalog else {
            return;
        };
        for entry in batch.iter().rev() {
            let (id, preference) = (&entry.episode_id, &entry.preference);
            let result = match entry.previous {
                Some((LabelOutcome::Lose, Some(from))) => catalog
                    .label_lose_from(id, preference, from, annotator)
                    .map(drop),
                Some((outcome, _)) => catalog.label(id, preference, outcome, annotator).map(drop),
                None => catalog.retract_label(id, preference, annotator).map(drop),
            };
            if let Err(error) = result {
                self.error = Some(error.to_string());
            }
        }
        self.reload();
    }

    /// Labels the episode being played back a loss from the playhead on (one undo step).
    fn lose_from_playhead(&mut self, annotator: &str) {
        let (Some(row), Some(play)) = (self.selected_row().cloned(), &self.playback) else {
            self.error = Some("Select an episode and play it to where it went wrong.".into());
            return;
        };
        let from_ns = play.time_ns.saturating_sub(play.reader.time_range().0);
        let (Some(preference), Some((_, catalog))) =
            (self.active_preference(&row.garment), &self.catalog)
        else {
            self.error = Some(format!("{} has no preferences yet.", row.garment));
            return;
        };
        let previous = self.label_of(&row).map(|l| (l.outcome, l.lose_from_ns));
        match catalog.label_lose_from(&row.id, &preference, from_ns, annotator) {
            Ok(_) => {
                self.error = None;
                self.undo.push(vec![UndoEntry {
                    episode_id: row.id,
                    preference,
                    previous,
                }]);
            }
            Err(error) => self.error = Some(format!("{}: {error}", row.id)),
        }
        self.reload();
    }

    /// The episodes a label goes to: the selected one, then the marked ones, in list order.
    fn label_targets(&self) -> Vec<EpisodeRow> {
        (self.rows.iter())
            .filter(|r| self.selected.as_ref() == Some(&r.id) || self.marked.contains(&r.id))
            .cloned()
            .collect()
    }

    /// Ctrl-click: adds an episode to the batch, or takes it out.
    fn toggle_mark(&mut self, id: &str) {
        if !self.marked.remove(id) {
            self.marked.insert(id.to_string());
        }
    }

    /// Whether an episode is loaded for playback.
    #[cfg(test)]
    pub fn is_playing_back(&self) -> bool {
        self.playback.is_some()
    }

    /// Moves the playhead to `seconds` from the episode's start, as the slider does.
    #[cfg(test)]
    pub fn seek(&mut self, seconds: f64) {
        if let Some(play) = &mut self.playback {
            play.time_ns = play.reader.time_range().0 + (seconds * 1e9) as u64;
            play.playing = false;
        }
    }

    fn selected_row(&self) -> Option<&EpisodeRow> {
        let id = self.selected.as_ref()?;
        self.rows.iter().find(|r| &r.id == id)
    }

    /// The rows as filtered and sorted by the controls.
    pub fn visible_rows(&self) -> Vec<&EpisodeRow> {
        let needle = self.search.to_lowercase();
        let mut rows: Vec<&EpisodeRow> = self
            .rows
            .iter()
            .filter(|r| match self.status {
                None => r.status != EpisodeStatus::Discarded,
                Some(status) => r.status == status,
            })
            .filter(|r| {
                needle.is_empty()
                    || [&r.id, &r.garment, &r.operator, r.source.name()]
                        .iter()
                        .any(|f| f.to_lowercase().contains(&needle))
                    || r.preference
                        .as_ref()
                        .is_some_and(|p| p.to_lowercase().contains(&needle))
            })
            .filter(|r| {
                (self.label_filter).is_none_or(|f| f.admits(self.label_of(r).map(|l| l.outcome)))
            })
            .filter(|r| self.ranges.admits(r))
            .collect();
        match self.sort {
            SortOrder::Newest => rows.sort_by(|a, b| b.id.cmp(&a.id)),
            SortOrder::Oldest => rows.sort_by(|a, b| a.id.cmp(&b.id)),
            SortOrder::Longest => rows.sort_by(|a, b| {
                b.duration_s
                    .unwrap_or(0.0)
                    .total_cmp(&a.duration_s.unwrap_or(0.0))
            }),
            SortOrder::HighestScore => rows.sort_by(|a, b| {
                let score = |r: &EpisodeRow| r.score.unwrap_or(f64::NEG_INFINITY);
                score(b).total_cmp(&score(a))
            }),
            SortOrder::MostTakeovers => rows.sort_by_key(|r| std::cmp::Reverse(r.takeovers)),
        }
        if self.unlabelled_first {
            // A stable sort keeps the chosen order within each group.
            rows.sort_by_key(|r| self.label_of(r).is_some());
        }
        rows
    }
}

fn label_keys(tab: &mut AnnotateTab, ctx: &egui::Context, annotator: &str) {
    if ctx.egui_wants_keyboard_input() {
        return;
    }
    let (win, lose, lose_from, retract, undo) = ctx.input(|i| {
        (
            i.key_pressed(WIN_KEY),
            i.key_pressed(LOSE_KEY),
            i.key_pressed(LOSE_FROM_KEY),
            i.key_pressed(RETRACT_KEY),
            i.key_pressed(UNDO_KEY) || (i.modifiers.command && i.key_pressed(Key::Z)),
        )
    });
    if win {
        tab.change_label(LabelChange::Labelled(LabelOutcome::Win), annotator);
    } else if lose {
        tab.change_label(LabelChange::Labelled(LabelOutcome::Lose), annotator);
    } else if lose_from {
        tab.lose_from_playhead(annotator);
    } else if retract {
        tab.change_label(LabelChange::Retracted, annotator);
    } else if undo {
        tab.undo_label(annotator);
    }
}

/// The status filter's words.
fn status_name(status: Option<EpisodeStatus>) -> &'static str {
    status.map_or("all but discarded", EpisodeStatus::name)
}

/// "Ranges": at least and at most, per numeric column, each bound switched on by its box.
fn range_filters(ui: &mut egui::Ui, ranges: &mut RangeFilters) {
    let active = *ranges != RangeFilters::default();
    egui::CollapsingHeader::new(if active { "Ranges (on)" } else { "Ranges" })
        .id_salt("browser_ranges")
        .show(ui, |ui| {
            egui::Grid::new("browser_range_grid").show(ui, |ui| {
                bounds_row(ui, "score", &mut ranges.score, 0.75, 0.01);
                bounds_row(ui, "duration s", &mut ranges.duration_s, 10.0, 0.5);
                bounds_row(ui, "takeovers", &mut ranges.takeovers, 1.0, 1.0);
            });
        });
}

fn bounds_row(ui: &mut egui::Ui, column: &str, bounds: &mut Bounds, start: f64, speed: f64) {
    ui.label(column);
    for (name, bound) in [("at least", &mut bounds.min), ("at most", &mut bounds.max)] {
        let mut on = bound.is_some();
        let check = ui.checkbox(&mut on, format!("{column} {name}"));
        match (on, bound.as_mut()) {
            (true, Some(value)) => {
                let field = egui::DragValue::new(value)
                    .speed(speed)
                    .range(0.0..=f64::MAX);
                ui.add(field).labelled_by(check.id);
            }
            (true, None) => *bound = Some(start),
            (false, _) => *bound = None,
        }
    }
    ui.end_row();
}

fn browser(tab: &mut AnnotateTab, ui: &mut egui::Ui, dataset: &Path) {
    ui.heading("Episodes");
    views::text_field(ui, "Search", &mut tab.search);
    ui.horizontal(|ui| {
        ui.checkbox(&mut tab.unlabelled_first, "Unlabelled first");
        egui::ComboBox::from_label("order")
            .selected_text(tab.sort.name())
            .show_ui(ui, |ui| {
                for order in SortOrder::ALL {
                    ui.selectable_value(&mut tab.sort, order, order.name());
                }
            });
        egui::ComboBox::from_label("status")
            .selected_text(status_name(tab.status))
            .show_ui(ui, |ui| {
                ui.selectable_value(&mut tab.status, None, status_name(None));
                for status in EpisodeStatus::ALL {
                    ui.selectable_value(&mut tab.status, Some(status), status_name(Some(status)));
                }
            });
    });
    egui::ComboBox::from_label("label")
        .selected_text(LabelFilter::name(tab.label_filter))
        .show_ui(ui, |ui| {
            ui.selectable_value(&mut tab.label_filter, None, LabelFilter::name(None));
            for filter in LabelFilter::ALL {
                let name = LabelFilter::name(Some(filter));
                ui.selectable_value(&mut tab.label_filter, Some(filter), name);
            }
        });
    range_filters(ui, &mut tab.ranges);
    if let Some(error) = &tab.error {
        ui.label(RichText::new(error).color(Color32::LIGHT_RED));
    }
    let mut clicked = None;
    let rows: Vec<EpisodeRow> = tab.visible_rows().into_iter().cloned().collect();
    ui.label(format!("{} episodes", rows.len()));
    egui::ScrollArea::vertical().show(ui, |ui| {
        for row in &rows {
            let selected = tab.selected.as_ref() == Some(&row.id);
            let label = tab.label_of(row).map(|l| l.outcome);
            let frame = egui::Frame::new()
                .fill(if selected {
                    Color32::from_rgb(40, 60, 90)
                } else if tab.marked.contains(&row.id) {
                    Color32::from_rgb(40, 75, 70)
                } else {
                    Color32::from_gray(32)
                })
                .inner_margin(4.0)
                .corner_radius(4.0);
            let response = frame
                .show(ui, |ui| {
                    ui.horizontal(|ui| {
                        match tab.thumbnails.get(&row.id) {
                            Some(texture) => {
                                ui.add(egui::Image::new((texture.id(), Vec2::splat(56.0))));
                            }
                            None => views::no_image(ui, Vec2::splat(56.0), "…"),
                        }
                        ui.vertical(|ui| {
                            if ui
                                .selectable_label(selected, RichText::new(&row.id).monospace())
                                .clicked()
                            {
                                clicked = Some(row.id.clone());
                            }
                            ui.label(format!(
                                "{} · {} · {} · {}{}",
                                row.garment,
                                row.preference.as_deref().unwrap_or("no preference"),
                                row.source,
                                row.duration_s
                                    .map(|d| format!("{d:.1} s"))
                                    .unwrap_or_else(|| "recording".into()),
                                row.score
                                    .map(|s| format!(" · score {s:.2}"))
                                    .unwrap_or_default(),
                            ));
                            ui.horizontal(|ui| {
                                if row.takeovers > 0 {
                                    ui.label(
                                        RichText::new(format!("{} takeovers", row.takeovers))
                                            .color(Color32::from_rgb(255, 170, 60)),
                                    );
                                }
                                if row.status != EpisodeStatus::Complete {
                                    ui.label(
                                        RichText::new(format!("{:?}", row.status).to_lowercase())
                                            .color(Color32::YELLOW),
                                    );
                                }
                                match label {
                                    Some(LabelOutcome::Win) => ui
                                        .label(RichText::new("WIN").strong().color(Color32::GREEN)),
                                    Some(LabelOutcome::Lose) => ui.label(
                                        RichText::new("LOSE")
                                            .strong()
                                            .color(Color32::from_rgb(255, 90, 90)),
                                    ),
                                    None => ui.label(RichText::new("unlabelled").weak()),
                                };
                            });
                        });
                    });
                })
                .response
                .interact(Sense::click());
            if response.clicked() {
                clicked = Some(row.id.clone());
            }
        }
    });
    if let Some(id) = clicked {
        if ui.input(|i| i.modifiers.command) {
            tab.toggle_mark(&id);
        } else {
            tab.marked.clear();
            tab.select(&id, dataset);
        }
    }
}

fn label_panel(tab: &mut AnnotateTab, ui: &mut egui::Ui, annotator: &str) {
    ui.heading("Label");
    let Some(row) = tab.selected_row().cloned() else {
        ui.label("Select an episode on the left.");
        return;
    };
    match tab.label_targets().len() {
        1 => ui.label(RichText::new("Ctrl-click episodes to label several at once.").weak()),
        n => ui.label(
            RichText::new(format!(
                "{n} episodes: a label goes to all, one undo takes it back"
            ))
            .strong(),
        ),
    };
    let preferences = tab
        .catalog
        .as_ref()
        .and_then(|(_, c)| c.preferences(&row.garment).ok())
        .unwrap_or_default();
    let active = tab.active_preference(&row.garment);
    let caption = ui.label(format!("Active preference for {}:", row.garment));
    egui::ComboBox::from_id_salt("active_preference")
        .selected_text(active.clone().unwrap_or_else(|| "none yet".into()))
        .show_ui(ui, |ui| {
            for p in &preferences {
                if ui
                    .selectable_label(
                        active.as_deref() == Some(&p.name),
                        format!("{}: {}", p.name, p.description),
                    )
                    .clicked()
                {
                    tab.active_preference
                        .insert(row.garment.clone(), p.name.clone());
                }
            }
        })
        .response
        .labelled_by(caption.id);
    if let Some(p) = preferences
        .iter()
        .find(|p| Some(&p.name) == active.as_ref())
    {
        ui.label(RichText::new(&p.description).italics());
    }
    ui.horizontal(|ui| {
        let win = egui::Button::new(
            RichText::new(format!("WIN  ({})", WIN_KEY.name()))
                .strong()
                .size(18.0),
        )
        .fill(Color32::from_rgb(30, 110, 50));
        if ui.add(win).clicked() {
            tab.change_label(LabelChange::Labelled(LabelOutcome::Win), annotator);
        }
        let lose = egui::Button::new(
            RichText::new(format!("LOSE  ({})", LOSE_KEY.name()))
                .strong()
                .size(18.0),
        )
        .fill(Color32::from_rgb(130, 30, 30));
        if ui.add(lose).clicked() {
            tab.change_label(LabelChange::Labelled(LabelOutcome::Lose), annotator);
        }
        let lose_from =
            egui::Button::new(format!("Lose from playhead  ({})", LOSE_FROM_KEY.name()));
        if (ui.add_enabled(tab.playback.is_some(), lose_from))
            .on_hover_text("Only what follows the playhead trains as a loser.")
            .clicked()
        {
            tab.lose_from_playhead(annotator);
        }
        let labelled = (tab.label_targets().iter()).any(|r| tab.label_of(r).is_some());
        let retract = egui::Button::new(format!("Retract  ({})", RETRACT_KEY.name()));
        if ui.add_enabled(labelled, retract).clicked() {
            tab.change_label(LabelChange::Retracted, annotator);
        }
        if ui
            .add_enabled(
                !tab.undo.is_empty(),
                egui::Button::new(format!("Undo  ({})", UNDO_KEY.name())),
            )
            .clicked()
        {
            tab.undo_label(annotator);
        }
    });
    if let Some(from) = tab.label_of(&row).and_then(|l| l.lose_from_ns) {
        ui.label(format!("Loses from {} on", seconds(from)));
    }
    ui.label(RichText::new("History").strong());
    let history = tab
        .catalog
        .as_ref()
        .and_then(|(_, c)| c.label_history(&row.id).ok())
        .unwrap_or_default();
    if history.is_empty() {
        ui.label(RichText::new("never labelled").weak());
    }
    for entry in history.iter().rev() {
        let from = entry
            .lose_from_ns
            .map(|ns| format!(" from {}", seconds(ns)));
        ui.label(format!(
            "{} · {}: {}{} · {}",
            entry.labelled_at,
            entry.preference,
            entry.change,
            from.unwrap_or_default(),
            entry.annotator
        ));
    }
}

/// Nanoseconds from an episode's start, as the playback's clock reads them.
fn seconds(ns: u64) -> String {
    format!("{:.2} s", ns as f64 * 1e-9)
}

fn preference_manager(tab: &mut AnnotateTab, ui: &mut egui::Ui) {
    ui.heading("Preferences");
    let Some(garment) = tab.selected_row().map(|r| r.garment.clone()) else {
        ui.label("Select an episode to manage its garment's preferences.");
        return;
    };
    let Some((_, catalog)) = &tab.catalog else {
        return;
    };
    for p in catalog.preferences(&garment).unwrap_or_default() {
        ui.label(format!("{}: {}", p.name, p.description));
    }
    ui.label(format!("New preference for {garment}:"));
    views::text_field(ui, "name", &mut tab.new_preference.0);
    views::text_field(ui, "description", &mut tab.new_preference.1);
    let (name, description) = (
        tab.new_preference.0.trim().to_string(),
        tab.new_preference.1.trim().to_string(),
    );
    if ui
        .add_enabled(!name.is_empty(), egui::Button::new("Create preference"))
        .clicked()
    {
        let preference = Preference {
            garment: garment.clone(),
            name: name.clone(),
            description,
        };
        match catalog.upsert_preference(&preference) {
            Ok(()) => {
                tab.active_preference.insert(garment, name);
                tab.new_preference = Default::default();
            }
            Err(error) => tab.error = Some(error.to_string()),
        }
    }
}

/// "Open in Rerun": sends the episode to the viewer at `viewer` (started when none listens) on
/// a worker thread.
fn open_in_rerun(
    status: &Arc<Mutex<Option<String>>>,
    ui: &mut egui::Ui,
    reader: &Arc<EpisodeReader>,
    viewer: SocketAddr,
) {
    ui.horizontal(|ui| {
        if ui.button("Open in Rerun").clicked() {
            let (status, reader) = (status.clone(), reader.clone());
            let set =
                move |text: String| *status.lock().unwrap_or_else(|e| e.into_inner()) = Some(text);
            set("connecting to the Rerun viewer…".into());
            std::thread::spawn(move || {
                let name = reader
                    .path()
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default();
                let sent = crate::rerun_stream::RigStream::connect(&name, viewer).and_then(
                    |mut stream| {
                        crate::rerun_stream::log_episode(&mut stream, &reader, &mut |done| {
                            set(format!("sending to Rerun: {:.0} %", done * 100.0))
                        })
                    },
                );
                set(match sent {
                    Ok(()) => format!("{name} is open in the Rerun viewer"),
                    Err(error) => format!("{error:#}"),
                });
            });
        }
        if let Some(text) = status.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
            ui.label(RichText::new(text).weak());
        }
    });
}

fn playback(tab: &mut AnnotateTab, ui: &mut egui::Ui, viewer: SocketAddr) {
    if let Some((id, _)) = &tab.loading {
        ui.label(format!("Loading episode {id}…"));
        ui.spinner();
        return;
    }
    let lose_from = (tab.selected_row())
        .and_then(|row| tab.label_of(row))
        .and_then(|label| label.lose_from_ns);
    let Some(play) = &mut tab.playback else {
        ui.label("Select an episode to play it back.");
        return;
    };
    let reader = play.reader.clone();
    let (start, end) = reader.time_range();
    if play.playing {
        let step = play.last_frame.elapsed().as_nanos() as u64;
        play.time_ns = (play.time_ns + step).min(end);
        if play.time_ns >= end {
            play.playing = false;
        }
        ui.ctx().request_repaint();
    }
    play.last_frame = Instant::now();
    ui.horizontal(|ui| {
        let toggle = !ui.ctx().egui_wants_keyboard_input() && ui.input(|i| i.key_pressed(PLAY_KEY));
        let text = format!(
            "{}  ({})",
            if play.playing { "Pause" } else { "Play" },
            PLAY_KEY.name()
        );
        if ui.button(text).clicked() || toggle {
            if play.time_ns >= end {
                play.time_ns = start;
            }
            play.playing = !play.playing;
        }
        let mut t = (play.time_ns - start) as f64 * 1e-9;
        let length = (end - start) as f64 * 1e-9;
        // The time as a label that names the slider (screen readers, and the window's tests).
        let time = ui.label(format!("{t:6.2} s"));
        let slider = egui::Slider::new(&mut t, 0.0..=length.max(1e-3)).show_value(false);
        if ui
            .add_sized([ui.available_width() - 20.0, 20.0], slider)
            .labelled_by(time.id)
            .changed()
        {
            play.time_ns = start + (t * 1e9) as u64;
            play.playing = false;
        }
    });
    timeline(ui, &reader, play.time_ns, lose_from);
    open_in_rerun(&tab.rerun, ui, &reader, viewer);
    ui.label(format!(
        "{} · {} · operator {} · seed {}",
        reader.meta().garment,
        reader
            .meta()
            .preference
            .as_deref()
            .unwrap_or("no preference"),
        reader.meta().operator,
        reader
            .meta()
            .seed
            .map(|s| s.to_string())
            .unwrap_or_else(|| "-".into()),
    ));
    if let Some(robot) = &reader.meta().foreign_robot {
        ui.label(format!(
            "Robot {} ({} state and {} action values), not crease's arms: its episodes are \
             labelled and trained here, its policies deployed on that robot.",
            robot.robot_type,
            robot.state_names.len(),
            robot.action_names.len()
        ));
    }
    // The frames at the scrubber's time, one per camera.
    let cameras = reader.cameras();
    let mut shown = Vec::new();
    for camera in &cameras {
        if let Some(stored) = reader.frame_at(camera, play.time_ns) {
            let frame = match play
                .shown
                .iter()
                .find(|(t, f)| *t == stored.capture_ns && f.camera == *camera)
            {
                Some((_, frame)) => frame.clone(),
                None => Arc::new(CameraFrame {
                    camera: camera.clone(),
                    capture_ns: stored.capture_ns,
                    width: 0,
                    height: 0,
                    pixels: FramePixels::Jpeg(stored.jpeg.clone()),
                }),
            };
            shown.push((stored.capture_ns, frame));
        }
    }
    play.shown = shown;
    let size = Vec2::splat(
        ((ui.available_width() - 16.0) / cameras.len().max(1) as f32).min(ui.available_height()),
    );
    let ctx = ui.ctx().clone();
    ui.horizontal(|ui| {
        for (_, frame) in &play.shown {
            match tab
                .textures
                .texture(&ctx, &format!("playback/{}", frame.camera), frame)
            {
                Some(texture) => {
                    views::show_image(ui, &texture, size, &frame.camera);
                }
                None => views::no_image(ui, size, "undecodable frame"),
            }
        }
    });
}

/// The episode's timeline: who was in control (operator green, policy blue, hold yellow), the
/// takeover segments in orange above, a loss's lose-from mark in red with what it loses
/// underlined, and the playhead.
fn timeline(ui: &mut egui::Ui, reader: &EpisodeReader, now_ns: u64, lose_from: Option<u64>) {
    let (start, end) = reader.time_range();
    let (rect, _) = ui.allocate_exact_size(Vec2::new(ui.available_width(), 30.0), Sense::hover());
    let painter = ui.painter();
    painter.rect_filled(rect, 2.0, Color32::from_gray(25));
    let span = (end - start).max(1) as f32;
    let x = |t: u64| rect.left() + rect.width() * (t.saturating_sub(start) as f32 / span).min(1.0);
    let sources = reader.control_sources();
    for (k, (t, source)) in sources.iter().enumerate() {
        let next = sources.get(k + 1).map(|s| s.0).unwrap_or(end);
        let color = match source {
            ControlSource::Operator => Color32::from_rgb(60, 150, 80),
            ControlSource::Policy => Color32::from_rgb(60, 110, 200),
            ControlSource::Hold => Color32::from_rgb(170, 150, 50),
        };
        let band = egui::Rect::from_x_y_ranges(x(*t)..=x(next), rect.center().y..=rect.bottom());
        painter.rect_filled(band, 0.0, color);
    }
    for segment in reader.takeovers() {
        let band = egui::Rect::from_x_y_ranges(
            x(segment.start_ns)..=x(segment.end_ns.unwrap_or(end)),
            rect.top()..=rect.center().y,
        );
        painter.rect_filled(band, 0.0, Color32::from_rgb(255, 150, 40));
    }
    if let Some(from) = lose_from {
        let red = Color32::from_rgb(220, 40, 40);
        let mark = x(start + from);
        let lost =
            egui::Rect::from_x_y_ranges(mark..=rect.right(), rect.bottom() - 4.0..=rect.bottom());
        painter.rect_filled(lost, 0.0, red);
        let top = egui::pos2(mark, rect.top());
        painter.line_segment(
            [top, egui::pos2(mark, rect.bottom())],
            Stroke::new(3.0, red),
        );
    }
    let head = x(now_ns);
    painter.line_segment(
        [
            egui::pos2(head, rect.top()),
            egui::pos2(head, rect.bottom()),
        ],
        Stroke::new(2.0, Color32::WHITE),
    );
}

/// First bird's-eye frames of episodes, decoded on a worker thread for the browser.
struct Thumbnails {
    requests: Sender<(String, PathBuf)>,
    results: Receiver<(String, Option<egui::ColorImage>)>,
    asked: std::collections::HashSet<String>,
    textures: HashMap<String, TextureHandle>,
}

impl Default for Thumbnails {
    fn default() -> Self {
        let (requests, inbox) = channel::<(String, PathBuf)>();
        let (outbox, results) = channel();
        std::thread::Builder::new()
            .name("thumbnails".into())
            .spawn(move || {
                for (id, path) in inbox {
                    let image = thumbnail(&path);
                    if outbox.send((id, image)).is_err() {
                        break;
                    }
                }
            })
            .expect("starting the thumbnail thread");
        Thumbnails {
            requests,
            results,
            asked: Default::default(),
            textures: HashMap::new(),
        }
    }
}

impl Thumbnails {
    fn want(&mut self, id: &str, path: PathBuf) {
        if self.asked.insert(id.to_string()) {
            let _ = self.requests.send((id.to_string(), path));
        }
    }

    fn poll(&mut self, ctx: &egui::Context) {
        while let Ok((id, image)) = self.results.try_recv() {
            if let Some(image) = image {
                let texture =
                    ctx.load_texture(format!("thumb/{id}"), image, egui::TextureOptions::LINEAR);
                self.textures.insert(id, texture);
            }
        }
    }

    fn get(&self, id: &str) -> Option<&TextureHandle> {
        self.textures.get(id)
    }
}

/// The first frame of the episode's first camera (bird's eye when it has one).
fn thumbnail(path: &Path) -> Option<egui::ColorImage> {
    let reader = EpisodeReader::open(path).ok()?;
    let cameras = reader.cameras();
    let camera = cameras
        .iter()
        .find(|c| c.as_str() == "birdseye")
        .or(cameras.first())?;
    let stored = reader.frames(camera).first()?;
    views::color_image(&CameraFrame {
        camera: camera.clone(),
        capture_ns: stored.capture_ns,
        width: 0,
        height: 0,
        pixels: FramePixels::Jpeg(stored.jpeg.clone()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(id: &str, score: Option<f64>, takeovers: i64) -> EpisodeRow {
        EpisodeRow {
            id: id.into(),
            file: format!("episodes/{id}.mcap"),
            garment: "trousers".into(),
            task: rig::task::TaskKey::new("trousers", "pref_1"),
            preference: Some("pref_1".into()),
            operator: "ann".into(),
            source: recorder::EpisodeSource::Rollout,
            status: EpisodeStatus::Complete,
            started_at: std::time::SystemTime::UNIX_EPOCH,
            duration_s: Some(10.0),
            takeovers,
            seed: None,
            score,
            problem: None,
        }
    }

    /// Episodes a (score 0.2, one takeover), b (no score, three) and c (0.9, none).
    fn three_episodes() -> AnnotateTab {
        AnnotateTab {
            rows: vec![
                row("a", Some(0.2), 1),
                row("b", None, 3),
                row("c", Some(0.9), 0),
            ],
            ..AnnotateTab::default()
        }
    }

    fn ids(tab: &AnnotateTab) -> Vec<&str> {
        tab.visible_rows().iter().map(|r| r.id.as_str()).collect()
    }

    #[test]
    fn the_browser_sorts_by_score_and_takeovers_and_filters_by_label() {
        let mut tab = three_episodes();
        tab.sort = SortOrder::HighestScore;
        assert_eq!(ids(&tab), ["c", "a", "b"], "no score sorts last");
        tab.sort = SortOrder::MostTakeovers;
        assert_eq!(ids(&tab), ["b", "a", "c"]);

        tab.active_preference
            .insert("trousers".into(), "pref_1".into());
        tab.labels = vec![Label {
            episode_id: "a".into(),
            garment: "trousers".into(),
            preference: "pref_1".into(),
            outcome: LabelOutcome::Lose,
            lose_from_ns: None,
            annotator: "ann".into(),
            labelled_at: "2026-12-15T11:00:00Z".into(),
        }];
        tab.label_filter = Some(LabelFilter::Lose);
        assert_eq!(ids(&tab), ["a"]);
        tab.label_filter = Some(LabelFilter::Unlabelled);
        assert_eq!(ids(&tab), ["b", "c"]);
        tab.label_filter = Some(LabelFilter::Win);
        assert!(ids(&tab).is_empty());
    }

    #[test]
    fn the_browser_filters_by_score_duration_and_takeover_ranges() {
        let mut tab = three_episodes();
        tab.sort = SortOrder::Oldest;
        tab.ranges.score.min = Some(0.5);
        assert_eq!(
            ids(&tab),
            ["c"],
            "an episode without a score fails a score bound"
        );
        tab.ranges.score = Bounds::default();
        tab.ranges.takeovers = Bounds {
            min: Some(1.0),
            max: Some(2.0),
        };
        assert_eq!(ids(&tab), ["a"]);
        tab.ranges.takeovers.max = None;
        assert_eq!(ids(&tab), ["a", "b"]);
        tab.ranges = RangeFilters::default();
        assert_eq!(ids(&tab), ["a", "b", "c"]);
    }
}
