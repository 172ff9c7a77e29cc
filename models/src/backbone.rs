//! ResNet-18 with batch norm, returning the layer4 feature map (LeRobot's
//! `IntermediateLayerGetter(return_layers={"layer4": ...})`; no avgpool, no fc).
//!
//! Frozen BN (LeRobot's default, meant for pretrained statistics) is `y = x * s + (b - mean * s)`
//! with `s = w / sqrt(var + eps)`; it is folded into the convolution before it (weights scaled per
//! output channel, BN shift as the conv bias). In training the fold is recomputed every forward
//! pass so gradients reach the conv weights; a model built for inference caches the folded weights
//! and runs the im2col convolution of `fastconv`.
//!
//! Trained BN (`ModelConfig::train_batch_norm`, for a backbone trained from scratch): in training
//! each layer normalises with its batch's statistics (over batch and space, both eyes together),
//! learns `weight` and `bias`, and keeps running statistics (momentum 0.1, unbiased variance, as
//! torch); for inference the running statistics are folded into the convolutions as above.

use crate::fastconv::Epilogue;
use candle_core::Tensor;

use crate::error::Result;
use crate::params::{Builder, Init};

pub const BATCH_NORM_EPS: f64 = 1e-5;

/// Spatial size after the backbone's five stride-2 stages (ceil at each, as torch's padding gives).
pub fn output_size(input: usize) -> usize {
    (0..5).fold(input, |size, _| size.div_ceil(2))
}

/// 3x3 stride-2 max pool (padding 1) from ops candle can differentiate (its `max_pool2d` backward
/// needs kernel == stride): per axis, max(x[2i], x[2i+1], x[2i+2]) over the padded input.
fn max_pool_3x3_s2_differentiable(x: &Tensor) -> Result<Tensor> {
    let pool_axis = |x: &Tensor, axis: usize| -> Result<Tensor> {
        let size = x.dims()[axis];
        let out = (size - 1) / 2 + 1;
        // Pad to 2*out + 2 so both windows below fit (one extra zero for odd sizes).
        let padded = x.pad_with_zeros(axis, 1, 2 * out + 1 - size)?;
        let mut pairs_shape = padded.dims().to_vec();
        pairs_shape[axis] = out;
        pairs_shape.insert(axis + 1, 2);
        let first_two = padded
            .narrow(axis, 0, 2 * out)?
            .reshape(pairs_shape.clone())?
            .max(axis + 1)?;
        let third = padded
            .narrow(axis, 2, 2 * out)?
            .reshape(pairs_shape)?
            .narrow(axis + 1, 0, 1)?
            .squeeze(axis + 1)?;
        Ok(first_two.maximum(&third)?)
    };
    pool_axis(&pool_axis(x, 3)?, 2)
}

/// An inference convolution's weight with the batch norm folded in, in the layout its algorithm
/// multiplies by.
#[derive(Debug, Clone)]
enum FoldedWeight {
    /// (k*k*C, O) for [`crate::fastconv::conv2d_nhwc`].
    Patches(Tensor),
    /// (16, C, O) for the 3x3 stride-1 layers: [`crate::winograd::conv3x3_winograd_nhwc`].
    Winograd(Tensor),
}

/// Batch norm trained with batch statistics (training builders only).
#[derive(Debug, Clone)]
struct TrainedNorm {
    gamma: Tensor,
    beta: Tensor,
    running_mean: candle_core::Var,
    running_var: candle_core::Var,
}

/// torch's default BN momentum.
const BATCH_NORM_MOMENTUM: f64 = 0.1;

impl TrainedNorm {
    /// Normalises `y` (N, C, H, W) with its own per-channel statistics and updates the running
    /// ones.
    fn forward_batch(&self, y: &Tensor) -> Result<Tensor> {
        let (out, stats) =
            crate::batchnorm::batch_norm_train(y, &self.gamma, &self.beta, BATCH_NORM_EPS)?;
        let count = stats.count as f64;
        let unbiased = count / (count - 1.0).max(1.0);
        let m = BATCH_NORM_MOMENTUM;
        let update = |running: &candle_core::Var, batch: &[f32], factor: f64| -> Result<()> {
            let old = running.as_tensor().to_vec1::<f32>()?;
            let new: Vec<f32> = old
                .iter()
                .zip(batch)
                .map(|(&r, &b)| ((1.0 - m) * f64::from(r) + m * factor * f64::from(b)) as f32)
                .collect();
            running.set(&Tensor::from_vec(new, old.len(), running.device())?)?;
            Ok(())
        };
        update(&self.running_mean, &stats.mean, 1.0)?;
        update(&self.running_var, &stats.variance, unbiased)?;
        Ok(out)
    }

