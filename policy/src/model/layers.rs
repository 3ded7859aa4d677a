//! The layers both networks are built from, with PyTorch's variable names (`weight`, `bias`)
//! and initialisations. Each computes in its input's number format: weights of another format
//! are cast to it on the way in, a cast autograd carries back, so f32 weights train under
//! bf16 activations ([`crate::Precision::Bf16`] training) and bf16 weights run bf16 inference
//! without a cast.

use tch::Tensor;
use tch::nn::{self, Module};

/// PyTorch's default init for Conv/Linear weights and biases: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
pub(crate) fn torch_default_init(fan_in: i64) -> nn::Init {
    let bound = 1.0 / (fan_in as f64).sqrt();
    nn::Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// `weight` in the number format of `x` (itself when they agree).
pub(crate) fn cast_like(weight: &Tensor, x: &Tensor) -> Tensor {
    weight.to_kind(x.kind())
}

/// `nn.Linear` with PyTorch's default init.
#[derive(Debug)]
pub(crate) struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    pub(crate) fn new(path: nn::Path, input: i64, output: i64) -> Self {
        let init = torch_default_init(input);
        // Bias first: tch's creation order, so seeded weights stay as they were.
        let bias = path.var("bias", &[output], init);
        Linear {
            weight: path.var("weight", &[output, input], init),
            bias,
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Tensor {
        x.linear(&cast_like(&self.weight, x), Some(cast_like(&self.bias, x)))
    }
}

/// `nn.Conv2d` with square kernels.
#[derive(Debug)]
pub(crate) struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: i64,
    padding: i64,
}

impl Conv2d {
    /// A convolution of `input` to `output` channels with weights drawn from `init` and,
    /// when given, a bias drawn from `bias_init`.
    pub(crate) fn new(
        path: nn::Path,
        [input, output, kernel]: [i64; 3],
        [stride, padding]: [i64; 2],
        init: nn::Init,
        bias_init: Option<nn::Init>,
    ) -> Self {
        let bias = bias_init.map(|init| path.var("bias", &[output], init));
        Conv2d {
            weight: path.var("weight", &[output, input, kernel, kernel], init),
            bias,
            stride,
            padding,
        }
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Tensor {
        x.conv2d(
            &cast_like(&self.weight, x),
            self.bias.as_ref().map(|b| cast_like(b, x)),
            [self.stride; 2],
            [self.padding; 2],
            [1; 2],
            1,
        )
    }
}

/// `nn.GroupNorm` (weight 1, bias 0, eps 1e-5).
#[derive(Debug)]
pub(crate) struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: i64,
}

impl GroupNorm {
    pub(crate) fn new(path: nn::Path, groups: i64, channels: i64) -> Self {
        GroupNorm {
            weight: path.var("weight", &[channels], nn::Init::Const(1.0)),
            bias: path.var("bias", &[channels], nn::Init::Const(0.0)),
            groups,
        }
    }
}

impl Module for GroupNorm {
    fn forward(&self, x: &Tensor) -> Tensor {
        x.group_norm(
            self.groups,
            Some(cast_like(&self.weight, x)),
            Some(cast_like(&self.bias, x)),
            1e-5,
            true,
        )
    }
}

/// `nn.BatchNorm2d` in eval mode (eps 1e-5): the running statistics of the trunk it came with
/// (a LeRobot policy's), never updated; weight and bias train. Used where a loaded policy's
/// trunk has BatchNorm, which crease's own trunks replace with GroupNorm.
#[derive(Debug)]
pub(crate) struct FrozenBatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
}

impl FrozenBatchNorm {
    pub(crate) fn new(path: nn::Path, channels: i64) -> Self {
        FrozenBatchNorm {
            weight: path.var("weight", &[channels], nn::Init::Const(1.0)),
            bias: path.var("bias", &[channels], nn::Init::Const(0.0)),
            running_mean: path.zeros_no_train("running_mean", &[channels]),
            running_var: path.ones_no_train("running_var", &[channels]),
        }
    }
}

