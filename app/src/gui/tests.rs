//! Click-through tests of the window on the simulated rig, with egui_kittest: no display needed.
//! They drive the real rig service, recorder and catalog, and check the files that result.

use std::path::Path;
use std::time::{Duration, Instant};

use eframe::egui;
use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use recorder::{Catalog, EpisodeReader, EpisodeSource, EpisodeStatus, LabelChange, LabelOutcome};

use policy::loss::Method;

use super::settings::Tab;
use super::{CreaseApp, GuiArgs};

/// A window on the simulated rig recording into `dataset`, opened on `tab`.
fn window(dataset: &Path, tab: Tab) -> Harness<'static, CreaseApp> {
    window_with(
        GuiArgs {
            dataset: Some(dataset.to_path_buf()),
            ..GuiArgs::default()
        },
        tab,
    )
}

fn window_with(args: GuiArgs, tab: Tab) -> Harness<'static, CreaseApp> {
    let mut harness = open_window(args, tab);
    step_until(&mut harness, "every camera delivers frames", |app| {
        let snapshot = app.snapshot();
        snapshot.rig.as_ref().is_some_and(|rig| {
            !rig.cameras.is_empty() && snapshot.frames.len() == rig.cameras.len()
        })
    });
    harness
}

/// The window's arguments for a rig file, recording into `dataset`.
fn on_rig_file(file: std::path::PathBuf, dataset: std::path::PathBuf) -> GuiArgs {
    GuiArgs {
        rig: Some(drivers::RigSpec::File(file)),
        dataset: Some(dataset),
        ..GuiArgs::default()
    }
}

/// A window opened with `args` on `tab`, not waited for (a real rig may have no cameras).
fn open_window(args: GuiArgs, tab: Tab) -> Harness<'static, CreaseApp> {
    Harness::builder()
        .with_size([1280.0, 800.0])
        .build_eframe(move |cc| CreaseApp::new(cc, args, Some(tab)))
}

/// Steps the window until `done` holds, failing after 20 s with `what`.
fn step_until(harness: &mut Harness<'_, CreaseApp>, what: &str, done: impl Fn(&CreaseApp) -> bool) {
    step_until_within(harness, 20.0, what, done)
}

