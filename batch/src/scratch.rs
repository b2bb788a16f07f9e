//! Temporary folders and files of a batch run, removed on every way out: a [`Scratch`] folder
//! (downloads, staged outputs) and [`TempGuard`]s (a `.freespace-tmp-*` folder staged beside a
//! local output) are removed when dropped (a normal return or an error), by [`cleanup_all`]
//! (called before `std::process::exit` paths that skip destructors, such as the closed-stdout
//! exit) and by the SIGTERM / SIGINT / SIGHUP handler of [`exit_on_signals`] (Slurm's `scancel`
//! and Kubernetes send SIGTERM first), which removes them and exits with 128 + the signal.
//!
//! A `SIGKILL` (or a lost machine) cannot be caught: what such a run left is found by the next
//! run, [`sweep`]. Every name carries its owner, `<pid>@<host>`: a folder or file of this host
//! whose process is gone (no `/proc/<pid>`) is removed; one of another host (an output folder on
//! a shared file system) or of a live process is left alone and reported. Names without an
//! owner (written before owners were recorded) are reported, never removed.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use crate::shard::ShardSpec;

/// The live temporaries of this process (removed by [`cleanup_all`]).
fn live() -> &'static Mutex<BTreeSet<PathBuf>> {
    static LIVE: OnceLock<Mutex<BTreeSet<PathBuf>>> = OnceLock::new();
    LIVE.get_or_init(|| Mutex::new(BTreeSet::new()))
}

fn register(p: &Path) {
    if let Ok(mut l) = live().lock() {
        l.insert(p.to_path_buf());
    }
}

fn unregister(p: &Path) {
    if let Ok(mut l) = live().lock() {
        l.remove(p);
    }
}

/// Removes a folder or file, retrying a few times: a transfer still finishing may add a file
/// while the folder is being removed.
fn remove(p: &Path) {
    for _ in 0..5 {
        let r = if p.is_dir() { std::fs::remove_dir_all(p) } else { std::fs::remove_file(p) };
        match r {
            Ok(()) => return,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return,
            Err(_) => std::thread::sleep(std::time::Duration::from_millis(20)),
        }
    }
}

/// Removes every live temporary of this process now (before an exit that skips destructors).
pub fn cleanup_all() {
    let paths: Vec<PathBuf> = match live().lock() {
        Ok(mut l) => std::mem::take(&mut *l).into_iter().collect(),
        Err(_) => return,
    };
    for p in paths.iter().rev() {
        remove(p);
    }
}

/// This host's name as owners record it (`/proc/sys/kernel/hostname`, else `$HOSTNAME`, else
/// `localhost`), reduced to `[A-Za-z0-9._-]`.
pub fn host() -> &'static str {
    static HOST: OnceLock<String> = OnceLock::new();
    HOST.get_or_init(|| {
        let raw = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .ok()
            .or_else(|| std::env::var("HOSTNAME").ok())
            .unwrap_or_default();
        let h: String = raw.trim().chars().filter(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-')).collect();
        if h.is_empty() { "localhost".into() } else { h }
    })
}

/// `<pid>@<host>` of this process: the owner part of every temporary name.
pub fn owner() -> String {
    format!("{}@{}", std::process::id(), host())
}

/// The owner recorded in a temporary's name: the digits before the last `@` (after the last
/// `-` or `.`) and the host after it (up to a `.part` suffix); a legacy name with a trailing
/// `-<pid>` and no host is taken as this host's.
fn owner_of(name: &str) -> Option<(u32, String)> {
    let name = name.strip_suffix(".part").unwrap_or(name);
    match name.rsplit_once('@') {
        Some((head, host)) => {
            let pid = head.rsplit(['-', '.']).next()?.parse().ok()?;
            Some((pid, host.to_string()))
        }
        None => name.rsplit('-').next()?.parse().ok().map(|pid| (pid, host().to_string())),
    }
}

/// Whether process `pid` runs on this host: `/proc/<pid>` exists. `None` where there is no
/// `/proc` to ask (then nothing is removed).
fn alive(pid: u32) -> Option<bool> {
    if !Path::new("/proc/self").exists() {
        return None;
    }
    Some(pid == std::process::id() || Path::new("/proc").join(pid.to_string()).exists())
}

/// What [`sweep`] did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Sweep {
    /// Temporaries of dead processes of this host, removed.
    pub removed: Vec<PathBuf>,
    /// Temporaries left alone, with why (another host, no owner in the name, no `/proc`); those
    /// of live processes of this host are not listed.
    pub kept: Vec<(PathBuf, String)>,
}

