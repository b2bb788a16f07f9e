//! `freespace models download NAME`: ONNX exports from the Hugging Face hub, for users with
//! internet access.
//!
//! A file is fetched from `{endpoint}/{repo}/resolve/{revision}/{path}` (the endpoint defaults
//! to `https://huggingface.co`; `--endpoint` or `HF_ENDPOINT` override it, e.g. for a mirror).
//! The hub answers with a redirect to its CDN; redirects are followed by hand (at most
//! [`MAX_REDIRECTS`], relative `Location`s allowed) so that the hub's `X-Linked-Etag` — the
//! SHA-256 of an LFS file — is seen and checked when the catalog pins no hash. Bytes go to
//! `model.onnx.part`; an interrupted transfer is resumed with `Range: bytes=N-` (up to
//! [`MAX_ATTEMPTS`] tries in one run, and a later run picks the `.part` up again). When the
//! file is complete its SHA-256 is checked (a mismatch deletes the partial file), it is renamed
//! to `model.onnx` and the model folder's `manifest.toml` is written.
//!
//! The catalog ([`catalog`]):
//!
//! | name | repo | file | role |
//! |---|---|---|---|
//! | `depth_anything_v2_small` | `onnx-community/depth-anything-v2-small` | `onnx/model.onnx` (99 MB) | depth, `kind = "disparity"` |
//! | `dpt_large` | `Xenova/dpt-large` | `onnx/model.onnx` | depth, `kind = "disparity"` |
//! | `segformer_b0_ade` | `Xenova/segformer-b0-finetuned-ade-512-512` | `onnx/model.onnx` | semantic prior, walkable ground (floor 3, road 6, sidewalk 11, earth 13, rug 28, path 52, runway 54) |
//! | `segformer_b0_ade_segmenter` | same file | | segmenter, free = the same walkable-ground classes |
//!
//! Depth Anything V2 and DPT (MiDaS-style) predict relative inverse depth (`predicted_depth`,
//! `[1,H,W]`, larger = nearer), hence `disparity`. SegFormer takes `pixel_values` normalised
//! with the ImageNet mean/std and returns `logits` `[1,150,H/4,W/4]` (half-pixel cell centres);
//! Hugging Face's ADE20K `id2label` has no "other" class, so floor is 3 and rug 28 (DeepLab's
//! 4 and 29 minus one).

use std::io::Read;
#[cfg(feature = "hub")]
use std::io::Write;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::models::manifest::{
    Activation, ColorRange, DepthKind, DepthSpec, Fit, InputSpec, Layout, LogitGrid, Manifest,
    Role, SegmenterSpec, SemanticPriorSpec, SizePolicy, IMAGENET_MEAN, IMAGENET_STD,
};
use crate::models::ManifestError;

/// The hub used when neither `--endpoint` nor `HF_ENDPOINT` is given.
pub const DEFAULT_ENDPOINT: &str = "https://huggingface.co";
/// Redirects followed per request.
pub const MAX_REDIRECTS: usize = 10;
/// Tries per file in one run (the first plus resumes after an interrupted transfer).
pub const MAX_ATTEMPTS: usize = 4;

