use std::collections::HashMap;

use freespace_core::rng::Rng;

use super::pth::{write_legacy, StorageOrder};
use super::*;
use freespace_labeller::runtime::available_or_skip;

fn random_state_dict(seed: u64) -> StateDict {
    crate::fixtures::efficientnet_lite0_state_dict(seed)
}

/// A feature map in f64, channel-major.
#[derive(Clone)]
struct Map {
    c: usize,
    h: usize,
    w: usize,
    v: Vec<f64>,
}

/// TensorFlow "SAME" padding (before, after) for size `n`, kernel `k`, stride `s`, from its
/// definition: output `ceil(n/s)`, total padding split with the extra pixel after.
fn tf_same(n: usize, k: usize, s: usize) -> (usize, usize) {
    let out = n.div_ceil(s);
    let total = ((out - 1) * s + k).saturating_sub(n);
    (total / 2, total - total / 2)
}

fn conv_ref(x: &Map, w: &PthTensor, stride: usize, groups: usize) -> Map {
    let [o, ipg, k, _] = [w.shape[0], w.shape[1], w.shape[2], w.shape[3]];
    let wv = w.as_f32().expect("float kernel");
    let (top, bottom) = tf_same(x.h, k, stride);
    let (left, right) = tf_same(x.w, k, stride);
    let oh = (x.h + top + bottom - k) / stride + 1;
    let ow = (x.w + left + right - k) / stride + 1;
    let opg = o / groups;
    let mut v = vec![0.0f64; o * oh * ow];
    for oc in 0..o {
        let g = oc / opg;
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = 0.0f64;
                for icg in 0..ipg {
                    let ic = g * ipg + icg;
                    for ky in 0..k {
                        let iy = (oy * stride + ky) as isize - top as isize;
                        if iy < 0 || iy >= x.h as isize {
                            continue;
                        }
                        for kx in 0..k {
                            let ix = (ox * stride + kx) as isize - left as isize;
                            if ix < 0 || ix >= x.w as isize {
                                continue;
                            }
                            let xv = x.v[(ic * x.h + iy as usize) * x.w + ix as usize];
                            acc += xv * wv[((oc * ipg + icg) * k + ky) * k + kx] as f64;
                        }
                    }
                }
                v[(oc * oh + oy) * ow + ox] = acc;
            }
        }
    }
    Map {
        c: o,
        h: oh,
        w: ow,
        v,
    }
}

/// Unfolded BatchNorm (inference), so that the reference also checks the folding.
fn bn_ref(x: &mut Map, sd: &StateDict, p: &str) {
    let f = |n: &str| sd[&format!("{p}.{n}")].as_f32().expect("float").to_vec();
    let (g, b, m, var) = (f("weight"), f("bias"), f("running_mean"), f("running_var"));
    let hw = x.h * x.w;
    for c in 0..x.c {
        for v in &mut x.v[c * hw..(c + 1) * hw] {
            *v = (*v - m[c] as f64) / (var[c] as f64 + 1e-3).sqrt() * g[c] as f64 + b[c] as f64;
        }
    }
}

fn relu6_ref(x: &mut Map) {
    for v in &mut x.v {
        *v = v.clamp(0.0, 6.0);
    }
}