    /// The fold of the current weights and running statistics: (scale, shift) per channel.
    fn fold(&self) -> Result<(Tensor, Tensor)> {
        let scale = self
            .gamma
            .broadcast_div(&(self.running_var.as_tensor() + BATCH_NORM_EPS)?.sqrt()?)?;
        let shift = (&self.beta - self.running_mean.as_tensor().mul(&scale)?)?;
        Ok((scale, shift))
    }
}

#[derive(Debug, Clone)]
struct ConvBn {
    weight: Tensor,
    /// Trained batch norm in a training builder; `None`: the norm is the fixed fold below.
    trained: Option<TrainedNorm>,
    /// Per-output-channel BN scale, shaped (C, 1, 1, 1) for the weight fold.
    scale: Tensor,
    /// Per-output-channel BN shift, shaped (1, C, 1, 1).
    shift: Tensor,
    stride: usize,
    padding: usize,
    kernel: usize,
    /// Inference builders only: the BN-folded weight for the NHWC convolution.
    folded_weight: Option<FoldedWeight>,
    /// The BN shift as a plain (O) bias for the NHWC path.
    shift_flat: Tensor,
}

impl ConvBn {
    fn new(
        b: &mut Builder,
        conv: &str,
        bn: &str,
        (in_c, out_c, kernel): (usize, usize, usize),
        stride: usize,
        padding: usize,
        train_norm: bool,
    ) -> Result<Self> {
        let weight = b.param(
            &format!("{conv}.weight"),
            &[out_c, in_c, kernel, kernel],
            Init::KaimingNormalFanOut {
                fan_out: out_c * kernel * kernel,
            },
        )?;
        // Inference builders only read the four tensors, whichever way they were trained.
        let (gamma, beta, mean, var, trained) = if train_norm && !b.is_inference() {
            let gamma = b.param(&format!("{bn}.weight"), &[out_c], Init::Constant(1.0))?;
            let beta = b.param(&format!("{bn}.bias"), &[out_c], Init::Constant(0.0))?;
            let running_mean =
                b.running(&format!("{bn}.running_mean"), &[out_c], Init::Constant(0.0))?;
            let running_var =
                b.running(&format!("{bn}.running_var"), &[out_c], Init::Constant(1.0))?;
            let (mean, var) = (
                running_mean.as_tensor().clone(),
                running_var.as_tensor().clone(),
            );
            let norm = TrainedNorm {
                gamma: gamma.clone(),
                beta: beta.clone(),
                running_mean,
                running_var,
            };
            (gamma, beta, mean, var, Some(norm))
        } else {
            (
                b.frozen(&format!("{bn}.weight"), &[out_c], Init::Constant(1.0))?,
                b.frozen(&format!("{bn}.bias"), &[out_c], Init::Constant(0.0))?,
                b.frozen(&format!("{bn}.running_mean"), &[out_c], Init::Constant(0.0))?,
                b.frozen(&format!("{bn}.running_var"), &[out_c], Init::Constant(1.0))?,
                None,
            )
        };
        let scale = gamma.broadcast_div(&(var + BATCH_NORM_EPS)?.sqrt()?)?;
        let shift = (beta - mean.mul(&scale)?)?;
        let scale = scale.reshape((out_c, 1, 1, 1))?;
        let shift_flat = shift.clone();
        let shift = shift.reshape((1, out_c, 1, 1))?;
        let folded_weight = if !b.is_inference() {
            None
        } else if (kernel, stride, padding) == (3, 1, 1) {
            let folded = weight.detach().broadcast_mul(&scale)?;
            Some(FoldedWeight::Winograd(crate::winograd::winograd_weight(
                &folded,
            )?))
        } else {
            Some(FoldedWeight::Patches(Self::fold(&weight, &scale)?))
        };
        Ok(Self {
            weight,
            trained,
            scale,
            shift,
            stride,
            padding,
            kernel,
            folded_weight,
            shift_flat,
        })
    }

