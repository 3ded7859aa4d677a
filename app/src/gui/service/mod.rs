//! The rig service: a thread that runs the control loop at the rig's rate in real time, renders
//! the cameras, writes the recording, and publishes the newest [`Snapshot`] into a latest-value
//! slot. The GUI only sends [`Request`]s and reads snapshots, so a slow frame never slows the rig
//! and a slow rig never freezes the window.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use policy::executor::{ObservationBuilder, check_fits};
use policy::runner::{ActionSource, PolicyRunner};
use policy::{DiffusionPolicy, PolicyConfig, Precision};
use recorder::{Dataset, EpisodeMeta, EpisodeSource, EpisodeWriter, WriterOptions};
use rig::{
    ArmSide, CameraFrame, ControlSource, RigCommand, RigDescription, RigState, SafetyFilter,
};
use serde::{Deserialize, Serialize};
use teleop::calibration::Calibration;
use teleop::clutch::{Clutch, ClutchConfig};
use teleop::keyboard::{Key, KeyBindings, KeyboardTeleop, SafetyRequest};
use teleop::quest::HeadsetState;
use teleop::slot::LatestSlot;
use teleop::takeover::{EngageSignal, TakeoverEvent, TakeoverReason, TakeoverState};

use super::live_rig::{self, LiveRig, RigChoice, TaskInfo};
use crate::rerun_stream::RigStream;

/// Control ticks per second of the rig service.
pub const CONTROL_HZ: f64 = 50.0;
/// Cameras are read, and the scripted expert asked, every this many ticks (10 Hz).
const CAMERA_EVERY: u64 = 5;

/// The catalog's note on an episode the demonstrator discarded.
pub const DISCARDED: &str = "discarded by the demonstrator; file deleted";

/// Without a heartbeat from the window for this long, the keyboard's held keys are dropped and
/// the rig holds, so a frozen window never leaves an arm moving.
const KEYBOARD_TIMEOUT: Duration = Duration::from_millis(200);

/// Who the GUI wants to command the rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ControlMode {
    /// The arms stay where they were last commanded.
    Hold,
    /// The operator jogs the arms from the keyboard.
    Keyboard,
    /// The simulator's scripted demonstrator folds the garment.
    ScriptedExpert,
    /// The Quest headset drives through the clutch: an arm follows its hand while the grip is
    /// held, and holds where it is when released.
    Quest,
    /// The deployed policy drives; the operator takes over by holding a teleop key or the
    /// Quest grip.
    Policy,
}

impl ControlMode {
    /// A label for buttons and the status bar.
    pub fn label(self) -> &'static str {
        match self {
            ControlMode::Hold => "Hold",
            ControlMode::Keyboard => "Keyboard teleop",
            ControlMode::ScriptedExpert => "Scripted expert",
            ControlMode::Quest => "Quest headset (hold grip to move)",
            ControlMode::Policy => "Policy rollout",
        }
    }
}

/// What the GUI asks the rig service to do.
pub enum Request {
    EStop(String),
    ClearEStop,
    SetMode(ControlMode),
    /// Keys that went down (`true`) or up since the last frame, sent every frame while the
    /// keyboard drives (an empty list is the window's heartbeat), with the jog speed in m/s.
    Keys {
        events: Vec<(Key, bool)>,
        speed: f64,
        at: Instant,
    },
    StartRecording(RecordingPlan),
    /// Ends the recording; `keep: false` deletes the file (discard and re-record).
    StopRecording {
        keep: bool,
    },
    /// A fresh garment on the table (the reset phase between episodes).
    ResetScene {
        seed: u64,
    },
    /// Close the rig and open another (connection panel, task selector).
    Reopen(RigChoice),
    /// Starts a recorded rollout of the policy in `runner`.
    StartRollout {
        runner: Box<PolicyRunner>,
        checkpoint: String,
        /// The number format the runner's policy computes in.
        precision: Precision,
        /// The runner's policy configuration: what it reads and commands.
        config: Box<PolicyConfig>,
        plan: RecordingPlan,
    },
    /// Ends the rollout and keeps its recording.
    StopRollout,
    /// Hot-swaps the running policy (deploy) without stopping the rig.
    Deploy {
        policy: Box<DiffusionPolicy>,
        checkpoint: String,
    },
    /// Starts (with the stream, connected on the GUI's worker) or stops streaming the live rig
    /// to a Rerun viewer.
    Rerun(Option<Box<RigStream>>),
    /// The Quest endpoint's headset state and the calibration to drive with, or none when the
    /// endpoint stopped.
    Headset(Option<(Arc<LatestSlot<HeadsetState>>, Calibration)>),
}

