//! One way from what the rig measured to what the policy commands, for every caller:
//! - [`check_fits`] refuses a policy whose shapes are not the rig's, naming the mismatch;
//! - [`ObservationBuilder`] turns the rig's state, the newest camera frames and (in simulation)
//!   the garment landmarks into the policy's [`ObservationStep`];
//! - [`ActionSchedule`] keeps the observation history, stamps each chunk's actions with their
//!   times (the newest observation's time plus k policy periods, as in Chi et al.'s deployment)
//!   and hands out the action due, holding it for one period;
//! - [`SteppedExecutor`] infers on the caller's thread when no action is due (evaluation, stepped
//!   simulation); [`crate::runner::PolicyRunner`] infers on its own thread (the live rig).
//!
//! Both executors observe, window and schedule through the same types, so the policy that
//! `crease eval` scores is run exactly as the window and `crease rollout` run it.

use std::borrow::Borrow;
use std::collections::VecDeque;

use rig::{ACTION_DIM, CameraFrame, FramePixels, RigCommand, RigDescription, RigState};

use crate::config::{ObservationConfig, PolicyConfig};
use crate::diffusion_policy::{DiffusionPolicy, Image, ObservationStep};

/// Observations kept for windowing: at a 50 Hz loop, over a second, far more than To periods.
const HISTORY_LEN: usize = 64;

/// Why a policy cannot drive a rig.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Mismatch {
    #[error(
        "the policy's actions have {policy} numbers, the rig's commands {rig} (x, y, z, yaw and \
         gripper per arm)"
    )]
    ActionDim { policy: usize, rig: usize },
    #[error(
        "the policy learnt robot {0}'s state and action, not crease's arms: label and train \
         its episodes here, deploy it on that robot"
    )]
    ForeignRobot(String),
    #[error("the policy reads camera `{camera}`, which the rig does not have (it has {available})")]
    MissingCamera { camera: String, available: String },
    #[error("the policy reads a {policy}-number state, the rig gives {rig}")]
    StateDim { policy: usize, rig: usize },
    #[error(
        "the policy reads camera `{camera}` at {policy_width}x{policy_height}, the rig delivers \
         {rig_width}x{rig_height} (set the camera's size in the rig file)"
    )]
    CameraSize {
        camera: String,
        policy_width: usize,
        policy_height: usize,
        rig_width: u32,
        rig_height: u32,
    },
}

/// Whether `config` can drive `rig`: the same action vector, every camera it reads at the size it
/// reads, and its
/// state length (the arm state, plus three numbers per garment landmark for a low-dimensional
/// policy; `landmarks` is how many the rig reports, none on hardware).
pub fn check_fits(
    config: &PolicyConfig,
    rig: &RigDescription,
    landmarks: usize,
) -> Result<(), Mismatch> {
    check_robot(config)?;
    if config.action_dim != ACTION_DIM {
        return Err(Mismatch::ActionDim {
            policy: config.action_dim,
            rig: ACTION_DIM,
        });
    }
    if let Some(camera) = config.cameras().iter().find(|c| rig.camera(c).is_none()) {
        let names: Vec<&str> = rig.cameras.iter().map(|c| c.name.as_str()).collect();
        return Err(Mismatch::MissingCamera {
            camera: camera.clone(),
            available: if names.is_empty() {
                "no cameras".into()
            } else {
                names.join(", ")
            },
        });
    }
    if let ObservationConfig::Images { image_size, .. } = &config.observation {
        let [height, width] = *image_size;
        let wrong = rig.cameras.iter().find(|c| {
            config.cameras().contains(&c.name)
                && (c.width as usize != width || c.height as usize != height)
        });
        if let Some(camera) = wrong {
            return Err(Mismatch::CameraSize {
                camera: camera.name.clone(),
                policy_width: width,
                policy_height: height,
                rig_width: camera.width,
                rig_height: camera.height,
            });
        }
    }
    let rig_state = match config.observation {
        ObservationConfig::Images { .. } => ACTION_DIM,
        ObservationConfig::LowDim { .. } => ACTION_DIM + 3 * landmarks,
    };
    if config.state_dim() != rig_state {
        return Err(Mismatch::StateDim {
            policy: config.state_dim(),
            rig: rig_state,
        });
    }
    Ok(())
}