impl Sweep {
    /// One line per non-empty part, for the command's notes (empty when nothing was found).
    pub fn notes(&self) -> Vec<String> {
        let mut v = Vec::new();
        if !self.removed.is_empty() {
            v.push(format!(
                "removed {} temporaries left by killed runs ({}{})",
                self.removed.len(),
                self.removed[0].display(),
                if self.removed.len() > 1 { ", …" } else { "" }
            ));
        }
        if !self.kept.is_empty() {
            v.push(format!(
                "left {} temporaries of other runs alone ({}: {}{}); they are never read as inputs",
                self.kept.len(),
                self.kept[0].0.display(),
                self.kept[0].1,
                if self.kept.len() > 1 { ", …" } else { "" }
            ));
        }
        v
    }
}

/// Finds the temporaries in `dir` whose names start with one of `prefixes` (and, for the
/// `"."` prefix, end with `.part`): those of this host's dead processes are removed, the others
/// reported. A `dir` that does not exist has none.
pub fn sweep(dir: &Path, prefixes: &[&str]) -> Sweep {
    let mut s = Sweep::default();
    let Ok(rd) = std::fs::read_dir(dir) else { return s };
    let mut names: Vec<(String, PathBuf)> = rd.flatten().map(|e| (e.file_name().to_string_lossy().into_owned(), e.path())).collect();
    names.sort();
    for (name, path) in names {
        let matches = prefixes.iter().any(|p| name.starts_with(p) && (*p != "." || name.ends_with(".part")));
        if !matches {
            continue;
        }
        match owner_of(&name) {
            Some((pid, h)) if h == host() => match alive(pid) {
                Some(false) => {
                    remove(&path);
                    s.removed.push(path);
                }
                // A live run's: normal (concurrent shards), not worth a note.
                Some(true) => {}
                None => s.kept.push((path, "no /proc to tell whether its process runs".into())),
            },
            Some((_, h)) => s.kept.push((path, format!("written on host {h}"))),
            None => s.kept.push((path, "no owner in its name (an older freespace); remove it once no run is live".into())),
        }
    }
    s
}

/// A temporary folder or file removed when dropped, by [`cleanup_all`] and on SIGTERM.
#[derive(Debug)]
pub struct TempGuard {
    path: PathBuf,
}

impl TempGuard {
    /// Guards `path` (created by the caller, or about to be).
    pub fn new(path: PathBuf) -> TempGuard {
        register(&path);
        TempGuard { path }
    }

    /// The guarded path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for TempGuard {
    fn drop(&mut self) {
        remove(&self.path);
        unregister(&self.path);
    }
}

/// A run's scratch folder, `<root>/freespace-<command>-<I>-of-<N>-<pid>@<host>`: downloads and
/// outputs staged for an object store. Removed when dropped, by [`cleanup_all`] and on the
/// signals of [`exit_on_signals`]; a killed run's is removed by the next run's [`Scratch::new`].
#[derive(Debug)]
pub struct Scratch {
    guard: TempGuard,
    /// What the sweep of the root found (for the command's notes).
    pub swept: Sweep,
}

impl Scratch {
    /// Creates the folder under `root` (created if missing) after sweeping `root` for the
    /// scratch folders of dead runs (`freespace-*`).
    pub fn new(root: &Path, command: &str, shard: ShardSpec) -> std::io::Result<Scratch> {
        std::fs::create_dir_all(root)?;
        let swept = sweep(root, &["freespace-"]);
        // Folders of older binaries (a random suffix, no owner) are not this module's to judge.
        let swept = Sweep {
            removed: swept.removed,
            kept: swept.kept.into_iter().filter(|(p, _)| p.file_name().is_some_and(|n| n.to_string_lossy().contains('@'))).collect(),
        };
        let path = root.join(format!("freespace-{command}-{}-{}", shard.suffix(), owner()));
        if path.exists() {
            // This process's own name: left by an earlier Scratch of this process.
            std::fs::remove_dir_all(&path)?;
        }
        std::fs::create_dir(&path)?;
        Ok(Scratch { guard: TempGuard::new(path), swept })
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        self.guard.path()
    }

    /// A fresh sub-folder `name` (emptied if it exists). It is created with `create_dir`, so a
    /// transfer finishing after the scratch folder was removed cannot bring it back.
    pub fn dir(&self, name: &str) -> std::io::Result<PathBuf> {
        let d = self.path().join(name);
        if d.exists() {
            std::fs::remove_dir_all(&d)?;
        }
        let mut p = self.path().to_path_buf();
        for part in Path::new(name).components() {
            p.push(part);
            match std::fs::create_dir(&p) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(e),
            }
        }
        Ok(d)
    }
}

