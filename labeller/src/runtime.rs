//! Finding and loading ONNX Runtime (`ort` with `load-dynamic`), once per process.
//!
//! The shared library comes from the PyPI `onnxruntime` wheel, unpacked by `scripts/setup.sh`
//! into `<repo>/.cache/onnxruntime/lib/`. [`find_library`] looks, in this order, at:
//!
//! 1. `ORT_DYLIB_PATH`, when set and non-empty (a file; an error if it does not exist);
//! 2. `libonnxruntime.so*` next to the running executable;
//! 3. `.cache/onnxruntime/lib/libonnxruntime.so*` in the executable's directory or any parent,
//!    then in the current directory or any parent;
//! 4. `/usr/local/lib/freespace/libonnxruntime.so*` (the container image).
//!
//! No environment variable is needed after set-up.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use thiserror::Error;

/// The command that installs the runtime library.
pub const SETUP_COMMAND: &str = "scripts/setup.sh";
/// Directory (relative to the repository root) where set-up unpacks the library.
pub const CACHE_LIB_DIR: &str = ".cache/onnxruntime/lib";
/// Where the container image installs the library.
pub const SYSTEM_LIB_DIR: &str = "/usr/local/lib/freespace";
/// The ONNX Runtime version set-up installs.
pub const ORT_VERSION: &str = "1.32.0";

/// Errors from loading ONNX Runtime or creating a session.
#[derive(Debug, Error)]
pub enum RuntimeError {
    /// No library was found in any searched place.
    #[error(
        "ONNX Runtime (libonnxruntime.so) was not found; run `{SETUP_COMMAND}` from the repository \
         to install onnxruntime {ORT_VERSION}, or set ORT_DYLIB_PATH to the library. Searched: {}",
        .searched.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    NotFound {
        /// Every directory or file looked at.
        searched: Vec<PathBuf>,
    },
    /// `ORT_DYLIB_PATH` names a file that does not exist.
    #[error("ORT_DYLIB_PATH is set to {path} but that file does not exist; unset it to use the library installed by `{SETUP_COMMAND}`")]
    EnvPathMissing {
        /// The value of `ORT_DYLIB_PATH`.
        path: PathBuf,
    },
    /// The library exists but could not be loaded.
    #[error("could not load ONNX Runtime from {path}: {message} (re-run `{SETUP_COMMAND}`)")]
    Load {
        /// The library file.
        path: PathBuf,
        /// What `ort` reported.
        message: String,
    },
    /// The model file does not exist.
    #[error("model file {0} does not exist")]
    ModelMissing(PathBuf),
    /// ONNX Runtime rejected the session options or the model.
    #[error("ONNX Runtime could not create a session for {what}: {message}")]
    Session {
        /// The model (path or description).
        what: String,
        /// What ONNX Runtime reported.
        message: String,
    },
}

/// Session settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SessionConfig {
    /// Intra-op threads; `0` lets ONNX Runtime choose (one per core).
    pub intra_threads: usize,
    /// Full graph optimisation (`true`, the default) or basic only.
    pub optimize: bool,
    /// Let idle intra-op threads spin-wait for work (ONNX Runtime's default, `true`). Off where
    /// several sessions take turns on the same cores, as in the labeller: there the spinning
    /// threads of the session that just finished slow the next one down (int8 DeepLab after
    /// PyDNet++ on 2 cores: 72–79 ms with spinning, 52–54 ms without, 51 ms alone).
    pub spinning: bool,
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            intra_threads: 0,
            optimize: true,
            spinning: true,
        }
    }
}

impl SessionConfig {
    /// A configuration with `threads` intra-op threads.
    pub fn with_threads(threads: usize) -> Self {
        Self {
            intra_threads: threads,
            ..Self::default()
        }
    }
}

fn is_ort_lib_name(name: &str) -> bool {
    name == "libonnxruntime.so" || name.starts_with("libonnxruntime.so.")
}

/// The best `libonnxruntime.so*` in `dir`: the unversioned name first, then the highest
/// versioned name (file names sorted), `None` when there is none.
fn lib_in_dir(dir: &Path) -> Option<PathBuf> {
    let plain = dir.join("libonnxruntime.so");
    if plain.is_file() {
        return Some(plain);
    }
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_str().is_some_and(is_ort_lib_name))
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    found.sort();
    found.pop()
}

/// The directories searched after `ORT_DYLIB_PATH`, in order, for an executable at `exe` and a
/// working directory `cwd`.
pub fn search_dirs(exe: Option<&Path>, cwd: Option<&Path>) -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    let exe_dir = exe.and_then(Path::parent);
    if let Some(d) = exe_dir {
        dirs.push(d.to_path_buf());
    }
    for start in [exe_dir, cwd].into_iter().flatten() {
        for anc in start.ancestors() {
            let d = anc.join(CACHE_LIB_DIR);
            if !dirs.contains(&d) {
                dirs.push(d);
            }
        }
    }
    dirs.push(PathBuf::from(SYSTEM_LIB_DIR));
    dirs
}

