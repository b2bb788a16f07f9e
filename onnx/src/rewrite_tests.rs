//! Tests of the graph rewrites and of `models import` (fixtures; the shared DeepLab when present).

use std::path::{Path, PathBuf};

use super::import::{apply_edits, import_shared};
use super::rewrite::{fold_space_to_batch_convs, strip_output_resize};
use super::*;
use crate::builder::{Attr, GraphBuilder};
use crate::{data_type::FLOAT, fixtures, Dim, OnnxModel};
use freespace_core::image::RgbImage;
use freespace_labeller::models::*;
use freespace_labeller::runtime::SessionConfig;
use freespace_labeller::runtime::{available_or_skip, session_from_bytes};

fn fixed(d: &[i64]) -> Vec<Dim> {
    d.iter().map(|&v| Dim::Fixed(v)).collect()
}

/// tf2onnx's space-to-batch form of a depthwise 3×3 convolution with dilation `b` on
/// `x [1,2,9,9]`, exactly as in the DeepLab export (pads `b` before, `2b-1` after).
fn space_to_batch_model(b: i64) -> OnnxModel {
    let (c, h) = (2i64, 9i64);
    let hp = h + b + (2 * b - 1);
    let mut g = GraphBuilder::new("s2b", 13);
    g.input("x", FLOAT, &fixed(&[1, c, h, h]));
    let pads = g.init_i64("pads", &[8], &[0, 0, b, b, 0, 0, 2 * b - 1, 2 * b - 1]);
    let p = g.op("Pad", &["x", &pads], vec![]);
    let s1 = g.init_i64("shape1", &[4], &[c, 1, hp, hp]);
    let r = g.op("Reshape", &[&p, &s1], vec![]);
    let s = g.op("SpaceToDepth", &[&r], vec![("blocksize", Attr::Int(b))]);
    let t1 = g.op(
        "Transpose",
        &[&s],
        vec![("perm", Attr::Ints(vec![1, 0, 2, 3]))],
    );
    let w: Vec<f32> = (0..(c * 9)).map(|i| (i as f32 * 0.37).sin()).collect();
    let w = g.init_f32("w", &[c, 1, 3, 3], &w);
    let bias = g.init_f32("bias", &[c], &[0.5, -0.25]);
    let k = g.op(
        "Conv",
        &[&t1, &w, &bias],
        vec![
            ("kernel_shape", Attr::Ints(vec![3, 3])),
            ("group", Attr::Int(c)),
            ("strides", Attr::Ints(vec![1, 1])),
            ("dilations", Attr::Ints(vec![1, 1])),
        ],
    );
    let t2 = g.op(
        "Transpose",
        &[&k],
        vec![("perm", Attr::Ints(vec![1, 0, 2, 3]))],
    );
    let d = g.op("DepthToSpace", &[&t2], vec![("blocksize", Attr::Int(b))]);
    let starts = g.init_i64("starts", &[2], &[0, 0]);
    let crop = hp - 2 * b - h;
    let ends = g.init_i64("ends", &[2], &[-crop, -crop]);
    let axes = g.init_i64("axes", &[2], &[2, 3]);
    let l = g.op("Slice", &[&d, &starts, &ends, &axes], vec![]);
    let s2 = g.init_i64("shape2", &[4], &[1, c, h, h]);
    let r2 = g.op("Reshape", &[&l, &s2], vec![]);
    g.node("Relu", &[&r2], &["y"], vec![]);
    g.output("y", FLOAT, &fixed(&[1, c, h, h]));
    g.build()
}

fn run(
    model: &OnnxModel,
    input: &str,
    dims: [usize; 4],
    data: &[f32],
    output: &str,
) -> (Vec<i64>, Vec<f32>) {
    let mut s =
        session_from_bytes(&model.to_bytes(), &SessionConfig::with_threads(1)).expect("session");
    let t =
        ort::value::Tensor::from_array((dims, data.to_vec().into_boxed_slice())).expect("tensor");
    let outs = s.run(ort::inputs![input => t]).expect("run");
    let (shape, v) = outs[output].try_extract_tensor::<f32>().expect("f32");
    (shape.iter().copied().collect(), v.to_vec())
}

