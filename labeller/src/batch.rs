//! `freespace label`: automatic free-space masks for a folder of photos. Resumable (finished
//! masks are skipped), a bad file is reported and skipped, never fatal; parallel over images
//! with one [`Labeller`] (own ONNX sessions) per worker, so memory is bounded by the workers.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use freespace_core::image::DepthMap;
use serde::Serialize;

use crate::eval::{overlay, png_bytes, read_rgb, write_file, EvalError};
use crate::label::{LabelError, Labeller, LabellerConfig, ProbabilitySource, StageTimings};
use crate::policy::Resolved;

/// Batch options.
#[derive(Debug, Clone)]
pub struct BatchOptions {
    /// Photos to label.
    pub images: Vec<PathBuf>,
    /// Output folder for `<stem>.png` masks (0 / 255).
    pub out: PathBuf,
    /// Optional folder of 16-bit PNG sensor depth in millimetres, `<stem>.png` (the rule of
    /// [`crate::policy::sensor_depth`]: anything else is that photo's error).
    pub depth_dir: Option<PathBuf>,
    /// Optional folder for overlay pictures.
    pub overlays: Option<PathBuf>,
    /// Optional folder for the free-space probability the labeller decided on
    /// ([`crate::label::Labelled::probability`]): `<stem>.png`, 16-bit grayscale, value
    /// `round(p · 65535)`, the photo's size ([`crate::probability`]). A photo whose mask exists
    /// but whose probability PNG does not is labelled again.
    pub probabilities: Option<PathBuf>,
    /// Relabel images whose mask exists.
    pub force: bool,
    /// Parallel workers (each loads its own models).
    pub jobs: usize,
}

/// What happened to one image.
#[derive(Debug, Clone, Serialize)]
pub struct ImageLog {
    /// The photo.
    pub image: PathBuf,
    /// `labelled`, `skipped` (mask existed) or `failed`.
    pub status: &'static str,
    /// Error message for failures.
    pub error: Option<String>,
    /// Stage timings.
    pub timings: Option<StageTimings>,
    /// Models that ran.
    pub models: Vec<String>,
    /// Pipeline notes (fallbacks).
    pub notes: Vec<String>,
    /// Free-space fraction of the mask.
    pub free_fraction: Option<f64>,
    /// Where the written probability PNG came from (with `--probabilities`).
    pub probability: Option<ProbabilitySource>,
}

/// The batch log written as `label-log.json`.
#[derive(Debug, Clone, Serialize)]
pub struct BatchLog {
    /// Labeller configuration (models, pipeline parameters).
    pub config: LabellerConfig,
    /// Models directory.
    pub models_dir: PathBuf,
    /// Per image, in input order.
    pub images: Vec<ImageLog>,
    /// Notes from loading (models missing, degraded modes).
    pub notes: Vec<String>,
}

impl BatchLog {
    /// Number of failed images.
    pub fn failed(&self) -> usize {
        self.images.iter().filter(|i| i.status == "failed").count()
    }
}

/// Photos in a folder or the given files (PNG and JPEG), sorted.
pub fn collect_images(inputs: &[PathBuf]) -> std::io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            for e in std::fs::read_dir(p)? {
                let path = e?.path();
                let ext = path.extension().map(|x| x.to_string_lossy().to_ascii_lowercase());
                if matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) {
                    out.push(path);
                }
            }
        } else {
            out.push(p.clone());
        }
    }
    out.sort();
    Ok(out)
}

fn read_depth_mm(path: &Path) -> Result<DepthMap, String> {
    let img = image::open(path).map_err(|e| format!("depth {}: {e}", path.display()))?;
    crate::policy::sensor_depth(img).map_err(|e| format!("depth {}: {e}", path.display()))
}