/// Where and as whom to record the next episode.
#[derive(Debug, Clone)]
pub struct RecordingPlan {
    /// Dataset root; episodes go to `DIR/episodes/ID.mcap`.
    pub dataset: PathBuf,
    pub operator: String,
    pub source: EpisodeSource,
}

/// The episode being written.
#[derive(Debug, Clone)]
pub struct RecordingStatus {
    pub id: String,
    pub path: PathBuf,
    pub started: Instant,
    pub frames: u64,
}

/// An episode that was just finished.
#[derive(Debug, Clone)]
pub struct FinishedEpisode {
    pub id: String,
    pub path: PathBuf,
    pub duration_s: f64,
    pub frames_written: u64,
    pub frames_dropped: u64,
    /// False when it was discarded (its file deleted).
    pub kept: bool,
}

/// A policy rollout in progress.
#[derive(Debug, Clone)]
pub struct RolloutStatus {
    pub checkpoint: String,
    pub precision: Precision,
    pub chunks: u64,
    pub takeovers: usize,
    /// Actions queued by the runner for the coming ticks.
    pub queued: usize,
}

/// The live policy and who holds control during its rollout.
struct Rollout {
    runner: Box<PolicyRunner>,
    checkpoint: String,
    precision: Precision,
    takeover: TakeoverState,
    /// Builds the policy's observations from the rig's state and frames.
    builder: ObservationBuilder,
    /// Chunks already written to the recording's `/policy/action_chunk`.
    chunks_recorded: u64,
}

/// Everything the GUI shows about the live rig, as of one control tick.
#[derive(Debug, Clone)]
pub struct Snapshot {
    /// The rig clock.
    pub time_ns: u64,
    pub rig: Option<Arc<RigDescription>>,
    pub task: Option<TaskInfo>,
    pub state: RigState,
    pub command: RigCommand,
    pub mode: ControlMode,
    pub in_control: ControlSource,
    pub estop: Option<String>,
    /// The newest frame of every camera, in the rig's camera order.
    pub frames: Vec<Arc<CameraFrame>>,
    /// Measured frames per second of each camera, same order.
    pub camera_fps: Vec<f64>,
    /// The large overview image.
    pub scene: Option<Arc<CameraFrame>>,
    /// Where each arm's measured end effector is in the scene view, pixels.
    pub arms_in_scene: Vec<(ArmSide, [f32; 2])>,
    /// Where each arm's commanded target is in the scene view, pixels.
    pub targets_in_scene: Vec<(ArmSide, [f32; 2])>,
    /// The policy's predicted targets for the coming ticks, per arm, in the scene view.
    pub chunk_in_scene: Vec<(ArmSide, Vec<[f32; 2]>)>,
    /// Measured control ticks per second.
    pub loop_hz: f64,
    pub score: Option<f64>,
    pub recording: Option<RecordingStatus>,
    pub last_episode: Option<FinishedEpisode>,
    /// The running policy's checkpoint, chunks computed and takeovers so far.
    pub rollout: Option<RolloutStatus>,
    /// Whether the live rig streams to a Rerun viewer.
    pub rerun: bool,
    /// The newest problem, with what to do about it.
    pub error: Option<String>,
}

impl Snapshot {
    /// The snapshot before the rig's first tick.
    pub fn empty() -> Self {
        Snapshot {
            time_ns: 0,
            rig: None,
            task: None,
            state: RigState::default(),
            command: RigCommand::default(),
            mode: ControlMode::Hold,
            in_control: ControlSource::Hold,
            estop: None,
            frames: Vec::new(),
            camera_fps: Vec::new(),
            scene: None,
            arms_in_scene: Vec::new(),
            targets_in_scene: Vec::new(),
            chunk_in_scene: Vec::new(),
            loop_hz: 0.0,
            score: None,
            recording: None,
            last_episode: None,
            rollout: None,
            rerun: false,
            error: None,
        }
    }
}

/// The running service. Dropping it finishes any recording and stops the thread.
pub struct RigService {
    requests: Sender<Request>,
    snapshot: Arc<LatestSlot<Arc<Snapshot>>>,
    thread: Option<JoinHandle<()>>,
}

