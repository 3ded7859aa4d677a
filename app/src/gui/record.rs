//! The demonstrator's tab: live cameras and the scene view, the connection panel, the recording
//! controls with their keys, and keyboard teleop of the rig.

use std::path::PathBuf;
use std::time::Instant;

use eframe::egui::{self, Color32, Key, RichText, Vec2};
use recorder::EpisodeSource;
use rig::task::TaskKey;
use teleop::calibration::{Calibration, CalibrationProcedure};
use teleop::clutch::ClutchConfig;
use teleop::quest::{EndpointConfig, QuestEndpoint};

use super::app::{CreaseApp, format_duration};
use super::service::{ControlMode, HeadsetLink, RecordingPlan, Request};
use super::views;
use drivers::RigChoice;

/// Recording keys, shown on the buttons.
/// Chosen apart from every other key of the window (`keys` tests that none is shared).
pub const START_KEY: Key = Key::B;
pub const STOP_KEY: Key = Key::K;
pub const DISCARD_KEY: Key = Key::X;
pub const NEXT_KEY: Key = Key::N;

/// Where the demonstrator is in the record -> reset -> record cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Phase {
    /// Nothing recorded yet in this session.
    #[default]
    Ready,
    Recording,
    /// Between episodes: the garment is laid out again before the next one.
    Reset,
}

/// The Record tab's own state.
#[derive(Default)]
pub struct RecordTab {
    pub phase: Phase,
    /// Episodes kept in this session.
    pub kept: u32,
    /// The episode being recorded, as the rig service last showed it.
    recording_id: Option<String>,
    quest: Option<QuestEndpoint>,
    quest_error: Option<String>,
    /// The guided calibration of the Quest frame, while it runs.
    calibrating: Option<CalibrationProcedure>,
    /// The rig file field of the connection panel.
    hardware_config: String,
    /// "Real rig" is chosen but not connected yet: the simulated rig runs until Connect.
    choosing_hardware: bool,
}

/// Draws the tab.
pub fn show(app: &mut CreaseApp, ui: &mut egui::Ui) {
    recording_keys(app, ui.ctx());
    keyboard_teleop(app, ui.ctx());
    egui::Panel::left("record_side")
        .resizable(true)
        .default_size(330.0)
        .show(ui, |ui| {
            egui::ScrollArea::vertical().show(ui, |ui| {
                connection_panel(app, ui);
                ui.separator();
                quest_panel(app, ui);
                ui.separator();
                control_panel(app, ui);
            });
        });
    egui::CentralPanel::default_margins().show(ui, |ui| {
        recording_bar(app, ui);
        ui.separator();
        camera_grid(app, ui);
    });
}

fn connection_panel(app: &mut CreaseApp, ui: &mut egui::Ui) {
    ui.heading("Rig");
    let simulated = matches!(app.settings.rig, RigChoice::Simulated { .. });
    let hardware = !simulated || app.record.choosing_hardware;
    ui.horizontal(|ui| {
        if ui.radio(!hardware, "Simulated rig").clicked() && hardware {
            app.record.choosing_hardware = false;
            if !simulated {
                reopen(app, RigChoice::default().with_task(app.settings.rig.task()));
            }
        }
        if ui.radio(hardware, "Real rig").clicked() && !hardware {
            app.record.choosing_hardware = true;
        }
    });
    if let Some(task) = task_selector(app, ui) {
        reopen(app, app.settings.rig.with_task(task));
    }
    match &app.settings.rig {
        RigChoice::Simulated { seed, .. } if !hardware => {
            ui.label(format!(
                "Task: {} · episode seed {seed}",
                app.settings.rig.task()
            ));
        }
        RigChoice::Simulated { .. } => rig_file_field(app, ui, "rig.toml".into()),
        RigChoice::Hardware { config, .. } => rig_file_field(app, ui, config.clone()),
    }
    devices_grid(app, ui);
    let snapshot = app.snapshot.clone();
    if let Some(rig) = snapshot.rig.as_ref().filter(|r| !r.cameras.is_empty()) {
        egui::Grid::new("cameras").striped(true).show(ui, |ui| {
            ui.label(RichText::new("camera").strong());
            ui.label(RichText::new("size").strong());
            ui.label(RichText::new("measured").strong());
            ui.end_row();
            for (k, camera) in rig.cameras.iter().enumerate() {
                let fps = snapshot.camera_fps.get(k).copied().unwrap_or(0.0);
                ui.label(&camera.name);
                ui.label(format!("{}x{}", camera.width, camera.height));
                let ok = fps >= 0.8 * camera.fps;
                ui.label(RichText::new(format!("{fps:.1} fps")).color(if ok {
                    Color32::GREEN
                } else {
                    Color32::YELLOW
                }));
                ui.end_row();
            }
        });
    }
    if snapshot.rig.is_some() {
        ui.label(format!("Control loop {:.1} Hz", snapshot.loop_hz));
    }
    let mut text = app.settings.dataset.display().to_string();
    if views::text_field(ui, "Dataset folder", &mut text).changed() {
        app.settings.dataset = text.into();
    }
    views::text_field(ui, "Operator", &mut app.settings.operator);
}