/// On SIGTERM, SIGINT or SIGHUP: removes every live temporary ([`cleanup_all`]) and exits with
/// 128 + the signal (143 for SIGTERM). Installed once per process on `stores`' runtime.
#[cfg(unix)]
pub fn exit_on_signals(stores: &crate::Stores) {
    static ONCE: OnceLock<()> = OnceLock::new();
    ONCE.get_or_init(|| {
        use tokio::signal::unix::{signal, SignalKind};
        for (kind, code) in [(SignalKind::terminate(), 15), (SignalKind::interrupt(), 2), (SignalKind::hangup(), 1)] {
            // Registered here, synchronously: the handler is in place when this returns.
            let s = stores.block_on(async move { signal(kind) });
            let Ok(mut s) = s else { continue };
            stores.spawn(async move {
                if s.recv().await.is_some() {
                    cleanup_all();
                    eprintln!("freespace: signal {code}: temporaries removed; exiting (rerun the shard to resume)");
                    std::process::exit(128 + code);
                }
            });
        }
    });
}

/// Without Unix signals: nothing to install.
#[cfg(not(unix))]
pub fn exit_on_signals(_stores: &crate::Stores) {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn owners_parse_from_names() {
        assert_eq!(owner_of("freespace-label-0-of-1-123@node-7"), Some((123, "node-7".into())));
        assert_eq!(owner_of(".freespace-tmp-2-of-4-99@a.b.c"), Some((99, "a.b.c".into())));
        assert_eq!(owner_of(".x.png.4242@h.part"), Some((4242, "h".into())));
        assert_eq!(owner_of(".freespace-tmp-0-of-1-77"), Some((77, host().to_string())));
        assert_eq!(owner_of("freespace-label-0-of-1-0CxWiV"), None);
    }

    #[test]
    fn a_scratch_folder_is_removed_on_drop_and_on_cleanup_and_a_dead_runs_by_the_next() {
        let root = tempfile::tempdir().unwrap();
        let s = Scratch::new(root.path(), "label", ShardSpec::ALL).unwrap();
        let sub = s.dir("in-0/0").unwrap();
        std::fs::write(sub.join("a.png"), b"x").unwrap();
        let p = s.path().to_path_buf();
        drop(s);
        assert!(!p.exists());
        let s = Scratch::new(root.path(), "eval", ShardSpec::ALL).unwrap();
        let p = s.path().to_path_buf();
        cleanup_all();
        assert!(!p.exists(), "cleanup_all removes a live scratch folder");
        drop(s);
        // A dead process of this host (pid beyond any pid_max), another host, an old name.
        let dead = root.path().join(format!("freespace-label-0-of-1-4999999@{}", host()));
        let other = root.path().join("freespace-label-0-of-1-1@another-host");
        let old = root.path().join("freespace-label-0-of-1-0CxWiV");
        for d in [&dead, &other, &old] {
            std::fs::create_dir_all(d.join("in-0")).unwrap();
        }
        let s = Scratch::new(root.path(), "label", ShardSpec::ALL).unwrap();
        if alive(1).is_some() {
            assert_eq!(s.swept.removed, vec![dead.clone()]);
            assert!(!dead.exists());
        }
        assert!(other.exists() && old.exists());
        assert_eq!(s.swept.kept.len(), 1, "{:?}", s.swept);
        assert!(s.swept.notes().iter().any(|n| n.contains("another-host")), "{:?}", s.swept.notes());
        // A sub-folder is not recreated once the scratch folder is gone.
        let p = s.path().to_path_buf();
        drop(s);
        assert!(!p.exists());
    }

    #[test]
    fn sweeping_an_output_folder_removes_dead_temporaries_only() {
        let d = tempfile::tempdir().unwrap();
        let me = d.path().join(format!(".freespace-tmp-0-of-2-{}", owner()));
        let other = d.path().join(".freespace-tmp-0-of-2-5@elsewhere");
        let dead = d.path().join(format!(".freespace-tmp-1-of-2-4999999@{}", host()));
        let part = d.path().join(format!(".a.png.4999998@{}.part", host()));
        let mask = d.path().join("a.png");
        let hidden = d.path().join(".keep");
        for p in [&me, &dead, &other] {
            std::fs::create_dir_all(p).unwrap();
        }
        for p in [&part, &mask, &hidden] {
            std::fs::write(p, b"x").unwrap();
        }
        let s = sweep(d.path(), &[".freespace-tmp-", "."]);
        if alive(1).is_some() {
            assert_eq!(s.removed, vec![part.clone(), dead.clone()]);
            assert_eq!(s.kept.len(), 1, "{s:?}");
            assert!(other.exists() && me.exists() && mask.exists() && hidden.exists() && !dead.exists() && !part.exists());
        }
    }
}
