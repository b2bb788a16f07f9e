//! Tests of the DeepLab reading and export against ONNX Runtime (the shared model when present).

use std::path::{Path, PathBuf};

use freespace_labeller::models::manifest::presets;
use freespace_labeller::models::{preprocess, SegmenterModel, SemanticPriorModel};
use freespace_labeller::runtime::{available_or_skip, session_from_bytes, SessionConfig};
use freespace_train::candle_core::{Device, Tensor};
use freespace_train::deeplab::{self, DeeplabConfig};

use super::deeplab::{
    export, export_features, export_prior, export_walkable_segmenter, manifest, read_graph,
    rewrite_output_stride, OutputStride,
};
use crate::{data_type, Dim, OnnxModel};

fn shared_deeplab(test: &str) -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/models/deeplabv3_mnv2_ade20k.onnx");
    if !p.is_file() {
        eprintln!("SKIP {test}: ../shared/models/deeplabv3_mnv2_ade20k.onnx is absent");
        return None;
    }
    available_or_skip(test).then_some(p)
}

fn cfg() -> DeeplabConfig {
    DeeplabConfig::new(presets::ADE20K_WALKABLE.to_vec())
}

/// A procedural scene stretched to `size`², as `[1,3,S,S]` in [-1, 1].
fn scene_input(seed: u64, size: usize) -> Vec<f32> {
    let img = crate::quantize::procedural_scenes(seed as usize + 1)
        .pop()
        .expect("scene");
    let img = preprocess::resize_rgb(&img, size, size);
    let n = size * size;
    let mut x = vec![0f32; 3 * n];
    for (i, px) in img.as_raw().chunks_exact(3).enumerate() {
        for c in 0..3 {
            x[c * n + i] = px[c] as f32 / 127.5 - 1.0;
        }
    }
    x
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn run_ort(m: &OnnxModel, x: &[f32], size: usize, outs: &[&str]) -> Vec<(Vec<i64>, Vec<f32>)> {
    let mut s =
        session_from_bytes(&m.to_bytes(), &SessionConfig::with_threads(2)).expect("session");
    let t =
        ort::value::Tensor::from_array(([1usize, 3, size, size], x.to_vec().into_boxed_slice()))
            .expect("tensor");
    let res = s.run(ort::inputs!["image" => t]).expect("run");
    outs.iter()
        .map(|o| {
            let (shape, d) = res[*o].try_extract_tensor::<f32>().expect("output");
            (shape.to_vec(), d.to_vec())
        })
        .collect()
}

/// (a) The candle network on the weights read from the graph against ONNX Runtime on the
/// original file (its int8 `DequantizeLinear` weights and space-to-batch chains as they are):
/// features, 151 logits at 129² and the final 513² logits, max abs difference ≤ 1e-3; and the
/// grouped free-space probability equals the summed walkable-class softmax.
#[test]
fn shared_deeplab_candle_forward_matches_ort_on_the_original_graph() {
    let name = "shared_deeplab_candle_forward_matches_ort_on_the_original_graph";
    let Some(src) = shared_deeplab(name) else {
        return;
    };
    let dg = read_graph(&src).expect("read");
    assert_eq!(
        dg.folded_affine.len(),
        10,
        "the ten dilated depth-wise convs' Mul/Add"
    );
    let c = cfg();
    let p = c.load(&dg.tensors).expect("load");
    let size = 513;
    let x = scene_input(3, size);
    let xt = Tensor::from_vec(x.clone(), (1, 3, size, size), &Device::Cpu).unwrap();
    let o = deeplab::forward_parts(&c, &p, &xt).expect("forward");
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mut orig = OnnxModel::load(&src).expect("load original");
    let cls_out = dg.model.graph().node
        [dg.nodes.iter().find(|(n, _)| n == "classifier").unwrap().1]
        .output[0]
        .clone();
    orig.add_output(
        &cls_out,
        data_type::FLOAT,
        &[
            Dim::Fixed(1),
            Dim::Fixed(151),
            Dim::Fixed(129),
            Dim::Fixed(129),
        ],
    )
    .unwrap();
    let r = run_ort(&orig, &x, size, &["features", &cls_out, "logits"]);
    let df = max_abs(&flat(&o.features), &r[0].1);
    let dz = max_abs(&flat(&o.ade_logits), &r[1].1);
    let full = deeplab::resize_align_corners(&o.ade_logits, size, size).unwrap();
    let dl = max_abs(&flat(&full), &r[2].1);
    let zmax = r[1].1.iter().fold(0f32, |a, v| a.max(v.abs()));
    eprintln!("candle vs ORT (original graph, 513²): features {df:.2e}, 129² logits {dz:.2e}, 513² logits {dl:.2e} (|logit| up to {zmax:.1})");
    assert!(df <= 1e-3 && dz <= 1e-3 && dl <= 1e-3, "{df} {dz} {dl}");
    // The grouped head's probability is the prior's: Σ softmax over the walkable classes.
    let g = deeplab::group_logits(&c, &o.ade_logits).unwrap();
    let pf = flat(&deeplab::free_probability(&g).unwrap());
    let n = 129 * 129;
    let z = &r[1].1;
    let mut worst = 0f32;
    for i in 0..n {
        let m = (0..151)
            .map(|k| z[k * n + i])
            .fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = (0..151).map(|k| (z[k * n + i] - m).exp()).collect();
        let tot: f32 = e.iter().sum();
        let pw: f32 = c.free_classes.iter().map(|&k| e[k]).sum::<f32>() / tot;
        worst = worst.max((pw - pf[i]).abs());
    }
    eprintln!("grouped P(free) vs ORT's summed walkable softmax: max |dP| {worst:.2e}");
    assert!(worst <= 1e-4, "{worst}");
}

fn iou(pred: &[bool], gt: &[bool]) -> f64 {
    let i = pred.iter().zip(gt).filter(|(a, b)| **a && **b).count();
    let u = pred.iter().zip(gt).filter(|(a, b)| **a || **b).count();
    if u == 0 {
        1.0
    } else {
        i as f64 / u as f64
    }
}

/// (b) Before fine-tuning, the exported segmenter (ADE-initialised 2-class head) gives the
/// labeller's walkable-ground prior: same free-space probability through `SegmenterModel` as
/// `SemanticPriorModel` gives on the imported graph, and the same IoU against the scene's
/// ground truth, on procedural scenes of two aspect ratios.
#[test]
fn shared_deeplab_at_init_equals_the_walkable_ground_prior() {
    let name = "shared_deeplab_at_init_equals_the_walkable_ground_prior";
    let Some(src) = shared_deeplab(name) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    // The prior as `models import` installs it.
    let prior_dir = tmp.path().join("prior");
    std::fs::create_dir_all(&prior_dir).unwrap();
    let mut imported = OnnxModel::load(&src).unwrap();
    crate::import::apply_edits("deeplabv3_ade20k", &mut imported).unwrap();
    imported.save(&prior_dir.join("model.onnx")).unwrap();
    presets::deeplab_prior().save(&prior_dir).unwrap();
    // The fine-tuning start point, exported.
    let c = cfg();
    let dg = read_graph(&src).unwrap();
    let seg_dir = tmp.path().join("seg");
    export(&src, &c, &dg.tensors, 513)
        .unwrap()
        .save(&seg_dir.join("model.onnx"))
        .unwrap();
    manifest("model.onnx", 513).save(&seg_dir).unwrap();
    let sc = SessionConfig::with_threads(2);
    let mut prior = SemanticPriorModel::open(&prior_dir, &sc).unwrap();
    let mut seg = SegmenterModel::open(&seg_dir, &sc).unwrap();
    for (seed, w, h) in [(0u64, 640usize, 480usize), (1, 480, 640)] {
        let params = freespace_core::scene::SceneParams {
            seed,
            width: w,
            height: h,
            ..Default::default()
        };
        let scene = freespace_core::scene::render(&params);
        let a = prior.predict(&scene.rgb).unwrap();
        let b = seg.predict(&scene.rgb).unwrap();
        let gt: Vec<bool> = scene.free.as_slice().to_vec();
        let pa: Vec<bool> = a.probability.iter().map(|&v| v > 0.5).collect();
        let pb: Vec<bool> = b.probability.iter().map(|&v| v > 0.5).collect();
        let dmax = max_abs(&a.probability, &b.probability);
        let dmean = a
            .probability
            .iter()
            .zip(&b.probability)
            .map(|(x, y)| (x - y).abs() as f64)
            .sum::<f64>()
            / a.probability.len() as f64;
        let (ia, ib, agree) = (iou(&pa, &gt), iou(&pb, &gt), iou(&pa, &pb));
        eprintln!("scene {seed} {w}x{h}: prior IoU {ia:.4}, fine-tune start IoU {ib:.4}, masks agree (IoU) {agree:.4}, |dP| mean {dmean:.2e} max {dmax:.3}");
        assert!((ia - ib).abs() <= 1e-3, "{ia} vs {ib}");
        assert!(agree >= 0.999 && dmax <= 1e-3, "{agree} {dmax}");
    }
}

/// (5) The export runs the trained architecture: perturbed (as if trained) weights, exported at
/// 321², give ONNX Runtime free-space logits (81² cells) within 1e-3 of the candle forward.
#[test]
fn shared_deeplab_export_matches_candle_forward() {
    let name = "shared_deeplab_export_matches_candle_forward";
    let Some(src) = shared_deeplab(name) else {
        return;
    };
    let c = cfg();
    let dg = read_graph(&src).unwrap();
    let mut host = dg.tensors.clone();
    let mut rng = freespace_train::rng::Rng::new(4);
    for (n, _, d) in host.iter_mut() {
        if c.trains(n.trim_end_matches(".weight").trim_end_matches(".bias")) {
            let scale = d.iter().map(|v| v.abs()).fold(0f32, f32::max) * 0.05;
            for v in d.iter_mut() {
                *v += rng.normal() * scale;
            }
        }
    }
    let p = c.load(&host).unwrap();
    let size = 321;
    let m = export(&src, &c, &host, size).unwrap();
    let x = scene_input(5, size);
    let xt = Tensor::from_vec(x.clone(), (1, 3, size, size), &Device::Cpu).unwrap();
    let o = deeplab::forward_parts(&c, &p, &xt).unwrap();
    let want = deeplab::group_logits(&c, &o.ade_logits)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let r = run_ort(&m, &x, size, &["logits"]);
    let q = deeplab::logit_size(size) as i64;
    assert_eq!(r[0].0, vec![1, 2, q, q]);
    let d = max_abs(&r[0].1, &want);
    eprintln!("export at {size}² vs candle: max abs logit difference {d:.2e}");
    assert!(d <= 1e-3, "{d}");
    // The `models import`ed file (float weights, dilated convs, `logits` = the classifier's
    // 129² output) reads to the same tensors and exports the same model.
    let tmp = tempfile::tempdir().unwrap();
    let mut imported = OnnxModel::load(&src).unwrap();
    crate::import::apply_edits("deeplabv3_ade20k", &mut imported).unwrap();
    let ip = tmp.path().join("imported.onnx");
    imported.save(&ip).unwrap();
    let di = read_graph(&ip).unwrap();
    assert_eq!(di.tensors.len(), dg.tensors.len());
    for ((n, _, a), (_, _, b)) in dg.tensors.iter().zip(&di.tensors) {
        assert!(max_abs(a, b) <= 1e-6, "{n}");
    }
    let r2 = run_ort(
        &export(&ip, &c, &host, size).unwrap(),
        &x,
        size,
        &["logits"],
    );
    let d2 = max_abs(&r2[0].1, &want);
    assert!(d2 <= 1e-3, "export from the imported graph: {d2}");
    let man = manifest("model.onnx", size);
    let back =
        freespace_labeller::models::Manifest::parse(&man.to_toml(), Path::new("manifest.toml"))
            .unwrap();
    assert_eq!(back.role, freespace_labeller::models::Role::Segmenter);
}

/// The features export: at 513² it reproduces the original graph's `features` output; at
/// 257² (what a fast frozen-head student runs) it equals the candle network's features on the
/// same input, `[1, 256, 65, 65]`.
#[test]
fn shared_deeplab_features_export_at_other_sizes_matches_the_network() {
    let name = "shared_deeplab_features_export_at_other_sizes_matches_the_network";
    let Some(src) = shared_deeplab(name) else {
        return;
    };
    let x = scene_input(7, 513);
    let orig = OnnxModel::load(&src).unwrap();
    let want = run_ort(&orig, &x, 513, &["features"]);
    let got = run_ort(&export_features(&src, (513, 513), OutputStride::Eight).unwrap(), &x, 513, &["features"]);
    assert_eq!(got[0].0, want[0].0);
    let d513 = max_abs(&got[0].1, &want[0].1);
    let c = cfg();
    let dg = read_graph(&src).unwrap();
    let p = c.load(&dg.tensors).unwrap();
    let size = 257;
    let x = scene_input(7, size);
    let xt = Tensor::from_vec(x.clone(), (1, 3, size, size), &Device::Cpu).unwrap();
    let o = deeplab::forward_parts(&c, &p, &xt).unwrap();
    let r = run_ort(&export_features(&src, (size, size), OutputStride::Eight).unwrap(), &x, size, &["features"]);
    assert_eq!(r[0].0, vec![1, 256, 65, 65]);
    let d257 = max_abs(&r[0].1, &o.features.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    eprintln!("features export vs original graph at 513²: {d513:.2e}; vs candle at 257²: {d257:.2e}");
    assert!(d513 <= 1e-4 && d257 <= 1e-3, "{d513} {d257}");
    assert!(export_features(&src, (256, 256), OutputStride::Eight).unwrap_err().to_string().contains("8k + 1"));
}

/// Output stride 16: the rewritten graph runs at 257² with features `[1, 256, 65, 65]` (the
/// decoder still at stride 4), and its features stay those of the published stride-8 graph
/// (per-cell cosine similarity ≥ 0.95 on average on a rendered scene, measured 0.988: the same network with its
/// dilation undone, not another one); sides that are not 16k + 1 are refused.
#[test]
fn shared_deeplab_features_at_output_stride_16_keep_the_features() {
    let name = "shared_deeplab_features_at_output_stride_16_keep_the_features";
    let Some(src) = shared_deeplab(name) else {
        return;
    };
    let size = 257;
    let x = scene_input(9, size);
    let a = run_ort(&export_features(&src, (size, size), OutputStride::Eight).unwrap(), &x, size, &["features"]);
    let b = run_ort(&export_features(&src, (size, size), OutputStride::Sixteen).unwrap(), &x, size, &["features"]);
    assert_eq!(b[0].0, vec![1, 256, 65, 65]);
    let n = 65 * 65;
    let (fa, fb) = (&a[0].1, &b[0].1);
    let mut mean_cos = 0f64;
    for i in 0..n {
        let (mut ab, mut aa, mut bb) = (0f64, 0f64, 0f64);
        for c in 0..256 {
            let (u, v) = (fa[c * n + i] as f64, fb[c * n + i] as f64);
            ab += u * v;
            aa += u * u;
            bb += v * v;
        }
        mean_cos += ab / (aa.sqrt() * bb.sqrt()).max(1e-12);
    }
    mean_cos /= n as f64;
    eprintln!("features at output stride 16 vs 8, 257²: mean per-cell cosine {mean_cos:.3}");
    assert!(mean_cos >= 0.95, "{mean_cos}");
    let e = export_features(&src, (249, 249), OutputStride::Sixteen).unwrap_err().to_string();
    assert!(e.contains("16k + 1"), "{e}");
}

/// The imported prior at output stride 16: same outputs (`logits` `[1,151,129,129]`), and its
/// walkable-ground decision agrees with the published stride 8 on ≥ 97 % of the cells of a
/// rendered scene.
#[test]
fn shared_deeplab_prior_at_output_stride_16_keeps_its_decisions() {
    let name = "shared_deeplab_prior_at_output_stride_16_keeps_its_decisions";
    let Some(src) = shared_deeplab(name) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let mut imported = OnnxModel::load(&src).unwrap();
    crate::import::apply_edits("deeplabv3_ade20k", &mut imported).unwrap();
    let ip = tmp.path().join("imported.onnx");
    imported.save(&ip).unwrap();
    let x = scene_input(11, 513);
    let a = run_ort(&imported, &x, 513, &["logits"]);
    let b = run_ort(&rewrite_output_stride(&ip, 513, OutputStride::Sixteen).unwrap(), &x, 513, &["logits"]);
    assert_eq!(b[0].0, a[0].0);
    let n = 129 * 129;
    let walk = presets::ADE20K_WALKABLE;
    let free = |z: &[f32], i: usize| {
        let m = (0..151).map(|k| z[k * n + i]).fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = (0..151).map(|k| (z[k * n + i] - m).exp()).collect();
        walk.iter().map(|&k| e[k]).sum::<f32>() / e.iter().sum::<f32>() > 0.5
    };
    let agree = (0..n).filter(|&i| free(&a[0].1, i) == free(&b[0].1, i)).count() as f64 / n as f64;
    let frac = (0..n).filter(|&i| free(&a[0].1, i)).count() as f64 / n as f64;
    eprintln!("prior at stride 16 vs 8: walkable decision agrees on {:.1} % of cells ({:.1} % walkable)", agree * 100.0, frac * 100.0);
    assert!(agree >= 0.97 && frac > 0.05, "{agree} {frac}");
}

/// A frozen-head run on the fixed-513² DeepLab features folder at another size: an `8k + 1`
/// size passes the check (the graph is rewritten at open), any other size is refused before
/// any work with the sizes that work.
#[test]
fn shared_deeplab_features_folder_serves_8k_plus_1_sizes() {
    let name = "shared_deeplab_features_folder_serves_8k_plus_1_sizes";
    let Some(src) = shared_deeplab(name) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    presets::deeplab_features(&src.display().to_string())
        .save(tmp.path())
        .unwrap();
    assert!(crate::frozen_head::check(tmp.path(), 513).is_ok());
    assert!(crate::frozen_head::check(tmp.path(), 257).is_ok());
    let e = crate::frozen_head::check(tmp.path(), 256).unwrap_err().to_string();
    assert!(e.contains("8k + 1") && e.contains("--size 225, 257"), "{e}");
    let bb = crate::frozen_head::FeatureBackbone::open(tmp.path(), 257, 1).unwrap();
    assert_eq!(bb.resized_from(), Some(513));
}

/// Without the shared model: another graph is refused with a message naming the missing
/// convolution, and a size that is not `8k + 1` is refused before any reading.
#[test]
fn deeplab_reading_refuses_other_graphs_and_sizes() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("cnn.onnx");
    crate::fixtures::cnn("image", &["feat_a"], 8, 4)
        .save(&p)
        .unwrap();
    let e = read_graph(&p).unwrap_err().to_string();
    assert!(
        e.contains("no Conv with 3 → 32 channels") && e.contains("cnn.onnx"),
        "{e}"
    );
    let e = export(&p, &cfg(), &[], 320).unwrap_err().to_string();
    assert!(e.contains("8k + 1"), "{e}");
}

/// The realtime profile's prior twin ([`export_prior`], written by
/// [`crate::import::derive_realtime_priors`]): at 513² it gives the imported prior's floor
/// probability through `SemanticPriorModel` (the 2-class grouping is exact), and at the
/// landscape 385 × 289 ONNX Runtime's grouped logits equal the candle forward at that size (the
/// size edits are right for unequal sides). The derive step writes it once, leaves it alone
/// when fresh, and derives no walkable segmenter from it.
#[test]
fn shared_deeplab_prior_twin_equals_the_prior_and_runs_at_a_landscape_size() {
    let name = "shared_deeplab_prior_twin_equals_the_prior_and_runs_at_a_landscape_size";
    let Some(src) = shared_deeplab(name) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let models = tmp.path();
    let prior_dir = models.join("deeplabv3_ade20k");
    std::fs::create_dir_all(&prior_dir).unwrap();
    let mut imported = OnnxModel::load(&src).unwrap();
    crate::import::apply_edits("deeplabv3_ade20k", &mut imported).unwrap();
    imported.save(&prior_dir.join("model.onnx")).unwrap();
    presets::deeplab_prior().save(&prior_dir).unwrap();
    // (a) 513²: the same probability as the 151-class prior.
    let (m, man) = export_prior(&prior_dir, 513, 513, OutputStride::Eight, "model.onnx").unwrap();
    let same = models.join("twin513");
    m.save(&same.join("model.onnx")).unwrap();
    man.save(&same).unwrap();
    let sc = SessionConfig::with_threads(2);
    let mut prior = SemanticPriorModel::open(&prior_dir, &sc).unwrap();
    let mut twin = SemanticPriorModel::open(&same, &sc).unwrap();
    for (seed, w, h) in [(0u64, 640usize, 480usize), (1, 480, 640)] {
        let scene = freespace_core::scene::render(&freespace_core::scene::SceneParams {
            seed,
            width: w,
            height: h,
            ..Default::default()
        });
        let a = prior.predict(&scene.rgb).unwrap().probability;
        let b = twin.predict(&scene.rgb).unwrap().probability;
        let d = max_abs(&a, &b);
        eprintln!("scene {seed} {w}x{h}: twin at 513² vs prior, max |dP| {d:.2e}");
        assert!(d <= 1e-3, "{d}");
    }
    // (b) 385 × 289 against candle.
    let (w, h) = (385usize, 289usize);
    let (m, man) = export_prior(&prior_dir, w, h, OutputStride::Eight, "model.onnx").unwrap();
    assert_eq!(
        man.input.size,
        freespace_labeller::models::manifest::SizePolicy::Fixed { width: 385, height: 289 }
    );
    let img = crate::quantize::procedural_scenes(3).pop().expect("scene");
    let img = preprocess::resize_rgb(&img, w, h);
    let n = w * h;
    let mut x = vec![0f32; 3 * n];
    for (i, px) in img.as_raw().chunks_exact(3).enumerate() {
        for c in 0..3 {
            x[c * n + i] = px[c] as f32 / 127.5 - 1.0;
        }
    }
    let mut s = session_from_bytes(&m.to_bytes(), &sc).expect("session");
    let t = ort::value::Tensor::from_array(([1usize, 3, h, w], x.clone().into_boxed_slice())).unwrap();
    let res = s.run(ort::inputs!["image" => t]).unwrap();
    let (shape, got) = res["logits"].try_extract_tensor::<f32>().unwrap();
    let (qw, qh) = (deeplab::logit_size(w) as i64, deeplab::logit_size(h) as i64);
    assert_eq!(shape.to_vec(), vec![1, 2, qh, qw]);
    let c = cfg();
    let dg = read_graph(&prior_dir.join("model.onnx")).unwrap();
    let p = c.load(&dg.tensors).unwrap();
    let xt = Tensor::from_vec(x, (1, 3, h, w), &Device::Cpu).unwrap();
    let o = deeplab::forward_parts(&c, &p, &xt).unwrap();
    let want = deeplab::group_logits(&c, &o.ade_logits)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let d = max_abs(got, &want);
    eprintln!("twin at {w}x{h} vs candle: max abs logit difference {d:.2e}");
    assert!(d <= 1e-3, "{d}");
    // (c) The derive step: written once, then present; no `_walkable` segmenter of the twin.
    let folder = freespace_labeller::policy::realtime_prior_folder("deeplabv3_ade20k");
    let first = crate::import::derive_realtime_priors(models).unwrap();
    assert!(first.iter().any(|l| l.contains(&folder) && l.contains("385x289")), "{first:?}");
    let again = crate::import::derive_realtime_priors(models).unwrap();
    // Written once: the twin is present, its int8 twin (when the prior has one) up to date.
    assert_eq!(again.first(), Some(&format!("  {folder}: present")), "{again:?}");
    assert!(again[1..].iter().all(|l| l.contains("_int8") && l.contains("up to date")), "{again:?}");
    let mut rt = SemanticPriorModel::open(&models.join(&folder), &sc).unwrap();
    let scene = freespace_core::scene::render(&freespace_core::scene::SceneParams::default());
    let pr = rt.predict(&scene.rgb).unwrap().probability;
    assert_eq!(pr.len(), scene.rgb.width() * scene.rgb.height());
    assert!(pr.iter().all(|v| (0.0..=1.0).contains(v)));
    let walk = crate::import::derive_walkable_segmenters(models).unwrap();
    assert!(!walk.iter().any(|l| l.contains(&format!("{folder}_walkable"))), "{walk:?}");
    assert!(models.join("deeplabv3_ade20k_walkable").is_dir());
    assert!(!models.join(format!("{folder}_walkable")).exists());
    // (d) The twin at output stride 16 (not the profile's default): same shapes, and its
    // walkable decision agrees with stride 8's on ≥ 97 % of the scene's pixels.
    let (m16, man16) = export_prior(&prior_dir, w, h, OutputStride::Sixteen, "model.onnx").unwrap();
    assert!(man16.description.contains("output stride 16"), "{}", man16.description);
    let d16 = models.join("twin16");
    m16.save(&d16.join("model.onnx")).unwrap();
    man16.save(&d16).unwrap();
    let p16 = SemanticPriorModel::open(&d16, &sc).unwrap().predict(&scene.rgb).unwrap().probability;
    let agree = pr.iter().zip(&p16).filter(|(a, b)| (**a > 0.5) == (**b > 0.5)).count() as f64 / pr.len() as f64;
    eprintln!("twin at stride 16 vs 8: walkable decision agrees on {:.1} % of pixels", agree * 100.0);
    assert!(agree >= 0.97, "{agree}");
    assert!(export_prior(&prior_dir, 393, 289, OutputStride::Sixteen, "model.onnx").is_err());
}

/// The prior imported as `models import` writes it, in `models/deeplabv3_ade20k`.
fn import_shared_prior(src: &Path, models: &Path) -> PathBuf {
    let prior_dir = models.join("deeplabv3_ade20k");
    std::fs::create_dir_all(&prior_dir).unwrap();
    let mut imported = OnnxModel::load(src).unwrap();
    crate::import::apply_edits("deeplabv3_ade20k", &mut imported).unwrap();
    imported.save(&prior_dir.join("model.onnx")).unwrap();
    presets::deeplab_prior().save(&prior_dir).unwrap();
    prior_dir
}

/// The fast default segmenter ([`export_walkable_segmenter`], written by
/// [`crate::import::derive_fast_segmenters`]): at 513², output stride 8 it is exactly the
/// 513² walkable segmenter (free-space probability within 1e-3 on a landscape and a portrait
/// scene); the derive step writes `deeplabv3_ade20k_walkable_257x193` once (257×193, stride 16, its
/// own file), then leaves it alone, rewrites it when the prior is newer, and the policy picks it
/// over the 513² walkable segmenter.
#[test]
fn shared_deeplab_fast_walkable_segmenter_is_the_walkable_segmenter_at_another_size() {
    let name = "shared_deeplab_fast_walkable_segmenter_is_the_walkable_segmenter_at_another_size";
    let Some(src) = shared_deeplab(name) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let models = tmp.path();
    let prior_dir = import_shared_prior(&src, models);
    crate::import::derive_walkable_segmenters(models).unwrap();
    let sc = SessionConfig::with_threads(2);
    let mut walk = SegmenterModel::open(&models.join("deeplabv3_ade20k_walkable"), &sc).unwrap();
    // (a) At the prior's own size and stride: the same probabilities.
    let (m, man) =
        export_walkable_segmenter(&prior_dir, (513, 513), OutputStride::Eight, "same", "model.onnx")
            .unwrap();
    // (Outside the models directory: a segmenter of another name counts as trained there.)
    let other = tempfile::tempdir().unwrap();
    let same = other.path().join("same");
    m.save(&same.join("model.onnx")).unwrap();
    man.save(&same).unwrap();
    let mut s513 = SegmenterModel::open(&same, &sc).unwrap();
    assert_eq!(s513.describe(), "same (513x513, float)");
    for (seed, w, h) in [(0u64, 640usize, 480usize), (1, 480, 640)] {
        let scene = freespace_core::scene::render(&freespace_core::scene::SceneParams {
            seed,
            width: w,
            height: h,
            ..Default::default()
        });
        let a = walk.predict(&scene.rgb).unwrap().probability;
        let b = s513.predict(&scene.rgb).unwrap().probability;
        let d = max_abs(&a, &b);
        eprintln!("scene {seed} {w}x{h}: walkable segmenter exported at 513² vs derived, max |dP| {d:.2e}");
        assert!(d <= 1e-3, "{d}");
    }
    // (b) The derive step.
    let fast = freespace_labeller::policy::fast_segmenter_folder("deeplabv3_ade20k");
    assert_eq!(fast, "deeplabv3_ade20k_walkable_257x193");
    let first = crate::import::derive_fast_segmenters(models).unwrap();
    assert!(
        first.iter().any(|l| l.contains(&fast) && l.contains("257x193, output stride 16")),
        "{first:?}"
    );
    let again = crate::import::derive_fast_segmenters(models).unwrap();
    assert_eq!(again, vec![format!("  {fast}: present")]);
    let fm = freespace_labeller::models::Manifest::load(&models.join(&fast)).unwrap();
    assert_eq!(fm.file, Path::new("model.onnx"));
    assert_eq!(
        fm.input.size,
        freespace_labeller::models::manifest::SizePolicy::Fixed { width: 257, height: 193 }
    );
    let seg = SegmenterModel::open(&models.join(&fast), &sc).unwrap();
    assert_eq!(seg.describe(), "deeplabv3_ade20k_walkable_257x193 (257x193, float)");
    // A prior manifest newer than its own makes it stale.
    std::fs::File::options()
        .write(true)
        .open(models.join(&fast).join("manifest.toml"))
        .unwrap()
        .set_modified(std::time::SystemTime::now() - std::time::Duration::from_secs(3600))
        .unwrap();
    let redo = crate::import::derive_fast_segmenters(models).unwrap();
    assert!(redo[0].contains("segmenter = deeplabv3_ade20k"), "{redo:?}");
    // (c) The policy's default, with or without int8 preferred.
    for int8 in [true, false] {
        assert_eq!(
            freespace_labeller::policy::find_segmenter_with(models, int8),
            Some(models.join(&fast)),
            "int8 {int8}"
        );
    }
}
