//! Training data in memory: episodes resampled to the policy rate and decoded once into one
//! tensor per modality, so an epoch never re-decodes an image; batches are index gathers.
//!
//! Windows follow Chi et al.: a sample at step i observes steps i-To+1..=i and its action
//! sequence starts at step i-To+1 (so the executed slice pred[To-1..] starts at step i); indices
//! are clamped to the episode, repeating its first and last steps.

use anyhow::{Result, bail};
use rig::EpisodePart;
use tch::{Device, Kind, Tensor};

use crate::config::PolicyConfig;
use crate::diffusion_policy::Image;
use crate::model::ObservationBatch;
use crate::normalizer::{MinMaxNormalizer, Normalizers};
use crate::trainer::TrainBatch;

/// Whether an episode is a winner or a loser for the preference being trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    #[default]
    Win,
    Lose,
}

impl Outcome {
    /// Whether this is [`Outcome::Win`] (serde's test for the default).
    pub fn is_win(&self) -> bool {
        *self == Outcome::Win
    }
}

/// What one training episode is: a recorded episode, or one segment of a rollout: a takeover
/// segment (the operator's part, which is all a winning rollout teaches) or a policy segment
/// (the policy's own part between takeovers, which a losing rollout shows as what not to do).
/// Written `EPISODE`, `EPISODE#takeoverK` or `EPISODE#policyK` in checkpoints' training records.
#[derive(
    Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(into = "String", from = "String")]
pub struct DataId {
    pub episode: String,
    pub part: EpisodePart,
}

/// How a segment's id is marked in a training record.
const TAKEOVER_MARK: &str = "#takeover";
const POLICY_MARK: &str = "#policy";

impl DataId {
    /// A whole episode.
    pub fn episode(id: impl Into<String>) -> Self {
        DataId {
            episode: id.into(),
            part: EpisodePart::Whole,
        }
    }

    /// Takeover segment `k` of a rollout.
    pub fn takeover(id: impl Into<String>, k: usize) -> Self {
        DataId {
            episode: id.into(),
            part: EpisodePart::Takeover(k),
        }
    }

    /// Policy segment `k` of a rollout.
    pub fn policy(id: impl Into<String>, k: usize) -> Self {
        DataId {
            episode: id.into(),
            part: EpisodePart::Policy(k),
        }
    }
}

impl std::fmt::Display for DataId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.part {
            EpisodePart::Whole => f.write_str(&self.episode),
            EpisodePart::Takeover(k) => write!(f, "{}{TAKEOVER_MARK}{k}", self.episode),
            EpisodePart::Policy(k) => write!(f, "{}{POLICY_MARK}{k}", self.episode),
        }
    }
}

impl From<DataId> for String {
    fn from(id: DataId) -> String {
        id.to_string()
    }
}

/// Reads a training record's id; one that merely contains a mark is an episode id.
impl From<String> for DataId {
    fn from(text: String) -> DataId {
        let segment = |mark: &str| {
            let (episode, k) = text.rsplit_once(mark)?;
            Some((episode.to_string(), k.parse::<usize>().ok()?))
        };
        if let Some((episode, k)) = segment(TAKEOVER_MARK) {
            DataId::takeover(episode, k)
        } else if let Some((episode, k)) = segment(POLICY_MARK) {
            DataId::policy(episode, k)
        } else {
            DataId::episode(text)
        }
    }
}

/// One policy step of a recorded episode.
#[derive(Debug, Clone)]
pub struct Step {
    /// Observation context only: never the current step of a sample (e.g. policy-controlled
    /// steps before a takeover).
    pub context: bool,
    /// Robot state, or state plus landmarks for low-dimensional policies.
    pub state: Vec<f64>,
    /// The commanded action.
    pub action: Vec<f64>,
    /// One image per camera, in the policy's camera order.
    pub images: Vec<Image>,
}

