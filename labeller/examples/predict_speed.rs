//! Photos per second of `predict::predict_batch` (the library of `freespace predict`) on
//! procedural 640×480 scenes, with a small generated segmenter (one strided conv, the test
//! fixture; `-` or no second argument) or with the segmenter folder given as the second argument:
//!
//!     cargo run --release -p freespace-labeller --example predict_speed -- [N] [SEGMENTER_DIR|-] [JOBS]
//!
//! It writes N scenes as PNG to a temporary folder, runs the batch once (masks and probability
//! PNGs, decoding and encoding included) and prints the wall-clock photos/s and the mean time
//! inside the segmenter.

use std::path::PathBuf;
use std::time::Instant;

use freespace_core::scene::{render, SceneParams};
use freespace_labeller::predict::{predict_batch, PredictOptions};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let n: u64 = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let jobs: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let tmp = tempfile::tempdir()?;
    let segmenter = match args.get(2).filter(|d| d.as_str() != "-") {
        Some(d) => PathBuf::from(d),
        None => {
            let d = tmp.path().join("fixture_segmenter");
            std::fs::create_dir_all(&d)?;
            freespace_onnx::fixtures::segmenter(
                "image",
                "logits",
                4,
                &[-8.0, 8.0],
                &[0.0, -4.0],
                false,
            )
            .save(&d.join("model.onnx"))?;
            std::fs::write(
                d.join("manifest.toml"),
                "role = \"segmenter\"\nfile = \"model.onnx\"\n[input]\nname = \"image\"\nrange = \"unit\"\n\
                 size = { policy = \"multiple_of\", multiple = 4, long_side = 512 }\n[segmenter]\noutput = \"logits\"\nfree_class = 1\n",
            )?;
            d
        }
    };
    let photos = tmp.path().join("photos");
    std::fs::create_dir_all(&photos)?;
    for seed in 0..n {
        let s = render(&SceneParams {
            width: 640,
            height: 480,
            seed,
            ..Default::default()
        });
        image::RgbImage::from_raw(640, 480, s.rgb.as_raw().to_vec())
            .ok_or_else(|| anyhow::anyhow!("scene buffer"))?
            .save(photos.join(format!("scene{seed:03}.png")))?;
    }
    let opts = PredictOptions {
        inputs: vec![photos],
        image_topic: None,
        out: tmp.path().join("masks"),
        probabilities: Some(tmp.path().join("probs")),
        overlays: None,
        force: true,
        jobs,
        threads: 0,
    };
    let t = Instant::now();
    let log = predict_batch(&segmenter, &opts, &|_, _| {})?;
    let secs = t.elapsed().as_secs_f64();
    let done: Vec<f64> = log.images.iter().filter_map(|i| i.predict_ms).collect();
    println!(
        "{}: {} photos 640x480 in {secs:.2} s = {:.1} photos/s (jobs {jobs}; decode, segmenter, mask + probability PNGs); segmenter {:.1} ms per photo; {} failed",
        log.model,
        done.len(),
        done.len() as f64 / secs,
        done.iter().sum::<f64>() / done.len().max(1) as f64,
        log.failed()
    );
    Ok(())
}