/// The reference forward pass: outputs by name.
fn forward_ref(sd: &StateDict, img: &Map) -> HashMap<String, Vec<f64>> {
    let mut outs = HashMap::new();
    let mut x = img.clone();
    for v in &mut x.v {
        *v = (*v - 127.0) / 128.0;
    }
    x = conv_ref(&x, &sd["_conv_stem.weight"], 2, 1);
    bn_ref(&mut x, sd, "_bn0");
    relu6_ref(&mut x);
    for (i, b) in BLOCKS.iter().enumerate() {
        let p = format!("_blocks.{i}");
        let input = x.clone();
        if b.expand != 1 {
            x = conv_ref(&x, &sd[&format!("{p}._expand_conv.weight")], 1, 1);
            bn_ref(&mut x, sd, &format!("{p}._bn0"));
            relu6_ref(&mut x);
        }
        x = conv_ref(
            &x,
            &sd[&format!("{p}._depthwise_conv.weight")],
            b.stride,
            b.hidden(),
        );
        bn_ref(&mut x, sd, &format!("{p}._bn1"));
        relu6_ref(&mut x);
        x = conv_ref(&x, &sd[&format!("{p}._project_conv.weight")], 1, 1);
        bn_ref(&mut x, sd, &format!("{p}._bn2"));
        if b.stride == 1 && b.in_ch == b.out_ch {
            for (a, r) in x.v.iter_mut().zip(&input.v) {
                *a += r;
            }
        }
        if let Some(t) = FEATURE_TAPS.iter().find(|t| t.0 == i) {
            outs.insert(t.1.to_string(), x.v.clone());
        }
    }
    x = conv_ref(&x, &sd["_conv_head.weight"], 1, 1);
    bn_ref(&mut x, sd, "_bn1");
    relu6_ref(&mut x);
    let hw = (x.h * x.w) as f64;
    let pooled: Vec<f64> = (0..x.c)
        .map(|c| x.v[c * x.h * x.w..(c + 1) * x.h * x.w].iter().sum::<f64>() / hw)
        .collect();
    let fw = sd["_fc.weight"].as_f32().expect("float");
    let fb = sd["_fc.bias"].as_f32().expect("float");
    let logits = (0..CLASSES)
        .map(|o| {
            fb[o] as f64
                + (0..HEAD_CHANNELS)
                    .map(|i| fw[o * HEAD_CHANNELS + i] as f64 * pooled[i])
                    .sum::<f64>()
        })
        .collect();
    outs.insert(LOGITS.to_string(), logits);
    outs
}

type Outputs = HashMap<String, (Vec<i64>, Vec<f32>)>;

fn run_ort(session: &mut ort::session::Session, w: usize, h: usize, data: &[f32]) -> Outputs {
    let t = ort::value::Tensor::from_array(([1usize, 3, h, w], data.to_vec().into_boxed_slice()))
        .expect("tensor");
    let outs = session.run(ort::inputs![INPUT => t]).expect("run");
    let mut m = HashMap::new();
    for (name, _) in output_shapes(w, h) {
        let (shape, v) = outs[name].try_extract_tensor::<f32>().expect("f32");
        m.insert(
            name.to_string(),
            (shape.iter().copied().collect(), v.to_vec()),
        );
    }
    m
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .fold(0.0, f64::max)
}

fn random_image(w: usize, h: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..3 * w * h).map(|_| rng.below(256) as f32).collect()
}

#[test]
fn built_graph_matches_a_reference_forward_pass_on_odd_and_even_sizes() {
    if !available_or_skip("built_graph_matches_a_reference_forward_pass_on_odd_and_even_sizes") {
        return;
    }
    let sd = random_state_dict(11);
    let (model, stats) = build_from_state_dict(&sd).expect("build");
    assert_eq!(stats.convs, 1 + 15 + 16 + 16 + 1);
    let mut s =
        freespace_labeller::runtime::session_from_bytes(&model.to_bytes(), &SessionConfig::with_threads(1))
            .expect("session");
    // 45×37 takes both parity branches of the stride-2 paddings (37 → 19 → 10 → 5 → 3).
    for (w, h, seed) in [(45usize, 37usize, 1u64), (34, 40, 2)] {
        let data = random_image(w, h, seed);
        let got = run_ort(&mut s, w, h, &data);
        let img = Map {
            c: 3,
            h,
            w,
            v: data.iter().map(|&x| x as f64).collect(),
        };
        let want = forward_ref(&sd, &img);
        for (name, shape) in output_shapes(w, h) {
            let (gs, gv) = &got[name];
            assert_eq!(gs, &shape, "{name} at {w}x{h}");
            let rv: Vec<f32> = want[name].iter().map(|&x| x as f32).collect();
            let scale = rv.iter().fold(0.0f32, |m, x| m.max(x.abs()));
            let d = max_abs_diff(gv, &rv);
            eprintln!("{w}x{h} {name}: max |ORT - reference| = {d:.2e} (max |value| {scale:.2})");
            assert!(
                scale > 0.1,
                "{name}: degenerate reference (max |value| {scale})"
            );
            assert!(d <= 1e-3, "{name} at {w}x{h}: max abs diff {d}");
        }
    }
}

