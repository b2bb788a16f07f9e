//! ONNX export of trained segmenters in the segmenter layout the model layer serves
//! (`pixel_values` or the backbone's own input → `logits` `[N,K,h,w]`): SegFormer from its
//! Hugging Face-named weights, and a frozen backbone graph with the all-MLP head appended.
//!
//! The decode head is exported in an algebraically folded form: HF computes
//! `fuse(concat_i(up(L_i f_i + b_i)))` followed by batch norm; since bilinear upsampling and
//! per-pixel channel mixing commute (and interpolation rows sum to one), this equals
//! `Σ_i up(A_i f_i) + c` with `A_i = s ⊙ (F_i L_i)` applied at each stage's own resolution.
//! That removes the 1024→256 convolution at H/4, most of SegFormer-B0's inference cost.

use std::collections::BTreeMap;
use std::path::Path;

use freespace_train::segformer::{self, SegformerConfig};

use crate::builder::{Attr, GraphBuilder};
use crate::{data_type::FLOAT, Dim, OnnxError, OnnxModel};
use freespace_labeller::models::manifest::{
    ColorRange, Fit, InputSpec, Layout, Role, SegmenterSpec, SizePolicy, IMAGENET_MEAN,
    IMAGENET_STD,
};
use freespace_labeller::models::Manifest;
use freespace_labeller::runtime::RuntimeError;

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// A weight the architecture needs is not in the checkpoint.
    #[error("export: missing weight {0} (is the checkpoint for this architecture?)")]
    MissingWeight(String),
    /// A weight has another shape than the architecture needs.
    #[error("export: weight {name} has shape {got:?}, expected {want}")]
    WeightShape {
        /// Weight name.
        name: String,
        /// Its shape.
        got: Vec<usize>,
        /// What was expected.
        want: String,
    },
    /// The backbone ONNX file could not be read or edited.
    #[error("export: backbone {path}: {source}")]
    Backbone {
        /// The backbone file.
        path: String,
        /// The ONNX error.
        source: OnnxError,
    },
    /// ONNX Runtime failed while probing the backbone's feature shapes.
    #[error("export: probing the backbone's feature shapes: {0}")]
    Probe(String),
    /// The decoder has nothing to decode.
    #[error("export: no decoder inputs")]
    NoFeatures,
}

impl From<RuntimeError> for ExportError {
    fn from(e: RuntimeError) -> Self {
        Self::Probe(e.to_string())
    }
}

impl From<ort::Error> for ExportError {
    fn from(e: ort::Error) -> Self {
        Self::Probe(e.to_string())
    }
}

type Result<T> = std::result::Result<T, ExportError>;

/// The symbolic batch dimension of exported graphs.
pub const BATCH_DIM: &str = "batch";

/// The backbone graph (input fixed to `[1,3,S,S]`) plus the decode head on its feature
/// outputs; the only output is `logits`. New value names carry a `head/` prefix.
pub fn export_frozen_head(
    backbone: &Path,
    manifest: &Manifest,
    host: &[(String, Vec<usize>, Vec<f32>)],
    size: usize,
) -> Result<OnnxModel> {
    let m = OnnxModel::load(backbone).map_err(|source| ExportError::Backbone {
        path: backbone.display().to_string(),
        source,
    })?;
    export_frozen_head_on(m, &backbone.display().to_string(), manifest, host, (size, size))
}

