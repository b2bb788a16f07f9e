//! What the fine-tuned backbones (DeepLabV3-MobileNetV2, EfficientNet-Lite0) share: their
//! convolutions' specs, parameter shapes and initialisation, weights read from named tensors.

use candle_core::{Device, Tensor};

use crate::params::{Init, Params};
use crate::TrainError;

/// One convolution of a network: name (without `.weight`/`.bias`), output channels, input
/// channels per group, kernel, stride, dilation, groups.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConvSpec {
    /// Parameter name prefix, e.g. `backbone.block3.dw`.
    pub name: String,
    /// Output channels.
    pub cout: usize,
    /// Input channels per group.
    pub cin: usize,
    /// Kernel size.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Dilation (DeepLab's padding is `dilation · (k − 1) / 2`; 1 for EfficientNet).
    pub dilation: usize,
    /// Groups (`cout` for depth-wise).
    pub groups: usize,
}

impl ConvSpec {
    /// A spec with dilation 1.
    pub(crate) fn plain(name: String, cout: usize, cin: usize, k: usize, stride: usize, groups: usize) -> Self {
        Self::dilated(name, cout, cin, k, stride, 1, groups)
    }

    /// A spec.
    pub(crate) fn dilated(
        name: String,
        cout: usize,
        cin: usize,
        k: usize,
        stride: usize,
        dilation: usize,
        groups: usize,
    ) -> Self {
        Self {
            name,
            cout,
            cin,
            k,
            stride,
            dilation,
            groups,
        }
    }

    /// The weight's shape `[cout, cin, k, k]`.
    pub fn weight_shape(&self) -> Vec<usize> {
        vec![self.cout, self.cin, self.k, self.k]
    }
}

/// The parameter shapes of `specs`: Kaiming fan-out weights and zero biases, trainable as
/// `trains(name)` says.
pub(crate) fn conv_param_shapes(
    specs: &[ConvSpec],
    trains: &dyn Fn(&str) -> bool,
) -> Vec<(String, Vec<usize>, Init, bool)> {
    let mut shapes = Vec::with_capacity(2 * specs.len());
    for c in specs {
        let t = trains(&c.name);
        let fan_out = (c.cout / c.groups * c.k * c.k).max(1);
        shapes.push((format!("{}.weight", c.name), c.weight_shape(), Init::KaimingFanOut(fan_out), t));
        shapes.push((format!("{}.bias", c.name), vec![c.cout], Init::Zeros, t));
    }
    shapes
}

/// A convolution's weight and bias; detached (no gradient, no backward through them) when it
/// is not `trained`.
pub(crate) fn conv_weights(p: &Params, name: &str, trained: bool) -> Result<(Tensor, Tensor), TrainError> {
    let w = p.get(&format!("{name}.weight"))?;
    let b = p.get(&format!("{name}.bias"))?;
    Ok(if trained {
        (w.clone(), b.clone())
    } else {
        (w.detach(), b.detach())
    })
}

/// Sets every parameter of `p` whose name `wanted` accepts from the named `tensors` (e.g.
/// weights read from an ONNX graph); a missing one or another shape is an error.
pub(crate) fn load_named(
    p: &Params,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    wanted: &dyn Fn(&str) -> bool,
) -> Result<(), TrainError> {
    for (n, v) in p.iter().filter(|(n, _)| wanted(n)) {
        let (_, s, d) = tensors
            .iter()
            .find(|(k, _, _)| k == n)
            .ok_or_else(|| TrainError::MissingParam(n.clone()))?;
        if s.as_slice() != v.dims() {
            return Err(TrainError::Checkpoint(format!(
                "{n}: shape {s:?}, the network needs {:?}",
                v.dims()
            )));
        }
        v.set(&Tensor::from_vec(d.clone(), s.as_slice(), &Device::Cpu)?)?;
    }
    Ok(())
}
