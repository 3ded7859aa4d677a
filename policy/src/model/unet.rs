//! The conditional 1-D U-Net denoiser, one-to-one with Chi et al.'s `conditional_unet1d.py`
//! (`cond_predict_scale=True`): module names, shapes and the forward pass match, so PyTorch state
//! dicts of that class load by name (`down_modules.0.0.blocks.0.block.0.weight`, ...).
//!
//! One addition for speed: the FiLM parameters depend only on the step embedding and the global
//! condition, so [`ConditionalUnet1D::condition`] computes them for many timesteps in one batch
//! and the denoising loop only slices them.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::layers::{GroupNorm, Linear, cast_like, torch_default_init};
use crate::config::UnetConfig;

fn conv1d(path: nn::Path, i: i64, o: i64, k: i64, stride: i64, padding: i64) -> Conv1d {
    let init = torch_default_init(i * k);
    Conv1d {
        weight: path.var("weight", &[o, i, k], init),
        bias: path.var("bias", &[o], init),
        stride,
        padding,
        int8: None,
    }
}

/// `nn.Conv1d` computed as one matrix product over unfolded windows. At the U-Net's short
/// sequences (4 to 16 steps) and small batches, libtorch's convolution kernels are several
/// times slower than a GEMM that reads the weights once. The product is taken as
/// `windows (B * L', C * k) x weightᵀ`, the form of `nn.Linear`: with a handful of rows,
/// oneDNN streams the weights about 1.3x faster in bf16 this way than as `weight x windows`.
#[derive(Debug)]
struct Conv1d {
    /// (out, in, kernel), PyTorch's layout.
    weight: Tensor,
    bias: Tensor,
    stride: i64,
    padding: i64,
    /// The weight rounded for [`crate::Precision::Int8`], when inference uses it.
    int8: Option<Int8Weight>,
}

/// Products with at most this many rows use the int8 weight. libtorch's int8 kernel took 0.6
/// to 0.7 of bf16's time at four rows and 0.4 at one, but longer than bf16 from eight rows on
/// (a 1024 x 5120 weight, both threads).
const INT8_MAX_ROWS: i64 = 4;

/// A convolution weight rounded to int8 per output channel (symmetric, scale max |w| / 127),
/// as libtorch's `_weight_int8pack_mm` takes it: (out, in * k) values and (out,) scales.
#[derive(Debug)]
struct Int8Weight {
    values: Tensor,
    scales: Tensor,
}

impl Int8Weight {
    fn of(weight: &Tensor) -> Self {
        tch::no_grad(|| {
            let w = weight.reshape([weight.size()[0], -1]).to_kind(Kind::Float);
            // A zero row keeps a tiny scale (and zero values) rather than dividing by zero.
            let scales = (w.abs().amax([1i64].as_slice(), true) / 127.0).clamp_min(1e-30);
            Int8Weight {
                values: (&w / &scales).round().to_kind(Kind::Int8).contiguous(),
                scales: scales.view([-1]).to_kind(weight.kind()),
            }
        })
    }
}

impl Module for Conv1d {
    fn forward(&self, x: &Tensor) -> Tensor {
        let size = self.weight.size();
        let (out, input, k) = (size[0], size[1], size[2]);
        let b = x.size()[0];
        let padded = if self.padding > 0 {
            x.constant_pad_nd([self.padding, self.padding])
        } else {
            x.shallow_clone()
        };
        // (B, C, L', k) windows as a view, then one copy to rows of (channel, tap), the
        // order of the weight's columns.
        let windows = padded.unfold(2, k, self.stride);
        let l = windows.size()[2];
        let rows = windows.permute([0, 2, 1, 3]).reshape([b * l, input * k]);
        let y = match &self.int8 {
            Some(int8) if b * l <= INT8_MAX_ROWS && rows.kind() == int8.scales.kind() => {
                rows.contiguous()
                    .internal_weight_int8pack_mm(&int8.values, &int8.scales)
                    + &self.bias
            }
            _ => rows.linear(
                &cast_like(&self.weight, &rows).view([out, input * k]),
                Some(cast_like(&self.bias, &rows)),
            ),
        };
        y.view([b, l, out]).transpose(1, 2)
    }
}

