//! The e-stop latch on every path through the rig service: whatever the window asks for (a new
//! scene, the next episode, a discarded take, another rig, the end of a rollout), only an
//! explicit clear releases it, and after the clear no key held before it moves an arm.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use std::sync::Mutex;

use policy::executor::ObservationBuilder;
use policy::runner::PolicyRunner;
use policy::{DiffusionPolicy, PolicyConfig, Precision};
use recorder::EpisodeSource;
use rig::ArmSide;
use teleop::control::{ControlLoop, LoopConfig, Pacing};
use teleop::keyboard::Key;
use workflows::live_policy::RunnerSource;
use workflows::live_session::LivePolicy;

use super::*;

/// Jog speed the tests drive the keyboard at, m/s.
const JOG_SPEED: f64 = 0.1;

fn start() -> RigService {
    let service = RigService::start(RigChoice::default(), || {}).unwrap();
    wait_for(&service, "the rig's first tick", |s| s.rig.is_some());
    service
}

/// Waits until the newest snapshot satisfies `done`, failing after 20 s with `what`.
fn wait_for(service: &RigService, what: &str, done: impl Fn(&Snapshot) -> bool) -> Arc<Snapshot> {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let (snapshot, _) = service.latest();
        if done(&snapshot) {
            return snapshot;
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}; error: {:?}",
            snapshot.error
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Presses (`down`) or releases `key`, as the window does.
fn key(service: &RigService, key: Key, down: bool) {
    service.send(Request::Keys {
        events: vec![(key, down)],
        speed: JOG_SPEED,
        at: Instant::now(),
    });
}

/// The window's per-frame heartbeat while the keyboard drives.
fn heartbeat(service: &RigService) {
    service.send(Request::Keys {
        events: Vec::new(),
        speed: JOG_SPEED,
        at: Instant::now(),
    });
}

/// A service driven by the keyboard with `d` (+x) held down, e-stopped, and `d` pressed again
/// after the stop, so that the rig would move the moment the latch let go.
fn latched_with_a_key_held() -> RigService {
    let service = start();
    service.send(Request::SetMode(ControlMode::Keyboard));
    service.send(Request::EStop("test".into()));
    wait_for(&service, "the e-stop", |s| s.estop.is_some());
    key(&service, Key::Char('d'), true);
    service
}

/// Where the arms' end effectors are.
fn arm_positions(snapshot: &Snapshot) -> [[f64; 3]; 2] {
    ArmSide::BOTH.map(|side| snapshot.state.arms.get(side).pose.position)
}

fn distance(a: [[f64; 3]; 2], b: [[f64; 3]; 2]) -> f64 {
    (0..2)
        .map(|k| {
            let d: f64 = (0..3).map(|i| (a[k][i] - b[k][i]).powi(2)).sum();
            d.sqrt()
        })
        .fold(0.0, f64::max)
}

/// For `seconds`, with the keyboard's heartbeat going: the e-stop stays latched, the command
/// sent to the arms does not change, and neither arm moves more than its own braking allows
/// (it settles on the held target: 2 mm).
fn holds_still_and_latched(service: &RigService, seconds: f64) {
    let first = wait_for(service, "a tick", |_| true);
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < end {
        heartbeat(service);
        let (now, _) = service.latest();
        assert!(now.estop.is_some(), "the e-stop came undone");
        assert_eq!(now.command, first.command, "a new command while e-stopped");
        assert!(
            distance(arm_positions(&first), arm_positions(&now)) < 2e-3,
            "an arm moved while e-stopped: {:?} -> {:?}",
            arm_positions(&first),
            arm_positions(&now)
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Whether the arms move by more than 5 mm within `seconds`, heartbeat going.
fn moves_within(service: &RigService, seconds: f64) -> bool {
    let first = wait_for(service, "a tick", |_| true);
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < end {
        heartbeat(service);
        let (now, _) = service.latest();
        if distance(arm_positions(&first), arm_positions(&now)) > 5e-3 {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

fn plan(dataset: &Path, source: EpisodeSource) -> RecordingPlan {
    RecordingPlan {
        dataset: dataset.to_path_buf(),
        operator: "tester".into(),
        source,
    }
}

#[test]
fn the_latched_keyboard_would_move_the_arm_once_cleared() {
    // The premise of the tests below: without the latch, the held key moves the arm.
    let service = latched_with_a_key_held();
    holds_still_and_latched(&service, 0.3);
    service.send(Request::ClearEStop);
    wait_for(&service, "the clear", |s| s.estop.is_none());
    assert!(
        !moves_within(&service, 0.4),
        "a key held through the clear moved the arm"
    );
    key(&service, Key::Char('d'), true);
    assert!(moves_within(&service, 2.0), "a fresh press moves the arm");
}

#[test]
fn a_scene_reset_keeps_the_estop_latched() {
    let service = latched_with_a_key_held();
    service.send(Request::ResetScene { seed: 1 });
    holds_still_and_latched(&service, 0.4);
}

#[test]
fn the_next_episode_keeps_the_estop_latched() {
    let dir = tempfile::tempdir().unwrap();
    let service = latched_with_a_key_held();
    let plan = plan(dir.path(), EpisodeSource::Demonstration);
    service.send(Request::StartRecording(plan.clone()));
    wait_for(&service, "recording", |s| s.recording.is_some());
    // What `N` sends after a kept take.
    service.send(Request::StopRecording { keep: true });
    service.send(Request::ResetScene { seed: 1 });
    service.send(Request::StartRecording(plan));
    wait_for(&service, "the next take", |s| {
        s.recording.is_some() && s.last_episode.is_some()
    });
    holds_still_and_latched(&service, 0.4);
}

#[test]
fn a_discarded_take_keeps_the_estop_latched() {
    let dir = tempfile::tempdir().unwrap();
    let service = latched_with_a_key_held();
    let plan = plan(dir.path(), EpisodeSource::Demonstration);
    service.send(Request::StartRecording(plan.clone()));
    wait_for(&service, "recording", |s| s.recording.is_some());
    // What `X` sends.
    service.send(Request::StopRecording { keep: false });
    service.send(Request::ResetScene { seed: 0 });
    service.send(Request::StartRecording(plan));
    wait_for(&service, "the new take", |s| {
        s.recording.is_some() && s.last_episode.as_ref().is_some_and(|e| !e.kept)
    });
    holds_still_and_latched(&service, 0.4);
}

#[test]
fn reopening_the_rig_keeps_the_estop_latched_even_through_a_rig_that_fails_to_open() {
    let service = latched_with_a_key_held();
    service.send(Request::Reopen(RigChoice::Simulated {
        garment: "tshirt".into(),
        preference: "pref_1".into(),
        seed: 3,
    }));
    wait_for(&service, "the t-shirt", |s| {
        s.task.as_ref().is_some_and(|t| t.garment == "tshirt")
    });
    holds_still_and_latched(&service, 0.3);
    service.send(Request::Reopen(RigChoice::Hardware {
        config: "no-such-rig.toml".into(),
        task: rig::task::TaskKey::new("tshirt", "pref_1"),
    }));
    wait_for(&service, "the failed open", |s| s.rig.is_none());
    assert!(service.latest().0.estop.is_some());
    service.send(Request::Reopen(RigChoice::default()));
    wait_for(&service, "the rig again", |s| s.rig.is_some());
    holds_still_and_latched(&service, 0.3);
}

/// An untrained `lite` image policy reading `cameras`.
pub(crate) fn untrained_policy(cameras: &[&str]) -> DiffusionPolicy {
    use policy::{MinMaxNormalizer, Normalizers};
    let config = PolicyConfig::preset("lite")
        .unwrap()
        .with_cameras(cameras.iter().map(|c| c.to_string()).collect());
    let rows: Vec<Vec<f64>> = vec![vec![-0.5; 10], vec![0.5; 10]];
    let fit = || MinMaxNormalizer::fit(rows.iter().map(|r| r.as_slice())).unwrap();
    let normalizers = Normalizers {
        state: fit(),
        action: fit(),
        images: Vec::new(),
    };
    DiffusionPolicy::new(config, normalizers, policy::tch::Device::Cpu).unwrap()
}

/// That policy, running, named `checkpoint`.
fn untrained_runner(cameras: &[&str], checkpoint: &str) -> Box<LivePolicy> {
    Box::new(LivePolicy::start(
        untrained_policy(cameras),
        checkpoint.into(),
    ))
}

#[test]
fn an_estop_ends_a_rollout_and_stays_latched_after_it() {
    let dir = tempfile::tempdir().unwrap();
    let service = start();
    service.send(Request::StartRollout {
        policy: untrained_runner(&["birdseye", "right_wrist"], "untrained"),
        plan: plan(dir.path(), EpisodeSource::Rollout),
    });
    wait_for(&service, "the policy in control", |s| {
        s.in_control == ControlSource::Policy
    });
    service.send(Request::EStop("test".into()));
    let stopped = wait_for(&service, "the rollout's end", |s| {
        s.rollout.is_none() && s.last_episode.is_some()
    });
    assert!(stopped.estop.is_some());
    assert_eq!(stopped.mode, ControlMode::Hold);
    assert!(stopped.last_episode.as_ref().unwrap().kept);
    // A stop pressed afterwards changes nothing, and a key held does not move the arm.
    service.send(Request::StopRollout);
    service.send(Request::SetMode(ControlMode::Keyboard));
    key(&service, Key::Char('d'), true);
    holds_still_and_latched(&service, 0.4);
}

#[test]
fn after_the_clear_the_scripted_expert_does_not_resume_by_itself() {
    let service = start();
    service.send(Request::SetMode(ControlMode::ScriptedExpert));
    let driven = wait_for(&service, "the expert", |s| {
        s.mode == ControlMode::ScriptedExpert
    });
    assert!(
        driven.can_demonstrate,
        "the simulated rig carries its expert"
    );
    assert!(moves_within(&service, 5.0), "the expert moves the arms");
    service.send(Request::EStop("test".into()));
    wait_for(&service, "the e-stop", |s| {
        s.estop.is_some() && s.mode == ControlMode::Hold
    });
    service.send(Request::ClearEStop);
    wait_for(&service, "the clear", |s| s.estop.is_none());
    assert!(
        !moves_within(&service, 0.5),
        "the arm moved after the clear"
    );
}

#[test]
fn a_policy_for_other_cameras_is_refused_with_the_camera_named() {
    let dir = tempfile::tempdir().unwrap();
    let service = start();
    service.send(Request::StartRollout {
        policy: untrained_runner(&["birdseye", "ceiling"], "ceiling-policy"),
        plan: plan(dir.path(), EpisodeSource::Rollout),
    });
    let refused = wait_for(&service, "the refusal", |s| s.error.is_some());
    let error = refused.error.as_deref().unwrap();
    assert!(
        error.contains("ceiling-policy") && error.contains("`ceiling`"),
        "{error}"
    );
    assert!(refused.rollout.is_none() && refused.recording.is_none());
}

#[test]
fn a_rollout_in_the_window_acts_as_crease_eval_does_from_the_same_checkpoint_and_noise() {
    use policy::executor::{SamplerNoise, SteppedExecutor};
    use std::collections::BTreeMap;
    const NOISE_SEED: u64 = 7;
    // The first chunk's eight actions (0 to 700 ms): the runner below refills only when its
    // queue is empty, as the stepped executor does.
    const FIRST_CHUNK_NS: u64 = 800_000_000;
    let dir = tempfile::tempdir().unwrap();
    super::super::tests::untrained_checkpoint(dir.path(), &dir.path().join("dataset"));
    let best = dir.path().join("best");

    // crease eval's first run: the stepped executor on trousers/pref_1, seed 0.
    let (policy, task, image_size) =
        workflows::evaluate::load_for_sim(&best, None, "trousers", "pref_1", Precision::F32)
            .unwrap();
    let executor = SteppedExecutor::new(policy).with_noise(SamplerNoise::seeded(NOISE_SEED));
    let eval_policy = Arc::new(Mutex::new(workflows::stepped_policy::SteppedPolicy::new(
        executor,
    )));
    let mut by_eval = BTreeMap::new();
    workflows::evaluate::rollout(
        &eval_policy,
        &task,
        0,
        image_size,
        &mut |time_ns, action| {
            if time_ns < FIRST_CHUNK_NS {
                by_eval.insert(time_ns, *action);
            }
        },
    )
    .unwrap();

    // The window's rollout: the same rig and seed, the runner behind the window's policy source,
    // in the window's control loop.
    let (mut policy, _) = policy::checkpoint::load(&best, policy::tch::Device::Cpu).unwrap();
    policy.prepare_for_inference(Precision::F32);
    let builder = ObservationBuilder::new(&policy.config);
    let options = policy::runner::RunnerOptions {
        noise: SamplerNoise::seeded(NOISE_SEED),
        refill_at: 0,
    };
    let runner = PolicyRunner::start(policy, options, false);
    let source = Arc::new(Mutex::new(RunnerSource::new(runner, builder)));
    let rig = drivers::open(&RigChoice::default(), None).unwrap();
    // On a stepped clock, waiting for the first chunk after the first tick (as simulated time
    // stands still) makes the comparison independent of how fast this machine infers.
    let config = LoopConfig {
        rate_hz: rig.description().control_rate_hz,
        pacing: Pacing::Stepped,
        wake_on_input: false,
        ..LoopConfig::default()
    };
    let mut control = ControlLoop::new(rig, config);
    control.set_sources(Vec::new(), Some(Box::new(source.clone())));
    let mut by_window = BTreeMap::new();
    control
        .run(|tick, _| {
            let deadline = Instant::now() + Duration::from_secs(30);
            while source.lock().unwrap().runner.stats().chunks == 0 {
                assert!(Instant::now() < deadline, "no chunk from the runner");
                std::thread::sleep(Duration::from_millis(2));
            }
            if let (ControlSource::Policy, Some(action)) = (tick.controller, tick.proposal) {
                by_window.entry(tick.state.time_ns).or_insert(action);
            }
            tick.state.time_ns < FIRST_CHUNK_NS
        })
        .unwrap();

    let both: Vec<u64> = by_window
        .keys()
        .filter(|t| by_eval.contains_key(t))
        .copied()
        .collect();
    assert!(
        both.len() >= 7,
        "too few actions at common times: eval {:?}, window {:?}",
        by_eval.keys().collect::<Vec<_>>(),
        by_window.keys().collect::<Vec<_>>()
    );
    for t in both {
        assert_eq!(
            by_window[&t], by_eval[&t],
            "the actions due at {t} ns differ"
        );
    }
}

#[test]
fn a_panic_of_the_service_e_stops_the_rig_and_its_last_snapshot_says_why() {
    let service = start();
    service.send(Request::SetMode(ControlMode::Keyboard));
    key(&service, Key::Char('d'), true);
    service.send(ServiceRequest::Panic("index out of bounds in a test"));
    let last = wait_for(&service, "the service's last snapshot", |s| {
        s.error
            .as_ref()
            .is_some_and(|e| e.contains("index out of bounds"))
    });
    let error = last.error.as_deref().unwrap();
    assert!(
        error.contains("The rig service stopped") && error.contains("e-stopped"),
        "{error}"
    );
    let reason = last.estop.as_deref().expect("the e-stop latched");
    assert!(reason.contains("the rig service stopped"), "{reason}");
}

#[test]
fn the_estop_reaches_real_arms_while_the_service_is_stuck() {
    let dir = tempfile::tempdir().unwrap();
    let (fakes, text) = lite6::fake::loopback_pair(Duration::from_millis(300)).unwrap();
    let config = dir.path().join("loopback.toml");
    std::fs::write(&config, text).unwrap();
    let task = rig::task::TaskKey::new("trousers", "pref_1");
    let service = RigService::start(RigChoice::Hardware { config, task }, || {}).unwrap();
    let first = wait_for(&service, "the rig's first tick", |s| s.rig.is_some());
    assert!(!first.can_demonstrate, "real arms carry no scripted expert");
    service.send(ServiceRequest::Hang(Duration::from_secs(10)));
    // Stuck: the snapshots stop coming.
    let deadline = Instant::now() + Duration::from_secs(20);
    let stuck = loop {
        let before = service.latest().1;
        std::thread::sleep(Duration::from_millis(300));
        if service.latest().1 == before {
            break before;
        }
        assert!(
            Instant::now() < deadline,
            "the service never stopped publishing"
        );
    };
    service.emergency_stop("test".into());
    let stopped = || {
        ArmSide::BOTH
            .iter()
            .all(|&side| fakes.get(side).arm().state == lite6::protocol::MotionState::Stopped)
    };
    let pulled = Instant::now();
    while !stopped() {
        assert!(
            pulled.elapsed() < Duration::from_secs(8),
            "the controllers never got their stop state"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(
        service.latest().1,
        stuck,
        "the service was still stuck when they stopped"
    );
    drop(service);
    fakes.left.shut_down();
    fakes.right.shut_down();
}