/// An episode (or a takeover segment with its context) ready to become training data.
#[derive(Debug, Clone)]
pub struct Episode {
    pub id: DataId,
    pub outcome: Option<Outcome>,
    pub steps: Vec<Step>,
}

/// Decoded, normalised episodes of one role (reference set, winners or losers).
#[derive(Debug)]
pub struct EpisodeSet {
    /// (N, Ds) normalised states of all steps of all episodes.
    state: Tensor,
    /// (N, Da) normalised actions.
    actions: Tensor,
    /// (N, Ncam, 3, H, W) uint8 images, `None` for low-dimensional policies.
    images: Option<Tensor>,
    /// (first step, one past the last step) of each episode in the tensors.
    bounds: Vec<(i64, i64)>,
    /// Every sample: (episode index, global step index).
    samples: Vec<(usize, i64)>,
    ids: Vec<DataId>,
}

/// Fits the normalisers on every step of the episodes.
pub fn fit_normalizers(episodes: &[&Episode]) -> Result<Normalizers> {
    let steps = || episodes.iter().flat_map(|e| e.steps.iter());
    let state = MinMaxNormalizer::fit(steps().map(|s| s.state.as_slice()))
        .map_err(|e| anyhow::anyhow!("fitting the state normaliser: {e}"))?;
    let action = MinMaxNormalizer::fit(steps().map(|s| s.action.as_slice()))
        .map_err(|e| anyhow::anyhow!("fitting the action normaliser: {e}"))?;
    Ok(Normalizers {
        state,
        action,
        images: Vec::new(),
    })
}

impl EpisodeSet {
    /// Decodes and normalises `episodes` for `config`, checking every step's shapes.
    pub fn new(
        episodes: &[&Episode],
        config: &PolicyConfig,
        normalizers: &Normalizers,
    ) -> Result<Self> {
        let cameras = config.cameras().len();
        let mut state = Vec::new();
        let mut actions = Vec::new();
        let mut pixels: Vec<u8> = Vec::new();
        let mut image_shape = None;
        let mut bounds = Vec::new();
        let mut samples = Vec::new();
        let mut offset = 0i64;
        for (e, episode) in episodes.iter().enumerate() {
            if episode.steps.is_empty() {
                bail!("episode {} has no steps", episode.id);
            }
            for (index, step) in episode.steps.iter().enumerate() {
                let at = || format!("episode {}, step {index}", episode.id);
                if step.state.len() != config.state_dim() || step.action.len() != config.action_dim
                {
                    bail!(
                        "{}: state/action have {}/{} values, the policy reads {}/{}",
                        at(),
                        step.state.len(),
                        step.action.len(),
                        config.state_dim(),
                        config.action_dim
                    );
                }
                if step.images.len() != cameras {
                    bail!(
                        "{}: {} images, the policy reads {cameras} cameras",
                        at(),
                        step.images.len()
                    );
                }
                for image in &step.images {
                    let shape = (image.height, image.width);
                    if *image_shape.get_or_insert(shape) != shape
                        || image.rgb.len() != shape.0 * shape.1 * 3
                    {
                        bail!(
                            "{}: image {}x{} differs from the others",
                            at(),
                            image.width,
                            image.height
                        );
                    }
                    pixels.extend_from_slice(&image.rgb);
                }
                state.extend(
                    normalizers
                        .state
                        .normalize(&step.state)
                        .into_iter()
                        .map(|v| v as f32),
                );
                actions.extend(
                    normalizers
                        .action
                        .normalize(&step.action)
                        .into_iter()
                        .map(|v| v as f32),
                );
                if !step.context {
                    samples.push((e, offset + index as i64));
                }
            }
            bounds.push((offset, offset + episode.steps.len() as i64));
            offset += episode.steps.len() as i64;
        }
        let images = image_shape.map(|(h, w)| {
            Tensor::from_slice(&pixels)
                .view([offset, cameras as i64, h as i64, w as i64, 3])
                .permute([0, 1, 4, 2, 3])
                .contiguous()
        });
        Ok(EpisodeSet {
            state: Tensor::from_slice(&state).view([offset, -1]),
            actions: Tensor::from_slice(&actions).view([offset, -1]),
            images,
            bounds,
            samples,
            ids: episodes.iter().map(|e| e.id.clone()).collect(),
        })
    }