#[test]
fn space_to_batch_chains_become_dilated_convs() {
    for b in [2, 4] {
        let orig = space_to_batch_model(b);
        let mut m = orig.clone();
        assert_eq!(
            fold_space_to_batch_convs(&mut m).expect("fold"),
            1,
            "b = {b}"
        );
        let ops: Vec<&str> = m.graph().node.iter().map(|n| n.op_type.as_str()).collect();
        assert_eq!(ops, ["Conv", "Relu"], "b = {b}");
        assert_eq!(fold_space_to_batch_convs(&mut m).expect("again"), 0);
        if !available_or_skip("space_to_batch_chains_become_dilated_convs") {
            return;
        }
        let x: Vec<f32> = (0..2 * 81)
            .map(|i| ((i * 7919) % 97) as f32 / 50.0 - 1.0)
            .collect();
        let (s0, y0) = run(&orig, "x", [1, 2, 9, 9], &x, "y");
        let (s1, y1) = run(&m, "x", [1, 2, 9, 9], &x, "y");
        assert_eq!(s0, s1);
        let diff = y0
            .iter()
            .zip(&y1)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(diff < 1e-5, "b = {b}: max diff {diff}");
    }
}

#[test]
fn other_chains_are_left_alone() {
    // Wrong transpose permutation: not the space-to-batch pattern.
    let mut m = space_to_batch_model(2);
    for n in m
        .graph_mut()
        .node
        .iter_mut()
        .filter(|n| n.op_type == "Transpose")
        .take(1)
    {
        n.attribute[0].ints = vec![0, 1, 3, 2];
    }
    assert_eq!(fold_space_to_batch_convs(&mut m).expect("fold"), 0);
    assert_eq!(m.graph().node.len(), 10);
}

#[test]
fn strip_output_resize_exposes_the_coarse_logits() {
    let orig = fixtures::segmenter(
        "pixel_values",
        "logits",
        4,
        &[1.0, -1.0, 0.5],
        &[0.0, 0.1, 0.2],
        true,
    );
    let mut m = orig.clone();
    let s = strip_output_resize(&mut m, "logits", 3)
        .expect("strip")
        .expect("stripped");
    assert_eq!(s.removed_nodes, 1);
    assert!(m.graph().node.iter().all(|n| n.op_type != "Resize"));
    assert_eq!(m.outputs().len(), 1);
    assert_eq!(m.outputs()[0].name, "logits");
    assert!(strip_output_resize(&mut m, "logits", 3)
        .expect("again")
        .is_none());
    let err = strip_output_resize(&mut m, "nope", 3).expect_err("no such output");
    assert!(err.to_string().contains("logits"), "{err}");
    if !available_or_skip("strip_output_resize_exposes_the_coarse_logits") {
        return;
    }
    let x = vec![0.5f32; 3 * 16 * 24];
    let (s0, y0) = run(&orig, "pixel_values", [1, 3, 16, 24], &x, "logits");
    let (s1, y1) = run(&m, "pixel_values", [1, 3, 16, 24], &x, "logits");
    assert_eq!((s0, s1), (vec![1, 3, 16, 24], vec![1, 3, 4, 6]));
    // Nearest upsampling: every 4×4 block of the original equals one coarse cell.
    assert_eq!(y0[0], y1[0]);
    assert_eq!(y0[2 * 16 * 24 + 15 * 24 + 23], y1[2 * 24 + 3 * 6 + 5]);
}