/// Download errors.
#[derive(Debug, Error)]
pub enum HubError {
    /// The name is not in the catalog.
    #[error("unknown model '{name}'; available: {}", .known.join(", "))]
    UnknownModel {
        /// The name asked for.
        name: String,
        /// The catalog's names.
        known: Vec<String>,
    },
    /// The hub answered 404 (wrong repo, revision or path, or a gated/private repo).
    #[error(
        "{repo}: file '{file}' (revision {revision}) was not found on the hub: 404 from {url}"
    )]
    NotFound {
        /// Repository id.
        repo: String,
        /// File path inside the repository.
        file: String,
        /// Revision.
        revision: String,
        /// The URL that answered 404.
        url: String,
    },
    /// Another unexpected HTTP status.
    #[error("{repo}/{file}: HTTP {status} from {url}")]
    Status {
        /// Repository id.
        repo: String,
        /// File path.
        file: String,
        /// The status code.
        status: u16,
        /// The URL.
        url: String,
    },
    /// The connection failed or broke more often than [`MAX_ATTEMPTS`] allows.
    #[error("{repo}/{file}: download failed after {attempts} attempts ({bytes} bytes kept in {part} for the next run): {message}")]
    Transfer {
        /// Repository id.
        repo: String,
        /// File path.
        file: String,
        /// Tries made.
        attempts: usize,
        /// Bytes in the partial file.
        bytes: u64,
        /// The partial file.
        part: PathBuf,
        /// The last error.
        message: String,
    },
    /// Too many or malformed redirects.
    #[error("{repo}/{file}: {message}")]
    Redirect {
        /// Repository id.
        repo: String,
        /// File path.
        file: String,
        /// What went wrong.
        message: String,
    },
    /// The file's SHA-256 is not the expected one (the partial file is deleted).
    #[error("{repo}/{file}: sha256 mismatch: expected {expected}, got {actual} (deleted; run again to re-download)")]
    ShaMismatch {
        /// Repository id.
        repo: String,
        /// File path.
        file: String,
        /// Expected hash (catalog or `X-Linked-Etag`).
        expected: String,
        /// Hash of what arrived.
        actual: String,
    },
    /// A local file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Writing the manifest failed.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// Built without the `hub` feature.
    #[error("this freespace was built without the `hub` feature; rebuild with default features to download models")]
    Disabled,
}

/// One downloadable model.
#[derive(Debug, Clone, PartialEq)]
pub struct HubModel {
    /// Catalog name and model folder name.
    pub name: &'static str,
    /// Hub repository id (`owner/name`).
    pub repo: &'static str,
    /// Revision (branch, tag or commit).
    pub revision: &'static str,
    /// Path of the ONNX file inside the repository.
    pub file: &'static str,
    /// SHA-256 pinned by the catalog (the hub's `X-Linked-Etag` is used when `None`).
    pub sha256: Option<&'static str>,
    /// The manifest written beside it (`file = "model.onnx"`).
    pub manifest: Manifest,
}

fn imagenet_input(size: SizePolicy) -> InputSpec {
    InputSpec {
        name: "pixel_values".into(),
        layout: Layout::Nchw,
        range: ColorRange::Unit,
        mean: Some(IMAGENET_MEAN),
        std: Some(IMAGENET_STD),
        size,
        fit: Fit::Stretch,
        pad: None,
    }
}

fn base(role: Role, name: &str, description: &str, source: String, input: InputSpec) -> Manifest {
    Manifest {
        role,
        file: "model.onnx".into(),
        name: Some(name.into()),
        description: description.into(),
        source,
        input,
        depth: None,
        features: None,
        segmenter: None,
        semantic_prior: None,
    }
}

fn source(repo: &str, file: &str) -> String {
    format!("Hugging Face hub {repo}, {file} (freespace models download)")
}