    fn fold(weight: &Tensor, scale: &Tensor) -> Result<Tensor> {
        crate::fastconv::nhwc_weight(&weight.broadcast_mul(scale)?)
    }

    /// Inference on NHWC activations (only for models built for inference), with the block's
    /// residual add and ReLU fused into the bias pass.
    fn forward_nhwc(&self, x: &Tensor, epilogue: Epilogue<'_>) -> Result<Option<Tensor>> {
        match &self.folded_weight {
            Some(FoldedWeight::Patches(w)) => Ok(Some(crate::fastconv::conv2d_nhwc(
                x,
                w,
                &self.shift_flat,
                self.kernel,
                self.stride,
                self.padding,
                epilogue,
            )?)),
            Some(FoldedWeight::Winograd(u)) => Ok(Some(crate::winograd::conv3x3_winograd_nhwc(
                x,
                u,
                &self.shift_flat,
                epilogue,
            )?)),
            None => Ok(None),
        }
    }

    /// The differentiable path (training, and models not built for inference). A trained norm
    /// uses the batch's statistics in training and the running ones otherwise.
    fn forward(&self, x: &Tensor, training: bool) -> Result<Tensor> {
        match &self.trained {
            Some(norm) if training => {
                let y = crate::layers::conv2d_train(x, &self.weight, self.stride, self.padding)?;
                norm.forward_batch(&y)
            }
            Some(norm) => {
                let (scale, shift) = norm.fold()?;
                let c = scale.dims1()?;
                let weight = self.weight.broadcast_mul(&scale.reshape((c, 1, 1, 1))?)?;
                let y = crate::layers::conv2d_train(x, &weight, self.stride, self.padding)?;
                Ok(y.broadcast_add(&shift.reshape((1, c, 1, 1))?)?)
            }
            None => {
                let weight = self.weight.broadcast_mul(&self.scale)?;
                let y = crate::layers::conv2d_train(x, &weight, self.stride, self.padding)?;
                Ok(y.broadcast_add(&self.shift)?)
            }
        }
    }
}

#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: ConvBn,
    conv2: ConvBn,
    downsample: Option<ConvBn>,
}

impl BasicBlock {
    fn new(
        b: &mut Builder,
        name: &str,
        (in_c, out_c): (usize, usize),
        stride: usize,
        train_norm: bool,
    ) -> Result<Self> {
        let conv1 = ConvBn::new(
            b,
            &format!("{name}.conv1"),
            &format!("{name}.bn1"),
            (in_c, out_c, 3),
            stride,
            1,
            train_norm,
        )?;
        let conv2 = ConvBn::new(
            b,
            &format!("{name}.conv2"),
            &format!("{name}.bn2"),
            (out_c, out_c, 3),
            1,
            1,
            train_norm,
        )?;
        let downsample = if stride != 1 || in_c != out_c {
            Some(ConvBn::new(
                b,
                &format!("{name}.downsample.0"),
                &format!("{name}.downsample.1"),
                (in_c, out_c, 1),
                stride,
                0,
                train_norm,
            )?)
        } else {
            None
        };
        Ok(Self {
            conv1,
            conv2,
            downsample,
        })
    }

    fn forward(&self, x: &Tensor, training: bool) -> Result<Tensor> {
        let y = self.conv1.forward(x, training)?.relu()?;
        let y = self.conv2.forward(&y, training)?;
        let shortcut = match &self.downsample {
            Some(down) => down.forward(x, training)?,
            None => x.clone(),
        };
        Ok((y + shortcut)?.relu()?)
    }

    fn forward_nhwc(&self, x: &Tensor) -> Result<Option<Tensor>> {
        let relu = Epilogue {
            residual: None,
            relu: true,
        };
        let Some(y) = self.conv1.forward_nhwc(x, relu)? else {
            return Ok(None);
        };
        let shortcut = match &self.downsample {
            Some(down) => match down.forward_nhwc(x, Epilogue::default())? {
                Some(s) => s,
                None => return Ok(None),
            },
            None => x.clone(),
        };
        self.conv2.forward_nhwc(
            &y,
            Epilogue {
                residual: Some(&shortcut),
                relu: true,
            },
        )
    }
}

