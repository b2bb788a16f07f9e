use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use freespace_core::scene::{render, SceneKind, SceneParams};
use freespace_labeller::models::manifest::{presets, SizePolicy};
use freespace_onnx::fixtures;

use super::*;

/// A fixture CNN (`feat_s8`, `feat_s16`: block means of the image) as a features folder.
fn features_folder(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    fixtures::cnn("image", &["feat_s8", "feat_s16"], 8, 6)
        .save(&dir.join("model.onnx"))
        .unwrap();
    let mut m = presets::efficientnet_lite0();
    m.input.size = SizePolicy::MultipleOf {
        multiple: 32,
        long_side: 640,
    };
    if let Some(f) = m.features.as_mut() {
        f.outputs = vec!["feat_s8".into(), "feat_s16".into()];
    }
    m.save(dir).unwrap();
}

/// Generated scenes as in-memory frames with their exact masks as the teacher's.
fn frames(n: u64) -> Vec<Sample> {
    (0..n)
        .map(|i| {
            let sc = render(&SceneParams {
                seed: i,
                width: 96,
                height: 72,
                kind: if i % 2 == 0 {
                    SceneKind::Corridor
                } else {
                    SceneKind::Room
                },
                ..SceneParams::default()
            });
            let (w, h) = (sc.rgb.width(), sc.rgb.height());
            let conf: Vec<f32> = (0..w * h).map(|k| if k % 7 == 0 { 0.2 } else { 1.0 }).collect();
            Sample::from_teacher(
                &format!("s{i}"),
                sc.rgb.as_raw().to_vec(),
                w,
                h,
                sc.free.as_slice(),
                Some(&conf),
            )
            .unwrap()
        })
        .collect()
}

fn small(features: &str) -> Recipe {
    Recipe {
        features: features.into(),
        size: 64,
        output_stride: 8,
        head_dim: 16,
        schedule: Schedule {
            epochs: 3,
            batch: 2,
            ..Schedule::default()
        },
        seed: 4,
        ..Recipe::default()
    }
}