/// Every model `freespace models download` knows.
pub fn catalog() -> Vec<HubModel> {
    let da = "onnx-community/depth-anything-v2-small";
    let dpt = "Xenova/dpt-large";
    let seg = "Xenova/segformer-b0-finetuned-ade-512-512";
    let file = "onnx/model.onnx";
    let mut da_m = base(
        Role::Depth,
        "depth_anything_v2_small",
        "Depth Anything V2 Small (ViT-S/14 DPT head); relative inverse depth",
        source(da, file),
        imagenet_input(SizePolicy::MultipleOf {
            multiple: 14,
            long_side: 518,
        }),
    );
    da_m.depth = Some(DepthSpec {
        output: "predicted_depth".into(),
        kind: DepthKind::Disparity,
    });
    let mut dpt_m = base(
        Role::Depth,
        "dpt_large",
        "DPT-Large (MiDaS v3, ViT-L/16) at 384x384; relative inverse depth",
        source(dpt, file),
        InputSpec {
            mean: Some([0.5; 3]),
            std: Some([0.5; 3]),
            ..imagenet_input(SizePolicy::Fixed {
                width: 384,
                height: 384,
            })
        },
    );
    dpt_m.depth = Some(DepthSpec {
        output: "predicted_depth".into(),
        kind: DepthKind::Disparity,
    });
    let seg_input = imagenet_input(SizePolicy::Fixed {
        width: 512,
        height: 512,
    });
    let mut prior = base(
        Role::SemanticPrior,
        "segformer_b0_ade",
        "SegFormer-B0 fine-tuned on ADE20K at 512x512 (150 classes); floor prior = P(walkable ground: floor 3, road 6, sidewalk 11, earth 13, rug 28, path 52, runway 54)",
        source(seg, file),
        seg_input.clone(),
    );
    prior.semantic_prior = Some(SemanticPriorSpec {
        output: "logits".into(),
        // The walkable-ground classes of the DeepLab preset, in HF's 150-class indexing
        // (no "other" class: one less).
        floor_classes: crate::models::manifest::presets::ADE20K_WALKABLE
            .iter()
            .map(|c| c - 1)
            .collect(),
        activation: Activation::Softmax,
        num_classes: Some(150),
        grid: LogitGrid::HalfPixel,
    });
    let mut segm = base(
        Role::Segmenter,
        "segformer_b0_ade_segmenter",
        "SegFormer-B0 ADE20K as a free-space segmenter (free = the walkable-ground classes: floor 3, road 6, sidewalk 11, earth 13, rug 28, path 52, runway 54)",
        source(seg, file),
        seg_input,
    );
    segm.segmenter = Some(SegmenterSpec {
        // free_class 3 (floor) plus the other walkable-ground classes, as the prior.
        free_classes: crate::models::manifest::presets::ADE20K_WALKABLE
            .iter()
            .map(|c| c - 1)
            .filter(|&c| c != 3)
            .collect(),
        ..SegmenterSpec::new("logits", 3, 4)
    });
    let entry = |name, repo, manifest| HubModel {
        name,
        repo,
        revision: "main",
        file,
        sha256: None,
        manifest,
    };
    vec![
        entry("depth_anything_v2_small", da, da_m),
        entry("dpt_large", dpt, dpt_m),
        entry("segformer_b0_ade", seg, prior),
        entry("segformer_b0_ade_segmenter", seg, segm),
    ]
}

/// The catalog entry called `name`.
pub fn find(name: &str) -> Result<HubModel, HubError> {
    catalog()
        .into_iter()
        .find(|m| m.name == name)
        .ok_or_else(|| HubError::UnknownModel {
            name: name.to_string(),
            known: catalog().iter().map(|m| m.name.to_string()).collect(),
        })
}

/// `{endpoint}/{repo}/resolve/{revision}/{path}`.
pub fn resolve_url(endpoint: &str, repo: &str, revision: &str, path: &str) -> String {
    format!(
        "{}/{repo}/resolve/{revision}/{path}",
        endpoint.trim_end_matches('/')
    )
}

/// The URL a `Location` header points to, relative to `base`.
pub fn join_location(base: &str, location: &str) -> String {
    if location.starts_with("http://") || location.starts_with("https://") {
        return location.to_string();
    }
    let origin_end = base
        .find("://")
        .map(|i| i + 3)
        .and_then(|s| base[s..].find('/').map(|j| s + j))
        .unwrap_or(base.len());
    if location.starts_with('/') {
        format!("{}{location}", &base[..origin_end])
    } else {
        let dir_end = base
            .rfind('/')
            .filter(|&i| i >= origin_end)
            .unwrap_or(origin_end);
        format!("{}/{location}", &base[..dir_end])
    }
}

/// Progress callback: `(bytes so far, total if known)`.
pub type Progress<'a> = &'a mut dyn FnMut(u64, Option<u64>);