/// ResNet-18 trunk (conv1, bn1, relu, maxpool, layer1..layer4) at configurable widths.
#[derive(Debug, Clone)]
pub struct Backbone {
    stem: ConvBn,
    blocks: Vec<BasicBlock>,
    out_channels: usize,
}

impl Backbone {
    /// `name` is the prefix, e.g. `model.backbone`; `train_norm` trains the batch norm (see the
    /// module's notes) instead of keeping it frozen.
    pub fn new(b: &mut Builder, name: &str, widths: [usize; 4], train_norm: bool) -> Result<Self> {
        let stem = ConvBn::new(
            b,
            &format!("{name}.conv1"),
            &format!("{name}.bn1"),
            (3, widths[0], 7),
            2,
            3,
            train_norm,
        )?;
        let mut blocks = Vec::with_capacity(8);
        let mut in_c = widths[0];
        for (stage, &out_c) in widths.iter().enumerate() {
            let stride = if stage == 0 { 1 } else { 2 };
            blocks.push(BasicBlock::new(
                b,
                &format!("{name}.layer{}.0", stage + 1),
                (in_c, out_c),
                stride,
                train_norm,
            )?);
            blocks.push(BasicBlock::new(
                b,
                &format!("{name}.layer{}.1", stage + 1),
                (out_c, out_c),
                1,
                train_norm,
            )?);
            in_c = out_c;
        }
        Ok(Self {
            stem,
            blocks,
            out_channels: widths[3],
        })
    }

    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    /// (B, 3, H, W) normalised images -> (B, C4, ceil(H/32), ceil(W/32)).
    pub fn forward(&self, images: &Tensor, training: bool) -> Result<Tensor> {
        if !training && let Some(features) = self.forward_nhwc(images)? {
            return Ok(features);
        }
        let x = self.stem.forward(images, training)?.relu()?;
        // 3x3/2 max pool with padding 1: zero padding equals torch's -inf padding after a ReLU.
        let mut x = if training {
            max_pool_3x3_s2_differentiable(&x)?
        } else {
            x.pad_with_zeros(2, 1, 1)?
                .pad_with_zeros(3, 1, 1)?
                .max_pool2d_with_stride(3, 2)?
        };
        for block in &self.blocks {
            x = block.forward(&x, training)?;
        }
        Ok(x)
    }