/// `nn.ConvTranspose1d` as one matrix product and an overlap-add (`col2im`): every input
/// step contributes `kernel` output steps. In bf16 at batch 1, 2.4 to 2.9 times faster than
/// libtorch's transposed convolution at 512 channels by 4 steps, 1.3 to 1.7 at 256 by 8.
#[derive(Debug)]
struct ConvTranspose1d {
    /// (in, out, kernel), PyTorch's layout.
    weight: Tensor,
    bias: Tensor,
    stride: i64,
    padding: i64,
}

impl ConvTranspose1d {
    fn new(path: nn::Path, channels: i64, k: i64, stride: i64, padding: i64) -> Self {
        // PyTorch's fan-in for a transposed convolution is weight.size(1) * k.
        let init = torch_default_init(channels * k);
        ConvTranspose1d {
            weight: path.var("weight", &[channels, channels, k], init),
            bias: path.var("bias", &[channels], init),
            stride,
            padding,
        }
    }
}

impl Module for ConvTranspose1d {
    fn forward(&self, x: &Tensor) -> Tensor {
        let size = self.weight.size();
        let (input, out, k) = (size[0], size[1], size[2]);
        let l = x.size()[2];
        let length = (l - 1) * self.stride - 2 * self.padding + k;
        // (B, L, in) x (in, out * k) -> per input step, the k output steps of each channel.
        let contributions = x
            .transpose(1, 2)
            .matmul(&cast_like(&self.weight, x).view([input, out * k]))
            .transpose(1, 2);
        contributions
            .col2im(
                [1, length],
                [1, k],
                [1, 1],
                [0, self.padding],
                [1, self.stride],
            )
            .squeeze_dim(2)
            + cast_like(&self.bias, x).view([1, -1, 1])
    }
}

/// Conv1d -> GroupNorm -> Mish (`Conv1dBlock`).
#[derive(Debug)]
struct Conv1dBlock {
    conv: Conv1d,
    norm: GroupNorm,
}

impl Conv1dBlock {
    fn new(path: nn::Path, i: i64, o: i64, k: i64, groups: i64) -> Self {
        let block = &path / "block";
        Conv1dBlock {
            conv: conv1d(&block / 0, i, o, k, 1, k / 2),
            norm: GroupNorm::new(&block / 1, groups, o),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        self.norm.forward(&self.conv.forward(x)).mish()
    }
}

/// `ConditionalResidualBlock1D`: two Conv1dBlocks with FiLM between them and a residual path.
#[derive(Debug)]
struct ResidualBlock {
    blocks: [Conv1dBlock; 2],
    /// Linear(Mish(cond)) -> (scale, bias), `cond_encoder.1`.
    cond_encoder: Linear,
    residual_conv: Option<Conv1d>,
    out_channels: i64,
}

impl ResidualBlock {
    fn new(path: nn::Path, i: i64, o: i64, cond_dim: i64, k: i64, groups: i64) -> Self {
        let blocks = &path / "blocks";
        ResidualBlock {
            blocks: [
                Conv1dBlock::new(&blocks / 0, i, o, k, groups),
                Conv1dBlock::new(&blocks / 1, o, o, k, groups),
            ],
            cond_encoder: Linear::new(&path / "cond_encoder" / 1, cond_dim, 2 * o),
            residual_conv: (i != o).then(|| conv1d(&path / "residual_conv", i, o, 1, 1, 0)),
            out_channels: o,
        }
    }