/// The result of [`fetch`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fetched {
    /// Bytes in the file.
    pub bytes: u64,
    /// Its SHA-256 (hex).
    pub sha256: String,
    /// Whether the hash was checked against a known value.
    pub verified: bool,
    /// Tries needed (1 = no resume).
    pub attempts: usize,
}

#[cfg_attr(not(feature = "hub"), allow(dead_code))]
fn sha256_file(path: &Path) -> Result<String, HubError> {
    let io = |source| HubError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf).map_err(io)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// What one request attempt ended with.
#[cfg(feature = "hub")]
enum Attempt {
    /// The whole file is in the partial file.
    Complete,
    /// The transfer broke; resume.
    Broken(String),
}

/// Downloads `url` (a hub `resolve` URL) to `dest`, resuming `dest.part` when it exists;
/// `repo`/`file`/`revision` name it in errors, `sha256` is checked when given (else the hub's
/// `X-Linked-Etag` when it is a SHA-256).
#[allow(clippy::too_many_arguments)]
pub fn fetch(
    url: &str,
    dest: &Path,
    repo: &str,
    file: &str,
    revision: &str,
    sha256: Option<&str>,
    progress: Progress<'_>,
) -> Result<Fetched, HubError> {
    #[cfg(not(feature = "hub"))]
    {
        let _ = (url, dest, repo, file, revision, sha256, progress);
        Err(HubError::Disabled)
    }
    #[cfg(feature = "hub")]
    {
        let part = PathBuf::from(format!("{}.part", dest.display()));
        if let Some(dir) = dest.parent() {
            std::fs::create_dir_all(dir).map_err(|source| HubError::Io {
                path: dir.to_path_buf(),
                source,
            })?;
        }
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .max_redirects(0)
            .max_redirects_will_error(false)
            .http_status_as_error(false)
            .user_agent(concat!("freespace/", env!("CARGO_PKG_VERSION")))
            .timeout_connect(Some(std::time::Duration::from_secs(30)))
            .build()
            .into();
        let mut expected = sha256.map(|s| s.to_ascii_lowercase());
        let mut attempts = 0;
        let mut last = String::new();
        while attempts < MAX_ATTEMPTS {
            attempts += 1;
            let have = std::fs::metadata(&part).map(|m| m.len()).unwrap_or(0);
            match attempt(
                &agent,
                url,
                &part,
                have,
                repo,
                file,
                revision,
                &mut expected,
                progress,
            )? {
                Attempt::Complete => {
                    let actual = sha256_file(&part)?;
                    if let Some(exp) = &expected {
                        if *exp != actual {
                            let _ = std::fs::remove_file(&part);
                            return Err(HubError::ShaMismatch {
                                repo: repo.into(),
                                file: file.into(),
                                expected: exp.clone(),
                                actual,
                            });
                        }
                    }
                    let bytes = std::fs::metadata(&part).map(|m| m.len()).unwrap_or(0);
                    std::fs::rename(&part, dest).map_err(|source| HubError::Io {
                        path: dest.to_path_buf(),
                        source,
                    })?;
                    return Ok(Fetched {
                        bytes,
                        sha256: actual,
                        verified: expected.is_some(),
                        attempts,
                    });
                }
                Attempt::Broken(msg) => last = msg,
            }
        }
        Err(HubError::Transfer {
            repo: repo.into(),
            file: file.into(),
            attempts,
            bytes: std::fs::metadata(&part).map(|m| m.len()).unwrap_or(0),
            part,
            message: last,
        })
    }
}

#[cfg(feature = "hub")]
fn is_sha256(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| b.is_ascii_hexdigit())
}