/// The garment and preference selectors; the task newly chosen, if one was.
fn task_selector(app: &CreaseApp, ui: &mut egui::Ui) -> Option<TaskKey> {
    let current = app.settings.rig.task();
    let mut chosen = (current.garment.clone(), current.preference.clone());
    egui::ComboBox::from_label("Garment")
        .selected_text(&chosen.0)
        .show_ui(ui, |ui| {
            for (name, prefs) in &app.tasks {
                if ui.selectable_label(*name == chosen.0, name).clicked() {
                    chosen = (
                        name.clone(),
                        prefs.first().map(|p| p.0.clone()).unwrap_or_default(),
                    );
                }
            }
        });
    let prefs = app
        .tasks
        .iter()
        .find(|(g, _)| *g == chosen.0)
        .map(|(_, p)| p.clone())
        .unwrap_or_default();
    let described = |name: &str| {
        prefs
            .iter()
            .find(|(n, _)| n == name)
            .map(|(n, d)| format!("{n}: {d}"))
            .unwrap_or_else(|| name.to_string())
    };
    egui::ComboBox::from_label("Preference demonstrated")
        .selected_text(described(&chosen.1))
        .width(220.0)
        .show_ui(ui, |ui| {
            for (name, description) in &prefs {
                if ui
                    .selectable_label(*name == chosen.1, format!("{name}: {description}"))
                    .clicked()
                {
                    chosen.1 = name.clone();
                }
            }
        });
    let task = TaskKey::new(&chosen.0, &chosen.1);
    (task != current).then_some(task)
}

/// The rig file to connect to (the one open, else `default`), and Connect.
fn rig_file_field(app: &mut CreaseApp, ui: &mut egui::Ui, default: PathBuf) {
    if app.record.hardware_config.is_empty() {
        app.record.hardware_config = default.display().to_string();
    }
    views::text_field(ui, "Rig file", &mut app.record.hardware_config);
    if ui.button("Connect").clicked() {
        app.record.choosing_hardware = false;
        let choice = RigChoice::Hardware {
            config: app.record.hardware_config.clone().into(),
            task: app.settings.rig.task(),
        };
        reopen(app, choice);
    }
}