impl Module for FrozenBatchNorm {
    fn forward(&self, x: &Tensor) -> Tensor {
        x.batch_norm(
            Some(cast_like(&self.weight, x)),
            Some(cast_like(&self.bias, x)),
            Some(cast_like(&self.running_mean, x)),
            Some(cast_like(&self.running_var, x)),
            false,
            0.1,
            1e-5,
            true,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    /// A layer fed bf16 computes in bf16 from its f32 weights, lands near its f32 result,
    /// and passes f32 gradients back to those weights.
    fn check_mixed_precision(layer: &dyn Module, vs: &nn::VarStore, input: &Tensor) {
        let exact = layer.forward(input);
        let reduced = layer.forward(&input.to_kind(Kind::BFloat16));
        assert_eq!(reduced.kind(), Kind::BFloat16);
        let scale = f64::try_from(exact.abs().max()).unwrap();
        let diff = f64::try_from((reduced.to_kind(Kind::Float) - &exact).abs().max()).unwrap();
        assert!(diff > 0.0 && diff < 0.05 * scale, "{diff} at scale {scale}");
        let weights = vs.trainable_variables();
        let loss = reduced.to_kind(Kind::Float).square().sum(Kind::Float);
        for gradient in
            Tensor::run_backward(&[loss], &weights.iter().collect::<Vec<_>>(), false, false)
        {
            assert_eq!(gradient.kind(), Kind::Float);
            assert!(f64::try_from(gradient.abs().sum(Kind::Float)).unwrap() > 0.0);
        }
    }

    #[test]
    fn frozen_batch_norm_normalises_by_its_running_statistics_and_trains_only_its_affine() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut norm = FrozenBatchNorm::new(vs.root() / "bn", 2);
        tch::no_grad(|| {
            norm.running_mean
                .copy_(&Tensor::from_slice(&[1.0f32, -2.0]));
            norm.running_var.copy_(&Tensor::from_slice(&[4.0f32, 0.25]));
            norm.weight.copy_(&Tensor::from_slice(&[2.0f32, 1.0]));
            norm.bias.copy_(&Tensor::from_slice(&[0.5f32, 0.0]));
        });
        let x = Tensor::from_slice(&[3.0f32, -1.5]).view([1, 2, 1, 1]);
        let y: Vec<f32> = Vec::try_from(norm.forward(&x).flatten(0, -1)).unwrap();
        // (3 - 1) / sqrt(4) * 2 + 0.5 and (-1.5 + 2) / sqrt(0.25): eps 1e-5 aside.
        assert!(
            (y[0] - 2.5).abs() < 1e-4 && (y[1] - 1.0).abs() < 1e-4,
            "{y:?}"
        );
        assert_eq!(vs.trainable_variables().len(), 2, "weight and bias");
        assert_eq!(vs.variables().len(), 4);
    }

    #[test]
    fn layers_compute_in_their_inputs_format_and_train_f32_weights() {
        tch::manual_seed(3);
        let options = (Kind::Float, Device::Cpu);
        let vs = nn::VarStore::new(Device::Cpu);
        let linear = Linear::new(vs.root() / "linear", 16, 8);
        check_mixed_precision(&linear, &vs, &Tensor::randn([4, 16], options));

        let vs = nn::VarStore::new(Device::Cpu);
        let init = torch_default_init(27);
        let conv = Conv2d::new(vs.root() / "conv", [3, 8, 3], [2, 1], init, Some(init));
        check_mixed_precision(&conv, &vs, &Tensor::randn([2, 3, 9, 9], options));

        let vs = nn::VarStore::new(Device::Cpu);
        let norm = GroupNorm::new(vs.root() / "norm", 2, 8);
        // Shifted and scaled input, so the affine terms get gradients of both signs.
        let input = Tensor::randn([2, 8, 5], options) * 3.0 + 1.0;
        check_mixed_precision(&norm, &vs, &input);
    }
}