/// [`export_frozen_head`] on a backbone graph already in memory (e.g. one rewritten to another
/// size) with a `(width, height)` input, which need not be the square the head was trained
/// on: the head is convolutional; `label` names the graph in errors.
pub fn export_frozen_head_on(
    mut m: OnnxModel,
    label: &str,
    manifest: &Manifest,
    host: &[(String, Vec<usize>, Vec<f32>)],
    (width, height): (usize, usize),
) -> Result<OnnxModel> {
    let bb_err = |source| ExportError::Backbone {
        path: label.to_string(),
        source,
    };
    m.set_input_dims(
        &manifest.input.name,
        &[
            Dim::Fixed(1),
            Dim::Fixed(3),
            Dim::Fixed(height as i64),
            Dim::Fixed(width as i64),
        ],
    )
    .map_err(bb_err)?;
    m.clear_value_info();
    let outs = manifest.output_names();
    // Feature sizes at this input size: stride from the name-independent rule h = ceil(S / stride)
    // is model-specific, so take them from the trained head's cached shapes via ort instead.
    let sess = freespace_labeller::runtime::session_from_bytes(
        &m.to_bytes(),
        &freespace_labeller::runtime::SessionConfig::with_threads(1),
    )?;
    let zeros = ort::value::Tensor::from_array((
        [1usize, 3, height, width],
        vec![0f32; 3 * width * height].into_boxed_slice(),
    ))?;
    let mut sess = sess;
    let res = sess.run(ort::inputs![manifest.input.name.as_str() => zeros])?;
    let mut feats = Vec::new();
    for o in &outs {
        let (shape, _) = res[o.as_str()].try_extract_tensor::<f32>()?;
        if shape.len() != 4 {
            return Err(ExportError::Probe(format!(
                "feature output {o} has shape {shape:?}, expected [1,C,h,w]"
            )));
        }
        feats.push((
            o.clone(),
            shape[1] as usize,
            shape[2] as usize,
            shape[3] as usize,
        ));
    }
    drop(res);
    let w: Weights = host
        .iter()
        .map(|(n, s, d)| (n.clone(), (s.clone(), d.clone())))
        .collect();
    let mut e = Ex {
        g: GraphBuilder::new("head", m.opset()),
        w: &w,
    };
    export_decoder(&mut e, &feats)?;
    let head = e.g.build();
    let hg = head.graph().clone();
    let keep: std::collections::BTreeSet<&str> =
        outs.iter().map(String::as_str).chain(["logits"]).collect();
    let ren = |v: &str| {
        if v.is_empty() || keep.contains(v) {
            v.to_string()
        } else {
            format!("head/{v}")
        }
    };
    let g = m.graph_mut();
    for mut n in hg.node {
        n.name = format!("head/{}", n.name);
        n.input = n.input.iter().map(|v| ren(v)).collect();
        n.output = n.output.iter().map(|v| ren(v)).collect();
        g.node.push(n);
    }
    for mut t in hg.initializer {
        t.name = ren(&t.name);
        g.initializer.push(t);
    }
    g.output.clear();
    let k = w
        .get("decode_head.classifier.weight")
        .map(|v| v.0[0] as i64)
        .unwrap_or(2);
    let (_, _, h0, w0) = feats.first().cloned().ok_or(ExportError::NoFeatures)?;
    g.output.push(crate::value_info(
        "logits",
        FLOAT,
        &[
            Dim::Fixed(1),
            Dim::Fixed(k),
            Dim::Fixed(h0 as i64),
            Dim::Fixed(w0 as i64),
        ],
    ));
    m.prune();
    Ok(m)
}

/// The manifest's `fit` for a model trained on `fit` views (the model layer then feeds it the
/// way it was trained: letterboxed views are padded bottom/right with the default grey).
pub fn manifest_fit(fit: freespace_train::data::Fit) -> Fit {
    match fit {
        freespace_train::data::Fit::Stretch => Fit::Stretch,
        freespace_train::data::Fit::Letterbox => Fit::Letterbox,
    }
}

/// The manifest of an exported SegFormer-B0 (`freespace train --arch segformer-b0`): a
/// `size`² ImageNet-normalised input (stretched; set `input.fit` with [`manifest_fit`] for
/// letterboxed training), `logits` at stride 4, class 1 = free.
pub fn segformer_manifest(file: &str, size: usize) -> Manifest {
    Manifest {
        role: Role::Segmenter,
        file: file.into(),
        name: None,
        description: "SegFormer-B0 trained by freespace train (2 classes, 1 = free)".into(),
        source: "freespace train --arch segformer-b0".into(),
        input: InputSpec {
            name: "pixel_values".into(),
            layout: Layout::Nchw,
            range: ColorRange::Unit,
            mean: Some(IMAGENET_MEAN),
            std: Some(IMAGENET_STD),
            size: SizePolicy::Fixed {
                width: size as u32,
                height: size as u32,
            },
            fit: Fit::Stretch,
            pad: None,
        },
        depth: None,
        features: None,
        segmenter: Some(segmenter_spec(4)),
        semantic_prior: None,
    }
}

/// The manifest of an exported frozen-backbone head (`freespace train --arch frozen-head`):
/// the backbone's input at a fixed `size`², `logits` at `stride` input pixels per cell, class
/// 1 = free. `features` names the backbone folder, `backbone` its ONNX file (for `source`).
pub fn frozen_head_manifest(
    backbone_manifest: &Manifest,
    features: &str,
    backbone: &Path,
    file: &str,
    size: usize,
    stride: u32,
) -> Manifest {
    let mut m = backbone_manifest.clone();
    m.role = Role::Segmenter;
    m.file = file.into();
    m.name = None;
    m.description = format!("frozen {features} backbone + SegFormer-style MLP head trained by freespace train (1 = free)");
    m.source = format!(
        "freespace train --arch frozen-head on {}",
        backbone.display()
    );
    m.input.size = SizePolicy::Fixed {
        width: size as u32,
        height: size as u32,
    };
    m.features = None;
    m.segmenter = Some(segmenter_spec(stride));
    m
}