    /// Number of samples (non-context steps).
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether there is no sample.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Ids of the episodes in the set.
    pub fn ids(&self) -> &[DataId] {
        &self.ids
    }

    /// The windows of the given samples as a batch (on the CPU).
    /// (B, Ds) normalised states of the samples' current steps.
    pub fn current_states(&self, sample_indices: &[usize]) -> Tensor {
        let steps: Vec<i64> = sample_indices.iter().map(|&i| self.samples[i].1).collect();
        self.state.index_select(0, &Tensor::from_slice(&steps))
    }

    pub fn batch(
        &self,
        sample_indices: &[usize],
        config: &PolicyConfig,
    ) -> (ObservationBatch, Tensor) {
        let (to, h) = (config.n_obs_steps as i64, config.horizon as i64);
        let mut obs_index = Vec::with_capacity(sample_indices.len() * to as usize);
        let mut action_index = Vec::with_capacity(sample_indices.len() * h as usize);
        for &sample in sample_indices {
            let (episode, step) = self.samples[sample];
            let (first, end) = self.bounds[episode];
            let clamp = |i: i64| i.clamp(first, end - 1);
            obs_index.extend((0..to).map(|k| clamp(step - to + 1 + k)));
            action_index.extend((0..h).map(|k| clamp(step - to + 1 + k)));
        }
        let b = sample_indices.len() as i64;
        let obs_index = Tensor::from_slice(&obs_index);
        let action_index = Tensor::from_slice(&action_index);
        let state = self.state.index_select(0, &obs_index).view([b, to, -1]);
        let images = self.images.as_ref().map(|images| {
            let size = images.size();
            images
                .index_select(0, &obs_index)
                .view([b, to, size[1], size[2], size[3], size[4]])
        });
        let actions = self.actions.index_select(0, &action_index).view([b, h, -1]);
        (ObservationBatch { state, images }, actions)
    }
}

/// Draws training batches: plain batches from one set, or balanced winner-then-loser batches.
#[derive(Debug)]
pub struct BatchSampler {
    rng: u64,
}

impl BatchSampler {
    /// A sampler seeded for reproducible batches.
    pub fn new(seed: u64) -> Self {
        BatchSampler {
            rng: seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1,
        }
    }

    fn next_index(&mut self, n: usize) -> usize {
        // xorshift64*: fast, reproducible, good enough to pick samples.
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        (self.rng.wrapping_mul(0x2545_F491_4F6C_DD1D) % n as u64) as usize
    }

    /// `size` random samples of `set`.
    pub fn plain(
        &mut self,
        set: &EpisodeSet,
        size: usize,
        config: &PolicyConfig,
        device: Device,
    ) -> TrainBatch {
        let indices: Vec<usize> = (0..size).map(|_| self.next_index(set.len())).collect();
        let (observations, actions) = set.batch(&indices, config);
        TrainBatch {
            observations: observations.to_device(device),
            actions: actions.to_device(device),
            labels: None,
        }
    }