/// Each of the rig's devices: working or its fault, how often it reports, how fresh.
fn devices_grid(app: &CreaseApp, ui: &mut egui::Ui) {
    let devices = &app.snapshot.devices;
    if devices.is_empty() {
        return;
    }
    let millis = |d: Option<std::time::Duration>| {
        d.map_or("-".into(), |d| format!("{:.0} ms", d.as_secs_f64() * 1e3))
    };
    egui::Grid::new("devices").striped(true).show(ui, |ui| {
        for heading in ["device", "state", "rate", "last heard", "reply"] {
            ui.label(RichText::new(heading).strong());
        }
        ui.end_row();
        for device in devices {
            // "birdseye camera (/dev/video4)": the name in the grid, where it is on hover.
            match device.device.split_once(" (") {
                Some((name, place)) => ui.label(name).on_hover_text(place.trim_end_matches(')')),
                None => ui.label(&device.device),
            };
            match &device.fault {
                None => ui.label(RichText::new("connected").color(Color32::GREEN)),
                // The code and its meaning; the explanation in brackets on hover.
                Some(fault) => {
                    let short = fault
                        .split_once(" (")
                        .map_or(fault.as_str(), |(short, _)| short);
                    ui.label(RichText::new(short).color(Color32::RED))
                        .on_hover_text(fault)
                }
            };
            ui.label(device.rate_hz.map_or("-".into(), |r| format!("{r:.0} Hz")));
            ui.label(millis(device.last_heard));
            ui.label(millis(device.reply_latency));
            ui.end_row();
        }
    });
}

/// Opens `choice` in place of the rig open now.
fn reopen(app: &mut CreaseApp, choice: RigChoice) {
    app.settings.rig = choice.clone();
    app.request(Request::Reopen(choice));
    app.record.phase = Phase::Ready;
}

fn quest_panel(app: &mut CreaseApp, ui: &mut egui::Ui) {
    ui.heading("Quest headset");
    match &app.record.quest {
        None => {
            views::text_field(ui, "Listen on", &mut app.settings.quest_listen);
            if ui.button("Start Quest endpoint").clicked() {
                match app.settings.quest_listen.parse() {
                    Ok(listen) => match QuestEndpoint::start(EndpointConfig {
                        listen,
                        ..EndpointConfig::default()
                    }) {
                        Ok(endpoint) => {
                            let calibration = crate::calibration::for_rig(
                                &app.settings.rig,
                                app.settings.quest_calibration,
                            );
                            app.request(Request::Headset(Some(headset_link(
                                &endpoint,
                                calibration,
                            ))));
                            app.record.quest = Some(endpoint);
                            app.record.quest_error = None;
                        }
                        Err(error) => {
                            app.record.quest_error = Some(format!(
                                "{error}. Pick another port (the app's default is 10000) and start again."
                            ))
                        }
                    },
                    Err(error) => {
                        app.record.quest_error = Some(format!(
                            "\"{}\" is not an address:port ({error}); e.g. 0.0.0.0:10000",
                            app.settings.quest_listen
                        ))
                    }
                }
            }
        }
        Some(endpoint) => {
            let status = endpoint.status();
            let ips: Vec<String> = status
                .app_addresses
                .iter()
                .map(|a| a.ip().to_string())
                .collect();
            ui.label("In the Quest2ROS app, enter:");
            ui.label(
                RichText::new(format!(
                    "IP {}   port {}",
                    ips.join(" or "),
                    status.listen.port()
                ))
                .monospace()
                .strong(),
            );
            if let Some(client) = status.client {
                ui.label(RichText::new(format!("connected: {client}")).color(Color32::GREEN));
            } else {
                ui.label(RichText::new("not connected").color(Color32::YELLOW));
            }
            match status.last_pose_age() {
                Some(age) => ui.label(format!("last pose {:.0} ms ago", age.as_secs_f64() * 1e3)),
                None => ui.label("no pose received yet"),
            };
            ui.label(format!(
                "frames {} · dropped {}",
                status.frames_received, status.frames_dropped
            ));
            if let Some(event) = &status.last_event {
                ui.label(RichText::new(event).weak());
            }
            ui.label(
                RichText::new(
                    "Choose \"Quest headset\" below, then hold a grip to move that arm and the \
                     trigger to close its gripper. Releasing holds the arm where it is.",
                )
                .weak(),
            );
            calibration_step(app, ui);
            if ui.button("Stop Quest endpoint").clicked() {
                app.request(Request::Headset(None));
                app.record.quest = None;
                app.record.calibrating = None;
            }
        }
    }
    if let Some(error) = &app.record.quest_error {
        ui.label(RichText::new(error).color(Color32::LIGHT_RED));
    }
}

