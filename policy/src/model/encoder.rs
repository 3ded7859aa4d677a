//! Observation encoders. Per camera: a trunk (GroupNorm ResNet18, or a small CNN for the `lite`
//! preset), spatial softmax over 32 keypoints, Linear(64, 64) and ReLU, with LeRobot's module
//! names (`backbone.*`, `pool.nets`, `out`). The step feature is the robot state followed by the
//! camera features; the global condition flattens it over the To observation steps.

use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use super::layers::{Conv2d, FrozenBatchNorm, GroupNorm, Linear, torch_default_init};
use crate::config::{EncoderConfig, ObservationConfig};
use crate::normalizer::PixelNormalizer;

/// Encodes an observation window into the U-Net's global condition.
#[derive(Debug)]
pub struct ObservationEncoder {
    cameras: Vec<RgbEncoder>,
    crop_size: [i64; 2],
    /// Per camera and channel (1, 1, N, 3, 1, 1), the scale and offset from byte pixels to
    /// the trunk's input; `None`: [`PixelNormalizer::UNIT_RANGE`] for every camera.
    pixels: Option<(Tensor, Tensor)>,
}

/// A batch of observation windows, already normalised where the policy normalises.
#[derive(Debug)]
pub struct ObservationBatch {
    /// (B, To, Ds) float state, min-max normalised.
    pub state: Tensor,
    /// (B, To, Ncam, 3, H, W) uint8 images, or `None` for low-dimensional policies.
    pub images: Option<Tensor>,
}

impl ObservationBatch {
    /// The batch moved to `device`.
    pub fn to_device(&self, device: Device) -> ObservationBatch {
        ObservationBatch {
            state: self.state.to_device(device),
            images: self.images.as_ref().map(|i| i.to_device(device)),
        }
    }

    /// Number of windows in the batch.
    pub fn batch_size(&self) -> i64 {
        self.state.size()[0]
    }

    /// Rows `start..start + len` of the batch.
    pub fn narrow(&self, start: i64, len: i64) -> ObservationBatch {
        ObservationBatch {
            state: self.state.narrow(0, start, len),
            images: self.images.as_ref().map(|i| i.narrow(0, start, len)),
        }
    }

    /// Two batches one after the other.
    pub fn cat(a: &ObservationBatch, b: &ObservationBatch) -> ObservationBatch {
        ObservationBatch {
            state: Tensor::cat(&[&a.state, &b.state], 0),
            images: match (&a.images, &b.images) {
                (Some(x), Some(y)) => Some(Tensor::cat(&[x, y], 0)),
                _ => None,
            },
        }
    }
}

impl ObservationEncoder {
    /// One encoder per camera under `path` (`obs_encoder.<camera index>.*`); none for
    /// low-dimensional observations.
    pub fn new(path: nn::Path, config: &ObservationConfig) -> Self {
        match config {
            ObservationConfig::Images {
                cameras,
                crop_size,
                encoder,
                ..
            } => ObservationEncoder {
                cameras: (0..cameras.len())
                    .map(|i| RgbEncoder::new(&path / i, encoder, *crop_size))
                    .collect(),
                crop_size: crop_size.map(|c| c as i64),
                pixels: None,
            },
            ObservationConfig::LowDim { .. } => ObservationEncoder {
                cameras: Vec::new(),
                crop_size: [0, 0],
                pixels: None,
            },
        }
    }

    /// How each camera's pixels enter its trunk (one per camera; empty: all to [-1, 1]).
    pub fn normalize_pixels(&mut self, per_camera: &[PixelNormalizer]) {
        if per_camera.is_empty() {
            self.pixels = None;
            return;
        }
        let table = |values: Vec<f64>| {
            let values: Vec<f32> = values.into_iter().map(|v| v as f32).collect();
            Tensor::from_slice(&values).view([1, 1, per_camera.len() as i64, 3, 1, 1])
        };
        // The batch holds bytes; the normalisers map [0, 1].
        let scale = per_camera.iter().flat_map(|p| p.scale.map(|s| s / 255.0));
        let offset = per_camera.iter().flat_map(|p| p.offset);
        self.pixels = Some((table(scale.collect()), table(offset.collect())));
    }