#[test]
fn import_reports_missing_files_and_is_idempotent() {
    let tmp = tempfile::tempdir().expect("tmp");
    let err = import_shared(tmp.path(), &tmp.path().join("models")).expect_err("empty");
    let msg = err.to_string();
    assert!(
        msg.contains("deeplabv3_mnv2_ade20k.onnx") && msg.contains("none of the expected"),
        "{msg}"
    );
    // A stand-in DeepLab file: a segmenter whose logits are upsampled by a Resize.
    let from = tmp.path().join("from");
    std::fs::create_dir_all(&from).expect("mkdir");
    let seg = fixtures::segmenter("image", "logits", 4, &[1.0; 151], &[0.0; 151], true);
    seg.save(&from.join("deeplabv3_mnv2_ade20k.onnx"))
        .expect("save");
    let models = tmp.path().join("models");
    let lines = import_shared(&from, &models).expect("import");
    assert!(lines.iter().any(|l| l.contains("logits now")), "{lines:?}");
    assert!(
        lines
            .iter()
            .any(|l| l.contains("pydnet_pp_indoor.onnx: not in")),
        "{lines:?}"
    );
    let m = OnnxModel::load(&models.join("deeplabv3_ade20k/model.onnx")).expect("load");
    assert!(m.graph().node.iter().all(|n| n.op_type != "Resize"));
    // The default labeller's int8 twin is written next to it, then left alone.
    assert!(
        lines.iter().any(|l| l.contains("deeplabv3_ade20k_int8")
            && l.contains("calibrated on 16 procedural scenes")),
        "{lines:?}"
    );
    let q = OnnxModel::load(&models.join("deeplabv3_ade20k_int8/model.onnx")).expect("int8");
    assert!(q.graph().node.iter().any(|n| n.op_type == "QuantizeLinear"));
    let again = import_shared(&from, &models).expect("import again");
    assert!(!again.iter().any(|l| l.contains("logits now")), "{again:?}");
    assert!(
        again
            .iter()
            .any(|l| l.contains("deeplabv3_ade20k_int8") && l.contains("up to date")),
        "{again:?}"
    );
    let man = Manifest::load(&models.join("deeplabv3_ade20k")).expect("manifest");
    assert_eq!(
        man.semantic_prior.map(|s| s.grid),
        Some(LogitGrid::AlignCorners)
    );
    assert!(models
        .join("deeplabv3_ade20k_features/manifest.toml")
        .is_file());
}

fn shared_file(name: &str) -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/models")
        .join(name);
    p.is_file().then_some(p)
}

fn load_png(path: &Path) -> Option<RgbImage> {
    let img = image::open(path).ok()?.to_rgb8();
    RgbImage::from_raw(img.width() as usize, img.height() as usize, img.into_raw()).ok()
}