fn label_one(l: &mut Labeller, path: &Path, o: &BatchOptions) -> ImageLog {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let out = o.out.join(format!("{stem}.png"));
    let mut log = ImageLog {
        image: path.to_path_buf(),
        status: "failed",
        error: None,
        timings: None,
        models: vec![],
        notes: vec![],
        free_fraction: None,
        probability: None,
    };
    let prob_path = o.probabilities.as_ref().map(|d| d.join(format!("{stem}.png")));
    if out.exists() && prob_path.as_ref().is_none_or(|p| p.exists()) && !o.force {
        log.status = "skipped";
        return log;
    }
    let result = (|| -> Result<(), String> {
        let rgb = read_rgb(path).map_err(|e| e.to_string())?;
        let depth = match &o.depth_dir {
            Some(d) => Some(read_depth_mm(&d.join(format!("{stem}.png")))?),
            None => None,
        };
        let r = l.label(&rgb, depth.as_ref()).map_err(|e: LabelError| e.to_string())?;
        // The probability before the mask: the mask is what a resumed run checks first.
        if let Some(p) = &prob_path {
            let (prob, source) = r.probability();
            crate::probability::write_probability_png(p, &prob, r.mask.width(), r.mask.height()).map_err(|e| e.to_string())?;
            log.probability = Some(source);
        }
        let img = image::GrayImage::from_raw(r.mask.width() as u32, r.mask.height() as u32, r.mask.to_u8())
            .ok_or("mask buffer size")?;
        // Write atomically so an interrupted run never leaves a half mask that resume trusts.
        let tmp = o.out.join(format!(".{stem}.png.part"));
        img.save_with_format(&tmp, image::ImageFormat::Png).map_err(|e| format!("{}: {e}", tmp.display()))?;
        std::fs::rename(&tmp, &out).map_err(|e| format!("{}: {e}", out.display()))?;
        if let Some(dir) = &o.overlays {
            let ov = overlay(&rgb, &r.mask, None);
            let bytes = png_bytes(&ov).ok_or("overlay encoding failed")?;
            write_file(&dir.join(format!("{stem}.png")), &bytes).map_err(|e: EvalError| e.to_string())?;
        }
        log.timings = Some(r.timings);
        log.models = r.models;
        log.notes = r.notes;
        log.free_fraction = Some(r.mask.fraction());
        Ok(())
    })();
    match result {
        Ok(()) => log.status = "labelled",
        Err(e) => log.error = Some(e),
    }
    log
}

