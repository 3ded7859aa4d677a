//! The session's own paths: its pacing (the early tick on headset input, only where the rig's
//! clock is the wall clock), the end of a session and a panic inside one. The window's paths
//! through it are tested in the app's rig service.

use std::path::Path;
use std::sync::mpsc::{Receiver, Sender, channel};

use recorder::EpisodeSource;
use teleop::calibration::Calibration;

use super::pacing::Pacer;
use super::*;

/// Memory arms ticking at `rate_hz`, from the shipped rig file.
fn memory_arms(dir: &Path, rate_hz: f64) -> RigChoice {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/rigs/memory-arms.toml");
    let text = std::fs::read_to_string(shipped).unwrap();
    let config = dir.join("memory-arms.toml");
    let slow = text.replace(
        "control_rate_hz = 50.0",
        &format!("control_rate_hz = {rate_hz}"),
    );
    std::fs::write(&config, slow).unwrap();
    RigChoice::Hardware {
        config,
        task: rig::task::TaskKey::new("trousers", "pref_1"),
    }
}

fn headset() -> HeadsetLink {
    HeadsetLink {
        state: Arc::new(LatestSlot::new(HeadsetState::default())),
        calibration: Calibration::default(),
        haptics: None,
    }
}

/// Serves session requests and reports every tick's index; panics at the tick `panic_at`.
struct TestHost {
    ticks: Sender<u64>,
    panic_at: Option<u64>,
}

impl SessionHost for TestHost {
    type Message = Request;

    fn handle(&mut self, session: &mut LiveSession, message: Request) {
        session.handle(message);
    }

    fn ticked(&mut self, session: &mut LiveSession, new_frames: Option<usize>) -> bool {
        if let (Some(_), Some(tick)) = (new_frames, session.last_tick()) {
            if self.panic_at == Some(tick.tick) {
                panic!("a bug at tick {}", tick.tick);
            }
            let _ = self.ticks.send(tick.tick);
        }
        true
    }
}

/// `session` running on a thread, with its mailbox and its ticks.
fn spawn(
    session: LiveSession,
    panic_at: Option<u64>,
) -> (
    Mailbox<Request>,
    Receiver<u64>,
    std::thread::JoinHandle<(LiveSession, TestHost)>,
) {
    let (ticks, ticked) = channel();
    let (mailbox, inbox) = mailbox();
    let thread = std::thread::spawn(move || session.run(inbox, TestHost { ticks, panic_at }));
    (mailbox, ticked, thread)
}

/// Waits (generously, for a loaded machine) for the next tick after `seen`.
fn next_tick(ticks: &Receiver<u64>, seen: u64) -> u64 {
    loop {
        let tick = ticks
            .recv_timeout(Duration::from_secs(60))
            .expect("the session stopped ticking");
        if tick > seen {
            return tick;
        }
    }
}

#[test]
fn headset_input_ticks_a_wall_clock_rig_before_its_schedule() {
    const ROUNDS: u32 = 5;
    let dir = tempfile::tempdir().unwrap();
    // One tick every 5 s on schedule: five rounds on schedule alone would take 25 s, and the
    // early wake takes milliseconds a round, so a loaded machine has seconds to spare.
    let session = LiveSession::open(&memory_arms(dir.path(), 0.2), None).unwrap();
    let link = headset();
    let slot = link.state.clone();
    let (mailbox, ticks, thread) = spawn(session, None);
    mailbox.send(Request::Headset(Some(link)));
    let mut seen = next_tick(&ticks, 0);
    let started = Instant::now();
    for _ in 0..ROUNDS {
        slot.update(|_| {});
        seen = next_tick(&ticks, seen);
    }
    let took = started.elapsed();
    drop(mailbox);
    thread.join().unwrap();
    assert!(
        took < Duration::from_secs(12),
        "{ROUNDS} headset updates took {took:?} to tick: the loop waited for its schedule"
    );
}

#[test]
fn a_simulated_rig_never_ticks_early_on_input() {
    // Its every command advances one fixed period of simulated time, however soon it comes.
    let mut session = LiveSession::open(&RigChoice::default(), None).unwrap();
    session.set_headset(Some(headset()));
    let (_mailbox, inbox) = mailbox::<Request>();
    let mut pacer = Pacer::new(inbox);
    pacer.follow_headset(&session);
    assert!(!pacer.wakes_on_input());
    // The same headset on a wall-clock rig does.
    let dir = tempfile::tempdir().unwrap();
    session.reopen(&memory_arms(dir.path(), 50.0));
    pacer.follow_headset(&session);
    assert!(pacer.wakes_on_input());
}

fn recording_plan(dataset: &Path) -> RecordingPlan {
    RecordingPlan {
        dataset: dataset.to_path_buf(),
        operator: "tester".into(),
        source: EpisodeSource::Demonstration,
    }
}

#[test]
fn the_end_of_a_session_keeps_its_recording() {
    let dir = tempfile::tempdir().unwrap();
    let mut session = LiveSession::open(&RigChoice::default(), None).unwrap();
    session
        .start_recording(&recording_plan(dir.path()))
        .unwrap();
    let (mailbox, ticks, thread) = spawn(session, None);
    next_tick(&ticks, 3);
    drop(mailbox);
    let (session, _) = thread.join().unwrap();
    assert!(session.recording().is_none());
    let episode = session.last_episode().expect("the recording was finished");
    assert!(episode.kept && episode.path.exists());
    assert!(episode.frames_written > 0, "{episode:?}");
}

#[test]
fn a_panic_in_a_session_e_stops_the_rig_and_keeps_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let mut session = LiveSession::open(&RigChoice::default(), None).unwrap();
    session
        .start_recording(&recording_plan(dir.path()))
        .unwrap();
    session.set_mode(ControlMode::ScriptedExpert);
    let (_mailbox, _ticks, thread) = spawn(session, Some(5));
    let (session, _) = thread.join().unwrap();
    let reason = session.estop_reason().expect("the e-stop latched");
    assert!(reason.contains("a bug at tick 5"), "{reason}");
    let error = session.error().unwrap();
    assert!(error.contains("recording so far is kept"), "{error}");
    let episode = session.last_episode().expect("the recording was finished");
    assert!(episode.kept && episode.path.exists());
}

#[test]
fn an_estop_pressed_before_any_rig_opened_latches_the_rig_that_opens() {
    let dir = tempfile::tempdir().unwrap();
    let mut session = LiveSession::closed(None);
    session.engage_estop("pressed while connecting".into());
    // A rig that fails to open leaves the stop latched for the next.
    session.reopen(&RigChoice::Hardware {
        config: dir.path().join("no-such-rig.toml"),
        task: rig::task::TaskKey::new("trousers", "pref_1"),
    });
    assert!(session.rig().is_none());
    session.reopen(&RigChoice::default());
    assert!(session.rig().is_some());
    assert_eq!(session.estop_reason(), Some("pressed while connecting"));
    session.set_mode(ControlMode::ScriptedExpert);
    let before = session.tick().map(|_| session.last_tick().unwrap().command);
    for _ in 0..20 {
        session.tick();
    }
    let after = session.last_tick().map(|t| t.command);
    assert_eq!(before, after, "a command changed while e-stopped");
    session.clear_estop();
    assert_eq!(session.estop_reason(), None);
}