/// Whether `config` learnt crease's arms, the first thing [`check_fits`] asks: another robot's
/// policy never drives them, whatever its shapes.
pub fn check_robot(config: &PolicyConfig) -> Result<(), Mismatch> {
    match &config.robot {
        Some(robot) => Err(Mismatch::ForeignRobot(robot.clone())),
        None => Ok(()),
    }
}

/// Why no observation could be built this tick.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ObservationError {
    #[error("no frame from camera `{0}` yet")]
    NoFrame(String),
    #[error("camera `{0}` delivered JPEG; the policy reads RGB")]
    NotRgb(String),
}

/// Builds the policy's view of one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationBuilder {
    cameras: Vec<String>,
    reads_landmarks: bool,
}

impl ObservationBuilder {
    /// For a policy of this configuration.
    pub fn new(config: &PolicyConfig) -> Self {
        ObservationBuilder {
            cameras: config.cameras().to_vec(),
            reads_landmarks: matches!(config.observation, ObservationConfig::LowDim { .. }),
        }
    }

    /// The cameras the policy reads, in its order.
    pub fn cameras(&self) -> &[String] {
        &self.cameras
    }

    /// The arm state (followed by the landmarks' positions, for a low-dimensional policy) and
    /// the newest frame of each of the policy's cameras.
    pub fn build(
        &self,
        state: &RigState,
        landmarks: &[(String, [f64; 3])],
        frames: &[impl Borrow<CameraFrame>],
    ) -> Result<ObservationStep, ObservationError> {
        let mut vector = state.to_vector().to_vec();
        if self.reads_landmarks {
            vector.extend(landmarks.iter().flat_map(|(_, p)| *p));
        }
        let images = self
            .cameras
            .iter()
            .map(|name| {
                let frame = frames
                    .iter()
                    .map(Borrow::borrow)
                    .find(|f| &f.camera == name)
                    .ok_or_else(|| ObservationError::NoFrame(name.clone()))?;
                match &frame.pixels {
                    FramePixels::Rgb8(rgb) => Ok(Image {
                        width: frame.width as usize,
                        height: frame.height as usize,
                        rgb: rgb.clone(),
                    }),
                    FramePixels::Jpeg(_) => Err(ObservationError::NotRgb(name.clone())),
                }
            })
            .collect::<Result<_, _>>()?;
        Ok(ObservationStep {
            state: vector,
            images,
        })
    }
}

/// The action being executed.
#[derive(Debug, Clone)]
struct Current {
    time_ns: u64,
    action: Vec<f64>,
    /// Handed out at least once (else it was dropped unexecuted).
    executed: bool,
}

/// Observation history and timestamped actions, on the rig clock.
#[derive(Debug, Clone)]
pub struct ActionSchedule {
    period_ns: u64,
    history: VecDeque<(u64, ObservationStep)>,
    queue: VecDeque<(u64, Vec<f64>)>,
    current: Option<Current>,
    chunks: u64,
    dropped: u64,
}

impl ActionSchedule {
    /// A schedule for a policy running at `rate_hz`.
    pub fn new(rate_hz: f64) -> Self {
        ActionSchedule {
            period_ns: (1e9 / rate_hz).round() as u64,
            history: VecDeque::new(),
            queue: VecDeque::new(),
            current: None,
            chunks: 0,
            dropped: 0,
        }
    }

    /// One policy period, nanoseconds.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Keeps an observation captured at `time_ns`.
    pub fn observe(&mut self, time_ns: u64, observation: ObservationStep) {
        self.history.push_back((time_ns, observation));
        while self.history.len() > HISTORY_LEN {
            self.history.pop_front();
        }
    }

    /// The time of the newest observation.
    pub fn newest_observation_ns(&self) -> Option<u64> {
        self.history.back().map(|(t, _)| *t)
    }