/// Labels every image with the configuration the policy resolved
/// ([`crate::policy::labeller_config`]: its models are loaded as they are, its notes go to the
/// log); `progress(done, total)` is called after each one. Errors loading the models are
/// returned; errors on single images are recorded in the log.
pub fn label_batch(
    models_dir: &Path,
    resolved: Resolved,
    opts: &BatchOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<BatchLog, LabelError> {
    let jobs = opts.jobs.clamp(1, opts.images.len().max(1));
    Ok(Workers::load(models_dir, resolved, jobs)?.label(opts, progress))
}

/// A batch's workers, one [`Labeller`] (own model sessions) each, loaded once and reused over
/// several [`Workers::label`] calls: a chunked `freespace label` labels chunk after chunk with
/// the same sessions instead of loading the models per chunk.
pub struct Workers {
    labellers: Vec<Labeller>,
    config: LabellerConfig,
    notes: Vec<String>,
    models_dir: PathBuf,
}

impl Workers {
    /// Loads `jobs` (≥ 1) labellers of the configuration the policy resolved; with more than one
    /// and `threads` 0, the cores are divided among them.
    pub fn load(models_dir: &Path, resolved: Resolved, jobs: usize) -> Result<Self, LabelError> {
        let jobs = jobs.max(1);
        let Resolved { mut config, mut notes, warning } = resolved;
        notes.extend(warning);
        if config.threads == 0 && jobs > 1 {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            config.threads = (cores / jobs).max(1);
        }
        let mut labellers = Vec::new();
        for _ in 0..jobs {
            labellers.push(Labeller::from_models_dir(models_dir, config.clone())?);
        }
        Ok(Workers { labellers, config, notes, models_dir: models_dir.to_path_buf() })
    }

    /// Labels `opts.images` on the loaded workers (`opts.jobs` is not used: the workers are
    /// what was loaded); errors on single images are recorded in the log.
    pub fn label(&mut self, opts: &BatchOptions, progress: &(dyn Fn(usize, usize) + Sync)) -> BatchLog {
        let next = AtomicUsize::new(0);
        let done = AtomicUsize::new(0);
        let results: Mutex<Vec<Option<ImageLog>>> = Mutex::new(vec![None; opts.images.len()]);
        std::thread::scope(|s| {
            for l in self.labellers.iter_mut() {
                s.spawn(|| loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(path) = opts.images.get(i) else { break };
                    let log = label_one(l, path, opts);
                    if let Ok(mut r) = results.lock() {
                        r[i] = Some(log);
                    }
                    progress(done.fetch_add(1, Ordering::SeqCst) + 1, opts.images.len());
                });
            }
        });
        let images = results.into_inner().unwrap_or_default().into_iter().flatten().collect();
        BatchLog { config: self.config.clone(), models_dir: self.models_dir.clone(), images, notes: self.notes.clone() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use freespace_core::scene::{render, SceneParams};

    #[test]
    fn labels_resumes_and_reports_bad_files() {
        let dir = tempfile::tempdir().unwrap();
        let (imgs, depth, out) = (dir.path().join("images"), dir.path().join("depth"), dir.path().join("out"));
        for d in [&imgs, &depth, &out] {
            std::fs::create_dir_all(d).unwrap();
        }
        for seed in 0..2u64 {
            let s = render(&SceneParams { width: 160, height: 120, seed, ..Default::default() });
            image::RgbImage::from_raw(160, 120, s.rgb.as_raw().to_vec()).unwrap().save(imgs.join(format!("s{seed}.png"))).unwrap();
            let mm: Vec<u16> = s.depth.as_slice().iter().map(|&z| (z * 1000.0) as u16).collect();
            image::ImageBuffer::<image::Luma<u16>, _>::from_raw(160, 120, mm).unwrap().save(depth.join(format!("s{seed}.png"))).unwrap();
        }
        std::fs::write(imgs.join("broken.png"), b"\x89PNG truncated").unwrap();
        // An 8-bit depth PNG is that photo's error (never rescaled), as in `POST /segment`.
        let s = render(&SceneParams { width: 160, height: 120, seed: 9, ..Default::default() });
        image::RgbImage::from_raw(160, 120, s.rgb.as_raw().to_vec()).unwrap().save(imgs.join("d8.png")).unwrap();
        image::GrayImage::from_raw(160, 120, vec![40u8; 160 * 120]).unwrap().save(depth.join("d8.png")).unwrap();
        let opts = BatchOptions {
            images: collect_images(&[imgs.clone()]).unwrap(),
            out: out.clone(),
            depth_dir: Some(depth),
            overlays: None,
            probabilities: None,
            force: false,
            jobs: 2,
        };
        let cfg = LabellerConfig { depth: None, semantic_prior: None, features: None, ..Default::default() };
        let cfg = Resolved { config: cfg, notes: vec![], warning: None };
        let models = tempfile::tempdir().unwrap();
        let log = label_batch(models.path(), cfg.clone(), &opts, &|_, _| {}).unwrap();
        assert_eq!(log.images.len(), 4);
        assert_eq!(log.failed(), 2);
        let d8 = log.images.iter().find(|i| i.image.ends_with("d8.png")).unwrap();
        assert_eq!(d8.status, "failed");
        assert!(d8.error.as_deref().is_some_and(|e| e.contains("16-bit grayscale") && e.contains("8-bit")), "{:?}", d8.error);
        assert!(out.join("s0.png").exists() && out.join("s1.png").exists());
        let again = label_batch(models.path(), cfg, &opts, &|_, _| {}).unwrap();
        assert_eq!(again.images.iter().filter(|i| i.status == "skipped").count(), 2);
    }
}
