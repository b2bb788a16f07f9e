//! What every sharded batch command shares at the binary edge: `--shard`/`--scratch`/
//! `--chunk` flags, the shard from the engine's environment, run logs written after each chunk,
//! and the exit codes of [`freespace_batch::exit`] (documented for Kubernetes
//! `podFailurePolicy` in the README's "Fleet scale" section).

use std::path::{Path, PathBuf};


use anyhow::Result;
use freespace_batch::scratch::{self, Scratch};
use freespace_batch::units::{self, Unit};
use freespace_batch::{exit, shard, Location, ShardSpec, StoreError, Stores};
use serde_json::Value;

/// `--shard`, `--scratch`, `--chunk`.
#[derive(Debug, Clone, clap::Args)]
pub struct FleetArgs {
    /// Do shard I of N (0-based, e.g. 2/4): the items whose name hashes to I
    /// (freespace_batch::shard::shard_of). Default: $FREESPACE_SHARD, else the Slurm array task
    /// (SLURM_ARRAY_TASK_ID/MIN/STEP/COUNT), else the Kubernetes Indexed Job
    /// (JOB_COMPLETION_INDEX and FREESPACE_SHARD_COUNT), else everything.
    /// A bad spec (4/4, 0/0, x) is a one-line error before any work, exit 2.
    #[arg(long, value_name = "I/N", env = "FREESPACE_SHARD")]
    pub shard: Option<String>,
    /// Local scratch folder for objects read from and written to object stores (photos of one
    /// chunk, logs one at a time). Default: $FREESPACE_SCRATCH, else the system temp folder.
    #[arg(long, value_name = "DIR", env = "FREESPACE_SCRATCH")]
    pub scratch: Option<PathBuf>,
    /// Items per chunk: outputs are published and the run log written after each chunk, so a
    /// killed shard loses at most one chunk's work (default 32).
    #[arg(long, value_name = "N", default_value_t = 32)]
    pub chunk: usize,
}

/// The shard, the stores and a scratch folder for one command run.
pub struct Fleet {
    /// This process's shard.
    pub shard: ShardSpec,
    /// Object stores and their runtime.
    pub stores: Stores,
    /// Scratch folder: removed at the end, on an error, on SIGTERM/SIGINT/SIGHUP, and (left by a
    /// SIGKILL) by the next run on this host (freespace_batch::scratch).
    pub scratch: Scratch,
    /// Items per chunk.
    pub chunk: usize,
}

impl Fleet {
    /// Resolves the shard and the stores; every error is a usage error (exit 2).
    pub fn new(a: &FleetArgs, command: &str) -> Result<Fleet> {
        let flag = a.shard.as_deref().map(str::parse::<ShardSpec>).transpose().map_err(Usage::from)?;
        let shard = shard::resolve_env(flag).map_err(Usage::from)?;
        let stores = Stores::from_env().map_err(Usage::from)?;
        let root = a.scratch.clone().unwrap_or_else(std::env::temp_dir);
        std::fs::create_dir_all(&root).map_err(|e| Usage(format!("cannot create the scratch folder {}: {e}; pass --scratch DIR", root.display())))?;
        let scratch = Scratch::new(&root, command, shard)
            .map_err(|e| Usage(format!("cannot write to the scratch folder {}: {e}; pass --scratch DIR", root.display())))?;
        for n in scratch.swept.notes() {
            eprintln!("note: scratch {}: {n}", root.display());
        }
        scratch::exit_on_signals(&stores);
        Ok(Fleet { shard, stores, scratch, chunk: a.chunk.max(1) })
    }

    /// Parses a location (usage error when it cannot be).
    pub fn location(&self, s: &str) -> Result<Location> {
        Ok(self.stores.location(s).map_err(Usage::from)?)
    }

    /// The robot logs named on the command line (`.bag` / `.mcap` files, rosbag2 folders,
    /// object-store prefixes): their locations and every log under them as a shard unit. A
    /// local path that does not exist is a usage error.
    pub fn log_units(&self, logs: &[String]) -> Result<(Vec<Location>, Vec<Unit>)> {
        let inputs: Vec<Location> = logs.iter().map(|s| self.location(s)).collect::<Result<_>>()?;
        for l in &inputs {
            if let Location::Local(p) = l {
                if !p.exists() {
                    return Err(Usage(format!(
                        "{} does not exist; pass .bag / .mcap files, rosbag2 folders or object-store prefixes",
                        p.display()
                    ))
                    .into());
                }
            }
        }
        let units = units::list_units(&inputs, &["bag", "mcap"]).map_err(Usage::from)?;
        Ok((inputs, units))
    }

    /// A fresh scratch sub-folder (`a/b` creates both levels).
    pub fn dir(&self, name: &str) -> Result<PathBuf> {
        Ok(self.scratch.dir(name)?)
    }

    /// The previous run log of this shard at `out/<name>`, if one is there (a resumed shard
    /// keeps the entries of the items it finished before).
    pub fn previous_log(&self, out: &Location, name: &str) -> Option<Value> {
        out.read(name).ok().and_then(|b| serde_json::from_slice(&b).ok())
    }
}

/// A problem found before any work (arguments, environment, inputs, outputs): exit 2.
#[derive(Debug)]
pub struct Usage(pub String);

impl std::fmt::Display for Usage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Usage {}

impl From<freespace_batch::ShardError> for Usage {
    fn from(e: freespace_batch::ShardError) -> Self {
        Usage(e.to_string())
    }
}

impl From<StoreError> for Usage {
    fn from(e: StoreError) -> Self {
        Usage(e.to_string())
    }
}

/// A storage failure mid-run (a rerun of the shard resumes): exit 3.
#[derive(Debug)]
pub struct Transient(pub String);

impl std::fmt::Display for Transient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Transient {}

/// Ends the process with the batch exit codes: `Ok(true)` 0, `Ok(false)` 1 (items failed),
/// a [`Transient`] or transient [`StoreError`] 3, anything else 2; errors are one line.
pub fn finish(r: Result<bool>) -> ! {
    // Destructors ran when the command returned; this catches anything still registered.
    scratch::cleanup_all();
    match r {
        Ok(true) => std::process::exit(0),
        Ok(false) => std::process::exit(exit::ITEMS_FAILED),
        Err(e) => {
            let one = format!("{e:#}").split_whitespace().collect::<Vec<_>>().join(" ");
            eprintln!("error: {one}");
            let transient = e.downcast_ref::<Transient>().is_some()
                || e.downcast_ref::<StoreError>().is_some_and(StoreError::is_transient);
            std::process::exit(if transient { exit::TRANSIENT } else { exit::USAGE })
        }
    }
}

/// Writes a run log (JSON, pretty) as `out/<name>`, replacing an earlier one.
pub fn write_log(out: &Location, name: &str, log: &Value) -> Result<()> {
    let bytes = serde_json::to_vec_pretty(log)?;
    out.put(name, bytes, true).map_err(|e| Transient(format!("writing the run log {}: {e}; rerun the shard to resume", out.join_display(name))))?;
    Ok(())
}

/// `stem` of a file name (`a.b.png` → `a.b`).
pub fn stem(name: &str) -> &str {
    Path::new(name).file_stem().and_then(|s| s.to_str()).unwrap_or(name)
}
