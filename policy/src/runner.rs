//! The live runner: a thread that turns the latest observations into timestamped action chunks
//! at the policy rate, for the control loop to execute through [`ActionSource`].
//!
//! Following Chi et al.'s deployment: the executed slice of a chunk is timestamped from the
//! time of its newest observation plus k / rate; actions whose time has passed are dropped. The
//! runner can be paused, flushed (on takeover) and resumed, and swaps in a new checkpoint
//! between two inferences without stopping.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use anyhow::{Result, bail};
use rig::RigCommand;

use crate::PolicyConfig;
use crate::diffusion_policy::{DiffusionPolicy, ObservationStep};
use crate::executor::{ActionSchedule, SamplerNoise};

/// What the runner asks for chunks: a policy here ([`DiffusionPolicy`]) or on another machine
/// ([`crate::remote::RemotePolicy`]).
pub trait ChunkPolicy: Send {
    /// What the policy reads and acts.
    fn config(&self) -> &PolicyConfig;
    /// The `n_action_steps` unnormalised actions for `window`, from starting noise (1, H, Da).
    fn act_from_noise(
        &self,
        window: &[ObservationStep],
        noise: tch::Tensor,
    ) -> Result<Vec<Vec<f64>>>;
}

impl ChunkPolicy for DiffusionPolicy {
    fn config(&self) -> &PolicyConfig {
        &self.config
    }

    fn act_from_noise(
        &self,
        window: &[ObservationStep],
        noise: tch::Tensor,
    ) -> Result<Vec<Vec<f64>>> {
        DiffusionPolicy::act_from_noise(self, window, noise)
    }
}

/// What the control loop needs from an autonomous command source. The teleop crate drives it;
/// `policy` knows nothing of teleop.
pub trait ActionSource: Send {
    /// Hands over the newest observation, stamped with its capture time on the rig clock.
    fn observe(&mut self, time_ns: u64, observation: ObservationStep);
    /// The command to execute at `now_ns`: the latest action scheduled at or before `now_ns`
    /// and less than one policy period old. `None` when there is none (still thinking, paused,
    /// flushed); the control loop then holds.
    fn action_at(&mut self, now_ns: u64) -> Option<RigCommand>;
    /// Stops producing actions and forgets the queued ones (e.g. the operator took over).
    fn pause(&mut self);
    /// Produces actions again from the next observations.
    fn resume(&mut self);
    /// Forgets queued actions and any chunk being computed, without pausing.
    fn flush(&mut self);
}

/// Settings of the runner.
#[derive(Debug, Clone)]
pub struct RunnerOptions {
    /// Start the next inference when this few actions remain queued.
    pub refill_at: usize,
    /// Where each chunk's starting noise comes from.
    pub noise: SamplerNoise,
}

impl Default for RunnerOptions {
    fn default() -> Self {
        RunnerOptions {
            refill_at: 2,
            noise: SamplerNoise::Global,
        }
    }
}

/// Counters for the GUI and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunnerStats {
    /// Chunks computed and queued.
    pub chunks: u64,
    /// Actions dropped because their time had passed.
    pub dropped: u64,
    /// Checkpoints swapped in.
    pub swaps: u64,
}

/// The runner thread and its shared state; implements [`ActionSource`].
pub struct PolicyRunner {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    shape: (Vec<String>, usize),
    /// The rate the schedule runs at: a swapped-in policy must act at it too.
    rate_hz: f64,
}

struct Shared {
    state: Mutex<State>,
    wake: Condvar,
}

struct State {
    schedule: ActionSchedule,
    paused: bool,
    /// Bumped by flush and pause so a chunk computed before them is discarded.
    generation: u64,
    latest_now: u64,
    pending: Option<Box<dyn ChunkPolicy>>,
    swaps: u64,
    stop: bool,
    error: Option<String>,
}

impl PolicyRunner {
    /// Starts the runner thread with `policy`. It starts paused only if `paused` is set.
    pub fn start(policy: impl ChunkPolicy + 'static, options: RunnerOptions, paused: bool) -> Self {
        let policy: Box<dyn ChunkPolicy> = Box::new(policy);
        let config = policy.config();
        let shape = (config.cameras().to_vec(), config.state_dim());
        let rate_hz = config.rate_hz;
        let shared = Arc::new(Shared {
            state: Mutex::new(State {
                schedule: ActionSchedule::new(rate_hz),
                paused,
                generation: 0,
                latest_now: 0,
                pending: None,
                swaps: 0,
                stop: false,
                error: None,
            }),
            wake: Condvar::new(),
        });
        let thread_shared = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("policy-runner".into())
            .spawn(move || run(thread_shared, policy, options))
            .expect("spawning the policy runner thread");
        PolicyRunner {
            shared,
            thread: Some(thread),
            shape,
            rate_hz,
        }
    }