    /// The pixel normalisation of `other`, which has the same cameras.
    pub fn copy_pixels_of(&mut self, other: &ObservationEncoder) {
        self.pixels = (other.pixels.as_ref()).map(|(s, o)| (s.copy(), o.copy()));
    }

    /// Crops (randomly when `train` is set, centrally otherwise) and normalises the images
    /// (to [-1, 1] unless [`ObservationEncoder::normalize_pixels`] said otherwise), once, so
    /// that a policy and its frozen reference can encode the same crops.
    pub fn prepare(&self, batch: &ObservationBatch, train: bool) -> PreparedObservation {
        let images = batch.images.as_ref().map(|images| {
            let size = images.size();
            let (b, to, n, h, w) = (size[0], size[1], size[2], size[4], size[5]);
            let pixels = images.to_kind(Kind::Float);
            let scaled = match &self.pixels {
                None => pixels * (2.0 / 255.0) - 1.0,
                Some((scale, offset)) => {
                    let device = pixels.device();
                    pixels * scale.to_device(device) + offset.to_device(device)
                }
            };
            let flat = scaled.reshape([b * to * n, 3, h, w]);
            let cropped = if train {
                random_crop(&flat, self.crop_size)
            } else {
                center_crop(&flat, self.crop_size)
            };
            cropped.view([b, to, n, 3, self.crop_size[0], self.crop_size[1]])
        });
        PreparedObservation {
            state: batch.state.shallow_clone(),
            images,
        }
    }

    /// Step features (B, To, F): the state, then each camera's features. All To steps of a
    /// camera go through its encoder as one batch.
    pub fn step_features(&self, prepared: &PreparedObservation) -> Tensor {
        let size = prepared.state.size();
        let (b, to) = (size[0], size[1]);
        let mut parts = vec![prepared.state.shallow_clone()];
        if let Some(images) = &prepared.images {
            let size = images.size();
            for (index, encoder) in self.cameras.iter().enumerate() {
                let camera = images
                    .select(2, index as i64)
                    .reshape([b * to, 3, size[4], size[5]]);
                parts.push(encoder.forward(&camera).view([b, to, -1]));
            }
        }
        Tensor::cat(&parts, -1)
    }

    /// The global condition (B, To * F) of prepared observations.
    pub fn encode(&self, prepared: &PreparedObservation) -> Tensor {
        self.step_features(prepared).flatten(1, -1)
    }
}

/// Observations ready for the encoders: normalised state, cropped float images in [-1, 1].
#[derive(Debug)]
pub struct PreparedObservation {
    /// (B, To, Ds).
    pub state: Tensor,
    /// (B, To, Ncam, 3, h, w) cropped images, `None` for low-dimensional observations.
    pub images: Option<Tensor>,
}

impl PreparedObservation {
    /// The observations in number format `kind`, that of the encoder's weights.
    pub fn to_kind(&self, kind: Kind) -> PreparedObservation {
        PreparedObservation {
            state: self.state.to_kind(kind),
            images: self.images.as_ref().map(|i| i.to_kind(kind)),
        }
    }
}

fn center_crop(x: &Tensor, [ch, cw]: [i64; 2]) -> Tensor {
    let size = x.size();
    let (h, w) = (size[2], size[3]);
    x.narrow(2, (h - ch) / 2, ch).narrow(3, (w - cw) / 2, cw)
}

/// An independent random crop for every image of the batch, as two gathers.
fn random_crop(x: &Tensor, [ch, cw]: [i64; 2]) -> Tensor {
    let size = x.size();
    let (n, c, h, w) = (size[0], size[1], size[2], size[3]);
    let options = (Kind::Int64, x.device());
    let top = Tensor::randint(h - ch + 1, [n, 1], options);
    let left = Tensor::randint(w - cw + 1, [n, 1], options);
    let rows = (top + Tensor::arange(ch, options).unsqueeze(0))
        .view([n, 1, ch, 1])
        .expand([n, c, ch, w], false);
    let x = x.gather(2, &rows, false);
    let cols = (left + Tensor::arange(cw, options).unsqueeze(0))
        .view([n, 1, 1, cw])
        .expand([n, c, ch, cw], false);
    x.gather(3, &cols, false)
}