    /// The inference path: activations stay NHWC from the stem to layer4 (patch rows are
    /// contiguous channel runs), and only the small layer4 map is turned back to NCHW.
    fn forward_nhwc(&self, images: &Tensor) -> Result<Option<Tensor>> {
        let x = images.permute((0, 2, 3, 1))?.contiguous()?;
        let relu = Epilogue {
            residual: None,
            relu: true,
        };
        let Some(x) = self.stem.forward_nhwc(&x, relu)? else {
            return Ok(None);
        };
        let mut x = crate::fastconv::max_pool_3x3_s2_nhwc(&x)?;
        for block in &self.blocks {
            match block.forward_nhwc(&x)? {
                Some(y) => x = y,
                None => return Ok(None),
            }
        }
        Ok(Some(x.permute((0, 3, 1, 2))?.contiguous()?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn differentiable_max_pool_equals_candle_pool_and_has_gradients() {
        let dev = Device::Cpu;
        for (h, w) in [(8, 8), (9, 7), (5, 6)] {
            let x = crate::random_relu_nchw((2, 3, h, w));
            let fast = crate::reference_max_pool_3x3_s2(&x);
            let ours = max_pool_3x3_s2_differentiable(&x).unwrap();
            assert_eq!(ours.dims(), fast.dims());
            let diff = crate::max_abs_diff(&ours, &fast);
            assert_eq!(diff, 0.0);
        }
        let var =
            candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (1, 1, 6, 6), &dev).unwrap())
                .unwrap();
        let grads = max_pool_3x3_s2_differentiable(var.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(grads.get(var.as_tensor()).is_some());
    }

    #[test]
    fn output_sizes_follow_torch_rounding() {
        assert_eq!(output_size(480), 15);
        assert_eq!(output_size(640), 20);
        assert_eq!(output_size(96), 3);
        assert_eq!(output_size(240), 8);
        assert_eq!(output_size(320), 10);
    }

    #[test]
    fn feature_map_shape_and_fold_equals_unfolded() {
        let dev = Device::Cpu;
        let mut b = Builder::init(1, &dev);
        let trainable = Backbone::new(&mut b, "model.backbone", [4, 8, 8, 16], false).unwrap();
        let store = b.finish().unwrap();
        let mut b = Builder::load(store.tensors(), &dev).for_inference();
        let net = Backbone::new(&mut b, "model.backbone", [4, 8, 8, 16], false).unwrap();
        // 4 stages x 2 blocks x 2 convs + stem + 3 downsamples = 20 convs, each with 4 BN tensors.
        assert_eq!(store.buffers().len(), 20 * 4);
        assert!(
            store
                .params()
                .contains_key("model.backbone.layer2.0.downsample.0.weight")
        );
        assert!(
            !store
                .params()
                .contains_key("model.backbone.layer1.0.downsample.0.weight")
        );
        let x = Tensor::randn(0f32, 1.0, (2, 3, 70, 45), &dev).unwrap();
        let y = net.forward(&x, false).unwrap();
        assert_eq!(y.dims(), &[2, 16, output_size(70), output_size(45)]);
        let y_train = trainable.forward(&x, true).unwrap();
        let diff = crate::max_abs_diff(&y, &y_train);
        let scale = crate::max_abs(&y_train);
        assert!(diff <= 1e-5 * scale.max(1.0), "{diff} of {scale}");
        assert_eq!(y_train.dtype(), DType::F32);
    }

    #[test]
    fn a_trained_norm_uses_batch_statistics_keeps_running_ones_and_folds_them_for_inference() {
        let dev = Device::Cpu;
        let mut b = Builder::init(1, &dev);
        let net = Backbone::new(&mut b, "model.backbone", [4, 8, 8, 16], true).unwrap();
        let store = b.finish().unwrap();
        // The norm's weight and bias are trained; its statistics are buffers.
        assert!(store.params().contains_key("model.backbone.bn1.weight"));
        assert!(
            store
                .params()
                .contains_key("model.backbone.layer3.1.bn2.bias")
        );
        assert_eq!(store.buffers().len(), 20 * 2);
        // The stem's normalised output has zero mean and unit variance per channel in training.
        let x = Tensor::randn(0f32, 1.0, (4, 3, 64, 48), &dev)
            .unwrap()
            .affine(3.0, 2.0)
            .unwrap();
        let y = net.stem.forward(&x, true).unwrap();
        let mean = y
            .mean_keepdim(0)
            .unwrap()
            .mean_keepdim(2)
            .unwrap()
            .mean_keepdim(3)
            .unwrap();
        assert!(crate::max_abs(&mean) < 1e-4, "{mean}");
        let var = y
            .sqr()
            .unwrap()
            .mean_keepdim(0)
            .unwrap()
            .mean_keepdim(2)
            .unwrap()
            .mean_keepdim(3)
            .unwrap();
        assert!((crate::max_abs(&(var - 1.0).unwrap())) < 1e-3);
        // The running statistics moved a tenth of the way to the batch's, in the stored buffer.
        let running: Vec<f32> = store.buffers()["model.backbone.bn1.running_mean"]
            .to_vec1()
            .unwrap();
        assert!(running.iter().any(|m| m.abs() > 1e-3), "{running:?}");
        // Gradients reach the norm's weight.
        let var_gamma = &store.params()["model.backbone.bn1.weight"];
        let out = net.forward(&x, true).unwrap();
        let grads = out.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(var_gamma.as_tensor()).is_some());
        // An inference build of the stored tensors (the fold of the running statistics) equals
        // the training build's non-training path.
        let mut b = Builder::load(store.tensors(), &dev).for_inference();
        let inference = Backbone::new(&mut b, "model.backbone", [4, 8, 8, 16], true).unwrap();
        let (a, c) = (
            inference.forward(&x, false).unwrap(),
            net.forward(&x, false).unwrap(),
        );
        let diff = crate::max_abs_diff(&a, &c);
        assert!(diff <= 1e-4 * crate::max_abs(&c).max(1.0), "{diff}");
    }
}