    /// Replaces the policy before the next inference; queued actions of the old one stay until
    /// the new one's first chunk replaces them. The new policy must read the same cameras and
    /// state, at the same rate.
    pub fn swap(&self, policy: impl ChunkPolicy + 'static) -> Result<()> {
        let config = policy.config();
        if config.rate_hz != self.rate_hz {
            bail!(
                "the new checkpoint acts at {} Hz, the running one at {} Hz; stop the rollout and \
                 start one with the new checkpoint",
                config.rate_hz,
                self.rate_hz
            );
        }
        let shape = (config.cameras().to_vec(), config.state_dim());
        if shape != self.shape {
            bail!(
                "the new checkpoint reads cameras {:?} and a {}-D state; the running one {:?} and {}",
                shape.0,
                shape.1,
                self.shape.0,
                self.shape.1
            );
        }
        self.lock().pending = Some(Box::new(policy));
        self.shared.wake.notify_all();
        Ok(())
    }

    /// Counters so far.
    pub fn stats(&self) -> RunnerStats {
        let state = self.lock();
        RunnerStats {
            chunks: state.schedule.chunks(),
            dropped: state.schedule.dropped(),
            swaps: state.swaps,
        }
    }

    /// The error that stopped inference, if any (e.g. an observation of the wrong shape).
    pub fn error(&self) -> Option<String> {
        self.lock().error.clone()
    }

    /// Number of actions queued for the future.
    pub fn queued(&self) -> usize {
        self.lock().schedule.queued()
    }

    /// What the policy will do next: the action in force and the queued ones, each with the
    /// rig time it is scheduled for (for drawing the predicted chunk and recording it).
    pub fn upcoming(&self) -> Vec<(u64, RigCommand)> {
        self.lock().schedule.upcoming()
    }