/// Two-class soft-max logits named `logits`, class 1 = free.
fn segmenter_spec(stride: u32) -> SegmenterSpec {
    SegmenterSpec::new("logits", 1, stride)
}

type Weights = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

struct Ex<'a> {
    g: GraphBuilder,
    w: &'a Weights,
}

impl Ex<'_> {
    fn get(&self, n: &str) -> Result<&(Vec<usize>, Vec<f32>)> {
        self.w
            .get(n)
            .ok_or_else(|| ExportError::MissingWeight(n.to_string()))
    }
    fn init(&mut self, n: &str) -> Result<String> {
        let (s, d) = self.get(n)?.clone();
        let dims: Vec<i64> = s.iter().map(|&v| v as i64).collect();
        Ok(self.g.init_f32(n, &dims, &d))
    }
    fn const_f32(&mut self, dims: &[usize], d: &[f32]) -> String {
        let n = self.g.fresh("c");
        let dims: Vec<i64> = dims.iter().map(|&v| v as i64).collect();
        self.g.init_f32(&n, &dims, d)
    }
    fn shape(&mut self, dims: &[i64]) -> String {
        let n = self.g.fresh("shape");
        self.g.init_i64(&n, &[dims.len() as i64], dims)
    }
    /// `Reshape`; a `0` copies the input's size there (used for the batch dimension).
    fn reshape(&mut self, x: &str, dims: &[i64]) -> String {
        let s = self.shape(dims);
        self.g.op("Reshape", &[x, &s], vec![])
    }
    fn transpose(&mut self, x: &str, perm: &[i64]) -> String {
        self.g
            .op("Transpose", &[x], vec![("perm", Attr::Ints(perm.to_vec()))])
    }
    /// `x @ W^T + b` with W `[out, in]` stored transposed.
    fn linear(&mut self, x: &str, w: &str, b: Option<&str>) -> Result<String> {
        let (s, d) = self.get(w)?.clone();
        let (o, i) = (s[0], s[1]);
        let mut t = vec![0f32; o * i];
        for r in 0..o {
            for c in 0..i {
                t[c * o + r] = d[r * i + c];
            }
        }
        let wt = self.const_f32(&[i, o], &t);
        let y = self.g.op("MatMul", &[x, &wt], vec![]);
        Ok(match b {
            Some(b) => {
                let bb = self.init(b)?;
                self.g.op("Add", &[&y, &bb], vec![])
            }
            None => y,
        })
    }
    /// An attention projection `prefix.{weight,bias}` of `[N, n, C]`, split into `heads` heads
    /// of `d` channels (`[N, n, heads, d]`) and transposed by `perm`.
    fn heads(
        &mut self,
        x: &str,
        prefix: &str,
        n: i64,
        heads: usize,
        d: usize,
        perm: &[i64],
    ) -> Result<String> {
        let y = self.linear(
            x,
            &format!("{prefix}.weight"),
            Some(&format!("{prefix}.bias")),
        )?;
        let y = self.reshape(&y, &[0, n, heads as i64, d as i64]);
        Ok(self.transpose(&y, perm))
    }
    /// Channels-first `W x + b` on `[N, in, n]` → `[N, out, n]` (W `[out, in]` as stored).
    fn linear_cf(&mut self, x: &str, w: &str, b: &str) -> Result<String> {
        let wn = self.init(w)?;
        let (s, d) = self.get(b)?.clone();
        let bn = self.const_f32(&[s[0], 1], &d);
        let y = self.g.op("MatMul", &[&wn, x], vec![]);
        Ok(self.g.op("Add", &[&y, &bn], vec![]))
    }
    fn layer_norm(&mut self, x: &str, prefix: &str, eps: f64) -> Result<String> {
        let w = self.init(&format!("{prefix}.weight"))?;
        let b = self.init(&format!("{prefix}.bias"))?;
        Ok(self.g.op(
            "LayerNormalization",
            &[x, &w, &b],
            vec![
                ("axis", Attr::Int(-1)),
                ("epsilon", Attr::Float(eps as f32)),
            ],
        ))
    }
    /// A square `k×k` convolution with weights `prefix.weight` and bias `prefix.bias`.
    fn conv(
        &mut self,
        x: &str,
        prefix: &str,
        k: usize,
        stride: usize,
        pad: usize,
        group: usize,
    ) -> Result<String> {
        let wn = self.init(&format!("{prefix}.weight"))?;
        let bn = self.init(&format!("{prefix}.bias"))?;
        let (k, s, p) = (k as i64, stride as i64, pad as i64);
        Ok(self.g.op(
            "Conv",
            &[x, &wn, &bn],
            vec![
                ("kernel_shape", Attr::Ints(vec![k, k])),
                ("strides", Attr::Ints(vec![s, s])),
                ("pads", Attr::Ints(vec![p, p, p, p])),
                ("group", Attr::Int(group as i64)),
            ],
        ))
    }
    /// Bilinear resize along the height only, `[N,C,h,w]` → `[N,C,H,w]` (PyTorch
    /// `align_corners=False`): the `Resize` operator on opset ≥ 18 (its `axes` keep the
    /// batch symbolic), else a matmul with the fixed interpolation matrix of the Rust forward.
    fn upsample_h(&mut self, x: &str, h: usize, oh: usize) -> String {
        if h == oh {
            return x.to_string();
        }
        if self.g.opset() >= 18 {
            let sizes = self.g.fresh("sizes");
            let sizes = self.g.init_i64(&sizes, &[1], &[oh as i64]);
            return self.g.op(
                "Resize",
                &[x, "", "", &sizes],
                vec![
                    ("axes", Attr::Ints(vec![2])),
                    ("mode", Attr::Str("linear".into())),
                    (
                        "coordinate_transformation_mode",
                        Attr::Str("pytorch_half_pixel".into()),
                    ),
                ],
            );
        }
        let ry = self.const_f32(&[oh, h], &freespace_train::ops::interp_matrix(h, oh));
        self.g.op("MatMul", &[&ry, x], vec![])
    }
}