/// Steps the window until `done` holds, failing after `seconds` with `what`.
fn step_until_within(
    harness: &mut Harness<'_, CreaseApp>,
    seconds: f64,
    what: &str,
    done: impl Fn(&CreaseApp) -> bool,
) {
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    loop {
        harness.step();
        if done(harness.state()) {
            return;
        }
        let state = harness.state();
        assert!(
            Instant::now() < deadline,
            "timed out waiting until {what}; the window shows: {:?} {:?} {:?}, the episode: {:?}",
            state.snapshot().error,
            state.operate.error,
            state.snapshot().rollout,
            state.snapshot().episode_end,
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Steps the window for `seconds` of wall time (the rig runs in real time).
fn run_for(harness: &mut Harness<'_, CreaseApp>, seconds: f64) {
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < end {
        harness.step();
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn record_stop_and_label_a_demonstration_of_the_scripted_expert() {
    let dir = tempfile::tempdir().unwrap();
    let mut harness = window(dir.path(), Tab::Record);

    harness.get_by_label("Scripted expert").click();
    step_until(&mut harness, "the expert drives", |app| {
        app.snapshot().mode == super::service::ControlMode::ScriptedExpert
    });
    harness.get_by_label("Start recording  (B)").click();
    step_until(&mut harness, "recording starts", |app| {
        app.snapshot().recording.is_some()
    });
    run_for(&mut harness, 1.5);
    harness.get_by_label("Stop and keep  (K)").click();
    step_until(&mut harness, "the episode is finished", |app| {
        app.snapshot().last_episode.is_some()
    });
    let finished = harness.state().snapshot().last_episode.clone().unwrap();
    assert!(finished.kept);
    assert!(
        harness.query_by_label_contains("RESET").is_some(),
        "the reset phase is shown"
    );

    // The catalog lists it as complete, and its file holds every camera.
    let catalog = Catalog::open(dir.path().join("catalog.sqlite")).unwrap();
    let rows = catalog.episodes().unwrap();
    assert_eq!(rows.len(), 1);
    let row = &rows[0];
    assert_eq!(row.id, finished.id);
    assert_eq!(row.status, EpisodeStatus::Complete);
    assert_eq!(
        (row.garment.as_str(), row.preference.as_deref()),
        ("trousers", Some("pref_1"))
    );
    assert!(
        row.duration_s.unwrap() > 1.0,
        "duration {:?}",
        row.duration_s
    );
    let reader = EpisodeReader::open(dir.path().join(&row.file)).unwrap();
    let cameras = harness
        .state()
        .snapshot()
        .rig
        .as_ref()
        .unwrap()
        .cameras
        .len();
    assert_eq!(reader.cameras().len(), cameras);
    for camera in reader.cameras() {
        assert!(
            reader.frames(&camera).len() >= 10,
            "{camera}: {} frames",
            reader.frames(&camera).len()
        );
    }
    assert!(reader.states().len() >= 10);

    // Label it a win for its preference with one key, then undo by relabelling.
    harness.get_by_label("Annotate  (annotator)").click();
    step_until(&mut harness, "the episode is listed", |app| {
        app.annotate.visible_rows().len() == 1
    });
    harness.get_by_label(&row.id).click();
    step_until(&mut harness, "the episode plays back", |app| {
        app.annotate.is_playing_back()
    });
    harness.key_press(egui::Key::Y);
    harness.step();
    let labels = catalog.current_labels().unwrap();
    assert_eq!(labels.len(), 1);
    assert_eq!(
        (labels[0].preference.as_str(), labels[0].outcome),
        ("pref_1", LabelOutcome::Win)
    );
    harness.key_press(egui::Key::L);
    harness.step();
    assert_eq!(
        catalog.current_labels().unwrap()[0].outcome,
        LabelOutcome::Lose
    );
    harness.key_press(egui::Key::U);
    harness.step();
    assert_eq!(
        catalog.current_labels().unwrap()[0].outcome,
        LabelOutcome::Win,
        "undo restores the win"
    );
    assert_eq!(
        catalog.label_history(&row.id).unwrap().len(),
        3,
        "relabelling keeps history"
    );
    // Retracted with its key, the episode has no label; undo brings the win back.
    harness.key_press(egui::Key::Backspace);
    harness.step();
    assert!(catalog.current_labels().unwrap().is_empty());
    let history = catalog.label_history(&row.id).unwrap();
    assert_eq!(history.last().unwrap().change, LabelChange::Retracted);
    harness.key_press(egui::Key::U);
    harness.step();
    assert_eq!(
        catalog.current_labels().unwrap()[0].outcome,
        LabelOutcome::Win
    );
    // Undoing the session's first label, given to an unlabelled episode, retracts it.
    harness.key_press(egui::Key::U);
    harness.step();
    assert!(
        catalog.current_labels().unwrap().is_empty(),
        "no label before the session"
    );
}

/// Records `episodes` scripted trousers/pref_1 demonstrations (16x16 cameras) into a dataset
/// at `dir`; their ids.
fn record_demonstrations(dir: &Path, episodes: u64) -> Vec<String> {
    record_demonstrations_at(dir, episodes, 16)
}

/// [`record_demonstrations`] with cameras of `image_size` pixels a side.
fn record_demonstrations_at(dir: &Path, episodes: u64, image_size: u32) -> Vec<String> {
    let mut dataset = recorder::Dataset::create_or_open(dir).unwrap();
    let request = workflows::record::RecordRequest {
        task: sim::TaskLibrary::load_default()
            .unwrap()
            .task("trousers", "pref_1")
            .unwrap(),
        first_seed: 0,
        episodes,
        options: sim::SimOptions::with_image_size(image_size),
    };
    let recorded =
        workflows::record::record_expert_episodes(&mut dataset, &request, &mut |_| {}).unwrap();
    recorded.into_iter().map(|e| e.id).collect()
}

#[test]
fn a_loss_marked_from_the_playhead_is_shown_kept_in_the_history_and_undone() {
    let dir = tempfile::tempdir().unwrap();
    record_demonstrations(dir.path(), 1);
    let catalog = Catalog::open(dir.path().join("catalog.sqlite")).unwrap();
    let mut harness = window(dir.path(), Tab::Annotate);
    step_until(&mut harness, "the episode plays back", |app| {
        app.annotate.is_playing_back()
    });
    harness.state_mut().annotate.seek(3.0);
    harness.key_press(egui::Key::M);
    harness.step();
    let mark = |catalog: &Catalog| {
        let labels = catalog.current_labels().unwrap();
        labels.first().map(|l| (l.outcome, l.lose_from_ns))
    };
    assert_eq!(
        mark(&catalog),
        Some((LabelOutcome::Lose, Some(3_000_000_000)))
    );
    harness.step();
    assert!(harness.query_by_label("Loses from 3.00 s on").is_some());
    assert!(
        harness
            .query_by_label_contains("pref_1: lose from 3.00 s")
            .is_some(),
        "the history shows the mark"
    );
    // A plain win replaces the mark; undo brings the marked loss back, and undo again none.
    harness.key_press(egui::Key::Y);
    harness.step();
    assert_eq!(mark(&catalog), Some((LabelOutcome::Win, None)));
    harness.key_press(egui::Key::U);
    harness.step();
    assert_eq!(
        mark(&catalog),
        Some((LabelOutcome::Lose, Some(3_000_000_000)))
    );
    harness.key_press(egui::Key::U);
    harness.step();
    assert_eq!(mark(&catalog), None);
}

#[test]
fn an_episode_of_another_robot_plays_back_and_is_labelled() {
    let dir = tempfile::tempdir().unwrap();
    let mut dataset = recorder::Dataset::create_or_open(dir.path()).unwrap();
    let id = recorder::bench::record_foreign_episode(&mut dataset, 20).unwrap();
    let preference = recorder::Preference {
        garment: "trousers".into(),
        name: "pref_1".into(),
        description: "legs first, then in half".into(),
    };
    dataset.catalog().upsert_preference(&preference).unwrap();
    let mut harness = window(dir.path(), Tab::Annotate);
    step_until(&mut harness, "the episode plays back", |app| {
        app.annotate.is_playing_back()
    });
    let said = "Robot aloha (14 state and 14 action values), not crease's arms";
    assert!(harness.query_by_label_contains(said).is_some());
    harness.key_press(egui::Key::Y);
    harness.step();
    let labels = dataset.catalog().current_labels().unwrap();
    let labelled: Vec<_> = labels
        .iter()
        .map(|l| (l.episode_id.as_str(), l.outcome))
        .collect();
    assert_eq!(labelled, [(id.as_str(), LabelOutcome::Win)]);
}

#[test]
fn several_episodes_are_labelled_at_once_and_undone_in_one_step() {
    let dir = tempfile::tempdir().unwrap();
    let ids = record_demonstrations(dir.path(), 3);
    let catalog = Catalog::open(dir.path().join("catalog.sqlite")).unwrap();

    let mut harness = window(dir.path(), Tab::Annotate);
    step_until(&mut harness, "the episodes are listed", |app| {
        app.annotate.visible_rows().len() == 3
    });
    harness.get_by_label(&ids[0]).click();
    harness.step();
    for id in &ids[1..] {
        harness
            .get_by_label(id)
            .click_modifiers(egui::Modifiers::COMMAND);
        harness.step();
    }
    assert!(
        harness
            .query_by_label_contains("3 episodes: a label goes to all")
            .is_some()
    );
    harness.key_press(egui::Key::Y);
    harness.step();
    let labels = catalog.current_labels().unwrap();
    assert_eq!(labels.len(), 3, "{labels:?}");
    assert!(labels.iter().all(|l| l.outcome == LabelOutcome::Win));

    // One undo takes the whole batch back; none had a label before.
    harness.key_press(egui::Key::U);
    harness.step();
    assert!(catalog.current_labels().unwrap().is_empty());

    // A plain click ends the batch: the next label goes to that episode alone.
    harness.get_by_label(&ids[1]).click();
    harness.step();
    harness.key_press(egui::Key::L);
    harness.step();
    let labels = catalog.current_labels().unwrap();
    assert_eq!(labels.len(), 1);
    assert_eq!(
        (labels[0].episode_id.as_str(), labels[0].outcome),
        (ids[1].as_str(), LabelOutcome::Lose)
    );
}

#[test]
fn the_scripted_expert_in_the_window_folds_the_episode_that_sim_run_folds() {
    let dir = tempfile::tempdir().unwrap();
    let mut harness = window(dir.path(), Tab::Record);
    harness.get_by_label("Scripted expert").click();
    step_until(&mut harness, "the expert drives", |app| {
        app.snapshot().mode == super::service::ControlMode::ScriptedExpert
    });
    let take = start_take(&mut harness);
    // The rig runs in real time, and the expert needs some 16 simulated seconds.
    step_until_within(&mut harness, 120.0, "the episode ends", |app| {
        app.snapshot()
            .last_episode
            .as_ref()
            .is_some_and(|e| e.id == take.id && e.end.is_some())
    });
    let ended = harness.state().snapshot().last_episode.clone().unwrap();
    let end = ended.end.clone().unwrap();
    // What `crease sim run --garment trousers --pref pref_1 --seed 0` runs.
    let task = sim::TaskLibrary::load_default()
        .unwrap()
        .task("trousers", "pref_1")
        .unwrap();
    let reference =
        workflows::episode::run_expert(&task, 0, sim::SimOptions::default(), Vec::new()).unwrap();
    assert_eq!(Some(end.reason), reference.score.end, "{end:?}");
    assert!(
        (end.score - reference.score.score).abs() <= 0.05,
        "window {} against sim run {}",
        end.score,
        reference.score.score
    );
    harness.step();
    assert!(
        harness
            .query_by_label_contains("ended (completed")
            .is_some(),
        "the window says how it ended"
    );
    assert!(harness.query_by_label_contains("RESET").is_some());
    assert!(
        harness.state().snapshot().recording.is_none(),
        "recording stopped"
    );
    let catalog = Catalog::open(dir.path().join("catalog.sqlite")).unwrap();
    assert_eq!(
        catalog.episode(&take.id).unwrap().status,
        EpisodeStatus::Complete
    );
    let reader = EpisodeReader::open(&ended.path).unwrap();
    assert_eq!(
        reader.outcome().get("end_reason").map(String::as_str),
        Some("completed")
    );
}

/// Presses `B` and waits for the take to start.
fn start_take(harness: &mut Harness<'_, CreaseApp>) -> super::service::RecordingStatus {
    harness.key_press(egui::Key::B);
    step_until(harness, "recording starts", |app| {
        app.snapshot().recording.is_some()
    });
    harness.state().snapshot().recording.clone().unwrap()
}

/// Presses `X` and waits for the take after `discarded` to start.
fn discard_take(harness: &mut Harness<'_, CreaseApp>, discarded: &super::service::RecordingStatus) {
    harness.key_press(egui::Key::X);
    step_until(harness, "the take is discarded and recorded again", |app| {
        app.snapshot()
            .recording
            .as_ref()
            .is_some_and(|r| r.id != discarded.id)
    });
}

#[test]
fn discard_deletes_the_take_and_records_it_again() {
    let dir = tempfile::tempdir().unwrap();
    let mut harness = window(dir.path(), Tab::Record);
    let first = start_take(&mut harness);
    run_for(&mut harness, 0.5);
    discard_take(&mut harness, &first);
    assert!(!first.path.exists(), "the discarded take's file is gone");
    let catalog = Catalog::open(dir.path().join("catalog.sqlite")).unwrap();
    let discarded = catalog.episode(&first.id).unwrap();
    assert_eq!(discarded.status, EpisodeStatus::Discarded, "not corrupt");
    assert_eq!(
        discarded.problem.as_deref(),
        Some(workflows::live_session::DISCARDED)
    );
    // The annotator's browser leaves it out, unless asked for discarded takes.
    harness.get_by_label("Annotate  (annotator)").click();
    step_until(&mut harness, "the browser lists the take", |app| {
        !app.annotate.visible_rows().is_empty() || app.annotate.status.is_some()
    });
    let listed = |app: &CreaseApp| app.annotate.visible_rows().iter().any(|r| r.id == first.id);
    assert!(!listed(harness.state()));
    harness.state_mut().annotate.status = Some(EpisodeStatus::Discarded);
    assert!(listed(harness.state()));
    // Closing the window mid-recording finishes the episode.
    let second = harness.state().snapshot().recording.clone().unwrap();
    drop(harness);
    let row = catalog.episode(&second.id).unwrap();
    assert_eq!(row.status, EpisodeStatus::Complete);
    EpisodeReader::open(&second.path).unwrap();
}

#[test]
fn the_estop_key_latches_through_discard_and_next_episode_until_cleared() {
    let dir = tempfile::tempdir().unwrap();
    let mut harness = window(dir.path(), Tab::Record);
    let first = start_take(&mut harness);
    harness.key_press(egui::Key::Escape);
    step_until(&mut harness, "the e-stop latches", |app| {
        app.snapshot().estop.is_some()
    });
    discard_take(&mut harness, &first);
    run_for(&mut harness, 0.3);
    assert!(
        harness.state().snapshot().estop.is_some(),
        "discard cleared it"
    );
    harness.key_press(egui::Key::K);
    step_until(&mut harness, "the take is kept", |app| {
        app.snapshot().recording.is_none()
    });
    harness.key_press(egui::Key::N);
    step_until(&mut harness, "the next episode records", |app| {
        app.snapshot().recording.is_some()
    });
    run_for(&mut harness, 0.3);
    assert!(
        harness.state().snapshot().estop.is_some(),
        "next cleared it"
    );
    assert!(harness.query_by_label("E-STOPPED").is_some());
    harness.get_by_label("Clear e-stop  (Enter)").click();
    step_until(&mut harness, "the e-stop clears", |app| {
        app.snapshot().estop.is_none()
    });
}

/// An untrained `lite` policy for the cameras of trousers/pref_1, saved as `DIR/best` and
/// registered in `dataset`'s catalog as `crease train` registers it, so the Operate tab lists it.
pub(crate) fn untrained_checkpoint(dir: &Path, dataset: &Path) {
    untrained_checkpoint_of(dir, dataset, None);
}

/// [`untrained_checkpoint`], of `robot` (`None`: crease's arms).
fn untrained_checkpoint_of(dir: &Path, dataset: &Path, robot: Option<&str>) {
    use policy::checkpoint::TrainingRecord;
    let mut policy = super::service::tests::untrained_policy(&["birdseye", "right_wrist"]);
    policy.config.robot = robot.map(str::to_string);
    let record = TrainingRecord {
        loss: 0.0,
        preference: Some("pref_1".into()),
        ..TrainingRecord::before_training(policy::loss::Method::Ddpm)
    };
    let best = dir.join("best");
    policy::checkpoint::save(&best, &policy, &record, None).unwrap();
    let dataset = recorder::Dataset::create_or_open(dataset).unwrap();
    workflows::checkpoints::register(dataset.catalog(), &best, None, &[]).unwrap();
}

/// The checkpoints `dataset`'s catalog lists under `folder`.
fn listed(dataset: &Path, folder: &Path) -> Vec<recorder::CheckpointRow> {
    let catalog = recorder::Catalog::open(dataset.join(recorder::dataset::CATALOG_FILE)).unwrap();
    workflows::checkpoints::listed_under(&catalog, folder).unwrap()
}

#[test]
fn a_policy_served_from_another_machine_rolls_out_from_the_operate_tab() {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap().to_string();
    let served = super::service::tests::untrained_policy(&["birdseye", "right_wrist"]);
    std::thread::spawn(move || policy::remote::serve(listener, served, "untrained".into()));
    let dir = tempfile::tempdir().unwrap();
    let mut harness = window_with(
        GuiArgs {
            dataset: Some(dir.path().join("dataset")),
            ..GuiArgs::default()
        },
        Tab::Operate,
    );
    harness.state_mut().operate.server = address.clone();
    // Generous: this loaded host runs the server too.
    harness.state_mut().operate.server_deadline_ms = 60_000;
    harness.step();
    harness
        .get_by_label("Start rollout from the server")
        .click();
    step_until(&mut harness, "the served policy commands", |app| {
        app.snapshot().in_control == rig::ControlSource::Policy
    });
    step_until(&mut harness, "a chunk comes back", |app| {
        app.snapshot()
            .rollout
            .as_ref()
            .is_some_and(|r| r.chunks > 0)
    });
    let running = harness.state().snapshot().rollout.clone().unwrap();
    assert_eq!(running.checkpoint, format!("untrained at {address}"));
    assert_eq!(running.error, None);
}

/// A catalog row at step 200 of `method` on `preset`.
fn catalog_row(
    method: &str,
    preset: &str,
    network_evaluations: Option<i64>,
) -> recorder::CheckpointEntry {
    recorder::CheckpointEntry {
        path: "/runs/best".into(),
        method: method.into(),
        garment: None,
        preference: None,
        preset: preset.into(),
        step: 200,
        validation_loss: None,
        validation_reward_margin: None,
        robot: None,
        network_evaluations,
        loser_guidance: None,
    }
}

#[test]
fn a_lerobot_checkpoint_is_listed_as_lerobots() {
    let entry = |preset: &str| catalog_row("ddpm", preset, None);
    let lerobot = format!("{}diffusion", policy::lerobot::PRESET_PREFIX);
    assert_eq!(
        super::operate::method_label(&entry(&lerobot)),
        "ddpm · step 200 · LeRobot"
    );
    assert_eq!(
        super::operate::method_label(&entry("lite")),
        "ddpm · step 200"
    );
}

#[test]
fn a_checkpoint_is_listed_with_its_network_evaluations_per_chunk() {
    let label = |method, steps| super::operate::method_label(&catalog_row(method, "lite", steps));
    assert_eq!(label("ddpm", Some(10)), "ddpm · step 200 · 10 DDIM steps");
    assert_eq!(
        label("distill", Some(1)),
        "distill · step 200 · 1 step a chunk"
    );
    assert_eq!(
        label("distill", Some(3)),
        "distill · step 200 · 3 steps a chunk"
    );
    let guided = recorder::CheckpointEntry {
        loser_guidance: Some(1.5),
        ..catalog_row("ddpm", "lite", Some(20))
    };
    assert_eq!(
        super::operate::method_label(&guided),
        "ddpm · step 200 · 10 DDIM steps of 2 networks · guided away from the losers at 1.5"
    );
}

#[test]
fn the_retrain_tab_distils_the_picked_checkpoint_into_a_student_the_operate_tab_lists() {
    let dir = tempfile::tempdir().unwrap();
    record_demonstrations_at(&dir.path().join("dataset"), 1, 96);
    let mut harness = operate_with_checkpoint(dir.path(), None);
    let teacher = dir.path().join("checkpoints/best");
    harness.get_by_label("checkpoints/best").click();
    harness.step();
    let tab = &mut harness.state_mut().retrain;
    (tab.method, tab.steps, tab.batch, tab.student_steps) = (Method::Distill, 2, 4, 2);
    harness.get_by_label("Retrain  (operator)").click();
    harness.step();
    assert!(harness.query_by_label("Student steps").is_some());
    // A new policy has nothing to distil.
    harness.get_by_label("Start training").click();
    harness.step();
    let error = harness.state().retrain.error.clone().unwrap_or_default();
    assert!(error.contains("distill makes a fast student"), "{error}");
    harness.get_by_label("the checkpoint picked below").click();
    harness.step();
    wait_for_label(&mut harness, "Takes about", 300);
    harness.get_by_label("Start training").click();
    let best = wait_for_training(&mut harness);
    let info = policy::checkpoint::read_info(&best).unwrap();
    assert_eq!(info.training.method, Method::Distill);
    assert_eq!(info.policy.diffusion.distilled_steps, Some(2));
    let taught_by = info.training.reference.map(std::path::PathBuf::from);
    assert_eq!(taught_by, Some(teacher));
    harness.get_by_label("Operate  (operator)").click();
    let deadline = Instant::now() + Duration::from_secs(30);
    let student = "distill · step 2 · 2 steps a chunk";
    // The run's `best` and `last`, once the list has refreshed.
    while harness.query_all_by_label(student).count() < 2 {
        assert!(Instant::now() < deadline, "the student is not listed");
        run_for(&mut harness, 0.2);
    }
}

#[test]
fn the_retrain_tab_guides_a_ddpm_run_away_from_the_losers_and_the_operate_tab_lists_it() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("dataset");
    let recorded = record_demonstrations_at(&dataset, 2, 96);
    let catalog = Catalog::open(dataset.join(recorder::dataset::CATALOG_FILE)).unwrap();
    (catalog.label(&recorded[1], "pref_1", LabelOutcome::Lose, "test")).unwrap();
    let mut harness = operate_with_checkpoint(dir.path(), None);
    harness.get_by_label("checkpoints/best").click();
    harness.step();
    let tab = &mut harness.state_mut().retrain;
    (tab.steps, tab.batch) = (2, 4);
    harness.get_by_label("Retrain  (operator)").click();
    harness.step();
    // A new policy has no start for both models to share.
    assert!(
        harness
            .query_by_label("guide away from a model of the losers")
            .is_none()
    );
    harness.get_by_label("the checkpoint picked below").click();
    harness.step();
    harness
        .get_by_label("guide away from a model of the losers")
        .click();
    harness.step();
    assert_eq!(harness.state().retrain.guidance, Some(0.5));
    assert!(harness.query_by_label_contains("ddpm, guided: ").is_some());
    wait_for_label(&mut harness, "Takes about", 300);
    harness.get_by_label("Start training").click();
    let guided = wait_for_training(&mut harness);
    assert!(guided.ends_with("guided"), "{}", guided.display());
    let info = policy::checkpoint::read_info(&guided).unwrap();
    assert_eq!(info.policy.diffusion.loser_guidance, Some(0.5));
    harness.get_by_label("Operate  (operator)").click();
    let deadline = Instant::now() + Duration::from_secs(30);
    let label = "ddpm · step 2 · 10 DDIM steps of 2 networks · guided away from the losers at 0.5";
    while harness.query_by_label(label).is_none() {
        assert!(Instant::now() < deadline, "the guided policy is not listed");
        run_for(&mut harness, 0.2);
    }
}

/// The Operate tab of a dataset in `dir` whose `checkpoints/best` is an untrained policy of
/// `robot` (`None`: crease's arms).
fn operate_with_checkpoint(dir: &Path, robot: Option<&str>) -> Harness<'static, CreaseApp> {
    let checkpoints = dir.join("checkpoints");
    std::fs::create_dir_all(&checkpoints).unwrap();
    let dataset = dir.join("dataset");
    untrained_checkpoint_of(&checkpoints, &dataset, robot);
    window_with(
        GuiArgs {
            dataset: Some(dataset),
            checkpoints: Some(checkpoints),
            ..GuiArgs::default()
        },
        Tab::Operate,
    )
}

#[test]
fn a_policy_of_another_robot_is_listed_but_offers_no_rollout() {
    let dir = tempfile::tempdir().unwrap();
    let mut harness = operate_with_checkpoint(dir.path(), Some("aloha"));
    assert!(
        harness
            .query_by_label("ddpm · step 0 · 10 DDIM steps · robot aloha")
            .is_some()
    );
    harness.get_by_label("checkpoints/best").click();
    harness.step();
    let said = "This policy learnt robot aloha's state and action, not crease's arms";
    assert!(harness.query_by_label_contains(said).is_some());
    harness.get_by_label("Start rollout").click();
    run_for(&mut harness, 0.5);
    assert!(
        harness.state().snapshot().rollout.is_none(),
        "nothing started"
    );
    assert!(!harness.state().operate.is_loading());
}

#[test]
fn a_rollout_with_a_keyboard_takeover_is_recorded_with_its_segment() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("dataset");
    let mut harness = operate_with_checkpoint(dir.path(), None);
    harness.get_by_label("checkpoints/best").click();
    harness.get_by_label("bf16").click();
    harness.step();
    harness.get_by_label("Start rollout").click();
    step_until(&mut harness, "the policy commands", |app| {
        app.snapshot().in_control == rig::ControlSource::Policy
    });
    let running = harness.state().snapshot().rollout.clone().unwrap();
    assert_eq!(
        running.precision,
        policy::Precision::Bf16,
        "the chosen format"
    );
    step_until(&mut harness, "the predicted chunk is drawn", |app| {
        app.snapshot()
            .chunk_in_scene
            .iter()
            .any(|(_, points)| points.len() > 1)
    });
    harness.key_down(egui::Key::Space);
    step_until(&mut harness, "the operator takes over", |app| {
        app.snapshot().in_control == rig::ControlSource::Operator
    });
    assert!(
        harness
            .query_all_by_label_contains("OPERATOR")
            .next()
            .is_some(),
        "who is in control is shown"
    );
    run_for(&mut harness, 0.3);
    harness.key_up(egui::Key::Space);
    step_until(&mut harness, "the policy is back in control", |app| {
        app.snapshot().in_control != rig::ControlSource::Operator
    });
    assert_eq!(
        harness
            .state()
            .snapshot()
            .rollout
            .as_ref()
            .unwrap()
            .takeovers,
        1
    );
    harness.get_by_label("Stop rollout").click();
    step_until(&mut harness, "the rollout is finished", |app| {
        app.snapshot().last_episode.is_some() && app.snapshot().rollout.is_none()
    });
    let catalog = Catalog::open(dataset.join("catalog.sqlite")).unwrap();
    let rows = catalog.episodes().unwrap();
    assert_eq!(rows.len(), 1);
    assert_eq!(
        (rows[0].source, rows[0].takeovers),
        (EpisodeSource::Rollout, 1)
    );
    let segments = catalog.segments(&rows[0].id).unwrap();
    assert!(segments[0].end_ns.unwrap() > segments[0].start_ns);
    let reader = EpisodeReader::open(dataset.join(&rows[0].file)).unwrap();
    assert_eq!(reader.takeovers().len(), 1);
    assert!(
        reader
            .message_counts()
            .get("/policy/action_chunk")
            .is_some_and(|&n| n >= 1),
        "the predicted chunks are recorded: {:?}",
        reader.message_counts()
    );
}

/// Steps until the window shows a label containing `text`.
fn wait_for_label(harness: &mut Harness<'_, CreaseApp>, text: &str, seconds: u64) {
    let deadline = Instant::now() + Duration::from_secs(seconds);
    while harness.query_by_label_contains(text).is_none() {
        if Instant::now() >= deadline {
            let estimate = harness
                .query_by_label_contains("estimate")
                .or_else(|| harness.query_by_label_contains("measuring"))
                .map(|node| format!("{node:?}"));
            panic!("no label with {text:?} within {seconds} s; shown: {estimate:?}");
        }
        harness.step();
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Steps until the live rollout runs the policy of `checkpoint`.
fn wait_for_rollout_of(harness: &mut Harness<'_, CreaseApp>, checkpoint: &std::path::Path) {
    let checkpoint = checkpoint.display().to_string();
    step_until(harness, "the rollout runs the checkpoint", |app| {
        app.snapshot()
            .rollout
            .as_ref()
            .is_some_and(|r| r.checkpoint == checkpoint)
    });
}

/// Stops the live rollout from the Operate tab and waits until its episode is kept.
fn stop_rollout(harness: &mut Harness<'_, CreaseApp>) {
    harness.get_by_label("Operate  (operator)").click();
    run_for(harness, 0.2);
    harness.get_by_label("Stop rollout").click();
    step_until(harness, "the rollout is finished", |app| {
        app.snapshot().rollout.is_none() && app.snapshot().last_episode.is_some()
    });
}

/// Steps until the Retrain tab's training run has ended, failing with its error if it failed.
fn wait_for_training(harness: &mut Harness<'_, CreaseApp>) -> std::path::PathBuf {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        harness.step();
        if let Some(outcome) = harness.state().retrain.outcome() {
            let best = outcome.unwrap_or_else(|e| panic!("training failed: {e}"));
            // Let the buttons for the new checkpoint settle before clicking them.
            run_for(harness, 0.3);
            return best;
        }
        assert!(Instant::now() < deadline, "training did not end in 120 s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn record_label_train_roll_out_take_over_retrain_and_deploy() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("dataset");
    let checkpoints = dir.path().join("checkpoints");
    let mut harness = window_with(
        GuiArgs {
            dataset: Some(dataset.clone()),
            checkpoints: Some(checkpoints.clone()),
            ..GuiArgs::default()
        },
        Tab::Record,
    );

    // Record: a demonstration by the scripted expert.
    harness.get_by_label("Scripted expert").click();
    step_until(&mut harness, "the expert drives", |app| {
        app.snapshot().mode == super::service::ControlMode::ScriptedExpert
    });
    harness.key_press(egui::Key::B);
    step_until(&mut harness, "recording starts", |app| {
        app.snapshot().recording.is_some()
    });
    run_for(&mut harness, 2.0);
    harness.key_press(egui::Key::K);
    step_until(&mut harness, "the demonstration is kept", |app| {
        app.snapshot().last_episode.is_some()
    });
    let demo = harness.state().snapshot().last_episode.clone().unwrap();

    // Label: a win for pref_1.
    harness.get_by_label("Annotate  (annotator)").click();
    step_until(&mut harness, "the episode is listed", |app| {
        app.annotate.visible_rows().len() == 1
    });
    harness.get_by_label(&demo.id).click();
    harness.step();
    harness.key_press(egui::Key::Y);
    harness.step();
    let catalog = Catalog::open(dataset.join("catalog.sqlite")).unwrap();
    assert_eq!(
        catalog.current_labels().unwrap()[0].outcome,
        LabelOutcome::Win
    );

    // Train: DDPM from scratch, a few small steps; the tab counts the data first. The run's
    // size is set before the tab opens, so that the step time is measured only for it.
    harness.state_mut().retrain.steps = 3;
    harness.state_mut().retrain.batch = 4;
    harness.get_by_label("Retrain  (operator)").click();
    harness.step();
    assert!(
        harness
            .query_by_label_contains("winning: 1 demonstrations")
            .is_some(),
        "the data the run will use is shown"
    );
    assert!(
        harness
            .query_by_label_contains("ddpm: Best measured")
            .is_some(),
        "what the method did in the measured comparison is shown"
    );
    // Before it starts: how long it will take, from a step time measured now, and what it
    // would replace.
    wait_for_label(&mut harness, "Takes about", 300);
    assert!(
        harness
            .query_by_label_contains("Nothing is deployed: the result can start a rollout")
            .is_some()
    );
    harness.get_by_label("Start training").click();
    let first = wait_for_training(&mut harness);
    let info = policy::checkpoint::read_info(&first).unwrap();
    assert_eq!(info.training.step, 3);
    assert_eq!(
        info.training.training_episodes,
        vec![policy::data::DataId::episode(demo.id.clone())]
    );

    // Roll it out and take over with the keyboard.
    harness
        .get_by_label("Start a rollout with the best checkpoint")
        .click();
    step_until(&mut harness, "the policy commands", |app| {
        app.snapshot().in_control == rig::ControlSource::Policy
    });
    harness.key_down(egui::Key::Space);
    step_until(&mut harness, "the operator takes over", |app| {
        app.snapshot().in_control == rig::ControlSource::Operator
    });
    run_for(&mut harness, 0.3);
    harness.key_up(egui::Key::Space);
    step_until(&mut harness, "the policy is back in control", |app| {
        app.snapshot().in_control != rig::ControlSource::Operator
    });
    stop_rollout(&mut harness);

    // Retrain from this loop, after its rollout ended: warm-start from the policy it ran,
    // then roll out the result and hot-swap the first policy back in.
    harness.get_by_label("Retrain  (operator)").click();
    harness.step();
    harness
        .get_by_label("the deployed policy (retrain from this loop)")
        .click();
    harness.step();
    harness.state_mut().retrain.steps = 2;
    wait_for_label(
        &mut harness,
        &format!(
            "Deploying the result replaces {}",
            super::operate::short_name(&first)
        ),
        60,
    );
    wait_for_label(&mut harness, "Takes about", 300);
    harness.get_by_label("Start training").click();
    harness.step();
    assert_eq!(harness.state().retrain.error, None);
    let second = wait_for_training(&mut harness);
    assert_ne!(first, second, "each run keeps its own checkpoints");
    let info = policy::checkpoint::read_info(&second).unwrap();
    assert_eq!(
        info.training.init.as_deref().map(std::path::Path::new),
        Some(first.as_path())
    );
    // Before deploying: the new checkpoint side by side with the deployed one in the simulator.
    harness.state_mut().retrain.compare_runs = 1;
    harness
        .get_by_label("Compare with the deployed checkpoint side by side")
        .click();
    wait_for_label(
        &mut harness,
        "P(the new checkpoint succeeds more often) = ",
        300,
    );
    assert!(harness.query_by_label("deployed").is_some());
    harness
        .get_by_label("Start a rollout with the best checkpoint")
        .click();
    wait_for_rollout_of(&mut harness, &second);
    // The operator holds the arms through the swap, so that an untrained policy cannot end
    // the simulated episode (the garment off the table, a gripper in it) before it.
    harness.key_down(egui::Key::Space);
    step_until(
        &mut harness,
        "the operator takes over the new policy",
        |app| app.snapshot().in_control == rig::ControlSource::Operator,
    );
    harness.get_by_label("Operate  (operator)").click();
    // Let the checkpoint list settle: a click lands where the row was drawn last.
    run_for(&mut harness, 0.5);
    harness
        .get_by_label(&super::operate::short_name(&first))
        .click();
    harness.step();
    harness.get_by_label("Deploy to the running policy").click();
    wait_for_rollout_of(&mut harness, &first);
    harness.key_up(egui::Key::Space);
    stop_rollout(&mut harness);

    // The catalog holds the demonstration and both rollouts, each with its takeover segment;
    // the checkpoint index lists both runs.
    let rows = catalog.episodes().unwrap();
    assert_eq!(rows.len(), 3);
    let rollouts: Vec<_> = rows
        .iter()
        .filter(|r| r.source == EpisodeSource::Rollout)
        .collect();
    assert_eq!(rollouts.len(), 2);
    assert!(rollouts.iter().all(|r| r.status == EpisodeStatus::Complete));
    assert!(rollouts.iter().all(|r| r.takeovers == 1));
    let listed = listed(&dataset, &checkpoints);
    for best in [&first, &second] {
        let entry = listed
            .iter()
            .find(|e| Path::new(&e.checkpoint.path) == best);
        let entry = entry.unwrap_or_else(|| panic!("{best:?} not listed"));
        let runs = entry.evaluation.as_ref().map(|e| e.runs);
        assert_eq!(runs, Some(1), "the side-by-side evaluations are kept");
    }
}

/// Starts the Record tab's Quest endpoint on a free loopback port and returns the port.
fn start_quest_endpoint(harness: &mut Harness<'_, CreaseApp>) -> u16 {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    harness.state_mut().settings.quest_listen = format!("127.0.0.1:{port}");
    harness.get_by_label("Start Quest endpoint").click();
    run_for(harness, 0.2);
    port
}

/// A stand-in headset on `port` playing the right controller through `keys`: time (s),
/// position in the app's frame, grip.
fn right_hand(port: u16, keys: &[(f64, [f64; 3], f64)]) -> teleop::quest::StandInHeadset {
    let keys: String = keys
        .iter()
        .map(|(t, p, grip)| {
            format!(
                "[[key]]\nt = {t}\nhand = \"right\"\nposition = [{}, {}, {}]\ngrip = {grip}\n",
                p[0], p[1], p[2]
            )
        })
        .collect();
    let script =
        teleop::quest::HeadsetScript::parse(&format!("rate_hz = 72.0\n{keys}"), "test").unwrap();
    teleop::quest::StandInHeadset::spawn(
        teleop::quest::HeadsetOptions::new(format!("127.0.0.1:{port}")),
        script,
    )
    .unwrap()
}

#[test]
fn a_stand_in_quest_headset_drives_the_arm_from_the_window_and_its_input_is_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let mut harness = window(dir.path(), Tab::Record);
    let port = start_quest_endpoint(&mut harness);
    harness
        .get_by_label("Quest headset (hold grip to move)")
        .click();
    step_until(&mut harness, "the headset mode is on", |app| {
        app.snapshot().mode == super::service::ControlMode::Quest
    });
    let take = start_take(&mut harness);
    let start = harness.state().snapshot().state.arms.right.pose.position;
    let left_start = harness.state().snapshot().state.arms.left.pose.position;

    // Engage, move the controller 10 cm along the app's x (robot -x), release.
    let headset = right_hand(
        port,
        &[
            (0.0, [0.2, 1.0, 0.3], 0.0),
            (0.3, [0.2, 1.0, 0.3], 1.0),
            (1.5, [0.1, 1.0, 0.3], 1.0),
            (1.8, [0.1, 1.0, 0.3], 0.0),
        ],
    );
    step_until(&mut harness, "the operator drives", |app| {
        app.snapshot().in_control == rig::ControlSource::Operator
    });
    run_for(&mut harness, 2.0);
    headset.join();
    let end = harness.state().snapshot().state.arms.right.pose.position;
    let moved = (0..3)
        .map(|k| (end[k] - start[k]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(
        (0.06..0.14).contains(&moved),
        "the right arm moved {moved} m"
    );
    // The left arm has no hand on it; after the release the arm holds.
    let left = harness.state().snapshot().state.arms.left.pose.position;
    assert_eq!(left, left_start);
    assert_eq!(
        harness.state().snapshot().in_control,
        rig::ControlSource::Hold
    );
    // The take keeps the raw controller input beside the filtered commands.
    harness.key_press(super::record::STOP_KEY);
    step_until(&mut harness, "the take is kept", |app| {
        app.snapshot()
            .last_episode
            .as_ref()
            .is_some_and(|e| e.id == take.id)
    });
    let reader = recorder::EpisodeReader::open(&take.path).unwrap();
    let inputs = reader.message_counts().get("/teleop/input").copied();
    assert!(
        inputs.is_some_and(|n| n >= 10),
        "{inputs:?} /teleop/input messages"
    );
}

#[test]
fn the_quest_frame_is_calibrated_by_two_guided_moves() {
    let dir = tempfile::tempdir().unwrap();
    let mut harness = window(dir.path(), Tab::Record);
    let port = start_quest_endpoint(&mut harness);
    harness.get_by_label("Calibrate the Quest frame").click();
    run_for(&mut harness, 0.1);
    assert!(harness.query_by_label_contains("robot's +x").is_some());
    // 20 cm along the app's +x (right), then 20 cm along its +z (forward), grip held for each.
    let headset = right_hand(
        port,
        &[
            (0.0, [0.0, 1.0, 0.0], 0.0),
            (0.3, [0.0, 1.0, 0.0], 1.0),
            (1.0, [0.2, 1.0, 0.0], 1.0),
            (1.2, [0.2, 1.0, 0.0], 0.0),
            (1.5, [0.2, 1.0, 0.0], 1.0),
            (2.2, [0.2, 1.0, 0.2], 1.0),
            (2.4, [0.2, 1.0, 0.2], 0.0),
            (2.8, [0.2, 1.0, 0.2], 0.0),
        ],
    );
    step_until(&mut harness, "the calibration is measured", |app| {
        app.settings.quest_calibration.is_some()
    });
    headset.join();
    let measured = harness.state().settings.quest_calibration.unwrap();
    let expected = teleop::calibration::Calibration::default();
    for (row, want) in measured.rotation.iter().zip(expected.rotation) {
        for (got, want) in row.iter().zip(want) {
            assert!((got - want).abs() < 0.05, "{measured:?}");
        }
    }
}

#[test]
fn the_checkpoint_folder_defaults_to_one_inside_the_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("dataset");
    let harness = window(&dataset, Tab::Operate);
    assert_eq!(
        harness.state().operate.folder,
        dataset.join("checkpoints").display().to_string()
    );
}

#[test]
fn a_preference_run_holds_the_checkpoint_it_starts_from_unless_told_otherwise() {
    let dir = tempfile::tempdir().unwrap();
    let mut harness = window(&dir.path().join("dataset"), Tab::Retrain);
    harness.state_mut().retrain.method = policy::loss::Method::Kto;
    harness.step();
    // By default the start checkpoint is the reference, and a new policy has none.
    harness.get_by_label("the checkpoint it starts from");
    harness.get_by_label("Start training").click();
    harness.step();
    let error = harness.state().retrain.error.clone().unwrap_or_default();
    assert!(error.contains("starts from"), "{error}");
    assert!(
        !harness
            .state()
            .retrain
            .busy_with()
            .contains(&"training stops after its current step")
    );
    // Naming another reference asks for its folder.
    harness.get_by_label("another:").click();
    harness.step();
    harness.get_by_label("Start training").click();
    harness.step();
    let error = harness.state().retrain.error.clone().unwrap_or_default();
    assert!(error.contains("enter its checkpoint folder"), "{error}");
}

#[test]
fn closing_the_window_while_training_stops_the_run_and_keeps_its_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("dataset");
    let demo = record_demonstrations(&dataset, 1).remove(0);
    let catalog = Catalog::open(dataset.join("catalog.sqlite")).unwrap();
    catalog
        .label(&demo, "pref_1", LabelOutcome::Win, "test")
        .unwrap();
    let mut harness = window(&dataset, Tab::Retrain);
    harness.state_mut().retrain.steps = 100_000;
    harness.state_mut().retrain.batch = 2;
    harness.get_by_label("Start training").click();
    step_until_within(&mut harness, 120.0, "training takes a step", |app| {
        app.retrain.steps_taken().is_some()
    });

    let close_commands = |harness: &Harness<'_, CreaseApp>| {
        let output = &harness.output().viewport_output[&egui::ViewportId::ROOT];
        let is = |wanted: &egui::ViewportCommand| {
            output.commands.iter().filter(|c| *c == wanted).count()
        };
        (
            is(&egui::ViewportCommand::CancelClose),
            is(&egui::ViewportCommand::Close),
        )
    };
    let root = egui::ViewportId::ROOT;
    let viewport = harness.input_mut().viewports.get_mut(&root).unwrap();
    viewport.events.push(egui::ViewportEvent::Close);
    harness.step();
    assert_eq!(close_commands(&harness), (1, 0), "the window stays open");
    wait_for_label(&mut harness, "training stops after its current step", 60);
    let best = wait_for_training(&mut harness);
    // Then it closes, once the step-time measurement (if one runs) has ended too.
    let deadline = Instant::now() + Duration::from_secs(60);
    while close_commands(&harness) != (0, 1) {
        assert!(Instant::now() < deadline, "the window did not close");
        harness.step();
    }

    let last = best.with_file_name(policy::train::LAST);
    let steps = policy::checkpoint::read_info(&last).unwrap().training.step;
    assert!(steps < 100_000, "the run stopped early, at step {steps}");
    let listed = listed(&dataset, &dataset.join("checkpoints"));
    assert!(
        listed
            .iter()
            .any(|row| Path::new(&row.checkpoint.path) == last),
        "the stopped run's last checkpoint is listed: {listed:?}"
    );
}

/// Two fake Lite6 controllers on loopback and a rig file for them in `dir`.
fn fake_arms(dir: &Path) -> (rig::PerArm<lite6::fake::FakeController>, std::path::PathBuf) {
    let (fakes, text) = lite6::fake::loopback_pair(Duration::from_millis(300)).unwrap();
    let file = dir.join("loopback.toml");
    std::fs::write(&file, text).unwrap();
    (fakes, file)
}

#[test]
fn a_fault_on_a_real_arm_is_shown_with_its_code_and_cleared_from_the_window() {
    let dir = tempfile::tempdir().unwrap();
    let (fakes, file) = fake_arms(dir.path());
    let args = on_rig_file(file, dir.path().join("dataset"));
    let mut harness = open_window(args, Tab::Record);
    let connected = |app: &CreaseApp| {
        let devices = &app.snapshot().devices;
        devices.len() == 2 && devices.iter().all(|d| d.fault.is_none())
    };
    step_until(&mut harness, "both arms are connected", connected);
    assert_eq!(harness.query_all_by_label("connected").count(), 2);

    fakes.right.raise_error(31);
    step_until(&mut harness, "the fault latches the e-stop", |app| {
        app.snapshot().estop.is_some()
    });
    let estop = harness.state().snapshot().estop.clone().unwrap();
    assert!(
        estop.contains("right arm") && estop.contains("C31"),
        "{estop}"
    );
    assert_eq!(
        harness.query_all_by_label_contains("C31").count(),
        2,
        "the e-stop banner and the device list show the code"
    );
    harness.get_by_label("Clear fault  (Enter)").click();
    step_until(&mut harness, "the fault clears", |app| {
        app.snapshot().estop.is_none() && connected(app)
    });
    assert_eq!(fakes.right.arm().error, 0, "the clear re-ran the start-up");

    // The e-stop key stops both controllers.
    harness.key_press(egui::Key::Escape);
    step_until(&mut harness, "the e-stop latches", |app| {
        app.snapshot().estop.is_some()
    });
    run_for(&mut harness, 0.1);
    for side in rig::ArmSide::BOTH {
        assert_eq!(
            fakes.get(side).arm().state,
            lite6::protocol::MotionState::Stopped,
            "{side}"
        );
    }
}

#[test]
fn a_keyboard_demonstration_on_real_arms_is_recorded_for_the_task_chosen_in_the_window() {
    let dir = tempfile::tempdir().unwrap();
    let (fakes, file) = fake_arms(dir.path());
    let dataset = dir.path().join("dataset");
    let args = on_rig_file(file, dataset.clone());
    let mut harness = open_window(args, Tab::Record);
    step_until(&mut harness, "the arms are open", |app| {
        app.snapshot().devices.len() == 2
    });
    harness.get_by_label("Garment").click();
    run_for(&mut harness, 0.1);
    harness.get_by_label("tshirt").click();
    step_until(&mut harness, "the arms are open for the t-shirt", |app| {
        app.snapshot()
            .task
            .as_ref()
            .is_some_and(|t| t.garment == "tshirt")
            && app.snapshot().devices.len() == 2
    });
    harness.get_by_label("Keyboard teleop").click();
    harness.step();
    let before = fakes.right.arm().pose;
    harness.key_press(egui::Key::B);
    step_until(&mut harness, "recording starts", |app| {
        app.snapshot().recording.is_some()
    });
    harness.key_down(egui::Key::W);
    run_for(&mut harness, 0.6);
    harness.key_up(egui::Key::W);
    harness.key_press(egui::Key::K);
    step_until(&mut harness, "the take is kept", |app| {
        app.snapshot().last_episode.is_some()
    });
    let after = fakes.right.arm().pose;
    let moved = (0..3)
        .map(|k| (after[k] - before[k]).powi(2))
        .sum::<f32>()
        .sqrt();
    assert!(moved > 10.0, "the right arm moved {moved} mm");
    let catalog = Catalog::open(dataset.join("catalog.sqlite")).unwrap();
    let rows = catalog.episodes().unwrap();
    assert_eq!(rows.len(), 1);
    assert_eq!(
        (rows[0].garment.as_str(), rows[0].preference.as_deref()),
        ("tshirt", Some("pref_1"))
    );
    let reader = EpisodeReader::open(dataset.join(&rows[0].file)).unwrap();
    assert_eq!(reader.meta().rig.arms.right.model, "lite6");
    assert_eq!(reader.meta().task, "tshirt/pref_1");
}

#[test]
fn a_replayed_camera_on_real_arms_is_shown_listed_and_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let (fakes, file) = fake_arms_with_replayed_cameras(dir.path(), 64);
    let output = dir.path().join("dataset");
    let args = on_rig_file(file, output.clone());
    let mut harness = open_window(args, Tab::Record);
    step_until(&mut harness, "the cameras deliver", |app| {
        let snapshot = app.snapshot();
        snapshot.frames.len() == 2 && snapshot.devices.len() == 4
    });
    let devices = harness.state().snapshot().devices.clone();
    assert!(devices[2].device.starts_with("birdseye"), "{devices:?}");
    assert_eq!(harness.query_all_by_label("connected").count(), 4);
    let frame = harness.state().snapshot().frames[0].clone();
    assert_eq!(
        (frame.width, frame.height),
        (64, 64),
        "resized once, at capture"
    );

    harness.key_press(egui::Key::B);
    step_until(&mut harness, "recording starts", |app| {
        app.snapshot().recording.is_some()
    });
    run_for(&mut harness, 1.0);
    harness.key_press(egui::Key::K);
    step_until(&mut harness, "the take is kept", |app| {
        app.snapshot().last_episode.is_some()
    });
    let catalog = Catalog::open(output.join("catalog.sqlite")).unwrap();
    let row = &catalog.episodes().unwrap()[0];
    let reader = EpisodeReader::open(output.join(&row.file)).unwrap();
    assert_eq!(reader.cameras(), ["birdseye", "right_wrist"]);
    let frames = reader.frames("birdseye").len();
    assert!(
        (5..=15).contains(&frames),
        "{frames} frames in 1 s at 10 Hz"
    );
    drop(fakes);
}

/// Fake arms and the bird's-eye and right-wrist cameras of a recorded simulator episode,
/// replayed at `size`, as a rig file in `dir`.
fn fake_arms_with_replayed_cameras(
    dir: &Path,
    size: u32,
) -> (rig::PerArm<lite6::fake::FakeController>, std::path::PathBuf) {
    let episode = workflows::record::record_sample_episode(&dir.join("source")).unwrap();
    let (fakes, file) = fake_arms(dir);
    let mut text = std::fs::read_to_string(&file).unwrap();
    for (camera, mount) in [("birdseye", "birds_eye"), ("right_wrist", "right_wrist")] {
        text += &format!(
            "\n[[cameras]]\nname = \"{camera}\"\nmount = \"{mount}\"\nsize = [{size}, {size}]\n\
             replay = {{ episode = \"{}\", camera = \"{camera}\" }}\n",
            episode.display()
        );
    }
    std::fs::write(&file, text).unwrap();
    (fakes, file)
}

#[test]
fn a_policy_rolls_out_on_real_arms_with_replayed_cameras_and_the_operator_takes_over() {
    let dir = tempfile::tempdir().unwrap();
    let (fakes, file) = fake_arms_with_replayed_cameras(dir.path(), 96);
    let checkpoints = dir.path().join("checkpoints");
    std::fs::create_dir_all(&checkpoints).unwrap();
    let dataset = dir.path().join("dataset");
    untrained_checkpoint(&checkpoints, &dataset);
    let args = GuiArgs {
        checkpoints: Some(checkpoints),
        ..on_rig_file(file, dataset.clone())
    };
    let mut harness = open_window(args, Tab::Operate);
    step_until(&mut harness, "both cameras deliver", |app| {
        app.snapshot().frames.len() == 2
    });
    harness.get_by_label("checkpoints/best").click();
    harness.step();
    harness.get_by_label("Start rollout").click();
    step_until(&mut harness, "the policy commands the arms", |app| {
        app.snapshot().in_control == rig::ControlSource::Policy
    });
    run_for(&mut harness, 0.5);
    harness.key_down(egui::Key::Space);
    step_until(&mut harness, "the operator takes over", |app| {
        app.snapshot().in_control == rig::ControlSource::Operator
    });
    run_for(&mut harness, 0.3);
    harness.key_up(egui::Key::Space);
    harness.get_by_label("Stop rollout").click();
    step_until(&mut harness, "the rollout is recorded", |app| {
        app.snapshot().last_episode.is_some() && app.snapshot().rollout.is_none()
    });
    let catalog = Catalog::open(dataset.join("catalog.sqlite")).unwrap();
    let rows = catalog.episodes().unwrap();
    assert_eq!(
        (rows[0].source, rows[0].takeovers),
        (EpisodeSource::Rollout, 1)
    );
    assert!(
        fakes.right.servo_log().len() > 50 && fakes.left.servo_log().len() > 50,
        "the policy's commands reached both controllers"
    );
}

#[test]
fn question_mark_opens_the_key_help_where_win_is_not_a_teleop_key() {
    let dir = tempfile::tempdir().unwrap();
    let mut harness = window(dir.path(), Tab::Annotate);
    assert!(harness.query_by_label("Keys").is_none());
    harness.key_press(egui::Key::Questionmark);
    run_for(&mut harness, 0.1);
    assert!(
        harness.query_by_label("Keys").is_some(),
        "the help window opens"
    );
    assert!(
        harness
            .query_by_label("label win (yes: folded the preferred way)")
            .is_some()
    );
    assert!(harness.query_by_label("move away (+y)").is_some());
    harness.key_press(egui::Key::Questionmark);
    run_for(&mut harness, 0.1);
    assert!(harness.query_by_label("Keys").is_none(), "and closes");
}

#[test]
fn the_window_streams_the_live_rig_to_the_rerun_viewer_it_was_given() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().unwrap();
    let address: std::net::SocketAddr = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    // The real Rerun server, saving what it receives (the tests have no display), in a process
    // group of its own to close it with the viewer the pip launcher runs.
    let received = dir.path().join("live.rrd");
    let _viewer = ClosedOnDrop(
        std::process::Command::new(crate::rerun_viewer::executable())
            .arg("--save")
            .arg(&received)
            .args(["--port", &address.port().to_string()])
            .process_group(0)
            .spawn()
            .unwrap(),
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    while !crate::rerun_viewer::listening(address) {
        assert!(Instant::now() < deadline, "the Rerun server did not start");
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut harness = window_with(
        GuiArgs {
            dataset: Some(dir.path().join("dataset")),
            rerun: Some(address),
            ..GuiArgs::default()
        },
        Tab::Record,
    );
    harness.get_by_label("Stream to Rerun").click();
    step_until(&mut harness, "the rig streams to Rerun", |app| {
        app.snapshot().rerun
    });
    run_for(&mut harness, 1.0);
    harness.get_by_label("Stop streaming to Rerun").click();
    step_until(&mut harness, "the stream stops", |app| {
        !app.snapshot().rerun
    });
    let printed = loop {
        let output = std::process::Command::new(crate::rerun_viewer::executable())
            .args(["rrd", "print"])
            .arg(&received)
            .output()
            .unwrap();
        let printed = String::from_utf8_lossy(&output.stdout).to_string();
        if printed.contains("camera/birdseye") || Instant::now() > deadline {
            break printed;
        }
        std::thread::sleep(Duration::from_millis(300));
    };
    assert!(printed.contains("camera/birdseye"), "{printed}");
}

/// A process group ended when the test ends, passed or not.
struct ClosedOnDrop(std::process::Child);

impl Drop for ClosedOnDrop {
    fn drop(&mut self) {
        let group = format!("-{}", self.0.id());
        let _ = std::process::Command::new("kill")
            .args(["--", &group])
            .status();
        let _ = self.0.wait();
    }
}

#[test]
fn the_episode_browser_filters_by_a_takeover_range_set_in_the_window() {
    let dir = tempfile::tempdir().unwrap();
    record_demonstrations(dir.path(), 2);

    let mut harness = window(dir.path(), Tab::Annotate);
    step_until(&mut harness, "the episodes are listed", |app| {
        app.annotate.visible_rows().len() == 2
    });
    harness.get_by_label("Ranges").click();
    harness.step();
    // Demonstrations have no takeovers: at least one hides both.
    harness.get_by_label("takeovers at least").click();
    harness.step();
    harness.step();
    assert_eq!(harness.state().annotate.ranges.takeovers.min, Some(1.0));
    assert!(harness.query_by_label("0 episodes").is_some());
    assert!(harness.query_by_label("Ranges (on)").is_some());
    // The bound's value field is named after its box now: click the box.
    harness
        .get_by_role_and_label(egui::accesskit::Role::CheckBox, "takeovers at least")
        .click();
    harness.step();
    harness.step();
    assert!(harness.query_by_label("2 episodes").is_some());
}