    /// The `n_obs_steps` observations one policy period apart ending at the newest, oldest
    /// first, with the newest one's time. A step older than the history repeats the oldest
    /// observation, as training pads the start of an episode.
    pub fn window(&self, n_obs_steps: usize) -> Option<(u64, Vec<ObservationStep>)> {
        let &(newest, _) = self.history.back()?;
        let steps = (0..n_obs_steps)
            .rev()
            .map(|k| {
                let wanted = newest.saturating_sub(k as u64 * self.period_ns);
                self.history
                    .iter()
                    .rev()
                    .find(|(t, _)| *t <= wanted)
                    .unwrap_or(&self.history[0])
                    .1
                    .clone()
            })
            .collect();
        Some((newest, steps))
    }

    /// Queues a chunk inferred from observations up to `time_ns`: action k is due at `time_ns`
    /// plus k periods. Actions already past at `now_ns` are dropped.
    pub fn accept(&mut self, time_ns: u64, chunk: Vec<Vec<f64>>, now_ns: u64) {
        let period = self.period_ns;
        let before = chunk.len() as u64;
        self.queue = chunk
            .into_iter()
            .enumerate()
            .map(|(k, a)| (time_ns + k as u64 * period, a))
            .filter(|(t, _)| *t + period > now_ns)
            .collect();
        self.dropped += before - self.queue.len() as u64;
        self.chunks += 1;
    }

    /// Drops queued actions whose time has passed at `now_ns`, so they neither run nor delay
    /// the next inference.
    pub fn drop_passed(&mut self, now_ns: u64) {
        let period = self.period_ns;
        let before = self.queue.len();
        self.queue.retain(|(t, _)| *t + period > now_ns);
        self.dropped += (before - self.queue.len()) as u64;
    }

    /// The command to execute at `now_ns`: the newest action due at or before `now_ns` and less
    /// than one period old; `None` when there is none (the loop then holds).
    pub fn action_at(&mut self, now_ns: u64) -> Option<RigCommand> {
        while let Some((time_ns, action)) = self.queue.pop_front_if(|(t, _)| *t <= now_ns) {
            let replaced = self.current.replace(Current {
                time_ns,
                action,
                executed: false,
            });
            if replaced.is_some_and(|c| !c.executed) {
                self.dropped += 1;
            }
        }
        let command = match &mut self.current {
            Some(current) if now_ns - current.time_ns < self.period_ns => {
                current.executed = true;
                Some(to_command(&current.action))
            }
            _ => None,
        };
        if command.is_none() && self.current.take().is_some_and(|c| !c.executed) {
            self.dropped += 1;
        }
        command
    }

    /// Whether [`ActionSchedule::action_at`] has an action for `now_ns`.
    pub fn has_action_at(&self, now_ns: u64) -> bool {
        let due = |t: u64| t <= now_ns && now_ns - t < self.period_ns;
        self.queue
            .iter()
            .rev()
            .find(|(t, _)| *t <= now_ns)
            .map_or_else(
                || self.current.as_ref().is_some_and(|c| due(c.time_ns)),
                |(t, _)| due(*t),
            )
    }

    /// Forgets the queued actions and the one in force (a takeover, a flush).
    pub fn clear_actions(&mut self) {
        self.queue.clear();
        self.current = None;
    }

    /// Forgets the observations too: they no longer describe the rig (after a pause, a new
    /// episode).
    pub fn clear(&mut self) {
        self.clear_actions();
        self.history.clear();
    }

    /// Actions queued for the future.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }

    /// The action in force and the queued ones, each with the rig time it is due.
    pub fn upcoming(&self) -> Vec<(u64, RigCommand)> {
        self.current
            .iter()
            .map(|c| (c.time_ns, to_command(&c.action)))
            .chain(self.queue.iter().map(|(t, a)| (*t, to_command(a))))
            .collect()
    }

    /// Chunks accepted so far.
    pub fn chunks(&self) -> u64 {
        self.chunks
    }