/// Appends the all-MLP decode head to `feats` (`(value, channels, h, w)`, finest first) in
/// the folded form of the module docs; batch norm is folded too. Returns the logits value.
fn export_decoder(e: &mut Ex<'_>, feats: &[(String, usize, usize, usize)]) -> Result<String> {
    let (_, _, h0, w0) = feats.first().cloned().ok_or(ExportError::NoFeatures)?;
    let nst = feats.len();
    let dim = e.get("decode_head.linear_c.0.proj.weight")?.0[0];
    let (fs, fuse) = e.get("decode_head.linear_fuse.weight")?.clone();
    if fs.len() < 2 || fs[0] != dim || fs[1] != nst * dim {
        return Err(ExportError::WeightShape {
            name: "decode_head.linear_fuse.weight".into(),
            got: fs,
            want: format!("[{dim}, {}, 1, 1]", nst * dim),
        });
    }
    let g = |e: &Ex<'_>, n: &str| -> Result<Vec<f32>> {
        Ok(e.get(&format!("decode_head.batch_norm.{n}"))?.1.clone())
    };
    let (bw, bb, rm, rv) = (
        g(e, "weight")?,
        g(e, "bias")?,
        g(e, "running_mean")?,
        g(e, "running_var")?,
    );
    let scale: Vec<f64> = bw
        .iter()
        .zip(&rv)
        .map(|(w, v)| *w as f64 / (*v as f64 + segformer::BN_EPS).sqrt())
        .collect();
    // Folded per-stage matrices A_i = s ⊙ (F_i L_i) and the constant c = s ⊙ Σ F_i b_i + shift.
    let mut bias_sum = vec![0f64; dim];
    let mut mats = Vec::new();
    for (i, (_, c, _, _)) in feats.iter().enumerate() {
        let (ls, l) = e
            .get(&format!("decode_head.linear_c.{i}.proj.weight"))?
            .clone();
        if ls != [dim, *c] {
            return Err(ExportError::WeightShape {
                name: format!("decode_head.linear_c.{i}.proj.weight"),
                got: ls,
                want: format!("[{dim}, {c}]"),
            });
        }
        let b = e
            .get(&format!("decode_head.linear_c.{i}.proj.bias"))?
            .1
            .clone();
        // The concatenation is coarsest first, so stage i's block of fuse columns is nst-1-i.
        let off = (nst - 1 - i) * dim;
        let mut a = vec![0f32; dim * c];
        for o in 0..dim {
            let frow = &fuse[o * nst * dim + off..o * nst * dim + off + dim];
            for k in 0..*c {
                let mut acc = 0f64;
                for (j, f) in frow.iter().enumerate() {
                    acc += *f as f64 * l[j * c + k] as f64;
                }
                a[o * c + k] = (acc * scale[o]) as f32;
            }
            bias_sum[o] += frow
                .iter()
                .zip(&b)
                .map(|(f, bj)| *f as f64 * *bj as f64)
                .sum::<f64>();
        }
        mats.push(a);
    }
    let shift: Vec<f32> = (0..dim)
        .map(|o| (scale[o] * bias_sum[o] + bb[o] as f64 - rm[o] as f64 * scale[o]) as f32)
        .collect();
    // Each coarser stage is projected at its own resolution and upsampled along the height;
    // the width upsampling of all of them and their sum are then one matmul: the height-
    // upsampled maps concatenated along the width times the stacked width-interpolation
    // matrices. The constant rides on the coarsest stage (upsampling keeps constants).
    let finest = {
        let (v, c, h, w) = &feats[0];
        let t = e.reshape(v, &[0, *c as i64, (h * w) as i64]);
        let an = e.const_f32(&[dim, *c], &mats[0]);
        let t = e.g.op("MatMul", &[&an, &t], vec![]);
        let t = if nst == 1 {
            let sh = e.const_f32(&[dim, 1], &shift);
            e.g.op("Add", &[&t, &sh], vec![])
        } else {
            t
        };
        e.reshape(&t, &[0, dim as i64, h0 as i64, w0 as i64])
    };
    let mut parts = Vec::new();
    let mut rx_stack: Vec<f32> = Vec::new(); // [Σ w_i, w0], row-major
    for (i, (v, c, h, w)) in feats.iter().enumerate().skip(1).rev() {
        let t = e.reshape(v, &[0, *c as i64, (h * w) as i64]);
        let an = e.const_f32(&[dim, *c], &mats[i]);
        let mut t = e.g.op("MatMul", &[&an, &t], vec![]);
        if i == nst - 1 {
            let sh = e.const_f32(&[dim, 1], &shift);
            t = e.g.op("Add", &[&t, &sh], vec![]);
        }
        let t = e.reshape(&t, &[0, dim as i64, *h as i64, *w as i64]);
        parts.push(e.upsample_h(&t, *h, h0));
        let rx = freespace_train::ops::interp_matrix(*w, w0); // [w0, w]
        for k in 0..*w {
            rx_stack.extend((0..w0).map(|o| rx[o * w + k]));
        }
    }
    let y = if parts.is_empty() {
        finest
    } else {
        let refs: Vec<&str> = parts.iter().map(String::as_str).collect();
        let cat = if refs.len() == 1 {
            parts[0].clone()
        } else {
            e.g.op("Concat", &refs, vec![("axis", Attr::Int(3))])
        };
        let kw = rx_stack.len() / w0;
        let rxs = e.const_f32(&[kw, w0], &rx_stack);
        let up = e.g.op("MatMul", &[&cat, &rxs], vec![]);
        e.g.op("Add", &[&finest, &up], vec![])
    };
    let y = e.g.op("Relu", &[&y], vec![]);
    let wn = e.init("decode_head.classifier.weight")?;
    let bn = e.init("decode_head.classifier.bias")?;
    Ok(e.g.node(
        "Conv",
        &[&y, &wn, &bn],
        &["logits"],
        vec![("kernel_shape", Attr::Ints(vec![1, 1]))],
    ))
}

