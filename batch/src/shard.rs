//! Shards: which part of a batch this process does. `--shard I/N` (0-based `I`), else the batch
//! engine's environment: Slurm job arrays (`SLURM_ARRAY_TASK_ID`, `_MIN`, `_MAX`, `_STEP`,
//! `_COUNT`; a range array's task id maps to its ordinal `(ID - MIN) / STEP`, a list of ids
//! needs [`SHARD_COUNT_VAR`] and then the ids are the indices, [`from_slurm`]) or Kubernetes Indexed Jobs
//! (`JOB_COMPLETION_INDEX`, with N from [`SHARD_COUNT_VAR`], which the manifest sets to the Job's
//! `completions`). The partition is a stable hash of each item's key ([`shard_of`]), so a retried
//! shard does exactly its own work even if items were added to the input meanwhile.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The shard count where the engine does not give it: a Kubernetes Indexed Job's manifest sets
/// it to the Job's `completions` (`JOB_COMPLETION_INDEX` is the index Kubernetes sets itself);
/// with a Slurm array whose ids are not one range, the task ids are the shard indices and this
/// is their count (see [`from_slurm`]).
pub const SHARD_COUNT_VAR: &str = "FREESPACE_SHARD_COUNT";

/// Shard `index` of `count` (0 ≤ index < count).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ShardSpec {
    /// 0-based shard index.
    pub index: u32,
    /// Number of shards (≥ 1).
    pub count: u32,
}

/// A shard spec or shard environment that cannot be used; each message names the value and the fix.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ShardError {
    /// `--shard` text that is not `I/N`.
    #[error("--shard {0:?} is not I/N: pass a 0-based index and a count, e.g. --shard 0/4 (shards 0/4 … 3/4)")]
    Syntax(String),
    /// A count of 0.
    #[error("--shard {0:?}: the shard count must be at least 1, e.g. --shard 0/1 for everything")]
    ZeroCount(String),
    /// An index not below the count.
    #[error("--shard {spec:?}: the index must be below the count (0-based: 0/{count} … {last}/{count})")]
    IndexTooLarge {
        /// As given.
        spec: String,
        /// The count.
        count: u32,
        /// `count - 1`.
        last: u32,
    },
    /// A variable that is not a number.
    #[error("{var}={value:?} is not a non-negative integer; fix the job's environment or pass --shard I/N")]
    NotANumber {
        /// The variable.
        var: &'static str,
        /// Its value.
        value: String,
    },
    /// One variable of a pair without the other.
    #[error("{set} is set but {missing} is not; {fix}")]
    Missing {
        /// The variable that is set.
        set: &'static str,
        /// The one that is missing.
        missing: &'static str,
        /// What to do.
        fix: &'static str,
    },
    /// A Slurm task id that is not in its array's range.
    #[error(
        "SLURM_ARRAY_TASK_ID={id} has no ordinal in a range array (MIN={min}, STEP={step}, COUNT={count}): \
         for an array of listed ids (--array=1,5,6 or a rerun of failed shards) set FREESPACE_SHARD_COUNT to the \
         run's shard count so that task ids are shard indices, submit a range (--array=0-{last}) or pass --shard I/N"
    )]
    SlurmId {
        /// SLURM_ARRAY_TASK_ID.
        id: u64,
        /// SLURM_ARRAY_TASK_MIN.
        min: u64,
        /// SLURM_ARRAY_TASK_STEP.
        step: u64,
        /// SLURM_ARRAY_TASK_COUNT.
        count: u64,
        /// `count - 1`.
        last: u64,
    },
    /// A Slurm task id used as the shard index that is not below FREESPACE_SHARD_COUNT.
    #[error(
        "SLURM_ARRAY_TASK_ID={id} is used as the shard index (FREESPACE_SHARD_COUNT={count} is set) but is not below \
         the count; submit ids within 0-{last}, or fix FREESPACE_SHARD_COUNT"
    )]
    SlurmIndex {
        /// SLURM_ARRAY_TASK_ID.
        id: u64,
        /// FREESPACE_SHARD_COUNT.
        count: u64,
        /// `count - 1`.
        last: u64,
    },
    /// Slurm and Kubernetes variables that disagree.
    #[error(
        "the environment names two different shards: Slurm array task {slurm} and Kubernetes completion index {k8s}; \
         unset one engine's variables or pass --shard I/N"
    )]
    Conflict {
        /// From Slurm.
        slurm: ShardSpec,
        /// From Kubernetes.
        k8s: ShardSpec,
    },
}

