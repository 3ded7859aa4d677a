//! `meta/stats.json`: what LeRobot's normalisers read (min, max, mean, std, count and the
//! quantiles q01, q10, q50, q90, q99) for every numeric feature and, per channel, every camera.

use recorder::RgbImage;
use serde_json::{Map, Value, json};

/// Exact statistics of a numeric feature, dimension by dimension.
#[derive(Debug, Clone, Default)]
pub struct FeatureStats {
    /// Per dimension, every frame's value.
    dims: Vec<Vec<f64>>,
}

/// Per-channel statistics of a camera's pixels (scaled to 0..1), from a histogram.
#[derive(Debug, Clone)]
pub struct ImageStats {
    histogram: [[u64; 256]; 3],
    frames: u64,
}

/// LeRobot's quantiles, by the names of its stats keys.
const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// LeRobot samples about this many frames of an episode for image statistics.
pub const IMAGE_FRAMES_PER_EPISODE: usize = 100;

impl FeatureStats {
    /// Adds one frame's values.
    pub fn push(&mut self, row: &[f64]) {
        self.dims.resize_with(row.len(), Vec::new);
        for (dim, &v) in self.dims.iter_mut().zip(row) {
            dim.push(v);
        }
    }

    pub fn to_json(&self) -> Value {
        let mut sorted = self.dims.clone();
        for dim in &mut sorted {
            dim.sort_by(f64::total_cmp);
        }
        let per_dim =
            |f: &dyn Fn(&[f64]) -> f64| json!(sorted.iter().map(|d| f(d)).collect::<Vec<_>>());
        let mut out = Map::new();
        out.insert("min".into(), per_dim(&|d| d[0]));
        out.insert("max".into(), per_dim(&|d| d[d.len() - 1]));
        out.insert("mean".into(), per_dim(&|d| mean(d)));
        out.insert("std".into(), per_dim(&|d| std(d)));
        out.insert("count".into(), json!([sorted.first().map_or(0, Vec::len)]));
        for (name, q) in QUANTILES {
            out.insert(name.into(), per_dim(&|d| quantile(d.len(), q, |i| d[i])));
        }
        Value::Object(out)
    }
}

impl Default for ImageStats {
    fn default() -> Self {
        ImageStats {
            histogram: [[0; 256]; 3],
            frames: 0,
        }
    }
}

impl ImageStats {
    /// Adds an episode's frames, evenly spaced, at most [`IMAGE_FRAMES_PER_EPISODE`].
    pub fn push_episode(&mut self, images: &[RgbImage]) {
        let every = images.len().div_ceil(IMAGE_FRAMES_PER_EPISODE).max(1);
        for image in images.iter().step_by(every) {
            for pixel in image.data.chunks_exact(3) {
                for (channel, &v) in pixel.iter().enumerate() {
                    self.histogram[channel][v as usize] += 1;
                }
            }
            self.frames += 1;
        }
    }

    /// Every statistic as LeRobot shapes an image's: per channel, `[[[r]], [[g]], [[b]]]`.
    pub fn to_json(&self) -> Value {
        let per_channel = |f: &dyn Fn(&[u64; 256]) -> f64| {
            json!(self.histogram.iter().map(|h| [[f(h)]]).collect::<Vec<_>>())
        };
        let total = |h: &[u64; 256]| h.iter().sum::<u64>();
        let value_at = |h: &[u64; 256], rank: usize| {
            let mut seen = 0;
            (0..256)
                .find(|&v| {
                    seen += h[v];
                    seen as usize > rank
                })
                .unwrap_or(255) as f64
                / 255.0
        };
        let moment = |h: &[u64; 256], power: i32, about: f64| {
            let sum: f64 = (0..256)
                .map(|v| h[v] as f64 * (v as f64 / 255.0 - about).powi(power))
                .sum();
            sum / total(h).max(1) as f64
        };
        let mut out = Map::new();
        out.insert("min".into(), per_channel(&|h| value_at(h, 0)));
        out.insert(
            "max".into(),
            per_channel(&|h| value_at(h, total(h) as usize - 1)),
        );
        out.insert("mean".into(), per_channel(&|h| moment(h, 1, 0.0)));
        out.insert(
            "std".into(),
            per_channel(&|h| moment(h, 2, moment(h, 1, 0.0)).sqrt()),
        );
        out.insert("count".into(), json!([self.frames]));
        for (name, q) in QUANTILES {
            out.insert(
                name.into(),
                per_channel(&|h| quantile(total(h) as usize, q, |i| value_at(h, i))),
            );
        }
        Value::Object(out)
    }
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// The population standard deviation (numpy's default, which LeRobot uses).
fn std(values: &[f64]) -> f64 {
    let m = mean(values);
    (values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / values.len() as f64).sqrt()
}

/// The `q` quantile of `n` sorted values, interpolated linearly between ranks (numpy's default).
fn quantile(n: usize, q: f64, sorted: impl Fn(usize) -> f64) -> f64 {
    let at = q * (n - 1) as f64;
    let (low, high) = (at.floor() as usize, at.ceil() as usize);
    sorted(low) + (sorted(high) - sorted(low)) * (at - low as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn feature_statistics_match_numpy() {
        let mut stats = FeatureStats::default();
        for v in [1.0, 2.0, 3.0, 4.0, 10.0] {
            stats.push(&[v, -v]);
        }
        let json = stats.to_json();
        assert_eq!(json["min"], json!([1.0, -10.0]));
        assert_eq!(json["max"], json!([10.0, -1.0]));
        assert_eq!(json["mean"], json!([4.0, -4.0]));
        // numpy: np.std([1, 2, 3, 4, 10]) = 3.1622776601683795, np.quantile(.., 0.1) = 1.4
        let std = json["std"][0].as_f64().unwrap();
        assert!((std - 10f64.sqrt()).abs() < 1e-12, "{std}");
        assert!((json["q10"][0].as_f64().unwrap() - 1.4).abs() < 1e-12);
        assert_eq!(json["q50"], json!([3.0, -3.0]));
        assert_eq!(json["count"], json!([5]));
    }

    #[test]
    fn image_statistics_are_per_channel_in_unit_range() {
        let image = |r: u8, g: u8, b: u8| RgbImage {
            width: 2,
            height: 1,
            data: vec![r, g, b, r, g, b],
        };
        let mut stats = ImageStats::default();
        stats.push_episode(&[image(0, 255, 51), image(255, 255, 51)]);
        let json = stats.to_json();
        assert_eq!(json["mean"], json!([[[0.5]], [[1.0]], [[0.2]]]));
        assert_eq!(json["min"], json!([[[0.0]], [[1.0]], [[0.2]]]));
        assert_eq!(json["max"], json!([[[1.0]], [[1.0]], [[0.2]]]));
        assert_eq!(json["std"][0], json!([[0.5]]));
        assert_eq!(json["count"], json!([2]));
    }

    #[test]
    fn long_episodes_are_sampled_for_image_statistics() {
        let frame = RgbImage {
            width: 2,
            height: 2,
            data: vec![7; 12],
        };
        let mut stats = ImageStats::default();
        stats.push_episode(&vec![frame; 1000]);
        assert_eq!(stats.frames, IMAGE_FRAMES_PER_EPISODE as u64);
    }
}