    fn convs_mut(&mut self) -> impl Iterator<Item = &mut Conv1d> {
        let [first, second] = &mut self.blocks;
        [&mut first.conv, &mut second.conv]
            .into_iter()
            .chain(self.residual_conv.as_mut())
    }

    /// FiLM parameters for a batch of conditions: (scale, bias), each (N, C, 1).
    fn film(&self, cond: &Tensor) -> Film {
        let embed = self
            .cond_encoder
            .forward(&cond.mish())
            .view([-1, 2, self.out_channels, 1]);
        Film {
            scale: embed.select(1, 0),
            bias: embed.select(1, 1),
        }
    }

    fn forward(&self, x: &Tensor, film: &Film) -> Tensor {
        let out = self.blocks[0].forward(x);
        let out = film.bias.addcmul(&out, &film.scale);
        let out = self.blocks[1].forward(&out);
        match &self.residual_conv {
            Some(conv) => out + conv.forward(x),
            None => out + x,
        }
    }
}

/// One block's FiLM scale and bias.
#[derive(Debug)]
struct Film {
    scale: Tensor,
    bias: Tensor,
}

/// FiLM parameters of every residual block for a batch of (timestep, condition) rows, in block
/// order (down, mid, up).
#[derive(Debug)]
pub struct Conditioning {
    films: Vec<Film>,
}

impl Conditioning {
    /// The parameters of rows `start..start + len`, as views (one denoising step's batch).
    pub fn rows(&self, start: i64, len: i64) -> Conditioning {
        Conditioning {
            films: self
                .films
                .iter()
                .map(|f| Film {
                    scale: f.scale.narrow(0, start, len),
                    bias: f.bias.narrow(0, start, len),
                })
                .collect(),
        }
    }
}

type Level<U> = (ResidualBlock, ResidualBlock, U);

/// `ConditionalUnet1D` over action sequences (B, H, Da).
#[derive(Debug)]
pub struct ConditionalUnet1D {
    step_embed_dim: i64,
    /// `diffusion_step_encoder.1` and `.3` (0 is the sinusoidal embedding, 2 is Mish).
    step_encoder: [Linear; 2],
    down_modules: Vec<Level<Option<Conv1d>>>,
    mid_modules: Vec<ResidualBlock>,
    up_modules: Vec<Level<ConvTranspose1d>>,
    final_block: Conv1dBlock,
    final_conv: Conv1d,
}

impl ConditionalUnet1D {
    /// A U-Net for `input_dim`-D actions conditioned on a `global_cond_dim` vector.
    pub fn new(
        path: nn::Path,
        input_dim: usize,
        global_cond_dim: usize,
        config: &UnetConfig,
    ) -> Self {
        let dsed = config.step_embed_dim as i64;
        let k = config.kernel_size as i64;
        let groups = config.n_groups as i64;
        let cond_dim = dsed + global_cond_dim as i64;
        let mut all_dims = vec![input_dim as i64];
        all_dims.extend(config.down_dims.iter().map(|&d| d as i64));
        let in_out: Vec<(i64, i64)> = all_dims.windows(2).map(|w| (w[0], w[1])).collect();

        let step = &path / "diffusion_step_encoder";
        let step_encoder = [
            Linear::new(&step / 1, dsed, dsed * 4),
            Linear::new(&step / 3, dsed * 4, dsed),
        ];

        let down = &path / "down_modules";
        let down_modules = in_out
            .iter()
            .enumerate()
            .map(|(index, &(dim_in, dim_out))| {
                let level = &down / index;
                let is_last = index + 1 >= in_out.len();
                (
                    ResidualBlock::new(&level / 0, dim_in, dim_out, cond_dim, k, groups),
                    ResidualBlock::new(&level / 1, dim_out, dim_out, cond_dim, k, groups),
                    (!is_last).then(|| conv1d(&level / 2 / "conv", dim_out, dim_out, 3, 2, 1)),
                )
            })
            .collect();

        let mid_dim = *all_dims.last().unwrap();
        let mid = &path / "mid_modules";
        let mid_modules = (0..2)
            .map(|index| ResidualBlock::new(&mid / index, mid_dim, mid_dim, cond_dim, k, groups))
            .collect();

        let up = &path / "up_modules";
        let up_modules = in_out[1..]
            .iter()
            .rev()
            .enumerate()
            .map(|(index, &(dim_in, dim_out))| {
                let level = &up / index;
                // Chi's `is_last` test never holds on the up path (it has one level fewer),
                // so every up level upsamples.
                let upsample = ConvTranspose1d::new(&level / 2 / "conv", dim_in, 4, 2, 1);
                (
                    ResidualBlock::new(&level / 0, dim_out * 2, dim_in, cond_dim, k, groups),
                    ResidualBlock::new(&level / 1, dim_in, dim_in, cond_dim, k, groups),
                    upsample,
                )
            })
            .collect();

        let start_dim = all_dims[1];
        let final_path = &path / "final_conv";
        ConditionalUnet1D {
            step_embed_dim: dsed,
            step_encoder,
            down_modules,
            mid_modules,
            up_modules,
            final_block: Conv1dBlock::new(&final_path / 0, start_dim, start_dim, k, groups),
            final_conv: conv1d(&final_path / 1, start_dim, input_dim as i64, 1, 1, 0),
        }
    }