    /// `size / 2` winners, each paired with the loser whose current state is nearest to its
    /// own among `candidates` random ones, labelled +1 / -1 as [`BatchSampler::preference`]
    /// lays them out: pairs that share their condition, as Diffusion-DPO's share a prompt.
    pub fn nearest_pairs(
        &mut self,
        winners: &EpisodeSet,
        losers: &EpisodeSet,
        size: usize,
        candidates: usize,
        config: &PolicyConfig,
        device: Device,
    ) -> TrainBatch {
        let half = (size / 2).max(1);
        let w: Vec<usize> = (0..half).map(|_| self.next_index(winners.len())).collect();
        let pool: Vec<usize> = (0..candidates.max(1))
            .map(|_| self.next_index(losers.len()))
            .collect();
        let distances = tch::no_grad(|| {
            let (a, b) = (winners.current_states(&w), losers.current_states(&pool));
            (a.unsqueeze(1) - b.unsqueeze(0))
                .square()
                .sum_dim_intlist(2, false, Kind::Float)
        });
        let nearest: Vec<i64> = Vec::try_from(distances.argmin(1, false)).expect("indices");
        let l: Vec<usize> = nearest.iter().map(|&k| pool[k as usize]).collect();
        preference_batch(winners, &w, losers, &l, config, device)
    }

    /// `size / 2` winners then `size / 2` losers, labelled +1 / -1; winner k and loser k form
    /// a pair for DPO and RPO.
    pub fn preference(
        &mut self,
        winners: &EpisodeSet,
        losers: &EpisodeSet,
        size: usize,
        config: &PolicyConfig,
        device: Device,
    ) -> TrainBatch {
        let half = (size / 2).max(1);
        let w: Vec<usize> = (0..half).map(|_| self.next_index(winners.len())).collect();
        let l: Vec<usize> = (0..half).map(|_| self.next_index(losers.len())).collect();
        preference_batch(winners, &w, losers, &l, config, device)
    }
}