impl ShardSpec {
    /// Everything in one shard.
    pub const ALL: ShardSpec = ShardSpec { index: 0, count: 1 };

    /// `index/count`, checked.
    pub fn new(index: u32, count: u32) -> Result<Self, ShardError> {
        let spec = format!("{index}/{count}");
        if count == 0 {
            return Err(ShardError::ZeroCount(spec));
        }
        if index >= count {
            return Err(ShardError::IndexTooLarge { spec, count, last: count - 1 });
        }
        Ok(ShardSpec { index, count })
    }

    /// Whether this shard does the item with this key.
    pub fn owns(&self, key: &str) -> bool {
        shard_of(key, self.count) == self.index
    }

    /// The items of `keys` this shard does, in their order.
    pub fn select<'a, T>(&self, items: &'a [T], key: impl Fn(&T) -> &str) -> Vec<&'a T> {
        items.iter().filter(|i| self.owns(key(i))).collect()
    }

    /// `<I>-of-<N>`: the suffix of per-shard file names (`label-log.0-of-4.json`).
    pub fn suffix(&self) -> String {
        format!("{}-of-{}", self.index, self.count)
    }

    /// `name.<I>-of-<N>.ext` for a sharded run, `name.ext` for one shard of one.
    pub fn file_name(&self, name: &str, ext: &str) -> String {
        if self.count == 1 {
            format!("{name}.{ext}")
        } else {
            format!("{name}.{}.{ext}", self.suffix())
        }
    }
}

impl fmt::Display for ShardSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for ShardSpec {
    type Err = ShardError;
    fn from_str(s: &str) -> Result<Self, ShardError> {
        let t = s.trim();
        let (i, n) = t.split_once('/').ok_or_else(|| ShardError::Syntax(s.to_string()))?;
        let parse = |x: &str| x.trim().parse::<u32>().map_err(|_| ShardError::Syntax(s.to_string()));
        let (i, n) = (parse(i)?, parse(n)?);
        if n == 0 {
            return Err(ShardError::ZeroCount(s.to_string()));
        }
        if i >= n {
            return Err(ShardError::IndexTooLarge { spec: s.to_string(), count: n, last: n - 1 });
        }
        Ok(ShardSpec { index: i, count: n })
    }
}

/// The shard of `key` among `count`: FNV-1a (64-bit) of the key's UTF-8 bytes, then the
/// SplitMix64 finaliser (so that the low bits mix), modulo `count`. Stable across runs,
/// machines and releases (a retried shard picks the same items); `count == 0` gives 0.
pub fn shard_of(key: &str, count: u32) -> u32 {
    if count <= 1 {
        return 0;
    }
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in key.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h ^= h >> 30;
    h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h ^= h >> 27;
    h = h.wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^= h >> 31;
    (h % u64::from(count)) as u32
}

fn number(var: &'static str, get: &dyn Fn(&str) -> Option<String>) -> Result<Option<u64>, ShardError> {
    match get(var) {
        None => Ok(None),
        Some(v) if v.trim().is_empty() => Ok(None),
        Some(v) => v.trim().parse::<u64>().map(Some).map_err(|_| ShardError::NotANumber { var, value: v }),
    }
}

fn to_u32(v: u64, var: &'static str) -> Result<u32, ShardError> {
    u32::try_from(v).map_err(|_| ShardError::NotANumber { var, value: v.to_string() })
}