    /// The FiLM parameters of every block for (N,) timesteps and (N, G) global conditions.
    pub fn condition(&self, timesteps: &Tensor, global_cond: &Tensor) -> Conditioning {
        let embedding =
            sinusoidal_embedding(timesteps, self.step_embed_dim).to_kind(global_cond.kind());
        let step = self.step_encoder[1].forward(&self.step_encoder[0].forward(&embedding).mish());
        let cond = Tensor::cat(&[step, global_cond.shallow_clone()], -1);
        let films = self.blocks().map(|block| block.film(&cond)).collect();
        Conditioning { films }
    }

    /// Predicted noise (B, H, Da) for noisy actions (B, H, Da) under precomputed conditioning
    /// (one row per sample, or a single row broadcast over the batch).
    pub fn forward_conditioned(&self, sample: &Tensor, conditioning: &Conditioning) -> Tensor {
        let mut films = conditioning.films.iter();
        let mut next = || films.next().expect("conditioning has a film per block");
        let mut x = sample.transpose(1, 2);
        let mut skips = Vec::with_capacity(self.down_modules.len());
        for (first, second, downsample) in &self.down_modules {
            x = first.forward(&x, next());
            x = second.forward(&x, next());
            skips.push(x.shallow_clone());
            if let Some(conv) = downsample {
                x = conv.forward(&x);
            }
        }
        for block in &self.mid_modules {
            x = block.forward(&x, next());
        }
        for (first, second, upsample) in &self.up_modules {
            let skip = skips.pop().expect("one skip per level");
            x = Tensor::cat(&[x, skip], 1);
            x = first.forward(&x, next());
            x = second.forward(&x, next());
            x = upsample.forward(&x);
        }
        let x = self.final_conv.forward(&self.final_block.forward(&x));
        x.transpose(1, 2)
    }

    /// Predicted noise for noisy actions (B, H, Da), timesteps (B,) and conditions (B, G).
    pub fn forward(&self, sample: &Tensor, timesteps: &Tensor, global_cond: &Tensor) -> Tensor {
        self.forward_conditioned(sample, &self.condition(timesteps, global_cond))
    }

    /// Rounds (`true`) or drops (`false`) the int8 copies of the convolution weights that
    /// [`crate::Precision::Int8`] multiplies with.
    pub fn use_int8_weights(&mut self, on: bool) {
        for conv in self.convs_mut() {
            conv.int8 = on.then(|| Int8Weight::of(&conv.weight));
        }
    }

