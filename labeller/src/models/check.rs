//! `freespace models check`: open every model folder in a models directory, run each once on a
//! generated image (a warm-up run, then timed runs) and describe its role, I/O and timings.

use std::path::Path;
use std::time::Instant;

use freespace_core::image::RgbImage;

use super::{discover, AnyModel, Manifest, MANIFEST_FILE};
use crate::label::ms;
use crate::runtime::{self, RuntimeError, SessionConfig};

/// What to run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CheckOptions {
    /// Intra-op threads (0 = one per core).
    pub threads: usize,
    /// Test image width, pixels.
    pub width: usize,
    /// Test image height, pixels.
    pub height: usize,
    /// Timed runs after the warm-up run.
    pub runs: usize,
    /// Override of the long side of `multiple_of` models.
    pub long_side: Option<u32>,
}

/// Why the check could not run at all (a model that fails is reported in the lines instead).
#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    /// ONNX Runtime is not available.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// No model folders.
    #[error("no model folders (with {MANIFEST_FILE}) in {0}; run scripts/setup.sh")]
    NoModels(String),
}

/// A horizontal/vertical colour ramp of `w`×`h`, so that every model sees structure.
fn ramp(w: usize, h: usize) -> RgbImage {
    let mut img = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            img.put(x, y, [(x * 255 / w) as u8, (y * 255 / h) as u8, ((x + y) % 256) as u8]);
        }
    }
    img
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Checks every model folder in `models_dir`, passing each report line to `out`; returns how
/// many models failed to load or run.
pub fn check_models(models_dir: &Path, opts: &CheckOptions, out: &mut dyn FnMut(String)) -> Result<usize, CheckError> {
    let (w, h) = (opts.width.max(1), opts.height.max(1));
    let lib = runtime::init()?;
    let threads = if opts.threads == 0 { "auto".to_string() } else { opts.threads.to_string() };
    out(format!("ONNX Runtime: {} ({threads} intra-op threads)", lib.display()));
    let dirs = discover(models_dir);
    if dirs.is_empty() {
        return Err(CheckError::NoModels(models_dir.display().to_string()));
    }
    let img = ramp(w, h);
    let config = SessionConfig::with_threads(opts.threads);
    let mut failed = 0;
    for dir in dirs {
        let label = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let t0 = Instant::now();
        let mut model = match AnyModel::open(&dir, &config) {
            Ok(m) => m,
            Err(e) => {
                out(format!("\n{label}: FAILED to load: {e}"));
                failed += 1;
                continue;
            }
        };
        let load_ms = ms(t0);
        let handle = model.handle();
        handle.set_long_side(opts.long_side);
        let manifest: Manifest = handle.manifest().clone();
        let plan = handle.plan(w, h);
        out(format!("\n{} [{}] {}", handle.name(), manifest.role.as_str(), handle.model_path().display()));
        out(format!("  inputs:  {}", handle.input_descriptions().join("; ")));
        out(format!("  outputs: {}", handle.output_descriptions().join("; ")));
        out(format!(
            "  uses input '{}' -> tensor [1,3,{},{}] (image area {}x{}), outputs {:?}",
            manifest.input.name,
            plan.tensor_h,
            plan.tensor_w,
            plan.content_w,
            plan.content_h,
            manifest.output_names()
        ));
        let first = Instant::now();
        match model.predict_summary(&img) {
            Ok(summary) => {
                let first_ms = ms(first);
                let (mut inf, mut total) = (Vec::new(), Vec::new());
                for _ in 0..opts.runs {
                    let t = Instant::now();
                    if let Err(e) = model.predict_summary(&img) {
                        out(format!("  FAILED: {e}"));
                        failed += 1;
                        break;
                    }
                    total.push(ms(t));
                    inf.push(model.handle().timing().inference_ms);
                }
                out(format!("  result:  {summary}"));
                out(format!(
                    "  timing:  load {load_ms:.0} ms, first run {first_ms:.0} ms, then {:.1} ms per image ({:.1} ms inference), mean of {}",
                    mean(&total),
                    mean(&inf),
                    opts.runs
                ));
            }
            Err(e) => {
                out(format!("  FAILED: {e}"));
                failed += 1;
            }
        }
    }
    Ok(failed)
}