/// The imported DeepLab (dilated convs, 129² logits, prior computed on 129² cells) against the
/// original file (513² logits) on hospital photos at the labeller's 512 px working size: the
/// floor IoU of `P(floor) > 0.5` must stay the same. `FREESPACE_FULL_EVAL=1` runs all 65 photos
/// (else the first 8).
#[test]
fn shared_deeplab_import_keeps_floor_iou() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/hospital");
    let Some(src) = shared_file("deeplabv3_mnv2_ade20k.onnx") else {
        eprintln!("SKIP shared_deeplab_import_keeps_floor_iou: ../shared/models is absent");
        return;
    };
    if !data.join("images").is_dir() {
        eprintln!("SKIP shared_deeplab_import_keeps_floor_iou: ../shared/data/hospital is absent");
        return;
    }
    if !available_or_skip("shared_deeplab_import_keeps_floor_iou") {
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let mut edited = OnnxModel::load(&src).expect("load");
    let edits = apply_edits("deeplabv3_ade20k", &mut edited).expect("edits");
    assert_eq!(edits.len(), 3, "{edits:?}");
    std::fs::create_dir_all(tmp.path().join("new")).expect("mkdir");
    edited
        .save(&tmp.path().join("new/model.onnx"))
        .expect("save");
    let mut man = manifest::presets::deeplab_prior();
    man.save(&tmp.path().join("new")).expect("manifest");
    man.file = src.clone();
    man.save(&tmp.path().join("old")).expect("manifest");
    // The int8 twin `models import` writes (calibrated on procedural scenes, no photos).
    quantize::quantize_folder(
        &tmp.path().join("new"),
        &tmp.path().join("int8"),
        "int8",
        &quantize::procedural_scenes(import::CALIBRATION_SCENES),
        "procedural indoor scenes",
    )
    .expect("quantize");
    let sc = SessionConfig::with_threads(2);
    let mut old = SemanticPriorModel::open(&tmp.path().join("old"), &sc).expect("old");
    let mut new = SemanticPriorModel::open(&tmp.path().join("new"), &sc).expect("new");
    let mut int8 = SemanticPriorModel::open(&tmp.path().join("int8"), &sc).expect("int8");
    let mut stems: Vec<PathBuf> = std::fs::read_dir(data.join("images"))
        .expect("dir")
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .collect();
    stems.sort();
    let n = if std::env::var("FREESPACE_FULL_EVAL").is_ok_and(|v| v == "1") {
        stems.len()
    } else {
        8
    };
    let (mut sum_old, mut sum_new, mut sum_int8, mut count, mut max_diff) =
        (0.0, 0.0, 0.0, 0usize, 0.0f32);
    let (mut t_old, mut t_new, mut t_int8) = (0.0, 0.0, 0.0);
    for p in stems.iter().take(n) {
        let (Some(img), Some(gt)) = (
            load_png(p),
            p.file_name()
                .and_then(|f| load_png(&data.join("masks").join(f))),
        ) else {
            continue;
        };
        // The labeller's working size: long side 512.
        let s = 512.0 / img.width().max(img.height()) as f64;
        let (w, h) = (
            (img.width() as f64 * s).round() as usize,
            (img.height() as f64 * s).round() as usize,
        );
        let work = preprocess::resize_rgb(&img, w, h);
        let gt = preprocess::resize_rgb(&gt, w, h);
        let a = old.predict_classes(&work, &[4]).expect("old");
        t_old += old.handle().timing().inference_ms + old.handle().timing().postprocess_ms;
        let b = new.predict_classes(&work, &[4]).expect("new");
        t_new += new.handle().timing().inference_ms + new.handle().timing().postprocess_ms;
        let c = int8.predict_classes(&work, &[4]).expect("int8");
        t_int8 += int8.handle().timing().inference_ms + int8.handle().timing().postprocess_ms;
        let iou = |prob: &[f32]| {
            let (mut i, mut u) = (0usize, 0usize);
            for (k, px) in gt.as_raw().chunks_exact(3).enumerate() {
                let (g, q) = (px[0] > 127, prob[k] > 0.5);
                i += (g && q) as usize;
                u += (g || q) as usize;
            }
            if u == 0 {
                1.0
            } else {
                i as f64 / u as f64
            }
        };
        sum_old += iou(&a.probability);
        sum_new += iou(&b.probability);
        sum_int8 += iou(&c.probability);
        for (x, y) in a.probability.iter().zip(&b.probability) {
            max_diff = max_diff.max((x - y).abs());
        }
        count += 1;
    }
    let per = |v: f64| v / count.max(1) as f64;
    let (mo, mn, mi) = (per(sum_old), per(sum_new), per(sum_int8));
    eprintln!(
        "floor IoU (P(floor) > 0.5, {count} photos at 512 px): original {mo:.4}, imported {mn:.4}, \
         int8 {mi:.4}; max |dP| {max_diff:.3}; model + prior {:.0} / {:.0} / {:.0} ms per photo",
        per(t_old),
        per(t_new),
        per(t_int8)
    );
    assert!(count >= 4);
    assert!((mo - mn).abs() < 0.01, "IoU {mo:.4} -> {mn:.4}");
    // int8 is used only where it pays and is exact: VNNI, or AVX2 where every session runs
    // 8-bit weights on u8×u8 kernels (`runtime::int8_saturates`; without that option the AVX2
    // u8×s8 kernel saturated, measured on an AMD EPYC without VNNI: 0.681 vs 0.798).
    if freespace_labeller::label::int8_is_fast() {
        assert!((mn - mi).abs() < 0.02, "int8 IoU {mi:.4} vs float {mn:.4}");
    } else {
        eprintln!("SKIP shared_deeplab_import_keeps_floor_iou (int8 part): int8 models are not used on this CPU (FREESPACE_INT8=1 forces them)");
    }
}