/// One camera's encoder: trunk, spatial softmax, linear projection, ReLU.
#[derive(Debug)]
struct RgbEncoder {
    backbone: Backbone,
    /// `pool.nets`: 1x1 convolution to the keypoint maps.
    keypoints: Conv2d,
    /// (h * w, 2) coordinate grid in [-1, 1], x varying fastest (LeRobot's `pos_grid`).
    pos_grid: Tensor,
    out: Linear,
}

impl RgbEncoder {
    fn new(path: nn::Path, config: &EncoderConfig, crop_size: [usize; 2]) -> Self {
        let backbone = Backbone::new(&path / "backbone", config);
        let num_keypoints = config.num_keypoints() as i64;
        let channels = backbone.out_channels;
        let device = path.device();
        // The feature map's size follows from the crop; a dry run finds it for any trunk.
        let probe = tch::no_grad(|| {
            backbone.forward(&Tensor::zeros(
                [1, 3, crop_size[0] as i64, crop_size[1] as i64],
                (Kind::Float, device),
            ))
        });
        let (fh, fw) = (probe.size()[2], probe.size()[3]);
        let init = torch_default_init(channels);
        let keypoints = Conv2d::new(
            &path / "pool" / "nets",
            [channels, num_keypoints, 1],
            [1, 0],
            init,
            Some(init),
        );
        let options = (Kind::Float, device);
        let xs = Tensor::linspace(-1.0, 1.0, fw, options)
            .unsqueeze(0)
            .expand([fh, fw], false);
        let ys = Tensor::linspace(-1.0, 1.0, fh, options)
            .unsqueeze(1)
            .expand([fh, fw], false);
        let pos_grid = Tensor::stack(&[xs.reshape([-1]), ys.reshape([-1])], 1);
        RgbEncoder {
            backbone,
            keypoints,
            pos_grid,
            out: Linear::new(&path / "out", 2 * num_keypoints, 2 * num_keypoints),
        }
    }

    /// (N, 3, h, w) images in [-1, 1] -> (N, 2K) features.
    fn forward(&self, x: &Tensor) -> Tensor {
        let features = self.keypoints.forward(&self.backbone.forward(x));
        let n = features.size()[0];
        let attention = features.flatten(2, 3).softmax(-1, features.kind());
        let keypoints = attention
            .matmul(&self.pos_grid.to_kind(attention.kind()))
            .view([n, -1]);
        self.out.forward(&keypoints).relu()
    }
}

/// The convolutional trunk: its layers in order, and the channels it ends with.
#[derive(Debug)]
struct Backbone {
    layers: Vec<Layer>,
    out_channels: i64,
}

#[derive(Debug)]
enum Layer {
    Conv(Conv2d),
    Norm(Norm),
    Relu,
    MaxPool,
    Block(Box<BasicBlock>),
}