/// The guided calibration of the Quest frame with the right controller: two grip-held moves
/// along the robot's axes. The result drives the arms at once and is remembered with the settings.
fn calibration_step(app: &mut CreaseApp, ui: &mut egui::Ui) {
    let Some(endpoint) = &app.record.quest else {
        return;
    };
    let Some(procedure) = &mut app.record.calibrating else {
        let label = if app.settings.quest_calibration.is_some() {
            "Calibrate the Quest frame again"
        } else {
            "Calibrate the Quest frame"
        };
        if ui.button(label).clicked() {
            app.record.calibrating = Some(CalibrationProcedure::new(1.0));
        }
        return;
    };
    let (headset, _) = endpoint.headset().get();
    let step = procedure.update_hand(&headset.hands.right, &ClutchConfig::default());
    egui::Frame::new()
        .fill(Color32::from_rgb(30, 50, 80))
        .inner_margin(8.0)
        .corner_radius(4.0)
        .show(ui, |ui| {
            ui.label(RichText::new("Calibration (right controller)").strong());
            ui.label(step.prompt());
            if let Some(error) = procedure.last_error() {
                ui.label(RichText::new(error).color(Color32::YELLOW));
            }
        });
    if let Some(calibration) = procedure.result() {
        app.settings.quest_calibration = Some(calibration);
        app.request(Request::Headset(Some(headset_link(endpoint, calibration))));
        app.record.calibrating = None;
    } else if ui.button("Cancel calibration").clicked() {
        app.record.calibrating = None;
    }
    ui.ctx().request_repaint();
}

/// The endpoint's headset as the rig drives with it, the takeover pulse included.
fn headset_link(endpoint: &QuestEndpoint, calibration: Calibration) -> HeadsetLink {
    HeadsetLink {
        state: endpoint.headset(),
        calibration,
        haptics: Some(endpoint.haptics()),
    }
}

fn control_panel(app: &mut CreaseApp, ui: &mut egui::Ui) {
    ui.heading("Who drives the arms");
    let mode = app.snapshot.mode;
    let snapshot = app.snapshot.clone();
    egui::Grid::new("arms").striped(true).show(ui, |ui| {
        ui.label("");
        ui.label(RichText::new("measured x y z (m) · yaw · grip").strong());
        ui.end_row();
        for side in rig::ArmSide::BOTH {
            let arm = snapshot.state.arms.get(side);
            let target = snapshot.command.arms.get(side);
            ui.label(RichText::new(side.name()).color(views::arm_color(side)));
            ui.label(format!(
                "{:+.3} {:+.3} {:+.3} · {:+.2} · {:.2}\ntarget {:+.3} {:+.3} {:+.3} · {:+.2} · {:.2}",
                arm.pose.position[0],
                arm.pose.position[1],
                arm.pose.position[2],
                arm.pose.yaw,
                arm.gripper,
                target.target.position[0],
                target.target.position[1],
                target.target.position[2],
                target.target.yaw,
                target.gripper,
            ));
            ui.end_row();
        }
    });
    for choice in [
        ControlMode::Keyboard,
        ControlMode::Quest,
        ControlMode::ScriptedExpert,
        ControlMode::Hold,
    ] {
        // A policy rollout is started from the Operate tab; choosing another driver ends it.
        let (available, why_not) = match choice {
            ControlMode::Quest => (
                app.record.quest.is_some(),
                "Start the Quest endpoint above first.",
            ),
            ControlMode::ScriptedExpert => (
                app.snapshot.can_demonstrate,
                "This rig has no scripted expert: the simulated rig has one.",
            ),
            _ => (true, ""),
        };
        let radio = ui
            .add_enabled(
                available,
                egui::RadioButton::new(mode == choice, choice.label()),
            )
            .on_disabled_hover_text(why_not);
        if radio.clicked() && mode != choice {
            app.request(Request::SetMode(choice));
        }
    }
    if mode == ControlMode::Keyboard {
        ui.label(
            RichText::new(
                "W/S: away/towards you · A/D: left/right · R/F: up/down · Q/E: turn\n\
                 hold G: close the gripper · Tab: switch arm · Esc: e-stop · Enter: clear it",
            )
            .weak(),
        );
        ui.horizontal(|ui| {
            ui.label("Speed");
            ui.add(egui::Slider::new(&mut app.settings.jog_speed, 0.01..=0.25).suffix(" m/s"));
        });
    }
}