/// Renames the classifier's output to `ade_logits` and makes `logits` the two group logits of
/// [`freespace_train::ops::group_logits`]: `ReduceLogSumExp` over the gathered not-free and
/// free classes.
fn group_classifier(g: &mut GraphBuilder, free: &[usize], k: usize) {
    for n in g.graph_mut().node.iter_mut() {
        for o in n.output.iter_mut().filter(|o| *o == "logits") {
            *o = "ade_logits".into();
        }
    }
    let f: Vec<i64> = free.iter().filter(|&&c| c < k).map(|&c| c as i64).collect();
    let o: Vec<i64> = (0..k as i64).filter(|c| !f.contains(c)).collect();
    let axes = g.constant_i64(&[1], &[1]);
    let mut lse = |idx: &[i64]| {
        let i = g.constant_i64(&[idx.len() as i64], idx);
        let x = g.op("Gather", &["ade_logits", &i], vec![("axis", Attr::Int(1))]);
        g.op("ReduceLogSumExp", &[&x, &axes], vec![("keepdims", Attr::Int(1))])
    };
    let (lo, lf) = (lse(&o), lse(&f));
    g.node("Concat", &[&lo, &lf], &["logits"], vec![("axis", Attr::Int(1))]);
}

/// Exports SegFormer weights (HF names) as an ONNX graph: input `pixel_values` `[N,3,S,S]`
/// (ImageNet-normalised; `N` symbolic, [`BATCH_DIM`]), output `logits` `[N,K,S/4,S/4]`;
/// opset 20 (for `Gelu`).
pub fn export_segformer(
    cfg: &SegformerConfig,
    host: &[(String, Vec<usize>, Vec<f32>)],
    size: usize,
) -> Result<OnnxModel> {
    let w: Weights = host
        .iter()
        .map(|(n, s, d)| (n.clone(), (s.clone(), d.clone())))
        .collect();
    let mut e = Ex {
        g: GraphBuilder::new("segformer_b0", 20),
        w: &w,
    };
    e.g.input(
        "pixel_values",
        FLOAT,
        &[
            Dim::Param(BATCH_DIM.into()),
            Dim::Fixed(3),
            Dim::Fixed(size as i64),
            Dim::Fixed(size as i64),
        ],
    );
    let mut x = "pixel_values".to_string();
    let (mut hh, mut ww) = (size, size);
    let mut feats = Vec::new();
    for i in 0..cfg.hidden_sizes.len() {
        let c = cfg.hidden_sizes[i];
        let (k, s) = (cfg.patch_sizes[i], cfg.strides[i]);
        let pe = format!("segformer.encoder.patch_embeddings.{i}");
        let y = e.conv(&x, &format!("{pe}.proj"), k, s, k / 2, 1)?;
        hh = (hh + 2 * (k / 2) - k) / s + 1;
        ww = (ww + 2 * (k / 2) - k) / s + 1;
        let n = (hh * ww) as i64;
        let t = e.reshape(&y, &[0, c as i64, n]);
        let t = e.transpose(&t, &[0, 2, 1]);
        let mut t = e.layer_norm(&t, &format!("{pe}.layer_norm"), segformer::LN_EPS)?;
        let heads = cfg.num_heads[i];
        let d = c / heads;
        let sr = cfg.sr_ratios[i];
        for j in 0..cfg.depths[i] {
            let b = format!("segformer.encoder.block.{i}.{j}");
            let xn = e.layer_norm(&t, &format!("{b}.layer_norm_1"), segformer::LN_EPS)?;
            let q = e.heads(
                &xn,
                &format!("{b}.attention.self.query"),
                n,
                heads,
                d,
                &[0, 2, 1, 3],
            )?;
            let (kv, nk) = if sr > 1 {
                let m = e.transpose(&xn, &[0, 2, 1]);
                let m = e.reshape(&m, &[0, c as i64, hh as i64, ww as i64]);
                let m = e.conv(&m, &format!("{b}.attention.self.sr"), sr, sr, 0, 1)?;
                let nk = ((hh / sr) * (ww / sr)) as i64;
                let m = e.reshape(&m, &[0, c as i64, nk]);
                let m = e.transpose(&m, &[0, 2, 1]);
                (
                    e.layer_norm(
                        &m,
                        &format!("{b}.attention.self.layer_norm"),
                        segformer::LN_EPS,
                    )?,
                    nk,
                )
            } else {
                (xn.clone(), n)
            };
            let k_ = e.heads(
                &kv,
                &format!("{b}.attention.self.key"),
                nk,
                heads,
                d,
                &[0, 2, 3, 1],
            )?;
            let v = e.heads(
                &kv,
                &format!("{b}.attention.self.value"),
                nk,
                heads,
                d,
                &[0, 2, 1, 3],
            )?;
            let sc = e.g.op("MatMul", &[&q, &k_], vec![]);
            let scale = e.const_f32(&[], &[1.0 / (d as f32).sqrt()]);
            let sc = e.g.op("Mul", &[&sc, &scale], vec![]);
            let pr = e.g.op("Softmax", &[&sc], vec![("axis", Attr::Int(-1))]);
            let ctx = e.g.op("MatMul", &[&pr, &v], vec![]);
            let ctx = e.transpose(&ctx, &[0, 2, 1, 3]);
            let ctx = e.reshape(&ctx, &[0, n, c as i64]);
            let att = e.linear(
                &ctx,
                &format!("{b}.attention.output.dense.weight"),
                Some(&format!("{b}.attention.output.dense.bias")),
            )?;
            t = e.g.op("Add", &[&t, &att], vec![]);
            let xn = e.layer_norm(&t, &format!("{b}.layer_norm_2"), segformer::LN_EPS)?;
            // Mix-FFN channels-first, so the transposes move C channels, not 4C.
            let hid = e.get(&format!("{b}.mlp.dense1.weight"))?.0[0];
            let m = e.transpose(&xn, &[0, 2, 1]);
            let m = e.linear_cf(
                &m,
                &format!("{b}.mlp.dense1.weight"),
                &format!("{b}.mlp.dense1.bias"),
            )?;
            let m = e.reshape(&m, &[0, hid as i64, hh as i64, ww as i64]);
            let m = e.conv(&m, &format!("{b}.mlp.dwconv.dwconv"), 3, 1, 1, hid)?;
            // Exact (erf) GELU, the opset-20 operator.
            let m = e.g.op(
                "Gelu",
                &[&m],
                vec![("approximate", Attr::Str("none".into()))],
            );
            let m = e.reshape(&m, &[0, hid as i64, n]);
            let m = e.linear_cf(
                &m,
                &format!("{b}.mlp.dense2.weight"),
                &format!("{b}.mlp.dense2.bias"),
            )?;
            let h2 = e.transpose(&m, &[0, 2, 1]);
            t = e.g.op("Add", &[&t, &h2], vec![]);
        }
        let t = e.layer_norm(
            &t,
            &format!("segformer.encoder.layer_norm.{i}"),
            segformer::STAGE_LN_EPS,
        )?;
        let t = e.transpose(&t, &[0, 2, 1]);
        x = e.reshape(&t, &[0, c as i64, hh as i64, ww as i64]);
        feats.push((x.clone(), c, hh, ww));
    }
    export_decoder(&mut e, &feats)?;
    if !cfg.free_classes.is_empty() {
        group_classifier(&mut e.g, &cfg.free_classes, cfg.num_labels);
    }
    let k = cfg.output_classes() as i64;
    let (oh, ow) = (feats[0].2 as i64, feats[0].3 as i64);
    e.g.output(
        "logits",
        FLOAT,
        &[
            Dim::Param(BATCH_DIM.into()),
            Dim::Fixed(k),
            Dim::Fixed(oh),
            Dim::Fixed(ow),
        ],
    );
    Ok(e.g.build())
}

