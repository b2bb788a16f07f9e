//! The frozen-backbone head: a SegFormer-style all-MLP decode head (`decode_head.*`, see
//! [`crate::segformer::decoder`]) trained on multi-scale feature maps that a frozen backbone
//! (run elsewhere, e.g. through ONNX Runtime) computed once per image view and cached.

use candle_core::Tensor;

use crate::params::Params;
use crate::segformer::{decoder, decoder_param_shapes, init_params, Mode};
use crate::trainer::CachedViews;
use crate::TrainError;

/// Cached features of one image view: maps `[1,C_i,h_i,w_i]` (finest first) and its target
/// bytes at `size`² ([`crate::data`]'s encoding).
#[derive(Debug, Clone)]
pub struct CachedView {
    /// Feature maps, finest first.
    pub feats: Vec<Tensor>,
    /// Target bytes, `size`×`size`.
    pub target: Vec<u8>,
}

/// Head parameters for inputs with `in_channels` (finest first).
pub fn init_head(in_channels: &[usize], dim: usize, seed: u64) -> Result<Params, TrainError> {
    init_params(&decoder_param_shapes(in_channels, dim, 2), seed)
}

/// The [`Task`] for `--arch frozen-head`: each training image has several cached views
/// (view 0 plain, view 1 flipped, the rest augmented); each epoch draws one per image.
pub struct FrozenHeadTask {
    /// Per training image, its views.
    pub train: Vec<Vec<CachedView>>,
    /// Per validation image, one plain view.
    pub val: Vec<CachedView>,
    /// Label size.
    pub size: usize,
}

impl CachedViews for FrozenHeadTask {
    type View = CachedView;
    fn train_views(&self) -> &[Vec<CachedView>] {
        &self.train
    }
    fn val_views(&self) -> &[CachedView] {
        &self.val
    }
    fn label_size(&self) -> usize {
        self.size
    }
    fn target(view: &CachedView) -> &[u8] {
        &view.target
    }
    /// The head on the views' feature maps, concatenated per scale.
    fn forward(&self, p: &Params, views: &[&CachedView], mode: Mode) -> Result<Tensor, TrainError> {
        let scales = views.first().map(|v| v.feats.len()).unwrap_or(0);
        let mut feats = Vec::with_capacity(scales);
        for s in 0..scales {
            let parts: Vec<&Tensor> = views.iter().map(|v| &v.feats[s]).collect();
            feats.push(Tensor::cat(&parts, 0)?);
        }
        decoder(p, &feats, mode)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::trainer::{testing, train, TrainConfig};
    use candle_core::Device;

    #[test]
    fn head_learns_a_feature_threshold() {
        // Feature channel 0 is +1 on free cells, -1 elsewhere; the head must learn it.
        let mut rng = Rng::new(1);
        let mk = |rng: &mut Rng| {
            let split = 2 + rng.below(4);
            let f8: Vec<f32> = (0..64)
                .map(|i| if i / 8 >= split { 1.0 } else { -1.0 })
                .collect();
            let f16: Vec<f32> = (0..16).map(|_| rng.normal()).collect();
            let target: Vec<u8> = (0..32 * 32)
                .map(|i| {
                    if i / 32 / 4 >= split {
                        crate::data::FREE
                    } else {
                        0
                    }
                })
                .collect();
            CachedView {
                feats: vec![
                    Tensor::from_vec(f8, (1, 1, 8, 8), &Device::Cpu).unwrap(),
                    Tensor::from_vec(f16, (1, 1, 4, 4), &Device::Cpu).unwrap(),
                ],
                target,
            }
        };
        let train_v: Vec<Vec<CachedView>> = (0..6).map(|_| vec![mk(&mut rng)]).collect();
        let val: Vec<CachedView> = (0..2).map(|_| mk(&mut rng)).collect();
        let task = FrozenHeadTask {
            train: train_v,
            val,
            size: 32,
        };
        let p = init_head(&[1, 1], 8, 0).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let tc = TrainConfig {
            weight_decay: 0.0,
            ..testing::schedule(dir.path(), "head", 30, 3, 0.05, 0)
        };
        let s = train(&task, &p, &tc, false, &mut |_| {}).unwrap();
        let best = s.best.unwrap().0;
        assert!(best > 0.9, "best val IoU {best}");
    }
}