/// Moves to the reset phase when the simulated episode on the table has ended: the one being
/// recorded (its recording is then kept by the rig service), or one ended before recording.
fn follow_episode_end(app: &mut CreaseApp) {
    let snapshot = app.snapshot.clone();
    if let Some(status) = &snapshot.recording {
        app.record.recording_id = Some(status.id.clone());
        return;
    }
    let ours_ended = snapshot
        .last_episode
        .as_ref()
        .is_some_and(|last| last.end.is_some() && app.record.recording_id == Some(last.id.clone()));
    let ended_before = snapshot.episode_end.is_some() && app.record.phase == Phase::Ready;
    if ours_ended && app.record.phase == Phase::Recording {
        app.record.kept += 1;
    }
    if (ours_ended && app.record.phase == Phase::Recording) || ended_before {
        app.record.phase = Phase::Reset;
        app.record.recording_id = None;
    }
}

/// The start / stop / discard / next controls and the recording indicator.
fn recording_bar(app: &mut CreaseApp, ui: &mut egui::Ui) {
    follow_episode_end(app);
    let snapshot = app.snapshot.clone();
    let recording = snapshot.recording.is_some();
    ui.horizontal(|ui| {
        let big =
            |text: &str, key: Key| RichText::new(format!("{text}  ({})", key.name())).size(16.0);
        if ui
            .add_enabled(
                !recording && app.record.phase == Phase::Ready,
                egui::Button::new(big("Start recording", START_KEY)),
            )
            .clicked()
        {
            start(app);
        }
        if ui
            .add_enabled(recording, egui::Button::new(big("Stop and keep", STOP_KEY)))
            .clicked()
        {
            stop_and_keep(app);
        }
        if ui
            .add_enabled(
                recording,
                egui::Button::new(big("Discard and re-record", DISCARD_KEY)),
            )
            .clicked()
        {
            discard(app);
        }
        if ui
            .add_enabled(
                app.record.phase == Phase::Reset,
                egui::Button::new(big("Next episode", NEXT_KEY)),
            )
            .clicked()
        {
            next_episode(app);
        }
    });
    ui.horizontal(|ui| {
        match (&snapshot.recording, app.record.phase) {
            (Some(status), _) => {
                // Blinks once a second so it catches the eye from across the room.
                let on = status.started.elapsed().as_millis() % 1000 < 600;
                egui::Frame::new()
                    .fill(Color32::from_rgb(170, 0, 0))
                    .inner_margin(6.0)
                    .corner_radius(4.0)
                    .show(ui, |ui| {
                        ui.horizontal(|ui| {
                            let (dot, _) =
                                ui.allocate_exact_size(Vec2::splat(18.0), egui::Sense::hover());
                            if on {
                                ui.painter()
                                    .circle_filled(dot.center(), 8.0, Color32::WHITE);
                            }
                            ui.label(
                                RichText::new(format!(
                                    "RECORDING  {}",
                                    format_duration(status.started.elapsed())
                                ))
                                .size(20.0)
                                .strong()
                                .color(Color32::WHITE),
                            );
                        });
                    });
                ui.label(format!("episode {} · {} frames", status.id, status.frames));
                ui.ctx()
                    .request_repaint_after(std::time::Duration::from_millis(100));
            }
            (None, Phase::Reset) => {
                ui.label(
                    RichText::new("RESET: lay the garment out again, then press Next episode (N)")
                        .size(18.0)
                        .color(Color32::YELLOW),
                );
            }

            (None, _) => {
                ui.label(RichText::new("Not recording").size(18.0).weak());
            }
        }
        if let Some(task) = &snapshot.task {
            ui.separator();
            ui.label(format!(
                "{} · {} ({})",
                task.garment, task.preference, task.preference_description
            ));
        }
        ui.separator();
        ui.label(format!("kept this session: {}", app.record.kept));
    });
    if let Some(last) = &snapshot.last_episode {
        ui.label(
            RichText::new(format!(
                "Last episode {}: {}{:.1} s, {} frames{} — {}",
                last.id,
                last.end.as_ref().map_or(String::new(), |end| format!(
                    "ended ({}: {}, score {:.2}), ",
                    end.reason, end.detail, end.score
                )),
                last.duration_s,
                last.frames_written,
                if last.frames_dropped > 0 {
                    format!(", {} dropped", last.frames_dropped)
                } else {
                    String::new()
                },
                if last.kept {
                    format!("kept in {}", last.path.display())
                } else {
                    "discarded".into()
                }
            ))
            .weak(),
        );
    }
}