    /// One policy period, nanoseconds.
    pub fn period_ns(&self) -> u64 {
        self.lock().schedule.period_ns()
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl ActionSource for PolicyRunner {
    fn observe(&mut self, time_ns: u64, observation: ObservationStep) {
        let mut state = self.lock();
        state.schedule.observe(time_ns, observation);
        state.latest_now = state.latest_now.max(time_ns);
        drop(state);
        self.shared.wake.notify_all();
    }

    fn action_at(&mut self, now_ns: u64) -> Option<RigCommand> {
        let mut state = self.lock();
        state.latest_now = state.latest_now.max(now_ns);
        let action = state.schedule.action_at(now_ns);
        drop(state);
        self.shared.wake.notify_all();
        action
    }

    fn pause(&mut self) {
        let mut state = self.lock();
        state.paused = true;
        clear(&mut state);
    }

    fn resume(&mut self) {
        let mut state = self.lock();
        state.paused = false;
        // Observations from before the pause do not describe the rig now.
        state.schedule.clear();
        drop(state);
        self.shared.wake.notify_all();
    }

    fn flush(&mut self) {
        clear(&mut self.lock());
        self.shared.wake.notify_all();
    }
}

impl Drop for PolicyRunner {
    fn drop(&mut self) {
        self.lock().stop = true;
        self.shared.wake.notify_all();
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn clear(state: &mut State) {
    state.schedule.clear_actions();
    state.generation += 1;
}

fn run(shared: Arc<Shared>, mut policy: Box<dyn ChunkPolicy>, options: RunnerOptions) {
    let mut noise = options.noise.clone();
    let mut state = shared.state.lock().unwrap_or_else(|e| e.into_inner());
    loop {
        if state.stop {
            return;
        }
        if let Some(next) = state.pending.take() {
            policy = next;
            state.swaps += 1;
        }
        let now = state.latest_now;
        state.schedule.drop_passed(now);
        let wanted =
            !state.paused && state.error.is_none() && state.schedule.queued() <= options.refill_at;
        let observed = if wanted {
            state.schedule.window(policy.config().n_obs_steps)
        } else {
            None
        };
        let Some((time_ns, steps)) = observed else {
            state = shared.wake.wait(state).unwrap_or_else(|e| e.into_inner());
            continue;
        };
        let generation = state.generation;
        drop(state);
        let result = tch::no_grad(|| noise.act(policy.as_ref(), &steps));
        state = shared.state.lock().unwrap_or_else(|e| e.into_inner());
        match result {
            Err(error) => state.error = Some(format!("{error:#}")),
            Ok(actions) if generation == state.generation && !state.paused => {
                let now = state.latest_now;
                state.schedule.accept(time_ns, actions, now);
            }
            // Flushed or paused while thinking: the chunk is stale.
            Ok(_) => {}
        }
        // Wait for the queue to drain or new observations rather than spinning. A stop, swap or
        // flush that arrived while the lock was released for inference has already notified,
        // so it must not be slept through.
        let woken_while_thinking =
            state.stop || state.pending.is_some() || generation != state.generation;
        if !woken_while_thinking
            && (state.schedule.queued() > options.refill_at
                || state.schedule.newest_observation_ns() == Some(time_ns))
        {
            state = shared.wake.wait(state).unwrap_or_else(|e| e.into_inner());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion_policy::tests::{tiny_policy, tiny_window};
    use std::time::{Duration, Instant};

    const PERIOD: u64 = 100_000_000;

    fn wait_for(runner: &PolicyRunner, what: impl Fn(&PolicyRunner) -> bool) {
        let start = Instant::now();
        while !what(runner) {
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "timed out; stats {:?}, error {:?}",
                runner.stats(),
                runner.error()
            );
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn feed(runner: &mut PolicyRunner, t0: u64) {
        let window = tiny_window(&tiny_policy().config);
        runner.observe(t0, window[0].clone());
        runner.observe(t0 + PERIOD, window[1].clone());
    }

    #[test]
    fn chunks_are_timestamped_from_the_newest_observation_and_passed_actions_are_dropped() {
        tch::manual_seed(0);
        let mut runner = PolicyRunner::start(tiny_policy(), RunnerOptions::default(), false);
        feed(&mut runner, 0);
        wait_for(&runner, |r| r.stats().chunks >= 1);
        // The executed slice is queued one period apart (its first action may already have
        // passed if the chunk was inferred from the first observation alone).
        let upcoming: Vec<u64> = runner.upcoming().iter().map(|(t, _)| *t).collect();
        let n = tiny_policy().config.n_action_steps;
        assert!((n - 1..=n).contains(&upcoming.len()), "{upcoming:?}");
        assert!(
            upcoming.windows(2).all(|w| w[1] - w[0] == PERIOD),
            "{upcoming:?}"
        );
        // The first action is due at the newest observation's time.
        assert!(runner.action_at(PERIOD).is_some());
        // Half a period later the same action still holds.
        assert!(runner.action_at(PERIOD + PERIOD / 2).is_some());
        // Jumping far ahead: every queued action has passed; nothing stale is executed.
        assert!(runner.action_at(PERIOD * 50).is_none());
        assert!(runner.stats().dropped > 0);
    }

    #[test]
    fn pause_flush_resume_and_hot_swap() {
        tch::manual_seed(1);
        let mut runner = PolicyRunner::start(tiny_policy(), RunnerOptions::default(), true);
        feed(&mut runner, 0);
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(runner.stats().chunks, 0, "paused runners do not think");
        runner.resume();
        feed(&mut runner, 10 * PERIOD);
        wait_for(&runner, |r| r.stats().chunks >= 1);
        runner.flush();
        assert_eq!(runner.queued(), 0);
        assert!(
            runner.action_at(11 * PERIOD).is_none(),
            "flushed actions are gone"
        );
        runner.swap(tiny_policy()).unwrap();
        let chunks = runner.stats().chunks;
        feed(&mut runner, 20 * PERIOD);
        // A chunk from these observations (not a re-inference from the flushed history).
        wait_for(&runner, |r| {
            r.stats().swaps == 1
                && r.stats().chunks > chunks
                && r.upcoming().last().is_some_and(|(t, _)| *t >= 21 * PERIOD)
        });
        assert!(runner.action_at(21 * PERIOD).is_some());
        runner.pause();
        assert!(runner.action_at(21 * PERIOD).is_none());
    }

    #[test]
    fn a_checkpoint_with_other_inputs_is_not_swapped_in() {
        let runner = PolicyRunner::start(tiny_policy(), RunnerOptions::default(), true);
        let mut other = crate::diffusion_policy::tests::tiny_config();
        other = other.with_cameras(vec!["left_wrist".into()]);
        let normalizers = crate::diffusion_policy::tests::unit_normalizers(&other);
        let policy = DiffusionPolicy::new(other, normalizers, tch::Device::Cpu).unwrap();
        let error = runner.swap(policy).unwrap_err().to_string();
        assert!(error.contains("left_wrist"), "{error}");
    }

    #[test]
    fn a_checkpoint_at_another_rate_is_not_swapped_in() {
        let runner = PolicyRunner::start(tiny_policy(), RunnerOptions::default(), true);
        let mut other = crate::diffusion_policy::tests::tiny_config();
        other.rate_hz *= 2.0;
        let normalizers = crate::diffusion_policy::tests::unit_normalizers(&other);
        let policy = DiffusionPolicy::new(other, normalizers, tch::Device::Cpu).unwrap();
        let error = runner.swap(policy).unwrap_err().to_string();
        assert!(error.contains("Hz"), "{error}");
        assert_eq!(runner.stats().swaps, 0);
    }
}
