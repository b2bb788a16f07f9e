//! Fleet scale for `freespace`'s batch commands (`label`, `predict`, `eval`, `positives`, `annotate`): which
//! part of the work a process does ([`shard`]), where inputs and outputs live ([`store`]: local
//! folders and object-store URLs, create-only atomic outputs) and the per-shard run logs that
//! `freespace merge` combines ([`runlog`]), whole-file units such as robot logs ([`units`]) and
//! temporaries removed on every way out ([`scratch`]). The engines (Slurm arrays, Kubernetes Indexed Jobs)
//! schedule; nothing here queues or schedules.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod runlog;
pub mod scratch;
pub mod shard;
pub mod store;
pub mod units;

pub use shard::{ShardError, ShardSpec};
pub use store::{Location, StoreConfig, StoreError, Stores, Written};

/// Exit codes of the batch commands, for Kubernetes `podFailurePolicy` and Slurm: 0 all done;
/// [`exit::ITEMS_FAILED`] some items were bad input (reported, skipped, counted: a retry would
/// fail them again, so `FailIndex`); [`exit::USAGE`] a configuration error found before any work
/// (every index would hit it: `FailJob`); [`exit::TRANSIENT`] storage or network trouble
/// mid-run (a retry of the index resumes: `Count`, the default).
pub mod exit {
    /// Some items failed (bad input); every other item is done.
    pub const ITEMS_FAILED: i32 = 1;
    /// Bad arguments or environment, unreadable inputs, unwritable outputs, missing models.
    pub const USAGE: i32 = 2;
    /// A storage request failed after its retries; rerun the shard to resume.
    pub const TRANSIENT: i32 = 3;
}