fn plan(app: &CreaseApp) -> RecordingPlan {
    RecordingPlan {
        dataset: app.settings.dataset.clone(),
        operator: app.settings.operator.clone(),
        source: EpisodeSource::Demonstration,
    }
}

fn start(app: &mut CreaseApp) {
    app.request(Request::StartRecording(plan(app)));
    app.record.phase = Phase::Recording;
}

fn stop_and_keep(app: &mut CreaseApp) {
    app.request(Request::StopRecording { keep: true });
    app.record.kept += 1;
    app.record.phase = Phase::Reset;
}

fn discard(app: &mut CreaseApp) {
    app.request(Request::StopRecording { keep: false });
    // Same garment layout again: re-recording means another try at the same episode.
    let seed = current_seed(app);
    app.request(Request::ResetScene { seed });
    app.request(Request::StartRecording(plan(app)));
    app.record.phase = Phase::Recording;
}

fn next_episode(app: &mut CreaseApp) {
    next_scene(app);
    app.request(Request::StartRecording(plan(app)));
    app.record.phase = Phase::Recording;
}

/// Lays out the next seed's garment on the simulated rig.
pub(super) fn next_scene(app: &mut CreaseApp) {
    let seed = current_seed(app) + 1;
    if let RigChoice::Simulated { seed: stored, .. } = &mut app.settings.rig {
        *stored = seed;
    }
    app.request(Request::ResetScene { seed });
}

fn current_seed(app: &CreaseApp) -> u64 {
    match &app.settings.rig {
        RigChoice::Simulated { seed, .. } => *seed,
        RigChoice::Hardware { .. } => 0,
    }
}

fn recording_keys(app: &mut CreaseApp, ctx: &egui::Context) {
    if ctx.egui_wants_keyboard_input() {
        return;
    }
    let recording = app.snapshot.recording.is_some() || app.record.phase == Phase::Recording;
    let pressed = |key| ctx.input(|i| i.key_pressed(key));
    if pressed(START_KEY) && !recording && app.record.phase == Phase::Ready {
        start(app);
    } else if pressed(STOP_KEY) && recording {
        stop_and_keep(app);
    } else if pressed(DISCARD_KEY) && recording {
        discard(app);
    } else if pressed(NEXT_KEY) && app.record.phase == Phase::Reset {
        next_episode(app);
    }
}