#[cfg(feature = "hub")]
#[allow(clippy::too_many_arguments)]
fn attempt(
    agent: &ureq::Agent,
    url: &str,
    part: &Path,
    have: u64,
    repo: &str,
    file: &str,
    revision: &str,
    expected: &mut Option<String>,
    progress: Progress<'_>,
) -> Result<Attempt, HubError> {
    let io = |source| HubError::Io {
        path: part.to_path_buf(),
        source,
    };
    let mut current = url.to_string();
    let mut redirects = 0;
    let mut resp = loop {
        let mut req = agent.get(&current);
        if have > 0 {
            req = req.header("Range", format!("bytes={have}-"));
        }
        let resp = match req.call() {
            Ok(r) => r,
            Err(e) => return Ok(Attempt::Broken(format!("{current}: {e}"))),
        };
        let header = |name: &str| {
            resp.headers()
                .get(name)
                .and_then(|v| v.to_str().ok())
                .map(|s| s.trim().trim_matches('"').to_string())
        };
        if expected.is_none() {
            if let Some(tag) = header("x-linked-etag").filter(|t| is_sha256(t)) {
                *expected = Some(tag.to_ascii_lowercase());
            }
        }
        let status = resp.status().as_u16();
        if (300..400).contains(&status) {
            let Some(loc) = header("location") else {
                return Err(HubError::Redirect {
                    repo: repo.into(),
                    file: file.into(),
                    message: format!("HTTP {status} without Location from {current}"),
                });
            };
            redirects += 1;
            if redirects > MAX_REDIRECTS {
                return Err(HubError::Redirect {
                    repo: repo.into(),
                    file: file.into(),
                    message: format!("more than {MAX_REDIRECTS} redirects (last {current})"),
                });
            }
            current = join_location(&current, &loc);
            continue;
        }
        break resp;
    };
    let status = resp.status().as_u16();
    let length = resp
        .headers()
        .get("content-length")
        .and_then(|v| v.to_str().ok())
        .and_then(|s| s.trim().parse::<u64>().ok());
    let (mut out, start, total) = match status {
        200 => {
            let f = std::fs::File::create(part).map_err(io)?;
            (f, 0, length)
        }
        206 => {
            let f = std::fs::OpenOptions::new()
                .append(true)
                .open(part)
                .map_err(io)?;
            (f, have, length.map(|l| l + have))
        }
        // The partial file already holds everything.
        416 if have > 0 => return Ok(Attempt::Complete),
        404 => {
            return Err(HubError::NotFound {
                repo: repo.into(),
                file: file.into(),
                revision: revision.into(),
                url: current,
            })
        }
        s => {
            return Err(HubError::Status {
                repo: repo.into(),
                file: file.into(),
                status: s,
                url: current,
            })
        }
    };
    let mut done = start;
    progress(done, total);
    let mut reader = resp.body_mut().as_reader();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = match reader.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) => {
                out.flush().map_err(io)?;
                return Ok(Attempt::Broken(format!("{current}: {e}")));
            }
        };
        out.write_all(&buf[..n]).map_err(io)?;
        done += n as u64;
        progress(done, total);
    }
    out.flush().map_err(io)?;
    match total {
        Some(t) if done < t => Ok(Attempt::Broken(format!(
            "{current}: connection closed after {done} of {t} bytes"
        ))),
        _ => Ok(Attempt::Complete),
    }
}

/// Downloads catalog model `model` into `models_dir/<name>/model.onnx` and writes its
/// manifest; returns the folder and what [`fetch`] reported. An existing `model.onnx` is kept
/// (delete the folder to download again).
pub fn download(
    model: &HubModel,
    models_dir: &Path,
    endpoint: &str,
    progress: Progress<'_>,
) -> Result<(PathBuf, Option<Fetched>), HubError> {
    let dir = models_dir.join(model.name);
    let dest = dir.join("model.onnx");
    let fetched = if dest.is_file() {
        None
    } else {
        let url = resolve_url(endpoint, model.repo, model.revision, model.file);
        Some(fetch(
            &url,
            &dest,
            model.repo,
            model.file,
            model.revision,
            model.sha256,
            progress,
        )?)
    };
    model.manifest.save(&dir)?;
    Ok((dir, fetched))
}

