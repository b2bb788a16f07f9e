#!/bin/bash
# `freespace label` as a Slurm job array: one task per shard of an input folder or object-store
# prefix. Task I labels the photos whose file name hashes to shard I of FREESPACE_SHARDS
# (freespace_batch::shard::shard_of), writes their masks create-only (a rerun of a task skips
# what it finished, and never duplicates or truncates a mask) and its run log
# `label-log.<I>-of-<N>.json` into the output; `freespace merge OUTPUT` combines the logs.
#
#   sbatch deploy/slurm/label.sbatch                        # all 16 shards
#   sbatch --array=3,7 deploy/slurm/label.sbatch            # rerun shards 3 and 7 of the same 16
#   freespace merge /data/masks                             # counts, failures, missing shards
#
# The task id IS the shard index: this script exports FREESPACE_SHARD_COUNT=$FREESPACE_SHARDS,
# so `--array` must list ids below FREESPACE_SHARDS, and a resubmission with any subset of ids
# (or a range) redoes exactly those shards. Keep `--array=0-15` and FREESPACE_SHARDS=16 together.
#
# Exit status of a task (batch/README.md, "Exit codes"): 0 every photo done; 1 some photos were
# bad input (listed in its run log; a rerun fails them again); 2 a configuration error before any
# work (arguments, models, unwritable output: every task hits it); 3 a storage request failed
# mid-run (rerun the task: it resumes).
#
# Resources, measured 2026-12-22 with `/usr/bin/time -v freespace label --jobs 1` on hospital
# photos (812x550, default profile, float models, load average ~5): 1.29 CPU-seconds per photo
# and a peak RSS of 479 MiB. Hence 2 CPUs (the depth model and the semantic prior run at the same
# time, one core each) and 1 GiB. Time: photos / shards x 1.3 CPU-s / 2 CPUs, with a margin: 16
# shards of 10 000 photos are ~625 photos, ~7 minutes each on 2 free cores; the hour below leaves
# room for a loaded node. A task killed at its limit loses at most one chunk (--chunk, 32 photos).
#
# ---- what users change -------------------------------------------------------------------------
#SBATCH --job-name=freespace-label
#SBATCH --array=0-15
#SBATCH --cpus-per-task=2
#SBATCH --mem=1G
#SBATCH --time=01:00:00
#SBATCH --output=freespace-label_%A_%a.out
#SBATCH --error=freespace-label_%A_%a.err
# Everything below can also be set in the submitting shell (sbatch passes the environment on):
#   FREESPACE_INPUT=/data/photos FREESPACE_OUTPUT=/data/masks sbatch deploy/slurm/label.sbatch
# Photos: a folder, or an s3:// gs:// az:// prefix (its direct children; batch/README.md).
FREESPACE_INPUT="${FREESPACE_INPUT:-/data/photos}"
# Masks and run logs: a folder (on a file system every node sees) or an object-store prefix.
FREESPACE_OUTPUT="${FREESPACE_OUTPUT:-/data/masks}"
# Models directory (`freespace models install` writes it); empty: the binary's default
# (FREESPACE_MODELS, else <repo>/models; the container's own models).
FREESPACE_MODELS="${FREESPACE_MODELS:-}"
# The run's shard count: the number of ids in the first submission's --array.
FREESPACE_SHARDS="${FREESPACE_SHARDS:-16}"
# Extra `freespace label` arguments, e.g. "--overlays /data/overlays --chunk 16".
FREESPACE_ARGS="${FREESPACE_ARGS:-}"
# The binary; or run the container instead (one of the lines further down).
FREESPACE_BIN="${FREESPACE_BIN:-freespace}"
# Local scratch for photos fetched from an object store (about two chunks of photos).
export FREESPACE_SCRATCH="${FREESPACE_SCRATCH:-${TMPDIR:-/tmp}}"
# -------------------------------------------------------------------------------------------------

set -euo pipefail

if [[ -z "${SLURM_ARRAY_TASK_ID:-}" ]]; then
    echo "error: not a Slurm array task; submit with sbatch (--array=0-$((FREESPACE_SHARDS - 1)))" >&2
    exit 2
fi
if (( SLURM_ARRAY_TASK_ID >= FREESPACE_SHARDS )); then
    echo "error: array task id $SLURM_ARRAY_TASK_ID is not below FREESPACE_SHARDS=$FREESPACE_SHARDS; submit ids 0-$((FREESPACE_SHARDS - 1)) or fix FREESPACE_SHARDS" >&2
    exit 2
fi
# The binary reads its shard from SLURM_ARRAY_TASK_ID and this count.
export FREESPACE_SHARD_COUNT="$FREESPACE_SHARDS"
# Engine variables that would name another shard are not ours to pass on.
unset FREESPACE_SHARD JOB_COMPLETION_INDEX

args=(label "$FREESPACE_INPUT" --out "$FREESPACE_OUTPUT" --jobs 1)
if [[ -n "$FREESPACE_MODELS" ]]; then
    args+=(--models "$FREESPACE_MODELS")
fi
# shellcheck disable=SC2206 # word splitting of the extra arguments is wanted
args+=($FREESPACE_ARGS)

run=("$FREESPACE_BIN")
# Container instead of the binary (the image the Dockerfile builds; binds for local folders):
# run=(apptainer exec --bind "$FREESPACE_INPUT,$FREESPACE_OUTPUT" freespace.sif freespace)
# run=(podman run --rm --userns=keep-id --env 'SLURM_ARRAY_TASK_*' --env FREESPACE_SHARD_COUNT --env 'AWS_*'
#      -v "$FREESPACE_INPUT:$FREESPACE_INPUT:ro" -v "$FREESPACE_OUTPUT:$FREESPACE_OUTPUT" freespace:latest)

echo "freespace-label: job ${SLURM_ARRAY_JOB_ID:-?} task $SLURM_ARRAY_TASK_ID = shard $SLURM_ARRAY_TASK_ID/$FREESPACE_SHARDS on $(hostname): ${run[*]} ${args[*]}"
exec "${run[@]}" "${args[@]}"