/// Forwards teleop keys to the rig service while the keyboard drives or may take over.
pub(super) fn keyboard_teleop(app: &mut CreaseApp, ctx: &egui::Context) {
    let mode = app.snapshot.mode;
    if !matches!(mode, ControlMode::Keyboard | ControlMode::Policy)
        || ctx.egui_wants_keyboard_input()
    {
        return;
    }
    // A focused button would also take Space and Enter as a click: the keys belong to the arms.
    ctx.memory_mut(|memory| {
        if let Some(id) = memory.focused() {
            memory.surrender_focus(id);
        }
    });
    let events = ctx.input(|input| {
        input
            .events
            .iter()
            .filter_map(|event| match event {
                egui::Event::Key {
                    key,
                    pressed,
                    repeat: false,
                    ..
                } => teleop_key(*key).map(|k| (k, *pressed)),
                _ => None,
            })
            .collect::<Vec<_>>()
    });
    app.request(Request::Keys {
        events,
        speed: app.settings.jog_speed,
        at: Instant::now(),
    });
    // Keep the heartbeat going while nothing else repaints.
    ctx.request_repaint_after(std::time::Duration::from_millis(50));
}

/// The teleop crate's name for an egui key.
fn teleop_key(key: Key) -> Option<teleop::keyboard::Key> {
    use teleop::keyboard::Key as K;
    let name = key.name();
    Some(match key {
        Key::Space => K::Space,
        Key::Escape => K::Escape,
        Key::Enter => K::Enter,
        Key::Tab => K::Tab,
        Key::ArrowUp => K::Up,
        Key::ArrowDown => K::Down,
        Key::ArrowLeft => K::Left,
        Key::ArrowRight => K::Right,
        Key::PageUp => K::PageUp,
        Key::PageDown => K::PageDown,
        _ if name.len() == 1 => K::Char(name.chars().next()?.to_ascii_lowercase()),
        _ if name.starts_with('F') => K::F(name[1..].parse().ok()?),
        _ => return None,
    })
}

/// The scene view on the left, every camera in a column on the right: three cameras stack in
/// thirds, two in halves, so each stays as large as the window allows.
pub(super) fn camera_grid(app: &mut CreaseApp, ui: &mut egui::Ui) {
    let snapshot = app.snapshot.clone();
    let available = ui.available_size();
    let cameras = snapshot.frames.len().max(1) as f32;
    let column_width = (available.y / cameras).min(available.x * 0.3);
    let scene_size = Vec2::splat(
        (available.x - column_width - 16.0)
            .min(available.y)
            .max(64.0),
    );
    let ctx = ui.ctx().clone();
    ui.horizontal_top(|ui| {
        match snapshot
            .scene
            .as_ref()
            .and_then(|s| app.textures.texture(&ctx, "scene", s))
        {
            Some(texture) => {
                let (rect, scale) =
                    views::show_image(ui, &texture, scene_size, "scene (bird's eye)");
                views::draw_arms(ui.painter(), rect, scale, &snapshot);
            }
            // A real rig has no rendered scene: its first camera is the large view.
            None if !snapshot.frames.is_empty() => {
                let frame = &snapshot.frames[0];
                if let Some(texture) = app.textures.texture(&ctx, &frame.camera, frame) {
                    views::show_image(ui, &texture, scene_size, &frame.camera);
                }
            }
            None => {
                let cameraless = snapshot.rig.as_ref().is_some_and(|r| r.cameras.is_empty());
                let text = if cameraless {
                    "this rig has no cameras: the arms' state is on the left"
                } else {
                    "waiting for the rig…"
                };
                views::no_image(ui, scene_size, text);
            }
        }
        ui.vertical(|ui| {
            let tile = Vec2::splat(column_width - 8.0);
            for (k, frame) in snapshot.frames.iter().enumerate() {
                let fps = snapshot.camera_fps.get(k).copied().unwrap_or(0.0);
                match app.textures.texture(&ctx, &frame.camera, frame) {
                    Some(texture) => {
                        views::show_image(
                            ui,
                            &texture,
                            tile,
                            &format!("{} · {fps:.0} fps", frame.camera),
                        );
                    }
                    None => {
                        views::no_image(ui, tile, &format!("{}: undecodable frame", frame.camera))
                    }
                }
            }
        });
    });
}