/// The Slurm array task's shard, if `SLURM_ARRAY_TASK_ID` is set.
///
/// A range array (`--array=0-15`, `--array=10-40:10`, with or without a `%` throttle) maps its
/// task id to its ordinal `(ID - MIN) / STEP` of `COUNT`. An array whose ids are not one range
/// (`--array=1,5,6`, or `--array=3,7` to rerun two failed shards of a 16-task run) has no
/// ordinal in its environment, so it needs [`SHARD_COUNT_VAR`]: when that is set, the task id
/// *is* the shard index and the variable the count (`FREESPACE_SHARD_COUNT=16 sbatch
/// --array=3,7 …` redoes exactly shards 3/16 and 7/16).
pub fn from_slurm(get: &dyn Fn(&str) -> Option<String>) -> Result<Option<ShardSpec>, ShardError> {
    let Some(id) = number("SLURM_ARRAY_TASK_ID", get)? else { return Ok(None) };
    if let Some(n) = number(SHARD_COUNT_VAR, get)? {
        let index = to_u32(id, "SLURM_ARRAY_TASK_ID")?;
        let count = to_u32(n, SHARD_COUNT_VAR)?;
        return ShardSpec::new(index, count)
            .map(Some)
            .map_err(|_| ShardError::SlurmIndex { id, count: n, last: n.saturating_sub(1) });
    }
    let fix = "run inside a Slurm job array (sbatch --array=0-N) or pass --shard I/N";
    let count = number("SLURM_ARRAY_TASK_COUNT", get)?
        .ok_or(ShardError::Missing { set: "SLURM_ARRAY_TASK_ID", missing: "SLURM_ARRAY_TASK_COUNT", fix })?;
    let min = number("SLURM_ARRAY_TASK_MIN", get)?
        .ok_or(ShardError::Missing { set: "SLURM_ARRAY_TASK_ID", missing: "SLURM_ARRAY_TASK_MIN", fix })?;
    let step = number("SLURM_ARRAY_TASK_STEP", get)?.unwrap_or(1).max(1);
    let max = number("SLURM_ARRAY_TASK_MAX", get)?;
    let bad = ShardError::SlurmId { id, min, step, count, last: count.saturating_sub(1) };
    let on_grid = id >= min && (id - min) % step == 0 && (id - min) / step < count;
    // A list of ids (1,5,6) reports COUNT ids between MIN and MAX that are not one range.
    let one_range = max.is_none_or(|m| count > 0 && min.checked_add((count - 1).saturating_mul(step)) == Some(m));
    if !on_grid || !one_range {
        return Err(bad);
    }
    let index = to_u32((id - min) / step, "SLURM_ARRAY_TASK_ID")?;
    ShardSpec::new(index, to_u32(count, "SLURM_ARRAY_TASK_COUNT")?).map(Some)
}

/// The Kubernetes Indexed Job's shard, if `JOB_COMPLETION_INDEX` is set.
pub fn from_k8s(get: &dyn Fn(&str) -> Option<String>) -> Result<Option<ShardSpec>, ShardError> {
    let Some(index) = number("JOB_COMPLETION_INDEX", get)? else { return Ok(None) };
    let count = number(SHARD_COUNT_VAR, get)?.ok_or(ShardError::Missing {
        set: "JOB_COMPLETION_INDEX",
        missing: SHARD_COUNT_VAR,
        fix: "set FREESPACE_SHARD_COUNT to the Job's completions in the manifest's env or pass --shard I/N",
    })?;
    ShardSpec::new(to_u32(index, "JOB_COMPLETION_INDEX")?, to_u32(count, SHARD_COUNT_VAR)?).map(Some)
}

/// The shard to run: `flag` when given, else the engine's environment read through `get`
/// (Slurm or Kubernetes; both set and different is an error), else [`ShardSpec::ALL`].
pub fn resolve(flag: Option<ShardSpec>, get: &dyn Fn(&str) -> Option<String>) -> Result<ShardSpec, ShardError> {
    if let Some(s) = flag {
        return Ok(s);
    }
    match (from_slurm(get)?, from_k8s(get)?) {
        (Some(s), Some(k)) if s != k => Err(ShardError::Conflict { slurm: s, k8s: k }),
        (Some(s), _) => Ok(s),
        (None, Some(k)) => Ok(k),
        (None, None) => Ok(ShardSpec::ALL),
    }
}