/// The given winner samples then the given loser samples, labelled.
pub fn preference_batch(
    winners: &EpisodeSet,
    w: &[usize],
    losers: &EpisodeSet,
    l: &[usize],
    config: &PolicyConfig,
    device: Device,
) -> TrainBatch {
    let (ow, aw) = winners.batch(w, config);
    let (ol, al) = losers.batch(l, config);
    let labels = Tensor::cat(
        &[
            Tensor::ones([w.len() as i64], (Kind::Float, Device::Cpu)),
            -Tensor::ones([l.len() as i64], (Kind::Float, Device::Cpu)),
        ],
        0,
    );
    TrainBatch {
        observations: ObservationBatch::cat(&ow, &ol).to_device(device),
        actions: Tensor::cat(&[aw, al], 0).to_device(device),
        labels: Some(labels.to_device(device)),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::diffusion_policy::tests::tiny_config;

    #[test]
    fn segment_ids_round_trip_through_their_written_form() {
        for id in [
            DataId::takeover("ep-1", 3),
            DataId::policy("ep-1", 0),
            DataId::episode("ep-2"),
        ] {
            assert_eq!(DataId::from(id.to_string()), id);
            let json = serde_json::to_string(&id).unwrap();
            assert_eq!(serde_json::from_str::<DataId>(&json).unwrap(), id);
        }
        assert_eq!(DataId::takeover("ep-1", 3).to_string(), "ep-1#takeover3");
        assert_eq!(DataId::policy("ep-1", 2).to_string(), "ep-1#policy2");
        // An id that merely contains the mark is an episode id, not a segment.
        assert_eq!(
            DataId::from("ep#takeoverX".to_string()),
            DataId::episode("ep#takeoverX")
        );
        assert_eq!(
            DataId::from("ep#policy".to_string()),
            DataId::episode("ep#policy")
        );
    }

    /// An episode whose step k has state and action k/10 in every dimension and image bytes k.
    pub(crate) fn counting_episode(
        id: &str,
        steps: usize,
        context: usize,
        config: &PolicyConfig,
    ) -> Episode {
        Episode {
            id: DataId::episode(id),
            outcome: None,
            steps: (0..steps)
                .map(|k| Step {
                    context: k < context,
                    state: vec![k as f64 / 10.0; config.state_dim()],
                    action: vec![k as f64 / 10.0; config.action_dim],
                    images: config
                        .cameras()
                        .iter()
                        .map(|_| Image {
                            width: 16,
                            height: 16,
                            rgb: vec![k as u8; 16 * 16 * 3],
                        })
                        .collect(),
                })
                .collect(),
        }
    }

    #[test]
    fn windows_observe_the_past_and_actions_start_at_the_first_observation() {
        let config = tiny_config();
        let episode = counting_episode("a", 5, 1, &config);
        let normalizers = fit_normalizers(&[&episode]).unwrap();
        let set = EpisodeSet::new(&[&episode], &config, &normalizers).unwrap();
        assert_eq!(set.len(), 4, "the context step starts no sample");
        let (obs, actions) = set.batch(&[0, 3], &config);
        // Sample 0 is step 1: observes steps 0 and 1; actions from step 0, clamped at 4.
        let images: Vec<u8> = Vec::try_from(
            obs.images
                .unwrap()
                .select(5, 0)
                .select(4, 0)
                .select(3, 0)
                .select(2, 0)
                .reshape([-1]),
        )
        .unwrap();
        assert_eq!(images, vec![0, 1, 3, 4]);
        let steps: Vec<f32> = Vec::try_from(actions.select(2, 0).reshape([-1])).unwrap();
        let k = |v: f32| ((v + 1.0) / 2.0 * 4.0).round() as i64;
        let first: Vec<i64> = steps[..8].iter().map(|&v| k(v)).collect();
        assert_eq!(first, vec![0, 1, 2, 3, 4, 4, 4, 4]);
        let second: Vec<i64> = steps[8..].iter().map(|&v| k(v)).collect();
        assert_eq!(second, vec![3, 4, 4, 4, 4, 4, 4, 4]);
    }

    /// A winner and a loser set of one six-step counting episode each.
    fn counting_winner_and_loser(config: &PolicyConfig) -> (EpisodeSet, EpisodeSet) {
        let w = counting_episode("w", 6, 0, config);
        let l = counting_episode("l", 6, 0, config);
        let normalizers = fit_normalizers(&[&w, &l]).unwrap();
        let set = |e: &Episode| EpisodeSet::new(&[e], config, &normalizers).unwrap();
        (set(&w), set(&l))
    }

    #[test]
    fn preference_batches_put_winners_first_with_labels() {
        let config = tiny_config();
        let (winners, losers) = counting_winner_and_loser(&config);
        let batch = BatchSampler::new(1).preference(&winners, &losers, 6, &config, Device::Cpu);
        let labels: Vec<f32> = Vec::try_from(batch.labels.unwrap()).unwrap();
        assert_eq!(labels, vec![1.0, 1.0, 1.0, -1.0, -1.0, -1.0]);
        assert_eq!(batch.actions.size(), vec![6, 8, 10]);
    }

    #[test]
    fn nearest_pairs_put_each_winner_beside_the_loser_in_the_same_state() {
        let config = tiny_config();
        let (winners, losers) = counting_winner_and_loser(&config);
        let mut sampler = BatchSampler::new(3);
        let batch = sampler.nearest_pairs(&winners, &losers, 8, 64, &config, Device::Cpu);
        // Both episodes count the same steps: each pair is one step of both.
        let state = batch.observations.state.select(1, 1);
        let (pair_w, pair_l) = (state.narrow(0, 0, 4), state.narrow(0, 4, 4));
        assert!(f64::try_from((pair_w - pair_l).abs().max()).unwrap() < 1e-6);
    }

    #[test]
    fn mismatched_steps_are_refused_with_their_place() {
        let config = tiny_config();
        let mut episode = counting_episode("bad", 3, 0, &config);
        episode.steps[2].images.clear();
        let normalizers = fit_normalizers(&[&episode]).unwrap();
        let error = EpisodeSet::new(&[&episode], &config, &normalizers)
            .unwrap_err()
            .to_string();
        assert!(error.contains("episode bad, step 2"), "{error}");
    }
}