#[test]
fn the_default_is_the_deployed_recipe_and_reads_from_partial_json() {
    let r = Recipe::default();
    assert_eq!(
        (r.arch, r.features.as_str(), r.size, r.output_stride, r.views, r.fit),
        (Arch::FrozenHead, "deeplabv3_ade20k_features", 257, 16, 2, Fit::Letterbox)
    );
    assert_eq!(
        (r.schedule.epochs, r.schedule.batch, r.schedule.lr, r.schedule.patience),
        (6, 8, 0.01, 0)
    );
    let text = serde_json::to_string(&r).unwrap();
    assert_eq!(serde_json::from_str::<Recipe>(&text).unwrap(), r);
    let p: Recipe =
        serde_json::from_str(r#"{"size": 321, "schedule": {"epochs": 4}, "fit": "stretch"}"#).unwrap();
    assert_eq!((p.size, p.schedule.epochs, p.schedule.batch, p.fit), (321, 4, 8, Fit::Stretch));
    assert!(serde_json::from_str::<Recipe>(r#"{"sise": 1}"#).is_err());
}

#[test]
fn settings_and_models_are_checked_before_any_frame() {
    let t = tempfile::tempdir().unwrap();
    let e = Recipe::default().check(t.path()).err().unwrap().to_string();
    assert!(e.contains("deeplabv3_ade20k_features"), "{e}");
    let r = Recipe {
        output_stride: 12,
        ..Recipe::default()
    };
    assert!(r.check(t.path()).err().unwrap().to_string().contains("8 or 16"));
    let r = Recipe {
        arch: Arch::SegformerB0,
        size: 100,
        ..Recipe::default()
    };
    assert!(r.check(t.path()).err().unwrap().to_string().contains("multiple of 32"));
}

#[test]
fn from_teacher_encodes_confidence_as_certainty() {
    let s = Sample::from_teacher("a", vec![0; 12], 2, 2, &[true, false, true, false], Some(&[1.0, 1.0, 0.0, 0.5]))
        .unwrap();
    use freespace_train::data::target_weight;
    let w: Vec<f32> = s.target.iter().map(|&v| target_weight(v, 0.0)).collect();
    assert!((w[0] - 1.0).abs() < 0.01 && (w[1] - 1.0).abs() < 0.01 && w[2] < 0.01 && (w[3] - 0.5).abs() < 0.01, "{w:?}");
    assert!(freespace_train::data::target_is_free(s.target[0]) && !freespace_train::data::target_is_free(s.target[1]));
    assert!(Sample::from_teacher("b", vec![0; 11], 2, 2, &[true; 4], None).is_err());
}

#[test]
fn train_in_a_work_folder_is_cancellable_resumable_and_reproducible() {
    if !freespace_labeller::runtime::available_or_skip(
        "train_in_a_work_folder_is_cancellable_resumable_and_reproducible",
    ) {
        return;
    }
    let t = tempfile::tempdir().unwrap();
    let models = t.path().join("models");
    features_folder(&models.join("cnn"));
    let data = frames(5);
    let r = small("cnn");
    let opts = InFolder {
        threads: 1,
        ..InFolder::default()
    };
    // One run straight through.
    let mut epochs = 0;
    let a = r
        .train_in(&models, &t.path().join("a"), &data, &opts, &mut |p| {
            if let Progress::Epoch(_) = p {
                epochs += 1
            }
        })
        .unwrap();
    assert_eq!(epochs, 3);
    let m = freespace_labeller::models::Manifest::load(a.folder()).unwrap();
    assert_eq!(m.role, freespace_labeller::models::manifest::Role::Segmenter);
    // Cancelled after its first epoch, then resumed: the same model, byte for byte.
    let cancel = Arc::new(AtomicBool::new(false));
    let c2 = cancel.clone();
    let opts_c = InFolder {
        cancel: Some(cancel.clone()),
        ..opts.clone()
    };
    let e = r
        .train_in(&models, &t.path().join("b"), &data, &opts_c, &mut |p| {
            if let Progress::Epoch(_) = p {
                c2.store(true, Ordering::Relaxed)
            }
        })
        .unwrap_err();
    assert!(e.is_cancelled(), "{e}");
    cancel.store(false, Ordering::Relaxed);
    let mut resumed = 0;
    let b = r
        .train_in(&models, &t.path().join("b"), &data, &opts_c, &mut |p| {
            if let Progress::Epoch(_) = p {
                resumed += 1
            }
        })
        .unwrap();
    assert_eq!(resumed, 2, "the resumed run trains the two epochs left");
    assert_eq!(std::fs::read(&a.onnx).unwrap(), std::fs::read(&b.onnx).unwrap());
    // A work folder of another recipe is refused rather than mixed.
    let other = Recipe { seed: 5, ..r.clone() };
    let e = other
        .train_in(&models, &t.path().join("b"), &data, &opts, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("another recipe"), "{e}");
    // The model folder carries its head, which a later run of the same recipe warm-starts
    // from (its first epoch starts where this run ended: a lower loss than a cold start's);
    // a recipe of other head settings does not, and asking it to is an error before training.
    assert!(a.folder().join(HEAD_FILE).is_file());
    let warm = r.warm_started_from(a.folder()).expect("a head of the same recipe");
    assert_eq!(warm.init.as_deref(), Some(a.folder().join(HEAD_FILE).as_path()));
    let first_loss = |rec: &Recipe, dir: &str| {
        let mut loss = Vec::new();
        rec.train_in(&models, &t.path().join(dir), &data, &opts, &mut |p| {
            if let Progress::Epoch(e) = p {
                loss.push(e.loss)
            }
        })
        .unwrap();
        loss[0]
    };
    let (cold, warm_loss) = (first_loss(&r, "cold"), first_loss(&warm, "warm"));
    assert!(warm_loss < cold, "warm start: first epoch loss {warm_loss} vs cold {cold}");
    let wider = Recipe { head_dim: 8, ..r.clone() };
    assert!(wider.warm_started_from(a.folder()).is_none());
    assert!(r.warm_started_from(t.path()).is_none(), "a folder without a head");
    let e = Recipe { init: Some(a.folder().to_path_buf()), ..wider }
        .check(&models)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("warm start") && e.contains("other settings"), "{e}");
    // Installed with its provenance; a models directory that cannot be written is an error
    // naming it.
    let dest = install(a.folder(), &models, "student", &serde_json::json!({"frames": 5})).unwrap();
    assert!(dest.join("manifest.toml").is_file() && dest.join("provenance.json").is_file());
    assert!(install(a.folder(), &models, "../x", &serde_json::json!({})).is_err());
}