    /// Whether the convolutions hold int8 weights.
    pub fn uses_int8_weights(&self) -> bool {
        self.final_conv.int8.is_some()
    }

    fn convs_mut(&mut self) -> Vec<&mut Conv1d> {
        let mut convs = Vec::new();
        for (first, second, downsample) in &mut self.down_modules {
            convs.extend(first.convs_mut().chain(second.convs_mut()));
            convs.extend(downsample.as_mut());
        }
        for block in &mut self.mid_modules {
            convs.extend(block.convs_mut());
        }
        for (first, second, _) in &mut self.up_modules {
            convs.extend(first.convs_mut().chain(second.convs_mut()));
        }
        convs.push(&mut self.final_block.conv);
        convs.push(&mut self.final_conv);
        convs
    }

    fn blocks(&self) -> impl Iterator<Item = &ResidualBlock> {
        let down = self.down_modules.iter().flat_map(|(a, b, _)| [a, b]);
        let up = self.up_modules.iter().flat_map(|(a, b, _)| [a, b]);
        down.chain(self.mid_modules.iter()).chain(up)
    }
}

/// `SinusoidalPosEmb`: [sin(t w_k), cos(t w_k)], w_k = exp(-k log(10000) / (half - 1)).
fn sinusoidal_embedding(timesteps: &Tensor, dim: i64) -> Tensor {
    let half = dim / 2;
    let scale = (10000f64).ln() / (half - 1) as f64;
    let freqs = (Tensor::arange(half, (Kind::Float, timesteps.device())) * -scale).exp();
    let args = timesteps.to_kind(Kind::Float).unsqueeze(1) * freqs.unsqueeze(0);
    Tensor::cat(&[args.sin(), args.cos()], -1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn tiny() -> UnetConfig {
        UnetConfig {
            down_dims: vec![16, 32],
            step_embed_dim: 8,
            kernel_size: 5,
            n_groups: 8,
        }
    }

    #[test]
    fn names_follow_the_pytorch_module_tree() {
        let vs = nn::VarStore::new(Device::Cpu);
        ConditionalUnet1D::new(vs.root(), 3, 6, &tiny());
        let names = vs.variables();
        for name in [
            "diffusion_step_encoder.1.weight",
            "diffusion_step_encoder.3.bias",
            "down_modules.0.0.blocks.0.block.0.weight",
            "down_modules.0.0.blocks.1.block.1.weight",
            "down_modules.0.0.cond_encoder.1.weight",
            "down_modules.0.0.residual_conv.weight",
            "down_modules.0.2.conv.weight",
            "mid_modules.1.blocks.0.block.0.bias",
            "up_modules.0.0.residual_conv.weight",
            "final_conv.0.block.0.weight",
            "final_conv.1.weight",
        ] {
            assert!(names.contains_key(name), "missing {name}");
        }
        // Two levels: only the first downsamples; the single up level upsamples back.
        assert!(!names.contains_key("down_modules.1.2.conv.weight"));
        assert!(names.contains_key("up_modules.0.2.conv.weight"));
        assert_eq!(
            names["down_modules.0.0.cond_encoder.1.weight"].size(),
            vec![32, 8 + 6]
        );
    }

    #[test]
    fn the_output_has_the_input_shape_and_batched_conditioning_matches_per_row() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let unet = ConditionalUnet1D::new(vs.root(), 3, 6, &tiny());
        let sample = Tensor::randn([2, 8, 3], (Kind::Float, Device::Cpu));
        let t = Tensor::from_slice(&[3i64, 70]);
        let cond = Tensor::randn([2, 6], (Kind::Float, Device::Cpu));
        let out = unet.forward(&sample, &t, &cond);
        assert_eq!(out.size(), vec![2, 8, 3]);
        let conditioning = unet.condition(&t, &cond);
        let second = unet.forward_conditioned(&sample.narrow(0, 1, 1), &conditioning.rows(1, 1));
        let diff = f64::try_from((second - out.narrow(0, 1, 1)).abs().max()).unwrap();
        assert!(diff < 1e-5, "{diff}");
    }

    #[test]
    fn the_gemm_convolution_matches_libtorch_conv1d() {
        tch::manual_seed(2);
        let vs = nn::VarStore::new(Device::Cpu);
        for (k, stride, padding, b) in [(5, 1, 2, 1), (5, 1, 2, 3), (3, 2, 1, 2), (1, 1, 0, 2)] {
            let conv = conv1d(
                vs.root() / format!("c{k}{stride}{b}"),
                6,
                4,
                k,
                stride,
                padding,
            );
            let x = Tensor::randn([b, 6, 8], (Kind::Float, Device::Cpu));
            let expected = x.conv1d(&conv.weight, Some(&conv.bias), [stride], [padding], [1], 1);
            let got = conv.forward(&x);
            assert_eq!(got.size(), expected.size());
            let diff = f64::try_from((got - expected).abs().max()).unwrap();
            assert!(diff < 1e-5, "k {k} stride {stride}: {diff}");
        }
    }

    #[test]
    fn int8_products_use_the_weight_rounded_per_output_channel_up_to_four_rows() {
        tch::manual_seed(6);
        let vs = nn::VarStore::new(Device::Cpu);
        let mut conv = conv1d(vs.root() / "c", 6, 4, 5, 1, 2);
        let exact =
            |x: &Tensor, weight: &Tensor| x.conv1d(weight, Some(&conv.bias), [1], [2], [1], 1);
        conv.int8 = Some(Int8Weight::of(&conv.weight));
        let int8 = conv.int8.as_ref().unwrap();
        let rounded =
            (int8.values.to_kind(Kind::Float) * int8.scales.view([-1, 1])).view([4, 6, 5]);
        let diff = |a: Tensor, b: Tensor| f64::try_from((a - b).abs().max()).unwrap();
        tch::no_grad(|| {
            let short = Tensor::randn([1, 6, 4], (Kind::Float, Device::Cpu));
            let got = conv.forward(&short);
            assert!(diff(got.shallow_clone(), exact(&short, &rounded)) < 1e-4);
            let rounding = diff(got, exact(&short, &conv.weight));
            assert!(rounding > 0.0 && rounding < 0.05, "{rounding}");
            // Eight rows take the f32 weight.
            let long = Tensor::randn([1, 6, 8], (Kind::Float, Device::Cpu));
            assert!(diff(conv.forward(&long), exact(&long, &conv.weight)) < 1e-5);
        });
    }

    #[test]
    fn the_gemm_transposed_convolution_matches_libtorch() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let up = ConvTranspose1d::new(vs.root() / "up", 6, 4, 2, 1);
        for (b, l) in [(1, 4), (3, 8)] {
            let x = Tensor::randn([b, 6, l], (Kind::Float, Device::Cpu));
            let expected = x.conv_transpose1d(&up.weight, Some(&up.bias), [2], [1], [0], 1, [1]);
            let got = up.forward(&x);
            assert_eq!(got.size(), vec![b, 6, 2 * l]);
            let diff = f64::try_from((got - expected).abs().max()).unwrap();
            assert!(diff < 1e-5, "batch {b}, length {l}: {diff}");
        }
    }

    #[test]
    fn the_step_embedding_is_sin_then_cos() {
        let e = sinusoidal_embedding(&Tensor::from_slice(&[2i64]), 4);
        let got: Vec<f32> = Vec::try_from(e.view([-1])).unwrap();
        let w1 = (-(10000f64).ln()).exp() as f32;
        let expected = [2f32.sin(), (2.0 * w1).sin(), 2f32.cos(), (2.0 * w1).cos()];
        for (g, e) in got.iter().zip(expected) {
            assert!((g - e).abs() < 1e-6, "{got:?} vs {expected:?}");
        }
    }
}