impl Backbone {
    fn new(path: nn::Path, config: &EncoderConfig) -> Self {
        match config {
            &EncoderConfig::ResNet18 {
                frozen_batch_norm, ..
            } => {
                let norm = NormKind::of(frozen_batch_norm);
                // torchvision's resnet18 children without avgpool and fc:
                // conv1, bn1, relu, maxpool, layer1..layer4.
                let mut layers = vec![
                    Layer::Conv(resnet_conv(&path / 0, 3, 64, 7, 2, 3)),
                    Layer::Norm(norm.layer(&path / 1, 64)),
                    Layer::Relu,
                    Layer::MaxPool,
                ];
                let mut channels = 64;
                for (index, out) in [64, 128, 256, 512].into_iter().enumerate() {
                    let stage = &path / (4 + index);
                    let stride = if index == 0 { 1 } else { 2 };
                    layers.push(Layer::Block(Box::new(BasicBlock::new(
                        &stage / 0,
                        [channels, out, stride],
                        norm,
                    ))));
                    layers.push(Layer::Block(Box::new(BasicBlock::new(
                        &stage / 1,
                        [out, out, 1],
                        norm,
                    ))));
                    channels = out;
                }
                Backbone {
                    layers,
                    out_channels: channels,
                }
            }
            EncoderConfig::SmallCnn { channels, .. } => {
                let mut layers = Vec::new();
                let mut previous = 3;
                for (index, &out) in channels.iter().enumerate() {
                    let out = out as i64;
                    layers.push(Layer::Conv(resnet_conv(
                        &path / (3 * index),
                        previous,
                        out,
                        3,
                        2,
                        1,
                    )));
                    layers.push(Layer::Norm(
                        NormKind::Group.layer(&path / (3 * index + 1), out),
                    ));
                    layers.push(Layer::Relu);
                    previous = out;
                }
                Backbone {
                    layers,
                    out_channels: previous,
                }
            }
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let mut x = x.shallow_clone();
        for layer in &self.layers {
            x = match layer {
                Layer::Conv(conv) => conv.forward(&x),
                Layer::Norm(norm) => norm.forward(&x),
                Layer::Relu => x.relu(),
                Layer::MaxPool => x.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false),
                Layer::Block(block) => block.forward(&x),
            };
        }
        x
    }
}

/// torchvision's `BasicBlock` with GroupNorm (or a loaded trunk's frozen BatchNorm).
#[derive(Debug)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: Norm,
    conv2: Conv2d,
    bn2: Norm,
    downsample: Option<(Conv2d, Norm)>,
}

/// A trunk's normalisation layer.
#[derive(Debug)]
enum Norm {
    Group(GroupNorm),
    FrozenBatch(FrozenBatchNorm),
}

/// Which normalisation a trunk's layers get.
#[derive(Debug, Clone, Copy)]
enum NormKind {
    Group,
    FrozenBatch,
}

impl NormKind {
    fn of(frozen_batch_norm: bool) -> NormKind {
        match frozen_batch_norm {
            true => NormKind::FrozenBatch,
            false => NormKind::Group,
        }
    }

    /// GroupNorm with channels / 16 groups (at least one), as Chi et al. replace BatchNorm.
    fn layer(self, path: nn::Path, channels: i64) -> Norm {
        match self {
            NormKind::Group => Norm::Group(GroupNorm::new(path, (channels / 16).max(1), channels)),
            NormKind::FrozenBatch => Norm::FrozenBatch(FrozenBatchNorm::new(path, channels)),
        }
    }
}

impl Norm {
    fn forward(&self, x: &Tensor) -> Tensor {
        match self {
            Norm::Group(norm) => norm.forward(x),
            Norm::FrozenBatch(norm) => norm.forward(x),
        }
    }
}