impl RigService {
    /// Opens `choice` on a new thread. `repaint` is called after every published snapshot.
    pub fn start(
        choice: RigChoice,
        repaint: impl Fn() + Send + 'static,
    ) -> anyhow::Result<RigService> {
        let (requests, inbox) = channel();
        let snapshot = Arc::new(LatestSlot::new(Arc::new(Snapshot::empty())));
        let published = snapshot.clone();
        let thread = std::thread::Builder::new()
            .name("rig-service".into())
            .spawn(move || Loop::new(choice, inbox, published, Box::new(repaint)).run())
            .context("starting the rig service thread")?;
        Ok(RigService {
            requests,
            snapshot,
            thread: Some(thread),
        })
    }

    /// Sends a request; a stopped service ignores it (its last snapshot says why).
    pub fn send(&self, request: Request) {
        let _ = self.requests.send(request);
    }

    /// The newest snapshot and its version.
    pub fn latest(&self) -> (Arc<Snapshot>, u64) {
        self.snapshot.get()
    }
}

impl Drop for RigService {
    fn drop(&mut self) {
        // Closing the channel ends the loop, which finishes the episode being recorded.
        let (dead, _) = channel();
        drop(std::mem::replace(&mut self.requests, dead));
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// The state of the service thread.
struct Loop {
    inbox: Receiver<Request>,
    published: Arc<LatestSlot<Arc<Snapshot>>>,
    repaint: Box<dyn Fn() + Send>,
    rig: Option<Box<dyn LiveRig>>,
    filter: Option<SafetyFilter>,
    mode: ControlMode,
    keyboard: KeyboardTeleop,
    /// When the window last said the keyboard is live.
    keyboard_alive: Option<Instant>,
    last_command: Option<RigCommand>,
    in_control: ControlSource,
    frames: Vec<Arc<CameraFrame>>,
    scene: Option<Arc<CameraFrame>>,
    camera_times: Vec<VecDeque<Instant>>,
    tick_times: VecDeque<Instant>,
    state: RigState,
    ticks: u64,
    /// The scripted expert's newest proposal, held between its 10 Hz updates.
    expert_command: Option<RigCommand>,
    writer: Option<(EpisodeWriter, RecordingStatus)>,
    rollout: Option<Rollout>,
    /// The dataset recorded into, opened on the first recording.
    dataset: Option<Dataset>,
    last_episode: Option<FinishedEpisode>,
    error: Option<String>,
    /// The live stream to a Rerun viewer, while one is on.
    rerun: Option<Box<RigStream>>,
    /// The Quest headset, read through its clutch, while the endpoint runs.
    headset: Option<(Arc<LatestSlot<HeadsetState>>, Clutch)>,
}

impl Loop {
    fn new(
        choice: RigChoice,
        inbox: Receiver<Request>,
        published: Arc<LatestSlot<Arc<Snapshot>>>,
        repaint: Box<dyn Fn() + Send>,
    ) -> Self {
        let mut service = Loop {
            inbox,
            published,
            repaint,
            rig: None,
            filter: None,
            mode: ControlMode::Hold,
            keyboard: KeyboardTeleop::new(KeyBindings::default()),
            keyboard_alive: None,
            last_command: None,
            in_control: ControlSource::Hold,
            frames: Vec::new(),
            scene: None,
            camera_times: Vec::new(),
            tick_times: VecDeque::new(),
            state: RigState::default(),
            ticks: 0,
            expert_command: None,
            writer: None,
            rollout: None,
            dataset: None,
            last_episode: None,
            error: None,
            rerun: None,
            headset: None,
        };
        service.open(&choice);
        service
    }

    fn open(&mut self, choice: &RigChoice) {
        self.finish_recording(true);
        match live_rig::open(choice) {
            Ok(rig) => {
                // One filter for the service's life: reopening never clears a latched e-stop.
                match &mut self.filter {
                    Some(filter) => filter.reconfigure(rig.description()),
                    None => self.filter = Some(SafetyFilter::new(rig.description())),
                }
                self.camera_times = vec![VecDeque::new(); rig.description().cameras.len()];
                self.rig = Some(rig);
                self.error = None;
            }
            Err(error) => {
                self.rig = None;
                self.error = Some(format!("{error:#}"));
            }
        }
        self.release_operators();
        self.frames.clear();
        self.scene = None;
        self.last_command = None;
    }

    fn run(mut self) {
        let mut next_tick = Instant::now();
        let period = Duration::from_secs_f64(1.0 / CONTROL_HZ);
        loop {
            // Serve requests until the tick is due; a closed channel means the window is gone.
            loop {
                let now = Instant::now();
                if now >= next_tick {
                    break;
                }
                match self.inbox.recv_timeout(next_tick - now) {
                    Ok(request) => self.handle(request),
                    Err(RecvTimeoutError::Timeout) => break,
                    Err(RecvTimeoutError::Disconnected) => {
                        self.finish_recording(true);
                        return;
                    }
                }
            }
            self.tick();
            self.publish();
            next_tick += period;
            // After a stall, skip the missed ticks instead of racing to catch up.
            let now = Instant::now();
            if next_tick < now {
                next_tick = now;
            }
        }
    }

    fn handle(&mut self, request: Request) {
        match request {
            Request::EStop(reason) => self.engage_estop(reason),
            Request::ClearEStop => self.clear_estop(),
            Request::SetMode(mode) => {
                if mode != ControlMode::Policy {
                    self.stop_rollout();
                }
                self.mode = mode;
            }
            Request::Keys { events, speed, at } => {
                for (key, down) in events {
                    if down {
                        self.keyboard.key_down(key);
                    } else {
                        self.keyboard.key_up(key);
                    }
                }
                self.keyboard.speed = speed;
                self.keyboard_alive = Some(at);
            }
            Request::StartRecording(plan) => {
                if let Err(error) = self.start_recording(&plan) {
                    self.error = Some(format!(
                        "{error:#}. Choose a dataset folder you can write to in the connection \
                         panel, then press Start again."
                    ));
                }
            }
            Request::StopRecording { keep } => self.finish_recording(keep),
            Request::ResetScene { seed } => {
                self.finish_recording(true);
                if let (Some(rig), Some(filter)) = (&mut self.rig, &mut self.filter) {
                    rig.reset(seed);
                    self.expert_command = None;
                    // The arms start elsewhere; an e-stop stays latched.
                    filter.restart_motion();
                }
                self.last_command = None;
            }
            Request::Reopen(choice) => {
                self.stop_rollout();
                self.open(&choice);
            }
            Request::StartRollout {
                runner,
                checkpoint,
                precision,
                config,
                plan,
            } => {
                self.stop_rollout();
                if let Err(mismatch) = self.fits(&config) {
                    self.error = Some(format!(
                        "cannot roll out {checkpoint}: {mismatch}. Pick a checkpoint trained on \
                         this rig."
                    ));
                    return;
                }
                if let Err(error) = self.start_recording(&plan) {
                    self.error = Some(format!("{error:#}"));
                }
                self.rollout = Some(Rollout {
                    runner,
                    checkpoint,
                    precision,
                    takeover: TakeoverState::new(),
                    builder: ObservationBuilder::new(&config),
                    chunks_recorded: 0,
                });
                self.mode = ControlMode::Policy;
            }
            Request::StopRollout => self.stop_rollout(),
            Request::Rerun(stream) => self.rerun = stream,
            Request::Headset(headset) => {
                self.headset = headset.map(|(slot, calibration)| {
                    (slot, Clutch::new(ClutchConfig::default(), calibration))
                });
                if self.headset.is_none() && self.mode == ControlMode::Quest {
                    self.mode = ControlMode::Hold;
                }
            }
            Request::Deploy { policy, checkpoint } if self.fits(&policy.config).is_err() => {
                let mismatch = self.fits(&policy.config).unwrap_err();
                self.error = Some(format!(
                    "cannot deploy {checkpoint}: {mismatch}. Pick a checkpoint trained on this rig."
                ));
            }
            Request::Deploy { policy, checkpoint } => match &mut self.rollout {
                Some(rollout) => match (policy.inference_precision(), rollout.runner.swap(*policy))
                {
                    (precision, Ok(())) => {
                        rollout.checkpoint = checkpoint;
                        rollout.precision = precision;
                    }
                    (_, Err(error)) => {
                        self.error = Some(format!(
                            "cannot deploy {checkpoint}: {error:#}. Pick a checkpoint trained \
                             on the same cameras."
                        ))
                    }
                },
                None => {
                    self.error =
                        Some("No rollout is running: start one in the Operate tab first.".into())
                }
            },
        }
    }

    fn tick(&mut self) {
        if self.mode == ControlMode::Keyboard {
            for request in self.keyboard.take_requests() {
                match request {
                    SafetyRequest::EngageEStop => self.engage_estop("e-stop key".into()),
                    SafetyRequest::ClearEStop => self.clear_estop(),
                }
            }
        }
        let (Some(rig), Some(filter)) = (&mut self.rig, &mut self.filter) else {
            return;
        };
        let state = match rig.robot().read_state() {
            Ok(state) => state,
            Err(error) => {
                self.error = Some(format!(
                    "cannot read the arms: {error}. Check the arms' power and cables, then \
                     reopen the rig in the connection panel."
                ));
                return;
            }
        };
        let dt = 1.0 / CONTROL_HZ;
        let camera_tick = self.ticks.is_multiple_of(CAMERA_EVERY);
        self.ticks += 1;
        // The headset through its clutch, from what is commanded now (so engaging never jumps
        // the arm); only in the modes it drives, so a stale anchor never carries over.
        let quest = match (&mut self.headset, self.mode) {
            (Some((slot, clutch)), ControlMode::Quest | ControlMode::Policy) => {
                let commanded = self
                    .last_command
                    .unwrap_or_else(|| RigCommand::hold(&state));
                let (headset, _) = slot.get();
                headset
                    .client
                    .is_some()
                    .then(|| clutch.update(&headset, &commanded))
            }
            (Some((_, clutch)), _) => {
                clutch.release_all();
                None
            }
            (None, _) => None,
        };
        let quest_engaged = quest.as_ref().is_some_and(|q| q.any_engaged());
        let (proposal, in_control) = match self.mode {
            ControlMode::Hold => (self.last_command, ControlSource::Hold),
            ControlMode::Quest => match &quest {
                Some(output) if output.any_engaged() => {
                    (Some(output.command), ControlSource::Operator)
                }
                _ => (self.last_command, ControlSource::Hold),
            },
            ControlMode::ScriptedExpert => {
                if camera_tick || self.expert_command.is_none() {
                    self.expert_command = rig.scripted_command();
                }
                (self.expert_command, ControlSource::Operator)
            }
            ControlMode::Keyboard => {
                let alive = self
                    .keyboard_alive
                    .is_some_and(|at| at.elapsed() < KEYBOARD_TIMEOUT);
                if alive {
                    // From what is commanded now, so taking the keyboard never jumps the arm.
                    let commanded = self
                        .last_command
                        .unwrap_or_else(|| RigCommand::hold(&state));
                    (
                        Some(self.keyboard.command(&commanded, dt)),
                        ControlSource::Operator,
                    )
                } else {
                    self.keyboard = KeyboardTeleop::new(KeyBindings::default());
                    (None, ControlSource::Hold)
                }
            }
            ControlMode::Policy => {
                let alive = self
                    .keyboard_alive
                    .is_some_and(|at| at.elapsed() < KEYBOARD_TIMEOUT);
                let commanded = self
                    .last_command
                    .unwrap_or_else(|| RigCommand::hold(&state));
                match &mut self.rollout {
                    None => (None, ControlSource::Hold),
                    Some(Rollout {
                        runner, takeover, ..
                    }) => {
                        let keyboard = alive && self.keyboard.engaged();
                        let signal = EngageSignal {
                            engaged: keyboard || quest_engaged,
                            reason: if keyboard {
                                TakeoverReason::Key
                            } else {
                                TakeoverReason::Grip
                            },
                            by: if keyboard { "keyboard" } else { "headset" }.into(),
                            detail: String::new(),
                        };
                        let (controller, event) = takeover.step(self.ticks, state.time_ns, &signal);
                        if let Some((writer, _)) = &mut self.writer {
                            let written = match &event {
                                Some(TakeoverEvent::Started(_)) => {
                                    writer.begin_takeover(state.time_ns, &signal.by).map(|_| ())
                                }
                                Some(TakeoverEvent::Ended(_)) => {
                                    writer.end_takeover(state.time_ns, "released")
                                }
                                None => Ok(()),
                            };
                            if let Err(error) = written {
                                self.error =
                                    Some(format!("recording the takeover failed: {error}"));
                            }
                        }
                        match event {
                            // The pending chunk is thrown away; the policy restarts from a
                            // fresh inference on the observations after the hand-back.
                            Some(TakeoverEvent::Started(_)) => runner.pause(),
                            Some(TakeoverEvent::Ended(_)) => runner.resume(),
                            None => {}
                        }
                        match controller {
                            ControlSource::Operator => (
                                match &quest {
                                    Some(output) if quest_engaged => Some(output.command),
                                    _ => Some(self.keyboard.command(&commanded, dt)),
                                },
                                ControlSource::Operator,
                            ),
                            ControlSource::Policy => match runner.action_at(state.time_ns) {
                                Some(action) => (Some(action), ControlSource::Policy),
                                None => (None, ControlSource::Hold),
                            },
                            ControlSource::Hold => (None, ControlSource::Hold),
                        }
                    }
                }
            }
        };
        let output = filter.filter(state.time_ns, proposal.as_ref(), &state);
        let in_control = if filter.estop_reason().is_some() {
            ControlSource::Hold
        } else {
            in_control
        };
        if let Err(error) = rig.robot().send(&output.command) {
            self.error = Some(format!(
                "the arms refused the command: {error}. Press the e-stop, check the arms, then \
                 reopen the rig."
            ));
        }
        rig.advance(dt);
        let command = *output.command.command();
        self.last_command = Some(command);
        self.in_control = in_control;
        self.state = state;

        let now = Instant::now();
        push_rate_sample(&mut self.tick_times, now);
        if camera_tick {
            self.capture(now);
            self.observe_for_policy(&state);
        }
        self.record_tick(&state, &command, in_control);
        self.stream_tick(&state, &command, camera_tick);
    }

    /// Reads every camera and the scene view, and records the frames.
    fn capture(&mut self, now: Instant) {
        let Some(rig) = &mut self.rig else {
            return;
        };
        match rig.capture() {
            Ok(frames) => {
                for frame in frames {
                    let index = rig
                        .description()
                        .cameras
                        .iter()
                        .position(|c| c.name == frame.camera);
                    if let Some(index) = index {
                        push_rate_sample(&mut self.camera_times[index], now);
                        let frame = Arc::new(frame);
                        if let Some((writer, status)) = &mut self.writer
                            && writer.record_frame(&frame).is_ok()
                        {
                            status.frames += 1;
                        }
                        if self.frames.len() <= index {
                            self.frames.resize(index + 1, frame.clone());
                        }
                        self.frames[index] = frame;
                    }
                }
            }
            Err(error) => {
                self.error = Some(format!(
                    "a camera failed: {error:#}. Check its cable, then reopen the rig."
                ))
            }
        }
        self.scene = rig.scene_view().map(Arc::new);
    }

    /// Latches the e-stop. The scripted expert and a policy rollout end with it, so that after
    /// the clear the rig holds until someone chooses who drives again.
    fn engage_estop(&mut self, reason: String) {
        if let Some(filter) = &mut self.filter {
            filter.engage_estop(reason);
        }
        self.release_operators();
        match self.mode {
            ControlMode::ScriptedExpert => self.mode = ControlMode::Hold,
            ControlMode::Policy => self.stop_rollout(),
            ControlMode::Hold | ControlMode::Keyboard | ControlMode::Quest => {}
        }
    }

    /// Clears a latched e-stop; the rig holds where it is until an operator engages afresh.
    fn clear_estop(&mut self) {
        if let Some(filter) = &mut self.filter {
            filter.clear_estop();
        }
        self.release_operators();
    }

    /// Drops what the operators held (the clutch's anchors, the keys down), so that no old
    /// anchor or held key moves an arm: each must engage afresh.
    fn release_operators(&mut self) {
        if let Some((_, clutch)) = &mut self.headset {
            clutch.release_all();
        }
        self.keyboard = KeyboardTeleop::new(KeyBindings::default());
    }

    /// Whether a policy of `config` can drive the open rig.
    fn fits(&self, config: &PolicyConfig) -> Result<(), String> {
        let rig = self.rig.as_ref().ok_or("no rig is open")?;
        check_fits(config, rig.description(), rig.landmarks().len()).map_err(|m| m.to_string())
    }

    /// Hands the newest frames and state to the policy runner.
    fn observe_for_policy(&mut self, state: &RigState) {
        let (Some(rollout), Some(rig)) = (&mut self.rollout, &self.rig) else {
            return;
        };
        match rollout.builder.build(state, &rig.landmarks(), &self.frames) {
            Ok(observation) => rollout.runner.observe(state.time_ns, observation),
            Err(error) => self.error = Some(format!("the policy cannot see: {error}")),
        }
    }

    /// Ends the rollout: closes an open takeover, keeps the recording, stops the runner.
    fn stop_rollout(&mut self) {
        let Some(mut rollout) = self.rollout.take() else {
            return;
        };
        if rollout.takeover.is_taken_over() {
            rollout.takeover.close(self.ticks, self.state.time_ns);
            if let Some((writer, _)) = &mut self.writer {
                let _ = writer.end_takeover(self.state.time_ns, "rollout stopped");
            }
        }
        self.finish_recording(true);
        self.mode = ControlMode::Hold;
    }

    /// Records the tick's state, command and commanding source.
    /// Sends the tick (and the frames that arrived with it) to the Rerun viewer, if streaming;
    /// a failed stream is stopped with the reason shown.
    fn stream_tick(&mut self, state: &RigState, command: &RigCommand, new_frames: bool) {
        let Some(stream) = &mut self.rerun else {
            return;
        };
        let chunk: Vec<RigCommand> = match (&self.rollout, self.in_control) {
            (Some(rollout), ControlSource::Policy) => rollout
                .runner
                .upcoming()
                .into_iter()
                .map(|(_, c)| c)
                .collect(),
            _ => Vec::new(),
        };
        let mut sent = stream.log_tick(state, command, self.in_control, &chunk);
        if new_frames {
            for frame in &self.frames {
                sent = sent.and_then(|()| stream.log_frame(frame));
            }
        }
        if let Err(error) = sent {
            self.rerun = None;
            self.error = Some(format!(
                "streaming to Rerun stopped: {error:#}. Check the viewer, then start the stream \
                 again."
            ));
        }
    }

    fn record_tick(&mut self, state: &RigState, command: &RigCommand, in_control: ControlSource) {
        if let Some((writer, _)) = &mut self.writer {
            // A chunk computed since the last tick is kept as the policy predicted it.
            let chunk = self.rollout.as_mut().and_then(|rollout| {
                let chunks = rollout.runner.stats().chunks;
                (chunks > rollout.chunks_recorded).then(|| {
                    rollout.chunks_recorded = chunks;
                    let step_s = rollout.runner.period_ns() as f64 * 1e-9;
                    (step_s, rollout.runner.upcoming())
                })
            });
            let written = writer
                .record_state(state)
                .and_then(|()| writer.record_command(state.time_ns, command))
                .and_then(|()| writer.record_control(state.time_ns, in_control))
                .and_then(|()| match chunk {
                    Some((step_s, actions)) if !actions.is_empty() => {
                        let vectors: Vec<[f32; rig::ACTION_DIM]> = actions
                            .iter()
                            .map(|(_, a)| a.to_vector().map(|v| v as f32))
                            .collect();
                        writer.record_action_chunk(actions[0].0, step_s, &vectors)
                    }
                    _ => Ok(()),
                });
            if let Err(error) = written {
                self.error = Some(format!(
                    "recording stopped: {error}. Everything up to now is kept; free some disk \
                     space or choose another dataset folder, then start a new episode."
                ));
                self.finish_recording(true);
            }
        }
    }

    fn start_recording(&mut self, plan: &RecordingPlan) -> anyhow::Result<()> {
        self.finish_recording(true);
        let rig = self
            .rig
            .as_ref()
            .context("no rig is open, so there is nothing to record")?;
        let task = rig.task();
        let mut meta = EpisodeMeta::new(
            &task.garment,
            "fold",
            &plan.operator,
            plan.source,
            rig.description().clone(),
        );
        meta.preference = Some(task.preference.clone());
        meta.seed = task.seed;
        if let Some((_, clutch)) = &self.headset {
            // The controller-to-robot frame the demonstrator drove with.
            meta.calibration = serde_json::json!({ "teleop": clutch.calibration() });
        }
        let id = meta.id.to_string();
        if self
            .dataset
            .as_ref()
            .is_none_or(|d| d.root() != plan.dataset)
        {
            let dataset = Dataset::create_or_open(&plan.dataset)
                .with_context(|| format!("cannot open the dataset {}", plan.dataset.display()))?;
            self.dataset = Some(dataset);
        }
        let dataset = self.dataset.as_ref().expect("opened above");
        // The catalog learns the preference this episode demonstrates, so it can be labelled.
        dataset
            .catalog()
            .upsert_preference(&recorder::Preference {
                garment: task.garment.clone(),
                name: task.preference.clone(),
                description: task.preference_description.clone(),
            })
            .context("cannot register the episode's preference in the catalog")?;
        let writer = dataset
            .begin_episode(meta, WriterOptions::default())
            .with_context(|| format!("cannot start recording episode {id}"))?;
        let path = writer.path().to_path_buf();
        self.writer = Some((
            writer,
            RecordingStatus {
                id,
                path,
                started: Instant::now(),
                frames: 0,
            },
        ));
        self.error = None;
        Ok(())
    }

    /// Finishes the episode being recorded, if any. A discarded one (`keep: false`) loses its
    /// file and stays in the catalog marked as discarded, since the catalog never forgets rows.
    fn finish_recording(&mut self, keep: bool) {
        let Some((writer, status)) = self.writer.take() else {
            return;
        };
        let Some(dataset) = &mut self.dataset else {
            return;
        };
        match dataset.finish_episode(writer) {
            Ok(summary) => {
                if !keep {
                    let deleted = std::fs::remove_file(&summary.path)
                        .map_err(anyhow::Error::from)
                        .and_then(|()| {
                            dataset
                                .catalog()
                                .mark_corrupt(&status.id, DISCARDED)
                                .map_err(anyhow::Error::from)
                        });
                    if let Err(error) = deleted {
                        self.error = Some(format!(
                            "cannot discard episode {}: {error:#}",
                            summary.path.display()
                        ));
                    }
                }
                self.last_episode = Some(FinishedEpisode {
                    id: status.id,
                    path: summary.path.clone(),
                    duration_s: summary.duration_s(),
                    frames_written: summary.frames_written,
                    frames_dropped: summary.frames_dropped,
                    kept: keep,
                });
            }
            Err(error) => {
                self.error = Some(format!(
                    "finishing episode {} failed: {error}. What was written has been salvaged \
                     and the episode is marked recovered.",
                    status.path.display()
                ))
            }
        }
    }

    fn publish(&mut self) {
        let rig = self.rig.as_ref();
        let snapshot = Snapshot {
            time_ns: self.state.time_ns,
            rig: rig.map(|r| Arc::new(r.description().clone())),
            task: rig.map(|r| r.task()),
            state: self.state,
            command: self.last_command.unwrap_or_default(),
            mode: self.mode,
            in_control: self.in_control,
            estop: self
                .filter
                .as_ref()
                .and_then(|f| f.estop_reason().map(str::to_string)),
            frames: self.frames.clone(),
            camera_fps: self.camera_times.iter().map(rate_of).collect(),
            scene: self.scene.clone(),
            arms_in_scene: project_arms(rig.map(|r| r.as_ref()), |side| {
                self.state.arms.get(side).pose.position
            }),
            targets_in_scene: match self.last_command {
                Some(command) => project_arms(rig.map(|r| r.as_ref()), |side| {
                    command.arms.get(side).target.position
                }),
                None => Vec::new(),
            },
            chunk_in_scene: match (&self.rollout, rig) {
                (Some(rollout), Some(rig)) if self.in_control == ControlSource::Policy => {
                    let upcoming = rollout.runner.upcoming();
                    ArmSide::BOTH
                        .into_iter()
                        .map(|side| {
                            let points = upcoming
                                .iter()
                                .filter_map(|(_, c)| {
                                    rig.project_to_scene(c.arms.get(side).target.position)
                                })
                                .collect();
                            (side, points)
                        })
                        .collect()
                }
                _ => Vec::new(),
            },
            loop_hz: rate_of(&self.tick_times),
            score: rig.and_then(|r| r.score()),
            recording: self.writer.as_ref().map(|(_, status)| status.clone()),
            last_episode: self.last_episode.clone(),
            rollout: self.rollout.as_ref().map(|rollout| RolloutStatus {
                checkpoint: rollout.checkpoint.clone(),
                precision: rollout.precision,
                chunks: rollout.runner.stats().chunks,
                takeovers: rollout.takeover.segments().len(),
                queued: rollout.runner.queued(),
            }),
            rerun: self.rerun.is_some(),
            error: self.error.clone(),
        };
        self.published.update(|slot| *slot = Arc::new(snapshot));
        (self.repaint)();
    }
}

/// Projects one point per arm into the scene view.
fn project_arms(
    rig: Option<&dyn LiveRig>,
    point: impl Fn(ArmSide) -> [f64; 3],
) -> Vec<(ArmSide, [f32; 2])> {
    let Some(rig) = rig else {
        return Vec::new();
    };
    ArmSide::BOTH
        .into_iter()
        .filter_map(|side| rig.project_to_scene(point(side)).map(|p| (side, p)))
        .collect()
}

/// Keeps the last second of event times.
fn push_rate_sample(times: &mut VecDeque<Instant>, now: Instant) {
    times.push_back(now);
    while times
        .front()
        .is_some_and(|t| now.duration_since(*t) > Duration::from_secs(1))
    {
        times.pop_front();
    }
}

/// Events per second over the kept window.
fn rate_of(times: &VecDeque<Instant>) -> f64 {
    match (times.front(), times.back()) {
        (Some(first), Some(last)) if times.len() > 1 => {
            (times.len() - 1) as f64 / last.duration_since(*first).as_secs_f64().max(1e-9)
        }
        _ => 0.0,
    }
}

/// The default dataset folder: `./dataset` under the working directory.
pub fn default_dataset() -> PathBuf {
    PathBuf::from("dataset")
}

#[cfg(test)]
pub(crate) mod tests;