    /// Actions dropped because their time passed before they were executed.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// An action vector as a command. [`check_fits`] refuses policies whose actions are not
/// [`ACTION_DIM`] long; should one slip through, a missing number becomes NaN, which the safety
/// filter drops (the rig holds) instead of this panicking.
pub fn to_command(action: &[f64]) -> RigCommand {
    let vector: [f64; ACTION_DIM] =
        std::array::from_fn(|k| action.get(k).copied().unwrap_or(f64::NAN));
    RigCommand::from_vector(&vector)
}

/// Where each chunk's starting noise comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum SamplerNoise {
    /// Torch's global generator (live use: nothing needs to repeat).
    Global,
    /// A stream of its own from a seed: the same seed gives the same chunks in any executor,
    /// on any thread, whatever else draws from torch's generator (comparisons, tests).
    Seeded(NoiseStream),
}

impl SamplerNoise {
    /// A seeded stream.
    pub fn seeded(seed: u64) -> Self {
        SamplerNoise::Seeded(NoiseStream { state: seed })
    }

    /// The next chunk's actions for `window`.
    pub fn act(
        &mut self,
        policy: &dyn crate::runner::ChunkPolicy,
        window: &[ObservationStep],
    ) -> anyhow::Result<Vec<Vec<f64>>> {
        let config = policy.config();
        let noise = match self {
            SamplerNoise::Global => crate::model::action_noise(config, 1, tch::Device::Cpu),
            SamplerNoise::Seeded(stream) => {
                stream.normal_tensor([1, config.horizon, config.action_dim])
            }
        };
        policy.act_from_noise(window, noise)
    }
}

/// Standard normal numbers from a seed (SplitMix64 and the Box-Muller transform).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NoiseStream {
    state: u64,
}

impl NoiseStream {
    fn next_unit(&mut self) -> f64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        // 53 random bits in (0, 1]: never 0, so the logarithm below is finite.
        ((z >> 11) + 1) as f64 / (1u64 << 53) as f64
    }

    fn normal_tensor(&mut self, shape: [usize; 3]) -> tch::Tensor {
        let n = shape.iter().product::<usize>();
        let values: Vec<f32> = (0..n)
            .map(|_| {
                let (u, v) = (self.next_unit(), self.next_unit());
                ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
            })
            .collect();
        tch::Tensor::from_slice(&values).view(shape.map(|d| d as i64))
    }
}

/// What one [`SteppedExecutor::act`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct ExecutorStep {
    /// The command due now; `None` when there is no observation yet.
    pub command: Option<RigCommand>,
    /// The chunk inferred this call, with the time of its first action, for recording.
    pub new_chunk: Option<(u64, Vec<Vec<f64>>)>,
}

/// The policy run on the caller's thread: when no action is due, it infers a chunk from the
/// newest window before answering, so a stepped simulation waits for each inference instead of
/// running ahead of it.
#[derive(Debug)]
pub struct SteppedExecutor {
    policy: DiffusionPolicy,
    builder: ObservationBuilder,
    schedule: ActionSchedule,
    noise: SamplerNoise,
}

impl SteppedExecutor {
    /// Runs `policy` at its configuration's rate.
    pub fn new(policy: DiffusionPolicy) -> Self {
        SteppedExecutor {
            builder: ObservationBuilder::new(&policy.config),
            schedule: ActionSchedule::new(policy.config.rate_hz),
            policy,
            noise: SamplerNoise::Global,
        }
    }

    /// Draws each chunk's starting noise from `noise`.
    pub fn with_noise(mut self, noise: SamplerNoise) -> Self {
        self.noise = noise;
        self
    }

    /// The policy.
    pub fn policy(&self) -> &DiffusionPolicy {
        &self.policy
    }

    /// How observations for this policy are built.
    pub fn builder(&self) -> &ObservationBuilder {
        &self.builder
    }

    /// Keeps an observation captured at `time_ns`.
    pub fn observe(&mut self, time_ns: u64, observation: ObservationStep) {
        self.schedule.observe(time_ns, observation);
    }