impl BasicBlock {
    fn new(path: nn::Path, [input, output, stride]: [i64; 3], norm: NormKind) -> Self {
        let downsample = (stride != 1 || input != output).then(|| {
            let down = &path / "downsample";
            (
                resnet_conv(&down / 0, input, output, 1, stride, 0),
                norm.layer(&down / 1, output),
            )
        });
        BasicBlock {
            conv1: resnet_conv(&path / "conv1", input, output, 3, stride, 1),
            bn1: norm.layer(&path / "bn1", output),
            conv2: resnet_conv(&path / "conv2", output, output, 3, 1, 1),
            bn2: norm.layer(&path / "bn2", output),
            downsample,
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let out = self.bn1.forward(&self.conv1.forward(x)).relu();
        let out = self.bn2.forward(&self.conv2.forward(&out));
        let identity = match &self.downsample {
            Some((conv, norm)) => norm.forward(&conv.forward(x)),
            None => x.shallow_clone(),
        };
        (out + identity).relu()
    }
}

/// A bias-free convolution with torchvision's init (Kaiming normal, fan out, ReLU gain).
fn resnet_conv(path: nn::Path, i: i64, o: i64, k: i64, stride: i64, padding: i64) -> Conv2d {
    let stdev = (2.0 / (o * k * k) as f64).sqrt();
    let init = nn::Init::Randn { mean: 0.0, stdev };
    Conv2d::new(path, [i, o, k], [stride, padding], init, None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PolicyConfig;

    #[test]
    fn resnet_names_and_feature_sizes_follow_lerobot() {
        let vs = nn::VarStore::new(Device::Cpu);
        let config = PolicyConfig::preset("paper").unwrap();
        let encoder = ObservationEncoder::new(vs.root() / "obs_encoder", &config.observation);
        let names = vs.variables();
        for name in [
            "obs_encoder.0.backbone.0.weight",
            "obs_encoder.0.backbone.1.weight",
            "obs_encoder.2.backbone.4.0.conv1.weight",
            "obs_encoder.1.backbone.5.0.downsample.0.weight",
            "obs_encoder.1.backbone.7.1.bn2.bias",
            "obs_encoder.0.pool.nets.weight",
            "obs_encoder.0.out.weight",
        ] {
            assert!(names.contains_key(name), "missing {name}");
        }
        let per_camera: i64 = names
            .iter()
            .filter(|(n, _)| n.starts_with("obs_encoder.0."))
            .map(|(_, t)| t.numel() as i64)
            .sum();
        // ResNet18 without fc (11.18 M) plus the keypoint conv and projection.
        assert!(
            (11_100_000..11_300_000).contains(&per_camera),
            "{per_camera}"
        );
        let batch = ObservationBatch {
            state: Tensor::zeros([1, 2, 10], (Kind::Float, Device::Cpu)),
            images: Some(Tensor::zeros(
                [1, 2, 3, 3, 96, 96],
                (Kind::Uint8, Device::Cpu),
            )),
        };
        let cond = tch::no_grad(|| encoder.encode(&encoder.prepare(&batch, false)));
        assert_eq!(cond.size(), vec![1, config.global_cond_dim() as i64]);
    }

    #[test]
    fn random_crops_differ_per_image_and_stay_inside() {
        tch::manual_seed(1);
        // Pixel value = its row index * 100 + column index, so a crop reveals its offset.
        let grid = (Tensor::arange(10, (Kind::Float, Device::Cpu)).view([10, 1]) * 100.0
            + Tensor::arange(10, (Kind::Float, Device::Cpu)).view([1, 10]))
        .view([1, 1, 10, 10])
        .expand([16, 2, 10, 10], false)
        .contiguous();
        let crops = random_crop(&grid, [4, 6]);
        assert_eq!(crops.size(), vec![16, 2, 4, 6]);
        let corners: Vec<f32> =
            Vec::try_from(crops.select(1, 1).select(1, 0).select(1, 0)).unwrap();
        for &corner in &corners {
            let (row, col) = ((corner / 100.0) as i64, (corner % 100.0) as i64);
            assert!(row <= 6 && col <= 4, "offset {row},{col}");
        }
        assert!(
            corners.iter().any(|&c| c != corners[0]),
            "all crops identical"
        );
        let centre = center_crop(&grid, [4, 6]);
        assert_eq!(
            f64::try_from(centre.get(0).get(0).get(0).get(0)).unwrap(),
            302.0
        );
    }

    #[test]
    fn spatial_softmax_finds_a_single_bright_spot() {
        let vs = nn::VarStore::new(Device::Cpu);
        let config = EncoderConfig::SmallCnn {
            channels: vec![8],
            num_keypoints: 1,
        };
        let encoder = RgbEncoder::new(vs.root(), &config, [8, 8]);
        // A map peaked at the bottom-right corner attends to (1, 1).
        let map = Tensor::full([1, 1, 4, 4], -50.0, (Kind::Float, Device::Cpu));
        let _ = map.get(0).get(0).get(3).get(3).fill_(50.0);
        let attention = map.flatten(2, 3).softmax(-1, Kind::Float);
        let xy: Vec<f32> = Vec::try_from(attention.matmul(&encoder.pos_grid).view([-1])).unwrap();
        assert!(
            (xy[0] - 1.0).abs() < 1e-4 && (xy[1] - 1.0).abs() < 1e-4,
            "{xy:?}"
        );
    }
}