#[cfg(test)]
mod tests {
    use super::*;
    use freespace_train::candle_core::{Device, Tensor};
    use freespace_train::head;
    use freespace_train::segformer::Mode;

    #[test]
    fn exported_segformer_matches_rust_forward_through_ort() {
        if !freespace_labeller::runtime::available_or_skip(
            "exported_segformer_matches_rust_forward_through_ort",
        ) {
            return;
        }
        // The last one: a 6-class classifier grouped into free {1, 4} and not free.
        let grouped = SegformerConfig { free_classes: vec![1, 4], ..SegformerConfig::tiny(6) };
        for (cfg, size) in [
            (SegformerConfig::tiny(2), 64usize),
            (SegformerConfig::b0(2), 64),
            (grouped, 64),
        ] {
            let p = cfg.init(11).unwrap();
            // Non-trivial batch-norm statistics.
            p.var("decode_head.batch_norm.running_mean")
                .unwrap()
                .set(&Tensor::full(0.1f32, cfg.decoder_hidden_size, &Device::Cpu).unwrap())
                .unwrap();
            p.var("decode_head.batch_norm.running_var")
                .unwrap()
                .set(&Tensor::full(0.5f32, cfg.decoder_hidden_size, &Device::Cpu).unwrap())
                .unwrap();
            let mut rng = freespace_train::rng::Rng::new(2);
            let xs: Vec<f32> = (0..3 * size * size).map(|_| rng.normal()).collect();
            let x = Tensor::from_vec(xs.clone(), (1, 3, size, size), &Device::Cpu).unwrap();
            let xs2 = xs.clone();
            let want = segformer::forward(&cfg, &p, &x, Mode::Eval)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let m = export_segformer(&cfg, &p.to_host().unwrap(), size).unwrap();
            let mut s = freespace_labeller::runtime::session_from_bytes(
                &m.to_bytes(),
                &freespace_labeller::runtime::SessionConfig::with_threads(1),
            )
            .unwrap();
            let t =
                ort::value::Tensor::from_array(([1usize, 3, size, size], xs.into_boxed_slice()))
                    .unwrap();
            let out = s.run(ort::inputs!["pixel_values" => t]).unwrap();
            let (shape, got) = out["logits"].try_extract_tensor::<f32>().unwrap();
            assert_eq!(
                shape.as_ref(),
                &[1, 2, (size / 4) as i64, (size / 4) as i64]
            );
            let d = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(d <= 1e-3, "max abs logit difference {d}");
            drop(out);
            // The batch dimension is symbolic: two images in one run give each one's logits.
            let mut rng = freespace_train::rng::Rng::new(3);
            let ys: Vec<f32> = (0..3 * size * size).map(|_| rng.normal()).collect();
            let y = Tensor::from_vec(ys.clone(), (1, 3, size, size), &Device::Cpu).unwrap();
            let want_y = segformer::forward(&cfg, &p, &y, Mode::Eval)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let both: Vec<f32> = xs2.iter().chain(&ys).copied().collect();
            let t =
                ort::value::Tensor::from_array(([2usize, 3, size, size], both.into_boxed_slice()))
                    .unwrap();
            let out = s.run(ort::inputs!["pixel_values" => t]).unwrap();
            let (shape, got) = out["logits"].try_extract_tensor::<f32>().unwrap();
            assert_eq!(shape[0], 2);
            let d = got
                .iter()
                .zip(want.iter().chain(&want_y))
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(d <= 1e-3, "batch of two: max abs logit difference {d}");
        }
    }

