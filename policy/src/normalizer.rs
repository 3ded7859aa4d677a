//! Per-dimension min-max normalisation to [-1, 1], fitted on the training data and stored in
//! every checkpoint (Chi et al.'s `LinearNormalizer` in `limits` mode).

use serde::{Deserialize, Serialize};

/// Dimensions whose range is below this keep scale 1 and are only centred.
pub const RANGE_EPS: f64 = 1e-4;

/// y = scale * x + offset, per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MinMaxNormalizer {
    pub scale: Vec<f64>,
    pub offset: Vec<f64>,
    /// Dimensions that never varied in the training data. Unnormalising returns their constant:
    /// with scale 1 an untrained output there would be metres of error (e.g. the idle arm of a
    /// single-arm task).
    #[serde(default)]
    pub constant: Vec<bool>,
}

/// Why a normaliser could not be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("no data to fit the normaliser on")]
    NoData,
    #[error("row {row} has {len} values, earlier rows {expected}")]
    Ragged {
        row: usize,
        len: usize,
        expected: usize,
    },
    #[error("row {row} value {index} is not finite ({value})")]
    NotFinite {
        row: usize,
        index: usize,
        value: f64,
    },
}

impl MinMaxNormalizer {
    /// Fits the normaliser on rows of equal length; errors on no rows, ragged rows or
    /// non-finite values.
    pub fn fit<'a>(rows: impl IntoIterator<Item = &'a [f64]>) -> Result<Self, FitError> {
        let mut min: Vec<f64> = Vec::new();
        let mut max: Vec<f64> = Vec::new();
        for (index, row) in rows.into_iter().enumerate() {
            if min.is_empty() {
                min = row.to_vec();
                max = row.to_vec();
            } else if row.len() != min.len() {
                return Err(FitError::Ragged {
                    row: index,
                    len: row.len(),
                    expected: min.len(),
                });
            }
            for (d, &v) in row.iter().enumerate() {
                if !v.is_finite() {
                    return Err(FitError::NotFinite {
                        row: index,
                        index: d,
                        value: v,
                    });
                }
                min[d] = min[d].min(v);
                max[d] = max[d].max(v);
            }
        }
        if min.is_empty() {
            return Err(FitError::NoData);
        }
        let (scale, offset) = min
            .iter()
            .zip(&max)
            .map(|(&lo, &hi)| {
                if hi - lo < RANGE_EPS {
                    (1.0, -lo)
                } else {
                    let scale = 2.0 / (hi - lo);
                    (scale, -1.0 - scale * lo)
                }
            })
            .unzip();
        let constant = min
            .iter()
            .zip(&max)
            .map(|(lo, hi)| hi - lo < RANGE_EPS)
            .collect();
        Ok(MinMaxNormalizer {
            scale,
            offset,
            constant,
        })
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    /// x -> [-1, 1].
    pub fn normalize(&self, x: &[f64]) -> Vec<f64> {
        x.iter()
            .zip(self.scale.iter().zip(&self.offset))
            .map(|(v, (s, o))| v * s + o)
            .collect()
    }

    /// [-1, 1] -> x; constant dimensions give their constant.
    pub fn unnormalize(&self, y: &[f64]) -> Vec<f64> {
        y.iter()
            .enumerate()
            .map(|(d, v)| {
                if self.constant.get(d).copied().unwrap_or(false) {
                    -self.offset[d]
                } else {
                    (v - self.offset[d]) / self.scale[d]
                }
            })
            .collect()
    }
}

/// The normalisers of a policy: one for the state (or low-dimensional observation), one for
/// actions, and how each camera's pixels enter the encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizers {
    pub state: MinMaxNormalizer,
    pub action: MinMaxNormalizer,
    /// One per camera; empty: every camera [`PixelNormalizer::UNIT_RANGE`], as crease trains.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub images: Vec<PixelNormalizer>,
}

/// A per-channel affine map of one camera's pixels, from [0, 1] to the encoder's input:
/// y = scale * x + offset.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PixelNormalizer {
    pub scale: [f64; 3],
    pub offset: [f64; 3],
}

impl PixelNormalizer {
    /// To [-1, 1], as Chi et al. and crease's own policies take images.
    pub const UNIT_RANGE: PixelNormalizer = PixelNormalizer {
        scale: [2.0; 3],
        offset: [-1.0; 3],
    };

    /// (x - mean) / std per channel, as LeRobot's `MEAN_STD` normalises images.
    pub fn mean_std(mean: [f64; 3], std: [f64; 3]) -> PixelNormalizer {
        PixelNormalizer {
            scale: std.map(|s| 1.0 / s),
            offset: [0, 1, 2].map(|c| -mean[c] / std[c]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fitted_range_maps_to_minus_one_one_and_constant_dims_are_centred() {
        let rows = [vec![0.0, 5.0, 2.0], vec![4.0, 5.0, -2.0]];
        let n = MinMaxNormalizer::fit(rows.iter().map(|r| r.as_slice())).unwrap();
        assert_eq!(n.normalize(&[0.0, 5.0, -2.0]), vec![-1.0, 0.0, -1.0]);
        assert_eq!(n.normalize(&[4.0, 6.0, 2.0]), vec![1.0, 1.0, 1.0]);
        let back = n.unnormalize(&n.normalize(&[1.5, 5.0, 0.3]));
        for (b, e) in back.iter().zip([1.5, 5.0, 0.3]) {
            assert!((b - e).abs() < 1e-12);
        }
        // Whatever the model outputs for the constant dimension, it is that constant.
        assert_eq!(n.unnormalize(&[0.0, 0.7, 0.0])[1], 5.0);
    }

    #[test]
    fn bad_rows_are_named() {
        let rows = [vec![0.0, 1.0], vec![2.0]];
        let error = MinMaxNormalizer::fit(rows.iter().map(|r| r.as_slice())).unwrap_err();
        assert_eq!(
            error,
            FitError::Ragged {
                row: 1,
                len: 1,
                expected: 2
            }
        );
        assert!(error.to_string().contains("row 1"), "{error}");
        let rows = [vec![f64::NAN]];
        assert!(matches!(
            MinMaxNormalizer::fit(rows.iter().map(|r| r.as_slice())),
            Err(FitError::NotFinite {
                row: 0,
                index: 0,
                ..
            })
        ));
    }
}