/// Finds the ONNX Runtime library (see the module documentation for the order).
pub fn find_library() -> Result<PathBuf, RuntimeError> {
    if let Some(v) = std::env::var_os("ORT_DYLIB_PATH").filter(|v| !v.is_empty()) {
        let p = PathBuf::from(v);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(RuntimeError::EnvPathMissing { path: p })
        };
    }
    let exe = std::env::current_exe()
        .ok()
        .map(|p| p.canonicalize().unwrap_or(p));
    let cwd = std::env::current_dir().ok();
    find_library_in(&search_dirs(exe.as_deref(), cwd.as_deref()))
}

/// The first directory of `dirs` holding a `libonnxruntime.so*`.
pub fn find_library_in(dirs: &[PathBuf]) -> Result<PathBuf, RuntimeError> {
    dirs.iter()
        .find_map(|d| lib_in_dir(d))
        .ok_or_else(|| RuntimeError::NotFound {
            searched: dirs.to_vec(),
        })
}

struct Loaded {
    env: Environment,
    path: PathBuf,
}

static RUNTIME: OnceLock<Result<Loaded, String>> = OnceLock::new();

fn load() -> Result<Loaded, RuntimeError> {
    let path = find_library()?;
    let builder = ort::init_from(&path).map_err(|e| RuntimeError::Load {
        path: path.clone(),
        message: e.to_string(),
    })?;
    let env = builder
        .with_name("freespace")
        .build()
        .map_err(|e| RuntimeError::Load {
            path: path.clone(),
            message: e.to_string(),
        })?;
    Ok(Loaded { env, path })
}

fn loaded() -> Result<&'static Loaded, RuntimeError> {
    // The error is kept as text so that every later call reports the same failure.
    match RUNTIME.get_or_init(|| load().map_err(|e| e.to_string())) {
        Ok(l) => Ok(l),
        Err(msg) => Err(RuntimeError::Load {
            path: PathBuf::from("libonnxruntime.so"),
            message: msg.clone(),
        }),
    }
}

/// Loads ONNX Runtime (once per process) and returns the library's path.
pub fn init() -> Result<&'static Path, RuntimeError> {
    loaded().map(|l| l.path.as_path())
}

/// The process-wide ONNX Runtime environment, loading the library on first use.
pub fn environment() -> Result<&'static Environment, RuntimeError> {
    loaded().map(|l| &l.env)
}

fn session_err(what: &str) -> impl Fn(String) -> RuntimeError + '_ {
    move |message| RuntimeError::Session {
        what: what.to_string(),
        message,
    }
}

fn builder(
    config: &SessionConfig,
    what: &str,
    precise_int8: bool,
) -> Result<ort::session::builder::SessionBuilder, RuntimeError> {
    let env = environment()?;
    let err = session_err(what);
    let b = Session::builder(env).map_err(|e| err(e.to_string()))?;
    let level = if config.optimize {
        GraphOptimizationLevel::All
    } else {
        GraphOptimizationLevel::Level1
    };
    let b = b
        .with_optimization_level(level)
        .map_err(|e| err(e.to_string()))?;
    let b = b
        .with_intra_threads(config.intra_threads)
        .map_err(|e| err(e.to_string()))?;
    let b = b
        .with_intra_op_spinning(config.spinning)
        .map_err(|e| err(e.to_string()))?;
    // Where the u8×s8 kernels can saturate, 8-bit weights run on exact u8×u8 kernels (ONNX
    // Runtime converts them at load); float models and 7-bit weights are left as they are.
    let b = if precise_int8 {
        b.with_config_entry(PRECISE_INT8_KEY, "1")
            .map_err(|e| err(e.to_string()))?
    } else {
        b
    };
    Ok(b)
}

/// The session option that makes ONNX Runtime run 8-bit weights on u8×u8 kernels on x86 CPUs
/// without VNNI (it converts int8 weights with a value outside -64..=64 to uint8 at load).
pub const PRECISE_INT8_KEY: &str = "session.x64quantprecision";

