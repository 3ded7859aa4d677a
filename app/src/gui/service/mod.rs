//! The rig service: the window's thread for the one live session
//! ([`workflows::live_session`], the same as `crease teleop` and `crease rollout` on real arms).
//! It serves the window's [`ServiceRequest`]s between ticks and, after every tick, publishes the
//! newest [`Snapshot`] (with what only the window has: the scene view and the Rerun stream) into
//! a latest-value slot. The GUI only sends requests and reads snapshots, so a slow frame never
//! slows the rig and a slow rig never freezes the window.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
#[cfg(test)]
use std::time::Duration;

use anyhow::Context as _;
use rig::{
    ArmSide, CameraFrame, ControlSource, DeviceStatus, EStopLine, RigCommand, RigDescription,
    RigState,
};
use teleop::slot::LatestSlot;

use crate::rerun_stream::RigStream;
use drivers::{LiveRig, RigChoice, TaskInfo};
pub use workflows::live_session::{
    ControlMode, EpisodeEnd, FinishedEpisode, HeadsetLink, RecordingPlan, RecordingStatus, Request,
    RolloutStatus,
};
use workflows::live_session::{LiveSession, Mailbox, SessionHost, mailbox};

/// What the window asks the rig service for.
pub enum ServiceRequest {
    /// What the live session does.
    Session(Request),
    /// Starts (with the stream, connected on the GUI's worker) or stops streaming the live rig
    /// to a Rerun viewer.
    Rerun(Option<Box<RigStream>>),
    /// Panics on the service thread, as a bug would: what the tests of that path send.
    #[cfg(test)]
    Panic(&'static str),
    /// Blocks the service thread, as a stuck call would.
    #[cfg(test)]
    Hang(Duration),
}

impl From<Request> for ServiceRequest {
    fn from(request: Request) -> Self {
        ServiceRequest::Session(request)
    }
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
    /// `None` once dropping began: closing the mailbox ends the session.
    requests: Option<Mailbox<ServiceRequest>>,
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
        let (requests, inbox) = mailbox();
        let snapshot = Arc::new(LatestSlot::new(Arc::new(Snapshot::empty())));
        let window = Window {
            published: snapshot.clone(),
            repaint: Box::new(repaint),
            scene: None,
            rerun: None,
        };
        // The rig opens on the service's thread, so connecting to real arms never blocks the
        // window.
        let session = LiveSession::closed(None);
        let estop_line = session.estop_line();
        requests.send(Request::Reopen(choice).into());
        let thread = std::thread::Builder::new()
            .name("rig-service".into())
            .spawn(move || drop(session.run(inbox, window)))
            .context("starting the rig service thread")?;
        Ok(RigService {
            requests: Some(requests),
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
    pub fn send(&self, request: impl Into<ServiceRequest>) {
        if let Some(requests) = &self.requests {
            requests.send(request.into());
        }
    }

    /// The newest snapshot and its version.
    pub fn latest(&self) -> (Arc<Snapshot>, u64) {
        self.snapshot.get()
    }
}

impl Drop for RigService {
    fn drop(&mut self) {
        // Closing the mailbox ends the session, which finishes the episode being recorded.
        drop(self.requests.take());
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// The window's side of the session: what it shows and streams after every tick.
struct Window {
    published: Arc<LatestSlot<Arc<Snapshot>>>,
    repaint: Box<dyn Fn() + Send>,
    /// The large overview image, rendered when new camera frames arrive.
    scene: Option<Arc<CameraFrame>>,
    /// The live stream to a Rerun viewer, while one is on.
    rerun: Option<Box<RigStream>>,
}

impl SessionHost for Window {
    type Message = ServiceRequest;

    fn handle(&mut self, session: &mut LiveSession, message: ServiceRequest) {
        match message {
            ServiceRequest::Session(request) => session.handle(request),
            ServiceRequest::Rerun(stream) => self.rerun = stream,
            #[cfg(test)]
            ServiceRequest::Panic(message) => panic!("{message}"),
            #[cfg(test)]
            ServiceRequest::Hang(duration) => std::thread::sleep(duration),
        }
    }

    fn ticked(&mut self, session: &mut LiveSession, new_frames: Option<usize>) -> bool {
        if session.frames().is_empty() {
            self.scene = None;
        }
        if let Some(new_frames) = new_frames {
            if new_frames > 0 {
                let view = session.rig().and_then(|rig| rig.scene_view());
                self.scene = view.and_then(|v| v.render_scene()).map(Arc::new);
            }
            self.stream_tick(session, new_frames > 0);
        }
        self.publish(session);
        true
    }
}

impl Window {
    /// Sends the tick (and the frames that arrived with it) to the Rerun viewer, if streaming;
    /// a failed stream is stopped with the reason shown.
    fn stream_tick(&mut self, session: &mut LiveSession, new_frames: bool) {
        let (Some(stream), Some(tick)) = (&mut self.rerun, session.last_tick()) else {
            return;
        };
        let chunk = session.upcoming_chunk();
        let mut sent = stream.log_tick(&tick.state, &tick.command, tick.controller, &chunk);
        if new_frames {
            for frame in session.frames() {
                sent = sent.and_then(|()| stream.log_frame(frame));
            }
        }
        if let Err(error) = sent {
            self.rerun = None;
            session.report_error(format!(
                "streaming to Rerun stopped: {error:#}. Check the viewer, then start the stream \
                 again."
            ));
        }
    }

    fn publish(&self, session: &LiveSession) {
        let rig = session.rig();
        let tick = session.last_tick();
        let state = tick.map(|t| t.state).unwrap_or_default();
        let command = tick.map(|t| t.command);
        let snapshot = Snapshot {
            time_ns: state.time_ns,
            rig: rig.map(|r| Arc::new(r.description().clone())),
            task: rig.map(|r| r.task()),
            state,
            command: command.unwrap_or_default(),
            mode: session.mode(),
            in_control: session.in_control(),
            estop: session.estop_reason().map(str::to_string),
            frames: session.frames().to_vec(),
            camera_fps: session.camera_fps(),
            scene: self.scene.clone(),
            arms_in_scene: project_arms(rig, |side| state.arms.get(side).pose.position),
            targets_in_scene: match command {
                Some(command) => project_arms(rig, |side| command.arms.get(side).target.position),
                None => Vec::new(),
            },
            chunk_in_scene: chunk_in_scene(rig, &session.upcoming_chunk()),
            loop_hz: session.loop_hz(),
            devices: rig.map(|r| r.devices()).unwrap_or_default(),
            can_demonstrate: rig.is_some_and(|r| r.scripted_demonstrator().is_some()),
            score: rig.and_then(|r| r.episode_score()).map(|s| s.score()),
            episode_end: session.episode_end(),
            recording: session.recording().cloned(),
            last_episode: session.last_episode().cloned(),
            rollout: session.rollout(),
            deployed: session.deployed().map(str::to_string),
            rerun: self.rerun.is_some(),
            error: session.error().map(str::to_string),
        };
        self.published.update(|slot| *slot = Arc::new(snapshot));
        (self.repaint)();
    }
}

/// The policy's predicted targets for the coming ticks, per arm, in the scene view.
fn chunk_in_scene(
    rig: Option<&dyn LiveRig>,
    chunk: &[RigCommand],
) -> Vec<(ArmSide, Vec<[f32; 2]>)> {
    let Some(view) = rig
        .and_then(|r| r.scene_view())
        .filter(|_| !chunk.is_empty())
    else {
        return Vec::new();
    };
    ArmSide::BOTH
        .into_iter()
        .map(|side| {
            let points = chunk
                .iter()
                .filter_map(|c| view.project_to_scene(c.arms.get(side).target.position))
                .collect();
            (side, points)
        })
        .collect()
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

/// The default dataset folder: `./dataset` under the working directory.
pub fn default_dataset() -> PathBuf {
    PathBuf::from("dataset")
}

#[cfg(test)]
pub(crate) mod tests;