#[cfg(any(test, feature = "test-server"))]
pub mod test_server;

#[cfg(all(test, feature = "hub"))]
mod tests {
    use super::test_server::{serve, sha, Served};
    use super::*;
    use std::collections::HashMap;

    fn fixture_bytes() -> Vec<u8> {
        freespace_onnx::fixtures::segmenter(
            "pixel_values",
            "logits",
            4,
            &[1.0; 150],
            &[0.0; 150],
            false,
        )
        .to_bytes()
    }

    fn model(repo: &'static str) -> HubModel {
        let mut m = find("segformer_b0_ade").expect("catalog");
        m.repo = repo;
        m
    }

    #[test]
    fn catalog_names_urls_and_locations() {
        let names: Vec<&str> = catalog().iter().map(|m| m.name).collect();
        assert_eq!(
            names,
            [
                "depth_anything_v2_small",
                "dpt_large",
                "segformer_b0_ade",
                "segformer_b0_ade_segmenter"
            ]
        );
        for m in catalog() {
            let text = m.manifest.to_toml();
            Manifest::parse(&text, Path::new("x")).expect(m.name);
        }
        let err = find("nope").expect_err("unknown").to_string();
        assert!(err.contains("dpt_large"), "{err}");
        assert_eq!(
            resolve_url(
                "https://huggingface.co/",
                "Xenova/dpt-large",
                "main",
                "onnx/model.onnx"
            ),
            "https://huggingface.co/Xenova/dpt-large/resolve/main/onnx/model.onnx"
        );
        assert_eq!(
            join_location("http://a:1/x/y/z", "/cdn/f"),
            "http://a:1/cdn/f"
        );
        assert_eq!(join_location("http://a:1/x/y/z", "w"), "http://a:1/x/y/w");
        assert_eq!(
            join_location("http://a:1/x", "https://cdn/q?x=1"),
            "https://cdn/q?x=1"
        );
    }

    #[test]
    fn downloads_through_a_redirect_and_writes_the_manifest() {
        let bytes = fixture_bytes();
        let mut files = HashMap::new();
        files.insert(
            "acme/seg/onnx/model.onnx".to_string(),
            Served {
                bytes: bytes.clone(),
                etag: Some(sha(&bytes)),
                truncate_first: 0,
            },
        );
        let hub = serve(files);
        let tmp = tempfile::tempdir().expect("tmp");
        let mut calls = 0;
        let mut last = (0, None);
        let (dir, fetched) = download(
            &model("acme/seg"),
            tmp.path(),
            &hub.endpoint,
            &mut |d, t| {
                calls += 1;
                last = (d, t);
            },
        )
        .expect("download");
        let fetched = fetched.expect("fetched");
        assert!(fetched.verified && fetched.attempts == 1, "{fetched:?}");
        assert_eq!(std::fs::read(dir.join("model.onnx")).expect("read"), bytes);
        assert_eq!(last, (bytes.len() as u64, Some(bytes.len() as u64)));
        assert!(calls >= 2);
        assert!(!dir.join("model.onnx.part").exists());
        let man = Manifest::load(&dir).expect("manifest");
        assert_eq!(
            man.semantic_prior.as_ref().map(|s| s.floor_classes.clone()),
            Some(vec![3, 6, 11, 13, 28, 52, 54])
        );
        // The folder opens as a semantic prior and runs (when ONNX Runtime is installed).
        if crate::runtime::available_or_skip("downloads_through_a_redirect_and_writes_the_manifest")
        {
            let mut m = crate::models::SemanticPriorModel::open(
                &dir,
                &crate::runtime::SessionConfig::with_threads(1),
            )
            .expect("open");
            let img = freespace_core::image::RgbImage::new(64, 48);
            let s = m.predict(&img).expect("predict");
            assert_eq!((s.width, s.height, s.num_classes), (64, 48, 150));
        }
        // A second run keeps the file.
        let (_, again) = download(
            &model("acme/seg"),
            tmp.path(),
            &hub.endpoint,
            &mut |_, _| {},
        )
        .expect("again");
        assert!(again.is_none());
        let log = hub.requests.lock().expect("log").clone();
        assert_eq!(log.len(), 2, "{log:?}");
        assert!(
            log[0].starts_with("/acme/seg/resolve/main/onnx/model.onnx"),
            "{log:?}"
        );
    }