/// Whether ONNX Runtime's u8×s8 kernels can saturate on this CPU: x86-64 without AVX-512 VNNI
/// or AVX-VNNI. There the kernels add two u8·s8 products in a saturating 16-bit sum
/// (`vpmaddubsw`), which 8-bit weights overflow (2·255·127 > 32 767) and 7-bit weights do not
/// (2·255·63 = 32 130). Every session sets [`PRECISE_INT8_KEY`] on such a CPU, and the
/// labeller's AVX2 twins have 7-bit weights (`freespace_onnx::quantize::QuantizeOptions::AVX2`).
pub fn int8_saturates() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        !(std::is_x86_feature_detected!("avx512vnni") || std::is_x86_feature_detected!("avxvnni"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Commits a session with [`PRECISE_INT8_KEY`] where [`int8_saturates`], else without it; a
/// model that ONNX Runtime cannot load with that option (1.32 fails on graphs whose int8 weights
/// it would convert twice: "Attempt to replace the existing tensor", e.g. the tf2onnx DeepLab
/// file with its int8 weights behind `DequantizeLinear`) is loaded without it, as before.
fn commit(
    config: &SessionConfig,
    what: &str,
    commit: impl Fn(ort::session::builder::SessionBuilder) -> ort::Result<Session>,
) -> Result<Session, RuntimeError> {
    let err = session_err(what);
    if int8_saturates() {
        if let Ok(s) = commit(builder(config, what, true)?) {
            return Ok(s);
        }
    }
    commit(builder(config, what, false)?).map_err(|e| err(e.to_string()))
}

/// Creates a session for the ONNX file at `path`.
pub fn session_from_file(path: &Path, config: &SessionConfig) -> Result<Session, RuntimeError> {
    if !path.is_file() {
        return Err(RuntimeError::ModelMissing(path.to_path_buf()));
    }
    let what = path.display().to_string();
    commit(config, &what, |mut b| b.commit_from_file(path))
}

/// Creates a session for an in-memory ONNX model (e.g. a generated fixture).
pub fn session_from_bytes(bytes: &[u8], config: &SessionConfig) -> Result<Session, RuntimeError> {
    commit(config, "an in-memory model", |mut b| b.commit_from_memory(bytes))
}

/// Writes the graph ONNX Runtime makes of `bytes` with its basic (level-1) optimisations —
/// constant folding, `Conv` + `BatchNormalization`/`Mul`/`Add` fusion, identity removal — to
/// `out`. Level 1 uses only standard ONNX operators, so the file is portable (input of
/// `freespace_onnx::quantize`).
pub fn write_basic_optimized(bytes: &[u8], out: &Path) -> Result<(), RuntimeError> {
    let what = out.display().to_string();
    let err = session_err(&what);
    let config = SessionConfig {
        intra_threads: 1,
        optimize: false,
        spinning: true,
    };
    let b = builder(&config, &what, false)?;
    let mut b = b
        .with_optimized_model_path(out)
        .map_err(|e| err(e.to_string()))?;
    b.commit_from_memory(bytes).map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// For tests that need ONNX Runtime: `true` when it loads; otherwise prints why the test is
/// skipped and returns `false`, or panics when `FREESPACE_REQUIRE_ORT=1` (CI, after set-up).
pub fn available_or_skip(test: &str) -> bool {
    match init() {
        Ok(_) => true,
        Err(e) => {
            if std::env::var("FREESPACE_REQUIRE_ORT").is_ok_and(|v| v == "1") {
                panic!("{test}: FREESPACE_REQUIRE_ORT=1 but ONNX Runtime is unavailable: {e}");
            }
            eprintln!("SKIP {test}: {e}");
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn search_order_walks_up_from_exe_then_cwd() {
        let dirs = search_dirs(
            Some(Path::new("/a/b/target/release/freespace")),
            Some(Path::new("/w/x")),
        );
        let s: Vec<String> = dirs.iter().map(|p| p.display().to_string()).collect();
        assert_eq!(s[0], "/a/b/target/release");
        assert_eq!(s[1], "/a/b/target/release/.cache/onnxruntime/lib");
        assert!(s.contains(&"/a/b/.cache/onnxruntime/lib".to_string()));
        assert!(s.contains(&"/w/.cache/onnxruntime/lib".to_string()));
        let exe_pos = s.iter().position(|d| d == "/a/.cache/onnxruntime/lib");
        let cwd_pos = s.iter().position(|d| d == "/w/x/.cache/onnxruntime/lib");
        assert!(exe_pos < cwd_pos);
        assert_eq!(s.last().map(String::as_str), Some(SYSTEM_LIB_DIR));
    }

    #[test]
    fn finds_versioned_library_and_reports_setup_when_missing() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let empty = tmp.path().join("empty");
        let with = tmp.path().join("with");
        std::fs::create_dir_all(&empty).expect("mkdir");
        std::fs::create_dir_all(&with).expect("mkdir");
        let err = find_library_in(&[empty.clone()]).expect_err("nothing there");
        let msg = err.to_string();
        assert!(msg.contains(SETUP_COMMAND), "{msg}");
        assert!(msg.contains(&empty.display().to_string()), "{msg}");
        std::fs::write(with.join("libonnxruntime.so.1.32.0"), b"x").expect("write");
        std::fs::write(with.join("libonnxruntime_providers_shared.so"), b"x").expect("write");
        let found = find_library_in(&[empty, with.clone()]).expect("found");
        assert_eq!(found, with.join("libonnxruntime.so.1.32.0"));
    }
}