    /// The command due at `now_ns`, inferring a chunk first if none is due.
    pub fn act(&mut self, now_ns: u64) -> anyhow::Result<ExecutorStep> {
        let mut new_chunk = None;
        if !self.schedule.has_action_at(now_ns)
            && let Some((time_ns, window)) = self.schedule.window(self.policy.config.n_obs_steps)
        {
            let chunk = self.noise.act(&self.policy, &window)?;
            self.schedule.accept(time_ns, chunk.clone(), now_ns);
            new_chunk = Some((time_ns, chunk));
        }
        Ok(ExecutorStep {
            command: self.schedule.action_at(now_ns),
            new_chunk,
        })
    }

    /// Drops the pending actions (a takeover): the next call infers afresh.
    pub fn discard_pending(&mut self) {
        self.schedule.clear_actions();
    }

    /// Forgets everything of the previous episode.
    pub fn reset(&mut self) {
        self.schedule.clear();
    }

    /// Chunks inferred so far.
    pub fn inferences(&self) -> u64 {
        self.schedule.chunks()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion_policy::tests::{tiny_config, tiny_policy, tiny_window};
    use rig::{
        ArmDescription, CameraDescription, CameraMount, EePose, MotionLimits, PerArm, WorkspaceBox,
    };

    const PERIOD: u64 = 100_000_000;

    fn step(x: f64) -> ObservationStep {
        ObservationStep {
            state: vec![x],
            images: Vec::new(),
        }
    }

    #[test]
    fn the_window_takes_one_observation_per_period_and_pads_with_the_oldest() {
        let mut schedule = ActionSchedule::new(10.0);
        // A 50 Hz loop: an observation every 20 ms.
        for k in 0..12 {
            schedule.observe(k * 20_000_000, step(k as f64));
        }
        let (newest, window) = schedule.window(3).unwrap();
        assert_eq!(newest, 220_000_000);
        assert_eq!(window, vec![step(1.0), step(6.0), step(11.0)]);
        let mut fresh = ActionSchedule::new(10.0);
        fresh.observe(0, step(7.0));
        assert_eq!(fresh.window(2).unwrap().1, vec![step(7.0), step(7.0)]);
    }

    #[test]
    fn each_action_holds_for_one_period_from_its_time() {
        let mut schedule = ActionSchedule::new(10.0);
        let chunk: Vec<Vec<f64>> = (0..3).map(|k| vec![k as f64; ACTION_DIM]).collect();
        schedule.accept(0, chunk, 0);
        let x = |c: Option<RigCommand>| c.map(|c| c.arms.left.target.position[0]);
        assert_eq!(x(schedule.action_at(0)), Some(0.0));
        assert_eq!(x(schedule.action_at(80_000_000)), Some(0.0), "held");
        assert_eq!(x(schedule.action_at(PERIOD)), Some(1.0));
        assert!(schedule.has_action_at(2 * PERIOD + 99_000_000));
        assert!(!schedule.has_action_at(3 * PERIOD), "the chunk ran out");
        assert_eq!(x(schedule.action_at(3 * PERIOD)), None);
        assert_eq!(schedule.dropped(), 1, "the action due at 200 ms never ran");
    }

    #[test]
    fn a_short_action_vector_becomes_a_command_the_safety_filter_drops() {
        let command = to_command(&[0.1; 4]);
        assert!(!command.arms.right.is_finite());
        assert_eq!(command.arms.left.target, EePose::new(0.1, 0.1, 0.1, 0.1));
    }

    /// A rig with two arms and the named cameras.
    fn rig_with(cameras: &[&str]) -> RigDescription {
        let arm = ArmDescription {
            model: "test".into(),
            base: [0.0; 3],
            workspace: WorkspaceBox {
                min: [-0.5; 3],
                max: [0.5; 3],
            },
            limits: MotionLimits {
                max_speed: 0.5,
                max_acceleration: 2.0,
                max_yaw_rate: 1.0,
                max_gripper_rate: 2.0,
            },
        };
        RigDescription {
            name: "test".into(),
            arms: PerArm {
                left: arm.clone(),
                right: arm,
            },
            cameras: cameras
                .iter()
                .map(|name| CameraDescription {
                    name: name.to_string(),
                    width: 16,
                    height: 16,
                    fps: 10.0,
                    mount: CameraMount::BirdsEye,
                })
                .collect(),
            control_rate_hz: 50.0,
        }
    }

    #[test]
    fn a_policy_that_does_not_fit_the_rig_is_refused_with_the_mismatch() {
        let config = tiny_config();
        assert_eq!(check_fits(&config, &rig_with(&["birdseye"]), 0), Ok(()));
        let aloha = PolicyConfig {
            robot: Some("aloha".into()),
            ..config.clone()
        };
        let error = check_fits(&aloha, &rig_with(&["birdseye"]), 0).unwrap_err();
        assert_eq!(error, Mismatch::ForeignRobot("aloha".into()));
        assert!(error.to_string().contains("not crease's arms"), "{error}");
        let error = check_fits(&config, &rig_with(&[]), 0).unwrap_err();
        assert!(matches!(error, Mismatch::MissingCamera { .. }), "{error}");
        assert!(error.to_string().contains("no cameras"), "{error}");
        let mut small = rig_with(&["birdseye"]);
        small.cameras[0].width = 12;
        let error = check_fits(&config, &small, 0).unwrap_err();
        assert!(
            matches!(
                error,
                Mismatch::CameraSize {
                    rig_width: 12,
                    rig_height: 16,
                    ..
                }
            ),
            "{error}"
        );
        let mut wide = config.clone();
        wide.action_dim = 14;
        assert_eq!(
            check_fits(&wide, &rig_with(&["birdseye"]), 0),
            Err(Mismatch::ActionDim {
                policy: 14,
                rig: ACTION_DIM
            })
        );
        let mut low_dim = config;
        low_dim.observation = ObservationConfig::LowDim {
            obs_dim: ACTION_DIM + 6,
        };
        assert_eq!(check_fits(&low_dim, &rig_with(&[]), 2), Ok(()));
        assert_eq!(
            check_fits(&low_dim, &rig_with(&[]), 3),
            Err(Mismatch::StateDim {
                policy: 16,
                rig: 19
            })
        );
    }

    #[test]
    fn seeded_noise_gives_the_same_chunk_whatever_else_draws_from_torch() {
        let policy = tiny_policy();
        let window = tiny_window(&policy.config);
        let (mut a, mut b) = (SamplerNoise::seeded(3), SamplerNoise::seeded(3));
        let first = a.act(&policy, &window).unwrap();
        let _ = tch::Tensor::randn([64], (tch::Kind::Float, tch::Device::Cpu));
        assert_eq!(b.act(&policy, &window).unwrap(), first);
        assert_ne!(
            a.act(&policy, &window).unwrap(),
            first,
            "the stream moves on"
        );
    }

    #[test]
    fn the_stepped_executor_infers_when_the_chunk_runs_out_and_after_a_discard() {
        tch::manual_seed(0);
        let policy = tiny_policy();
        let executed = policy.config.n_action_steps as u64;
        let window = tiny_window(&policy.config);
        let mut executor = SteppedExecutor::new(policy);
        // A 50 Hz loop over two chunks' worth of periods.
        let ticks = 2 * executed * 5;
        let mut inferred_at = Vec::new();
        for tick in 0..ticks {
            let now = tick * 20_000_000;
            executor.observe(now, window[(tick % 2) as usize].clone());
            let step = executor.act(now).unwrap();
            assert!(step.command.is_some(), "an action at every tick");
            if step.new_chunk.is_some() {
                inferred_at.push(now);
            }
        }
        assert_eq!(inferred_at, vec![0, executed * PERIOD]);
        executor.discard_pending();
        let now = ticks * 20_000_000;
        assert!(executor.act(now).unwrap().new_chunk.is_some());
        assert_eq!(executor.inferences(), 3);
    }
}