    #[test]
    fn missing_file_is_a_clear_404() {
        let hub = serve(HashMap::new());
        let tmp = tempfile::tempdir().expect("tmp");
        let err = download(
            &model("acme/absent"),
            tmp.path(),
            &hub.endpoint,
            &mut |_, _| {},
        )
        .expect_err("404");
        let msg = err.to_string();
        assert!(matches!(err, HubError::NotFound { .. }), "{msg}");
        assert!(
            msg.contains("acme/absent") && msg.contains("onnx/model.onnx") && msg.contains("404"),
            "{msg}"
        );
        assert!(!tmp.path().join("segformer_b0_ade/manifest.toml").exists());
    }

    #[test]
    fn truncated_transfer_is_resumed_with_range() {
        let bytes: Vec<u8> = (0..200_000u32).map(|i| (i * 31 % 251) as u8).collect();
        let mut files = HashMap::new();
        files.insert(
            "acme/big/onnx/model.onnx".to_string(),
            Served {
                bytes: bytes.clone(),
                etag: None,
                truncate_first: 1,
            },
        );
        let hub = serve(files);
        let tmp = tempfile::tempdir().expect("tmp");
        let dest = tmp.path().join("m/model.onnx");
        let url = resolve_url(&hub.endpoint, "acme/big", "main", "onnx/model.onnx");
        let f = fetch(
            &url,
            &dest,
            "acme/big",
            "onnx/model.onnx",
            "main",
            Some(&sha(&bytes)),
            &mut |_, _| {},
        )
        .expect("resumed");
        assert_eq!(f.attempts, 2, "{f:?}");
        assert!(f.verified);
        assert_eq!(std::fs::read(&dest).expect("read"), bytes);
        let log = hub.requests.lock().expect("log").clone();
        let half = bytes.len() / 2;
        assert!(
            log.iter()
                .any(|l| l.ends_with(&format!("range=Some({half})"))),
            "{log:?}"
        );
        // A leftover complete .part (e.g. killed before the rename) is finished without refetching.
        let dest2 = tmp.path().join("n/model.onnx");
        std::fs::create_dir_all(tmp.path().join("n")).expect("mkdir");
        std::fs::write(tmp.path().join("n/model.onnx.part"), &bytes).expect("write");
        let f2 = fetch(
            &url,
            &dest2,
            "acme/big",
            "onnx/model.onnx",
            "main",
            None,
            &mut |_, _| {},
        )
        .expect("416");
        assert_eq!(f2.bytes, bytes.len() as u64);
    }

    #[test]
    fn sha_mismatch_is_an_error_and_deletes_the_partial_file() {
        let bytes = fixture_bytes();
        let mut files = HashMap::new();
        files.insert(
            "acme/bad/onnx/model.onnx".to_string(),
            Served {
                bytes,
                etag: Some("0".repeat(64)),
                truncate_first: 0,
            },
        );
        let hub = serve(files);
        let tmp = tempfile::tempdir().expect("tmp");
        let err = download(
            &model("acme/bad"),
            tmp.path(),
            &hub.endpoint,
            &mut |_, _| {},
        )
        .expect_err("mismatch");
        let msg = err.to_string();
        assert!(matches!(err, HubError::ShaMismatch { .. }), "{msg}");
        assert!(
            msg.contains("acme/bad") && msg.contains(&"0".repeat(64)),
            "{msg}"
        );
        let dir = tmp.path().join("segformer_b0_ade");
        assert!(!dir.join("model.onnx").exists() && !dir.join("model.onnx.part").exists());
    }
}