#[test]
fn legacy_checkpoints_round_trip_in_both_storage_orders() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut rng = Rng::new(3);
    let k = PthTensor::f32(&[4, 3, 2, 5], (0..120).map(|_| rng.normal()).collect());
    let m = PthTensor::f32(&[7, 6], (0..42).map(|_| rng.normal()).collect());
    let v = PthTensor::f32(&[9], (0..9).map(|i| i as f32).collect());
    let s = PthTensor::i64(&[], vec![123_456]);
    let entries = [
        ("a.kernel", &k),
        ("a.matrix", &m),
        ("b.vector", &v),
        ("b.count", &s),
    ];
    for order in [StorageOrder::RowMajor, StorageOrder::TensorflowLike] {
        let path = tmp.path().join(format!("{order:?}.pth"));
        write_legacy(&path, &entries, order).expect("write");
        let sd = read_state_dict(&path).expect("read");
        assert_eq!(sd.len(), 4);
        for (name, t) in entries {
            assert_eq!(&sd[name], t, "{name} with {order:?}");
        }
    }
}

#[test]
fn the_full_state_dict_survives_a_checkpoint_and_builds_the_same_graph() {
    let tmp = tempfile::tempdir().expect("tmp");
    let sd = random_state_dict(5);
    let entries: Vec<(&str, &PthTensor)> = sd.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let path = tmp.path().join("lite0.pth");
    write_legacy(&path, &entries, StorageOrder::TensorflowLike).expect("write");
    let back = read_state_dict(&path).expect("read");
    assert_eq!(back.len(), 296);
    assert!(back == sd, "state dict changed in the round trip");
    let a = build_efficientnet_lite0(&path)
        .expect("build from file")
        .to_bytes();
    let b = build_from_state_dict(&sd).expect("build").0.to_bytes();
    assert!(a == b, "the graph built from the file differs");
}

#[test]
fn a_missing_key_is_named() {
    let mut sd = random_state_dict(1);
    sd.remove("_blocks.7._bn1.running_var");
    let e = build_from_state_dict(&sd).expect_err("must fail");
    assert_eq!(
        e,
        WeightsError::MissingKey {
            key: "_blocks.7._bn1.running_var".into()
        }
    );
    assert!(
        e.to_string().contains("'_blocks.7._bn1.running_var'"),
        "{e}"
    );
}

#[test]
fn a_wrong_shape_is_named_with_both_shapes() {
    let mut sd = random_state_dict(1);
    sd.insert(
        "_blocks.3._depthwise_conv.weight".into(),
        PthTensor::f32(&[144, 1, 3, 3], vec![0.0; 144 * 9]),
    );
    let e = build_from_state_dict(&sd).expect_err("must fail");
    let t = e.to_string();
    assert!(
        t.contains("'_blocks.3._depthwise_conv.weight'")
            && t.contains("[144, 1, 3, 3]")
            && t.contains("[144, 1, 5, 5]"),
        "{t}"
    );
}

