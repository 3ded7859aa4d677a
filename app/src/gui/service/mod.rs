//! The rig service: a thread that runs the one control loop ([`teleop::control::ControlLoop`],
//! the same as `crease teleop` and `crease rollout`) in real time with the sources of the chosen
//! mode, records through the same episode sink, and publishes the newest [`Snapshot`] into a
//! latest-value slot. The GUI only sends [`Request`]s and reads snapshots, so a slow frame never
//! slows the rig and a slow rig never freezes the window.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use policy::executor::{ObservationBuilder, check_fits};
use policy::runner::PolicyRunner;
use policy::{DiffusionPolicy, PolicyConfig, Precision};
use recorder::{Dataset, EpisodeSource, WriterOptions};
use rig::{
    ArmSide, CameraFrame, ControlSource, DeviceStatus, EStopLine, Rig as _, RigCommand,
    RigDescription, RigState, Robot,
};
use serde::{Deserialize, Serialize};
use teleop::arbiter::{Operator, PolicySource};
use teleop::calibration::Calibration;
use teleop::clutch::{Clutch, ClutchConfig};
use teleop::control::{ControlLoop, LoopConfig, LoopError, Pacing, TickSummary};
use teleop::keyboard::{Key, KeyBindings, KeyboardTeleop};
use teleop::operator::{KeyboardOperator, QuestOperator};
use teleop::quest::HeadsetState;
use teleop::slot::LatestSlot;
use teleop::supervisor::ScriptedOperator;

use crate::rerun_stream::RigStream;
use drivers::{LiveRig, RigChoice, RigDemonstrator, TaskInfo};
use workflows::episode_meta::EpisodeOrigin;
use workflows::episode_sink::{EpisodeSink, close_open_takeover};
use workflows::live_policy::{ChunkRecorder, RunnerSource, SharedRunner};
use workflows::record::SharedWriter;

/// Ticks per second of the rig service while no rig is open (then it only serves requests);
/// an open rig's loop ticks at the rig's own control rate.
const IDLE_RATE_HZ: f64 = 50.0;

/// The rig the window's control loop drives: whichever was opened.
pub type WindowRig = Box<dyn LiveRig>;

/// The catalog's note on an episode the demonstrator discarded (the catalog's migration 3
/// re-marks the takes earlier crease marked corrupt by this very text).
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
    /// Panics on the service thread, as a bug would: what the tests of that path send.
    #[cfg(test)]
    Panic(&'static str),
    /// Blocks the service thread, as a stuck call would.
    #[cfg(test)]
    Hang(Duration),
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
    /// How the simulated episode ended, when it ended by itself (and so stopped recording).
    pub end: Option<EpisodeEnd>,
}

/// How a simulated episode ended.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeEnd {
    pub reason: sim::EndReason,
    /// The end in words, with its details.
    pub detail: String,
    /// The simulator's step-wise score.
    pub score: f64,
}

impl EpisodeEnd {
    /// How the simulated rig's episode ended, once it has; `None` while it runs and on hardware.
    fn of(rig: &dyn LiveRig) -> Option<Self> {
        let score = rig.episode_score()?;
        let (reason, detail) = score.end()?;
        Some(EpisodeEnd {
            reason,
            detail,
            score: score.score(),
        })
    }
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

/// The live policy of a rollout.
struct Rollout {
    runner: SharedRunner,
    checkpoint: String,
    precision: Precision,
    /// Writes the runner's chunks into the recording.
    chunks: ChunkRecorder,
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
    /// Each of the rig's devices (a real rig's arms), with its fault, rate and freshness.
    pub devices: Vec<DeviceStatus>,
    /// Whether the rig carries a scripted demonstrator (the simulator's expert).
    pub can_demonstrate: bool,
    pub score: Option<f64>,
    /// How the simulated episode on the table ended, once it has.
    pub episode_end: Option<EpisodeEnd>,
    pub recording: Option<RecordingStatus>,
    pub last_episode: Option<FinishedEpisode>,
    /// The running policy's checkpoint, chunks computed and takeovers so far.
    pub rollout: Option<RolloutStatus>,
    /// The checkpoint the newest rollout on this rig ran, kept after the rollout ends: what
    /// "retrain from this loop" starts from and what deploying a new result replaces.
    pub deployed: Option<String>,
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
            devices: Vec::new(),
            can_demonstrate: false,
            score: None,
            episode_end: None,
            recording: None,
            last_episode: None,
            rollout: None,
            deployed: None,
            rerun: false,
            error: None,
        }
    }
}