    #[test]
    fn missing_and_misshapen_weights_are_named() {
        let cfg = SegformerConfig::tiny(2);
        let p = cfg.init(1).unwrap();
        let mut host = p.to_host().unwrap();
        host.retain(|(n, _, _)| n != "decode_head.linear_fuse.weight");
        let e = export_segformer(&cfg, &host, 32).unwrap_err();
        assert!(
            e.to_string().contains("decode_head.linear_fuse.weight"),
            "{e}"
        );
        let mut host = p.to_host().unwrap();
        for (n, s, d) in host.iter_mut() {
            if n == "decode_head.linear_c.0.proj.weight" {
                s.reverse();
                let _ = d;
            }
        }
        let e = export_segformer(&cfg, &host, 32).unwrap_err();
        assert!(matches!(e, ExportError::WeightShape { .. }), "{e}");
    }

    #[test]
    fn manifest_parses_as_segmenter() {
        let m = segformer_manifest("model.onnx", 224);
        let m =
            freespace_labeller::models::Manifest::parse(&m.to_toml(), Path::new("manifest.toml"))
                .unwrap();
        assert_eq!(
            m.input.size,
            SizePolicy::Fixed {
                width: 224,
                height: 224
            }
        );
        assert_eq!(m.role, freespace_labeller::models::Role::Segmenter);
        assert_eq!(m.segmenter.unwrap().free_class, 1);
    }