#[test]
fn wrong_dtypes_extra_keys_and_bad_variances_are_named() {
    let mut sd = random_state_dict(1);
    sd.insert("_fc.bias".into(), PthTensor::i64(&[1000], vec![0; 1000]));
    let t = build_from_state_dict(&sd).expect_err("dtype").to_string();
    assert!(t.contains("'_fc.bias'") && t.contains("int64"), "{t}");

    let mut sd = random_state_dict(1);
    sd.insert("_fc2.weight".into(), PthTensor::f32(&[1], vec![0.0]));
    let t = build_from_state_dict(&sd).expect_err("extra").to_string();
    assert!(t.contains("_fc2.weight"), "{t}");

    let mut sd = random_state_dict(1);
    let mut var = vec![1.0f32; 240];
    var[17] = -0.5;
    sd.insert(
        "_blocks.5._bn0.running_var".into(),
        PthTensor::f32(&[240], var),
    );
    let t = build_from_state_dict(&sd)
        .expect_err("variance")
        .to_string();
    assert!(
        t.contains("'_blocks.5._bn0.running_var'") && t.contains("channel 17"),
        "{t}"
    );
}

#[test]
fn unreadable_checkpoints_name_the_file() {
    let tmp = tempfile::tempdir().expect("tmp");
    let missing = tmp.path().join("none.pth");
    let t = build_efficientnet_lite0(&missing)
        .expect_err("missing")
        .to_string();
    assert!(t.contains("none.pth") && t.contains("pip download"), "{t}");

    let garbage = tmp.path().join("garbage.pth");
    std::fs::write(&garbage, b"not a checkpoint at all").expect("write");
    let t = build_efficientnet_lite0(&garbage)
        .expect_err("garbage")
        .to_string();
    assert!(t.contains("garbage.pth") && t.contains("magic"), "{t}");

    // A checkpoint cut inside its storages.
    let sd = random_state_dict(2);
    let entries: Vec<(&str, &PthTensor)> = sd.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let full = tmp.path().join("full.pth");
    write_legacy(&full, &entries, StorageOrder::RowMajor).expect("write");
    let bytes = std::fs::read(&full).expect("read");
    let cut = tmp.path().join("cut.pth");
    std::fs::write(&cut, &bytes[..bytes.len() - 1000]).expect("write");
    let t = build_efficientnet_lite0(&cut).expect_err("cut").to_string();
    assert!(t.contains("cut.pth") && t.contains("file ends"), "{t}");
    // ... and one cut inside its pickles.
    std::fs::write(&cut, &bytes[..5000]).expect("write");
    let t = build_efficientnet_lite0(&cut)
        .expect_err("cut pickle")
        .to_string();
    assert!(t.contains("cut.pth"), "{t}");
}

#[test]
fn install_builds_once_and_rebuilds_when_the_checkpoint_is_newer() {
    let tmp = tempfile::tempdir().expect("tmp");
    let sd = random_state_dict(9);
    let entries: Vec<(&str, &PthTensor)> = sd.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let pth = tmp.path().join(PTH_FILE);
    write_legacy(&pth, &entries, StorageOrder::TensorflowLike).expect("write");
    let out = tmp.path().join("models").join(FOLDER);
    let line = install_efficientnet_lite0(&pth, &out, false).expect("install");
    assert!(
        line.contains("wrote") && line.contains("NOT the wheel's"),
        "{line}"
    );
    let manifest = Manifest::load(&out).expect("manifest");
    assert_eq!(manifest, presets::efficientnet_lite0());
    let model = OnnxModel::load(&out.join("model.onnx")).expect("model");
    let outputs: Vec<String> = model.outputs().into_iter().map(|o| o.name).collect();
    assert_eq!(outputs, ["feat_s8", "feat_s16", "feat_s32", "logits"]);
    let written = std::fs::metadata(out.join("model.onnx"))
        .and_then(|m| m.modified())
        .expect("mtime");

    let line = install_efficientnet_lite0(&pth, &out, false).expect("again");
    assert!(line.contains("up to date"), "{line}");
    let again = std::fs::metadata(out.join("model.onnx"))
        .and_then(|m| m.modified())
        .expect("mtime");
    assert_eq!(written, again, "an up-to-date folder was rewritten");

    let later = written + std::time::Duration::from_secs(10);
    std::fs::File::options()
        .write(true)
        .open(&pth)
        .and_then(|f| f.set_modified(later))
        .expect("touch");
    let line = install_efficientnet_lite0(&pth, &out, false).expect("rebuild");
    assert!(line.contains("wrote"), "{line}");
}