/// [`resolve`] over the process environment.
pub fn resolve_env(flag: Option<ShardSpec>) -> Result<ShardSpec, ShardError> {
    resolve(flag, &|k| std::env::var(k).ok())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        move |k| m.get(k).cloned()
    }

    #[test]
    fn every_shard_count_covers_every_item_exactly_once() {
        for items in 0..=100usize {
            let keys: Vec<String> = (0..items).map(|i| format!("frame_{i:05}.png")).collect();
            for count in 1..=17u32 {
                let mut seen = vec![0u32; items];
                for index in 0..count {
                    let s = ShardSpec::new(index, count).unwrap();
                    for (i, k) in keys.iter().enumerate() {
                        if s.owns(k) {
                            seen[i] += 1;
                        }
                    }
                }
                assert!(seen.iter().all(|&n| n == 1), "{items} items, {count} shards: {seen:?}");
            }
        }
    }

    #[test]
    fn the_partition_is_stable_and_spreads() {
        // Fixed values: a change of the hash would move every retried shard's work.
        // (Computed independently from the definition in shard_of's documentation.)
        let fixed: Vec<u32> = ["0.png", "1.png", "2.png", "3.png", "x/y.jpg"].iter().map(|k| shard_of(k, 7)).collect();
        assert_eq!(fixed, vec![3, 1, 5, 1, 6]);
        assert_eq!([shard_of("a.png", 4), shard_of("frame_00000.png", 4), shard_of("frame_00001.png", 4)], [2, 0, 1]);
        let mut per = [0usize; 4];
        for i in 0..4000 {
            per[shard_of(&format!("frame_{i:06}.jpg"), 4) as usize] += 1;
        }
        assert!(per.iter().all(|&n| (900..=1100).contains(&n)), "{per:?}");
        assert_eq!(shard_of("anything", 1), 0);
    }

    #[test]
    fn shard_specs_parse_and_bad_ones_say_the_fix() {
        assert_eq!("3/4".parse::<ShardSpec>(), Ok(ShardSpec { index: 3, count: 4 }));
        assert_eq!(" 0/1 ".parse::<ShardSpec>(), Ok(ShardSpec::ALL));
        for (bad, says) in [("4/4", "below the count"), ("0/0", "at least 1"), ("1", "not I/N"), ("-1/4", "not I/N"), ("a/b", "not I/N"), ("1/2/3", "not I/N")] {
            let e = bad.parse::<ShardSpec>().unwrap_err().to_string();
            assert!(e.contains(says) && e.contains(bad) && !e.contains('\n'), "{bad}: {e}");
        }
        assert_eq!(ShardSpec::new(2, 4).unwrap().file_name("label-log", "json"), "label-log.2-of-4.json");
        assert_eq!(ShardSpec::ALL.file_name("label-log", "json"), "label-log.json");
    }

    #[test]
    fn slurm_arrays_map_task_ids_to_ordinals() {
        // --array=0-3
        let e = env(&[("SLURM_ARRAY_TASK_ID", "2"), ("SLURM_ARRAY_TASK_MIN", "0"), ("SLURM_ARRAY_TASK_COUNT", "4"), ("SLURM_ARRAY_TASK_STEP", "1")]);
        assert_eq!(resolve(None, &e), Ok(ShardSpec { index: 2, count: 4 }));
        // --array=10-40:10 → ids 10, 20, 30, 40
        let e = env(&[("SLURM_ARRAY_TASK_ID", "30"), ("SLURM_ARRAY_TASK_MIN", "10"), ("SLURM_ARRAY_TASK_COUNT", "4"), ("SLURM_ARRAY_TASK_STEP", "10")]);
        assert_eq!(resolve(None, &e), Ok(ShardSpec { index: 2, count: 4 }));
        // No STEP (older Slurm): 1.
        let e = env(&[("SLURM_ARRAY_TASK_ID", "5"), ("SLURM_ARRAY_TASK_MIN", "5"), ("SLURM_ARRAY_TASK_COUNT", "2")]);
        assert_eq!(resolve(None, &e), Ok(ShardSpec { index: 0, count: 2 }));
        // --array=1,5,6: id 6 is not on MIN + k·STEP.
        let e = env(&[("SLURM_ARRAY_TASK_ID", "6"), ("SLURM_ARRAY_TASK_MIN", "1"), ("SLURM_ARRAY_TASK_COUNT", "3"), ("SLURM_ARRAY_TASK_STEP", "4")]);
        let m = resolve(None, &e).unwrap_err().to_string();
        assert!(m.contains("SLURM_ARRAY_TASK_ID=6") && m.contains("--shard"), "{m}");
        // --array=1,5,6 as Slurm reports it (STEP 1, MAX 6): id 1 is on the grid but the ids are no range.
        let e = env(&[("SLURM_ARRAY_TASK_ID", "1"), ("SLURM_ARRAY_TASK_MIN", "1"), ("SLURM_ARRAY_TASK_MAX", "6"), ("SLURM_ARRAY_TASK_COUNT", "3"), ("SLURM_ARRAY_TASK_STEP", "1")]);
        let m = resolve(None, &e).unwrap_err().to_string();
        assert!(m.contains("SLURM_ARRAY_TASK_ID=1") && m.contains(SHARD_COUNT_VAR) && !m.contains('\n'), "{m}");
        // --array=0-15 with MAX: a range.
        let e = env(&[("SLURM_ARRAY_TASK_ID", "15"), ("SLURM_ARRAY_TASK_MIN", "0"), ("SLURM_ARRAY_TASK_MAX", "15"), ("SLURM_ARRAY_TASK_COUNT", "16"), ("SLURM_ARRAY_TASK_STEP", "1")]);
        assert_eq!(resolve(None, &e), Ok(ShardSpec { index: 15, count: 16 }));
        // A rerun of failed shards 3 and 7 of 16: FREESPACE_SHARD_COUNT makes the ids the indices.
        for id in ["3", "7"] {
            let e = env(&[("SLURM_ARRAY_TASK_ID", id), ("SLURM_ARRAY_TASK_MIN", "3"), ("SLURM_ARRAY_TASK_MAX", "7"), ("SLURM_ARRAY_TASK_COUNT", "2"), ("SLURM_ARRAY_TASK_STEP", "4"), (SHARD_COUNT_VAR, "16")]);
            assert_eq!(resolve(None, &e), Ok(ShardSpec { index: id.parse().unwrap(), count: 16 }));
        }
        let e = env(&[("SLURM_ARRAY_TASK_ID", "16"), (SHARD_COUNT_VAR, "16")]);
        let m = resolve(None, &e).unwrap_err().to_string();
        assert!(m.contains("SLURM_ARRAY_TASK_ID=16") && m.contains("0-15"), "{m}");
        let e = env(&[("SLURM_ARRAY_TASK_ID", "2")]);
        assert!(resolve(None, &e).unwrap_err().to_string().contains("SLURM_ARRAY_TASK_COUNT"));
        let e = env(&[("SLURM_ARRAY_TASK_ID", "two"), ("SLURM_ARRAY_TASK_MIN", "0"), ("SLURM_ARRAY_TASK_COUNT", "4")]);
        assert!(resolve(None, &e).unwrap_err().to_string().contains("\"two\""));
    }

    #[test]
    fn kubernetes_indexed_jobs_and_conflicts() {
        let e = env(&[("JOB_COMPLETION_INDEX", "7"), (SHARD_COUNT_VAR, "8")]);
        assert_eq!(resolve(None, &e), Ok(ShardSpec { index: 7, count: 8 }));
        let e = env(&[("JOB_COMPLETION_INDEX", "7")]);
        assert!(resolve(None, &e).unwrap_err().to_string().contains(SHARD_COUNT_VAR));
        let e = env(&[("JOB_COMPLETION_INDEX", "8"), (SHARD_COUNT_VAR, "8")]);
        assert!(resolve(None, &e).unwrap_err().to_string().contains("below the count"));
        // Both engines: the same shard is fine, different ones are an error.
        let both = |k: &'static str| {
            env(&[("SLURM_ARRAY_TASK_ID", "1"), ("SLURM_ARRAY_TASK_MIN", "0"), ("SLURM_ARRAY_TASK_COUNT", "4"), ("JOB_COMPLETION_INDEX", k), (SHARD_COUNT_VAR, "4")])
        };
        assert_eq!(resolve(None, &both("1")), Ok(ShardSpec { index: 1, count: 4 }));
        let m = resolve(None, &both("2")).unwrap_err().to_string();
        assert!(m.contains("1/4") && m.contains("2/4") && m.contains("--shard"), "{m}");
        // The flag wins; nothing set is everything.
        assert_eq!(resolve(Some(ShardSpec::new(0, 2).unwrap()), &both("2")), Ok(ShardSpec { index: 0, count: 2 }));
        assert_eq!(resolve(None, &env(&[])), Ok(ShardSpec::ALL));
    }
}