    #[test]
    fn exported_frozen_head_matches_rust_head_through_ort() {
        if !freespace_labeller::runtime::available_or_skip(
            "exported_frozen_head_matches_rust_head_through_ort",
        ) {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let bb = crate::fixtures::cnn("image", &["feat_a", "feat_b"], 8, 4);
        let bb_path = dir.path().join("bb.onnx");
        bb.save(&bb_path).unwrap();
        let manifest = Manifest::parse(
            "role = \"features\"\nfile = \"bb.onnx\"\n[input]\nname = \"image\"\nrange = \"byte\"\nsize = { policy = \"multiple_of\", multiple = 16, long_side = 64 }\n[features]\noutputs = [\"feat_a\", \"feat_b\"]\nkind = \"cnn_map\"\n",
            &dir.path().join("manifest.toml"),
        )
        .unwrap();
        let size = 64;
        let p = head::init_head(&[4, 4], 16, 5).unwrap();
        p.var("decode_head.batch_norm.running_var")
            .unwrap()
            .set(&Tensor::full(0.3f32, 16, &Device::Cpu).unwrap())
            .unwrap();
        let m = export_frozen_head(&bb_path, &manifest, &p.to_host().unwrap(), size).unwrap();
        let mut rng = freespace_train::rng::Rng::new(9);
        let xs: Vec<f32> = (0..3 * size * size)
            .map(|_| rng.uniform() * 255.0)
            .collect();
        let cfg = freespace_labeller::runtime::SessionConfig::with_threads(1);
        // Features from the backbone alone, head in Rust.
        let mut sb = freespace_labeller::runtime::session_from_bytes(&bb.to_bytes(), &cfg).unwrap();
        let t = ort::value::Tensor::from_array((
            [1usize, 3, size, size],
            xs.clone().into_boxed_slice(),
        ))
        .unwrap();
        let out = sb.run(ort::inputs!["image" => t]).unwrap();
        let mut feats = Vec::new();
        for n in ["feat_a", "feat_b"] {
            let (shape, d) = out[n].try_extract_tensor::<f32>().unwrap();
            let dims: Vec<usize> = shape.iter().map(|&v| v as usize).collect();
            feats.push(Tensor::from_vec(d.to_vec(), dims, &Device::Cpu).unwrap());
        }
        let want = segformer::decoder(&p, &feats, Mode::Eval)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let mut s = freespace_labeller::runtime::session_from_bytes(&m.to_bytes(), &cfg).unwrap();
        let t = ort::value::Tensor::from_array(([1usize, 3, size, size], xs.into_boxed_slice()))
            .unwrap();
        let out = s.run(ort::inputs!["image" => t]).unwrap();
        assert_eq!(out.len(), 1);
        let (shape, got) = out["logits"].try_extract_tensor::<f32>().unwrap();
        assert_eq!(shape.as_ref(), &[1, 2, 8, 8]);
        let d = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(d <= 1e-3, "max abs logit difference {d}");
    }
}