/// `<repo>/../shared/models/efficientnet_lite0_features.onnx`.
fn shared_export() -> PathBuf {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repo");
    let root = repo.parent().unwrap_or(repo);
    root.join("shared/models/efficientnet_lite0_features.onnx")
}

/// `$FREESPACE_EFFNET_PTH`, else where `scripts/setup.sh` puts the wheel's checkpoint.
fn wheel_checkpoint() -> PathBuf {
    match std::env::var_os("FREESPACE_EFFNET_PTH").filter(|v| !v.is_empty()) {
        Some(p) => PathBuf::from(p),
        None => cached_pth(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .parent()
                .expect("repo"),
        ),
    }
}

fn scene_tensor(w: usize, h: usize, seed: u64) -> Vec<f32> {
    use freespace_core::scene::{render, SceneKind, SceneParams};
    let rgb = render(&SceneParams {
        width: w,
        height: h,
        seed,
        kind: if seed % 2 == 0 {
            SceneKind::Corridor
        } else {
            SceneKind::Room
        },
        ..SceneParams::default()
    })
    .rgb;
    let mut t = vec![0.0f32; 3 * w * h];
    for y in 0..h {
        for x in 0..w {
            let p = rgb.get(x, y);
            for c in 0..3 {
                t[(c * h + y) * w + x] = p[c] as f32;
            }
        }
    }
    t
}

#[test]
fn the_wheel_checkpoint_has_the_lite0_state_dict() {
    let pth = wheel_checkpoint();
    if !pth.is_file() {
        eprintln!(
            "SKIP the_wheel_checkpoint_has_the_lite0_state_dict: no {} (set FREESPACE_EFFNET_PTH)",
            pth.display()
        );
        return;
    }
    let sd = read_state_dict(&pth).expect("read");
    assert_eq!(sd.len(), 296);
    check_state_dict(&sd).expect("keys and shapes");
}

#[test]
fn built_model_matches_the_shared_export() {
    if !available_or_skip("built_model_matches_the_shared_export") {
        return;
    }
    let (shared, pth) = (shared_export(), wheel_checkpoint());
    for p in [&shared, &pth] {
        if !p.is_file() {
            eprintln!("SKIP built_model_matches_the_shared_export: no {} (set FREESPACE_EFFNET_PTH for the checkpoint)", p.display());
            return;
        }
    }
    let built = build_efficientnet_lite0(&pth).expect("build");
    let reference = OnnxModel::load(&shared).expect("shared model");
    assert_eq!(built.inputs(), reference.inputs(), "inputs differ");
    assert_eq!(built.outputs(), reference.outputs(), "outputs differ");
    let cfg = SessionConfig::with_threads(2);
    let mut a = freespace_labeller::runtime::session_from_bytes(&built.to_bytes(), &cfg).expect("built session");
    let mut b = freespace_labeller::runtime::session_from_file(&shared, &cfg).expect("shared session");
    for (w, h, seed) in [(640usize, 480usize, 0u64), (333, 257, 1), (224, 224, 2)] {
        let data = scene_tensor(w, h, seed);
        let (got, want) = (run_ort(&mut a, w, h, &data), run_ort(&mut b, w, h, &data));
        for (name, shape) in output_shapes(w, h) {
            assert_eq!(got[name].0, shape, "{name} at {w}x{h}");
            assert_eq!(want[name].0, shape, "shared {name} at {w}x{h}");
            let d = max_abs_diff(&got[name].1, &want[name].1);
            let scale = want[name].1.iter().fold(0.0f32, |m, x| m.max(x.abs()));
            eprintln!("{w}x{h} {name}: max |built - shared| = {d:.2e} (max |value| {scale:.1})");
            assert!(d <= 1e-3, "{name} at {w}x{h}: max abs diff {d}");
        }
    }
}