/// The running service. Dropping it finishes any recording and stops the thread.
pub struct RigService {
    requests: Sender<Request>,
    snapshot: Arc<LatestSlot<Arc<Snapshot>>>,
    /// The open rig's hardware stop, pulled by the e-stop without waiting for the service.
    estop_line: Arc<Mutex<Option<EStopLine>>>,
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
        let estop_line = Arc::new(Mutex::new(None));
        let line = estop_line.clone();
        let thread = std::thread::Builder::new()
            .name("rig-service".into())
            .spawn(move || Loop::new(choice, inbox, published, line, Box::new(repaint)).run())
            .context("starting the rig service thread")?;
        Ok(RigService {
            requests,
            snapshot,
            estop_line,
            thread: Some(thread),
        })
    }

    /// The e-stop: the rig's hardware is stopped from this thread at once (a real rig's
    /// controllers, through its [`EStopLine`]), then the service latches its loop, so a
    /// service that is stuck or gone cannot swallow the stop.
    pub fn emergency_stop(&self, reason: String) {
        let line = self.estop_line.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(line) = line.as_ref() {
            line.pull();
        }
        drop(line);
        self.send(Request::EStop(reason));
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

/// How one cycle of the service ended.
enum Cycle {
    Served,
    /// The window closed the request channel: the service ends.
    WindowGone,
}

/// The state of the service thread.
struct Loop {
    inbox: Receiver<Request>,
    published: Arc<LatestSlot<Arc<Snapshot>>>,
    /// Where the open rig's hardware stop is kept for the window's e-stop.
    estop_line: Arc<Mutex<Option<EStopLine>>>,
    repaint: Box<dyn Fn() + Send>,
    /// The control loop and the rig in it. Once a rig has opened it lives as long as the
    /// service: reopening swaps the rig inside it, so its safety filter, the one place the e-stop
    /// latches, carries over.
    control: Option<ControlLoop<WindowRig>>,
    /// Whether the loop's rig is open; a failed reopen leaves it closed and unticked.
    rig_open: bool,
    mode: ControlMode,
    keyboard: Arc<Mutex<KeyboardTeleop>>,
    /// When the window last said the keyboard is live.
    keyboard_alive: Option<Instant>,
    last_tick: Option<TickSummary>,
    frames: Vec<Arc<CameraFrame>>,
    scene: Option<Arc<CameraFrame>>,
    camera_times: Vec<VecDeque<Instant>>,
    tick_times: VecDeque<Instant>,
    /// The episode being written, shared with the control loop's episode sink.
    writer: SharedWriter,
    recording: Option<RecordingStatus>,
    rollout: Option<Rollout>,
    /// See [`Snapshot::deployed`].
    deployed: Option<String>,
    /// The dataset recorded into, opened on the first recording.
    dataset: Option<Dataset>,
    last_episode: Option<FinishedEpisode>,
    error: Option<String>,
    /// The live stream to a Rerun viewer, while one is on.
    rerun: Option<Box<RigStream>>,
    /// The Quest endpoint's headset state and the calibration to drive with, while it runs.
    headset: Option<(Arc<LatestSlot<HeadsetState>>, Calibration)>,
}

impl Loop {
    fn new(
        choice: RigChoice,
        inbox: Receiver<Request>,
        published: Arc<LatestSlot<Arc<Snapshot>>>,
        estop_line: Arc<Mutex<Option<EStopLine>>>,
        repaint: Box<dyn Fn() + Send>,
    ) -> Self {
        let mut service = Loop {
            inbox,
            published,
            estop_line,
            repaint,
            control: None,
            rig_open: false,
            mode: ControlMode::Hold,
            keyboard: Arc::new(Mutex::new(KeyboardTeleop::new(KeyBindings::default()))),
            keyboard_alive: None,
            last_tick: None,
            frames: Vec::new(),
            scene: None,
            camera_times: Vec::new(),
            tick_times: VecDeque::new(),
            writer: Arc::new(Mutex::new(None)),
            recording: None,
            rollout: None,
            deployed: None,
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
        match drivers::open(choice, None) {
            Ok(rig) => {
                *self.estop_line.lock().unwrap_or_else(|e| e.into_inner()) = rig.estop_line();
                self.camera_times = vec![VecDeque::new(); rig.description().cameras.len()];
                match &mut self.control {
                    Some(control) => drop(control.replace_rig(rig)),
                    None => {
                        let sink = EpisodeSink::new(self.writer.clone());
                        let config = loop_config(rig.description().control_rate_hz);
                        self.control =
                            Some(ControlLoop::new(rig, config).with_sink(Box::new(sink)));
                    }
                }
                self.rig_open = true;
                self.error = None;
            }
            Err(error) => {
                self.rig_open = false;
                self.error = Some(format!("{error:#}"));
            }
        }
        self.frames.clear();
        self.scene = None;
        self.last_tick = None;
        self.apply_mode();
    }

    /// Serves and ticks until the window is gone. A panic of the service (a bug) e-stops the
    /// rig, keeps the recording and says so in the last snapshot, so the window shows it and
    /// nothing moves an arm meanwhile.
    fn run(mut self) {
        let mut next_tick = Instant::now();
        loop {
            let cycle = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                self.cycle(&mut next_tick)
            }));
            match cycle {
                Ok(Cycle::Served) => {}
                Ok(Cycle::WindowGone) => return,
                Err(payload) => {
                    let message = crate::gui::panic_message(payload.as_ref()).to_string();
                    self.stop_after_panic(&message);
                    return;
                }
            }
        }
    }

    /// E-stops the rig, keeps what was recorded and publishes why the service stopped.
    fn stop_after_panic(&mut self, message: &str) {
        let stopped = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            if let Some(control) = &mut self.control {
                control.engage_estop(format!("the rig service stopped: {message}"));
            }
            self.finish_recording(true);
        }));
        self.error = Some(format!(
            "The rig service stopped on an internal error ({message}). The arms were e-stopped \
             and hold{}. Close crease and start it again; please report the error.",
            if stopped.is_ok() {
                ", and the recording so far is kept"
            } else {
                ""
            }
        ));
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.publish()));
    }

    /// Serves requests until the next tick is due, then ticks and publishes.
    fn cycle(&mut self, next_tick: &mut Instant) -> Cycle {
        let rate_hz = self.control.as_ref().map_or(IDLE_RATE_HZ, |c| c.rate_hz());
        let period = Duration::from_secs_f64(1.0 / rate_hz);
        // Serve requests until the tick is due; a closed channel means the window is gone.
        loop {
            let now = Instant::now();
            if now >= *next_tick {
                break;
            }
            match self.inbox.recv_timeout(*next_tick - now) {
                Ok(request) => self.handle(request),
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => {
                    self.finish_recording(true);
                    return Cycle::WindowGone;
                }
            }
        }
        self.tick();
        self.publish();
        *next_tick += period;
        // After a stall, skip the missed ticks instead of racing to catch up.
        let now = Instant::now();
        if *next_tick < now {
            *next_tick = now;
        }
        Cycle::Served
    }

    fn handle(&mut self, request: Request) {
        match request {
            Request::EStop(reason) => {
                if let Some(control) = &mut self.control {
                    control.engage_estop(reason);
                }
                self.end_autonomous_runs();
            }
            Request::ClearEStop => {
                if let Some(control) = &mut self.control {
                    control.clear_estop();
                }
            }
            Request::SetMode(mode) => {
                if mode != ControlMode::Policy {
                    self.stop_rollout();
                }
                self.mode = mode;
                self.apply_mode();
            }
            Request::Keys { events, speed, at } => {
                let mut keyboard = self.keyboard();
                for (key, down) in events {
                    if down {
                        keyboard.key_down(key);
                    } else {
                        keyboard.key_up(key);
                    }
                }
                keyboard.speed = speed;
                drop(keyboard);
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
            Request::ResetScene { seed } => self.reset_scene(seed),
            Request::Reopen(choice) => {
                self.stop_rollout();
                self.deployed = None;
                self.open(&choice);
            }
            Request::StartRollout {
                runner,
                checkpoint,
                precision,
                config,
                plan,
            } => self.start_rollout(*runner, checkpoint, precision, &config, &plan),
            Request::StopRollout => self.stop_rollout(),
            Request::Rerun(stream) => self.rerun = stream,
            #[cfg(test)]
            Request::Panic(message) => panic!("{message}"),
            #[cfg(test)]
            Request::Hang(duration) => std::thread::sleep(duration),
            Request::Headset(headset) => {
                // Only the modes the headset drives in get it (or lose it) now.
                let drives = matches!(self.mode, ControlMode::Quest | ControlMode::Policy);
                self.headset = headset;
                if self.headset.is_none() && self.mode == ControlMode::Quest {
                    self.mode = ControlMode::Hold;
                }
                if drives {
                    self.apply_mode();
                }
            }
            Request::Deploy { policy, checkpoint } => self.deploy(*policy, checkpoint),
        }
    }

    /// Gives the control loop the sources of the current mode: fresh ones, so that no anchor,
    /// held key or expert plan of an earlier mode, scene or rig carries over.
    fn apply_mode(&mut self) {
        let Some(control) = &self.control else {
            return;
        };
        let keyboard = || -> Box<dyn Operator<WindowRig>> {
            Box::new(KeyboardOperator::new(self.keyboard.clone()))
        };
        let quest = self.headset.as_ref().map(|(slot, calibration)| {
            let clutch = Clutch::new(ClutchConfig::default(), *calibration);
            Box::new(QuestOperator::new(slot.clone(), clutch, None)) as Box<dyn Operator<_>>
        });
        let rig = control.rig();
        self.keyboard().release_all();
        let (operators, policy): (Vec<_>, Option<Box<dyn PolicySource<WindowRig>>>) =
            match (self.mode, &self.rollout) {
                (ControlMode::Hold, _) => (Vec::new(), None),
                (ControlMode::Keyboard, _) => (vec![keyboard()], None),
                (ControlMode::ScriptedExpert, _) => match RigDemonstrator::start(rig.as_ref()) {
                    Some(expert) => (
                        vec![Box::new(ScriptedOperator::new(expert)) as Box<dyn Operator<_>>],
                        None,
                    ),
                    None => {
                        self.error = Some("this rig has no scripted expert".into());
                        self.mode = ControlMode::Hold;
                        (Vec::new(), None)
                    }
                },
                (ControlMode::Quest, _) => (quest.into_iter().collect(), None),
                (ControlMode::Policy, Some(rollout)) => (
                    std::iter::once(keyboard()).chain(quest).collect(),
                    Some(Box::new(rollout.runner.clone())),
                ),
                (ControlMode::Policy, None) => (Vec::new(), None),
            };
        if let Some(control) = &mut self.control {
            control.set_sources(operators, policy);
        }
    }

    /// The e-stop ends the scripted expert's run and a rollout, so that after the clear the rig
    /// holds until someone chooses who drives again.
    fn end_autonomous_runs(&mut self) {
        match self.mode {
            ControlMode::ScriptedExpert => {
                self.mode = ControlMode::Hold;
                self.apply_mode();
            }
            ControlMode::Policy => self.stop_rollout(),
            ControlMode::Hold | ControlMode::Keyboard | ControlMode::Quest => {}
        }
    }

    fn keyboard(&self) -> MutexGuard<'_, KeyboardTeleop> {
        self.keyboard.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A fresh garment on the table; an e-stop stays latched.
    fn reset_scene(&mut self, seed: u64) {
        self.finish_recording(true);
        if let Some(control) = &mut self.control {
            control.rig_mut().reset(seed);
            control.restart_motion();
        }
        self.frames.clear();
        self.last_tick = None;
        self.apply_mode();
    }

    fn start_rollout(
        &mut self,
        runner: PolicyRunner,
        checkpoint: String,
        precision: Precision,
        config: &PolicyConfig,
        plan: &RecordingPlan,
    ) {
        self.stop_rollout();
        if let Err(mismatch) = self.fits(config) {
            self.error = Some(format!(
                "cannot roll out {checkpoint}: {mismatch}. Pick a checkpoint trained on this rig."
            ));
            return;
        }
        if let Err(error) = self.start_recording(plan) {
            self.error = Some(format!("{error:#}"));
        }
        let source = RunnerSource::new(runner, ObservationBuilder::new(config));
        self.deployed = Some(checkpoint.clone());
        self.rollout = Some(Rollout {
            runner: Arc::new(Mutex::new(source)),
            checkpoint,
            precision,
            chunks: ChunkRecorder::default(),
        });
        self.mode = ControlMode::Policy;
        self.apply_mode();
    }

    /// Ends the rollout: closes an open takeover, keeps the recording, stops the runner.
    fn stop_rollout(&mut self) {
        if self.rollout.take().is_none() {
            return;
        }
        self.finish_recording(true);
        self.mode = ControlMode::Hold;
        self.apply_mode();
    }

    /// Hot-swaps the running policy, if the new one fits the rig and reads what the old one read.
    fn deploy(&mut self, policy: DiffusionPolicy, checkpoint: String) {
        if let Err(mismatch) = self.fits(&policy.config) {
            self.error = Some(format!(
                "cannot deploy {checkpoint}: {mismatch}. Pick a checkpoint trained on this rig."
            ));
            return;
        }
        let Some(rollout) = &mut self.rollout else {
            self.error = Some("No rollout is running: start one in the Operate tab first.".into());
            return;
        };
        let precision = policy.inference_precision();
        let swapped = lock(&rollout.runner).runner.swap(policy);
        match swapped {
            Ok(()) => {
                self.deployed = Some(checkpoint.clone());
                rollout.checkpoint = checkpoint;
                rollout.precision = precision;
            }
            Err(error) => {
                self.error = Some(format!(
                    "cannot deploy {checkpoint}: {error:#}. Pick a checkpoint trained on the same \
                     cameras."
                ))
            }
        }
    }

    /// Whether a policy of `config` can drive the open rig.
    fn fits(&self, config: &PolicyConfig) -> Result<(), String> {
        let control = self
            .control
            .as_ref()
            .filter(|_| self.rig_open)
            .ok_or("no rig is open")?;
        let rig = control.rig();
        check_fits(config, rig.description(), rig.landmarks().len()).map_err(|m| m.to_string())
    }

    /// One control tick, then what the window shows of it.
    fn tick(&mut self) {
        let Some(control) = self.control.as_mut().filter(|_| self.rig_open) else {
            return;
        };
        let alive = self
            .keyboard_alive
            .is_some_and(|at| at.elapsed() < KEYBOARD_TIMEOUT);
        if !alive {
            // A frozen window never leaves an arm moving on a held key.
            self.keyboard
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .release_all();
        }
        let was_latched = control.estop_reason().is_some();
        let summary = match control.tick() {
            Ok(summary) => summary,
            Err(LoopError::Sink(error)) => {
                self.error = Some(format!(
                    "recording stopped: {error}. Everything up to now is kept; free some disk \
                     space or choose another dataset folder, then start a new episode."
                ));
                self.finish_recording(true);
                return;
            }
            Err(LoopError::Rig(error)) => {
                self.error = Some(format!(
                    "the rig failed: {error}. Press the e-stop, check the arms' power and \
                     cables, then reopen the rig in the connection panel."
                ));
                return;
            }
        };
        let newly_latched = !was_latched && control.estop_reason().is_some();
        let now = Instant::now();
        push_rate_sample(&mut self.tick_times, now);
        let new_frames = self.take_new_frames(now);
        if new_frames > 0
            && let Some(control) = &mut self.control
        {
            let scene = control
                .rig()
                .scene_view()
                .and_then(|view| view.render_scene());
            self.scene = scene.map(Arc::new);
        }
        if let Some(status) = &mut self.recording {
            status.frames += new_frames as u64;
        }
        self.record_chunk();
        self.stream_tick(&summary, new_frames > 0);
        if let Some(rollout) = &self.rollout
            && let Some(error) = lock(&rollout.runner).error.clone()
        {
            self.error = Some(format!("the policy cannot see: {error}"));
        }
        self.last_tick = Some(summary);
        if newly_latched {
            // A key latched it inside the loop.
            self.end_autonomous_runs();
        }
        self.finish_ended_episode();
    }

    /// A simulated episode that ended (completed, the time limit, a failure) stops its
    /// recording, kept with its score and end reason, and ends the run that drove it.
    fn finish_ended_episode(&mut self) {
        let Some(end) = self
            .control
            .as_ref()
            .and_then(|c| EpisodeEnd::of(c.rig().as_ref()))
        else {
            return;
        };
        if self.recording.is_none() {
            return;
        }
        if let Some(writer) = self
            .writer
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .as_mut()
        {
            let outcome = recorder::Outcome {
                score: Some(end.score),
                end_reason: Some(end.reason.to_string()),
                ..Default::default()
            };
            if let Err(error) = writer.record_outcome(&outcome) {
                self.error = Some(format!("recording the episode's outcome failed: {error}"));
            }
        }
        self.finish_recording(true);
        if let Some(last) = &mut self.last_episode {
            last.end = Some(end);
        }
        match self.mode {
            ControlMode::Policy => self.stop_rollout(),
            ControlMode::ScriptedExpert => {
                self.mode = ControlMode::Hold;
                self.apply_mode();
            }
            ControlMode::Hold | ControlMode::Keyboard | ControlMode::Quest => {}
        }
    }

    /// Takes the frames the loop received this tick into the window's views; returns how many.
    fn take_new_frames(&mut self, now: Instant) -> usize {
        let Some(control) = &self.control else {
            return 0;
        };
        let cameras = &control.rig().description().cameras;
        let mut new = 0;
        for frame in control.latest_frames() {
            let Some(index) = cameras.iter().position(|c| c.name == frame.camera) else {
                continue;
            };
            let seen = self
                .frames
                .get(index)
                // A slot filled by `resize` below may hold another camera's frame.
                .is_some_and(|f| f.capture_ns == frame.capture_ns && f.camera == frame.camera);
            if seen {
                continue;
            }
            new += 1;
            push_rate_sample(&mut self.camera_times[index], now);
            let frame = Arc::new(frame.clone());
            if self.frames.len() <= index {
                self.frames.resize(index + 1, frame.clone());
            }
            self.frames[index] = frame;
        }
        new
    }

    /// Keeps a chunk the policy computed since the last tick, as it predicted it.
    fn record_chunk(&mut self) {
        let Some(rollout) = &mut self.rollout else {
            return;
        };
        if let Err(error) = rollout.chunks.record(&rollout.runner, &self.writer) {
            self.error = Some(format!("recording the predicted chunk failed: {error}"));
        }
    }

    /// Sends the tick (and the frames that arrived with it) to the Rerun viewer, if streaming;
    /// a failed stream is stopped with the reason shown.
    fn stream_tick(&mut self, summary: &TickSummary, new_frames: bool) {
        let Some(stream) = &mut self.rerun else {
            return;
        };
        let chunk: Vec<RigCommand> = match &self.rollout {
            Some(rollout) if summary.controller == ControlSource::Policy => lock(&rollout.runner)
                .runner
                .upcoming()
                .into_iter()
                .map(|(_, c)| c)
                .collect(),
            _ => Vec::new(),
        };
        let mut sent =
            stream.log_tick(&summary.state, &summary.command, summary.controller, &chunk);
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

    fn start_recording(&mut self, plan: &RecordingPlan) -> anyhow::Result<()> {
        self.finish_recording(true);
        let control = self
            .control
            .as_ref()
            .filter(|_| self.rig_open)
            .context("no rig is open, so there is nothing to record")?;
        let rig = control.rig();
        let task = rig.task();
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
        let meta = EpisodeOrigin {
            task: &task,
            operator: &plan.operator,
            source: plan.source,
            rig: rig.description().clone(),
            // The controller-to-robot frame the demonstrator drove with.
            calibration: self.headset.as_ref().map(|(_, calibration)| calibration),
        }
        .meta(dataset.catalog())?;
        let id = meta.id.to_string();
        let writer = dataset
            .begin_episode(meta, WriterOptions::default())
            .with_context(|| format!("cannot start recording episode {id}"))?;
        self.recording = Some(RecordingStatus {
            id,
            path: writer.path().to_path_buf(),
            started: Instant::now(),
            frames: 0,
        });
        *self.writer.lock().unwrap_or_else(|e| e.into_inner()) = Some(writer);
        self.error = None;
        Ok(())
    }

    /// Finishes the episode being recorded, if any, closing an open takeover. A discarded one
    /// (`keep: false`) loses its file and stays in the catalog marked as discarded, since the
    /// catalog never forgets rows.
    fn finish_recording(&mut self, keep: bool) {
        let taken = self.writer.lock().unwrap_or_else(|e| e.into_inner()).take();
        let (Some(mut writer), Some(status)) = (taken, self.recording.take()) else {
            return;
        };
        let Some(dataset) = &mut self.dataset else {
            return;
        };
        let now_ns = self.last_tick.as_ref().map_or(0, |t| t.state.time_ns);
        if let Err(error) = close_open_takeover(&mut writer, now_ns, "recording stopped") {
            self.error = Some(format!("closing the takeover segment failed: {error}"));
        }
        match dataset.finish_episode(writer) {
            Ok(summary) => {
                if !keep {
                    let deleted = std::fs::remove_file(&summary.path)
                        .map_err(anyhow::Error::from)
                        .and_then(|()| {
                            dataset
                                .catalog()
                                .mark_discarded(&status.id, DISCARDED)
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
                    end: None,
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
        let rig = self
            .control
            .as_ref()
            .filter(|_| self.rig_open)
            .map(|c| c.rig().as_ref());
        let estop = self
            .control
            .as_ref()
            .and_then(|c| c.estop_reason().map(str::to_string));
        let state = self.last_tick.as_ref().map(|t| t.state).unwrap_or_default();
        let command = self.last_tick.as_ref().map(|t| t.command);
        let snapshot = Snapshot {
            time_ns: state.time_ns,
            rig: rig.map(|r| Arc::new(r.description().clone())),
            task: rig.map(|r| r.task()),
            state,
            command: command.unwrap_or_default(),
            mode: self.mode,
            in_control: self.in_control(estop.is_some()),
            estop,
            frames: self.frames.clone(),
            camera_fps: self.camera_times.iter().map(rate_of).collect(),
            scene: self.scene.clone(),
            arms_in_scene: project_arms(rig, |side| state.arms.get(side).pose.position),
            targets_in_scene: match command {
                Some(command) => project_arms(rig, |side| command.arms.get(side).target.position),
                None => Vec::new(),
            },
            chunk_in_scene: self.chunk_in_scene(rig),
            loop_hz: rate_of(&self.tick_times),
            devices: rig.map(|r| r.devices()).unwrap_or_default(),
            can_demonstrate: rig.is_some_and(|r| r.scripted_demonstrator().is_some()),
            score: rig.and_then(|r| r.episode_score()).map(|s| s.score()),
            episode_end: rig.and_then(EpisodeEnd::of),
            recording: self.recording.clone(),
            last_episode: self.last_episode.clone(),
            rollout: self.rollout.as_ref().map(|rollout| {
                let source = lock(&rollout.runner);
                RolloutStatus {
                    checkpoint: rollout.checkpoint.clone(),
                    precision: rollout.precision,
                    chunks: source.runner.stats().chunks,
                    takeovers: self.control.as_ref().map_or(0, |c| c.segments().len()),
                    queued: source.runner.queued(),
                }
            }),
            deployed: self.deployed.clone(),
            rerun: self.rerun.is_some(),
            error: self.error.clone(),
        };
        self.published.update(|slot| *slot = Arc::new(snapshot));
        (self.repaint)();
    }

    /// Who is in control, as the window shows it: an operator only while engaged (a released
    /// clutch or an idle keyboard holds), and nobody while e-stopped.
    fn in_control(&self, estopped: bool) -> ControlSource {
        match &self.last_tick {
            _ if estopped => ControlSource::Hold,
            Some(t) if t.controller == ControlSource::Operator && !t.operator_engaged => {
                ControlSource::Hold
            }
            Some(t) => t.controller,
            None => ControlSource::Hold,
        }
    }

    /// The policy's predicted targets for the coming ticks, per arm, in the scene view.
    fn chunk_in_scene(&self, rig: Option<&dyn LiveRig>) -> Vec<(ArmSide, Vec<[f32; 2]>)> {
        let (Some(rollout), Some(view)) = (&self.rollout, rig.and_then(|r| r.scene_view())) else {
            return Vec::new();
        };
        if self.in_control(false) != ControlSource::Policy {
            return Vec::new();
        }
        let upcoming = lock(&rollout.runner).runner.upcoming();
        ArmSide::BOTH
            .into_iter()
            .map(|side| {
                let points = upcoming
                    .iter()
                    .filter_map(|(_, c)| view.project_to_scene(c.arms.get(side).target.position))
                    .collect();
                (side, points)
            })
            .collect()
    }
}

/// The control loop of the window: real time at the rig's rate, ticking on its own schedule
/// (the service thread serves the window's requests between ticks).
fn loop_config(rate_hz: f64) -> LoopConfig {
    LoopConfig {
        rate_hz,
        pacing: Pacing::RealTime,
        wake_on_input: false,
        ..LoopConfig::default()
    }
}

fn lock(runner: &SharedRunner) -> MutexGuard<'_, RunnerSource> {
    runner.lock().unwrap_or_else(|e| e.into_inner())
}

/// Projects one point per arm into the scene view.
fn project_arms(
    rig: Option<&dyn LiveRig>,
    point: impl Fn(ArmSide) -> [f64; 3],
) -> Vec<(ArmSide, [f32; 2])> {
    let Some(view) = rig.and_then(|r| r.scene_view()) else {
        return Vec::new();
    };
    ArmSide::BOTH
        .into_iter()
        .filter_map(|side| view.project_to_scene(point(side)).map(|p| (side, p)))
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
