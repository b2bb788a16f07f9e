#!/bin/bash
# deploy/slurm/label.sbatch on a REAL one-node Slurm cluster (Debian slurm-wlm + munge), started
# here in a temporary folder and stopped again on every exit (trap EXIT):
#   1. `sbatch --wait --array=0-3 label.sbatch` over WORK/photos gives masks byte-identical to
#      one `freespace label` run over the same photos, one stdout and stderr file per task
#      (%A_%a), and `freespace merge` of the 4 run logs reports the single run's counts;
#   2. over WORK/big (more photos, --chunk 1), task 1 is cancelled (`scancel <job>_1`) once it has
#      published a chunk, then `sbatch --array=1` reruns that index: every photo then has exactly
#      one mask, byte-identical to one run, none truncated, and the merge is complete without
#      duplicates or failures;
#   3. an array id not below FREESPACE_SHARDS is refused (exit 2) before any work.
#
# Usage: deploy/slurm/test-cluster.sh WORK     (cli/tests/slurm.rs makes WORK and its photos)
#   WORK/photos/  photos of check 1;  WORK/big/  photos of check 2;  WORK/models/  models folder
#   (empty: the RGB-only labeller, fast). Results go to WORK/{ref,masks,big-ref,big-masks,slurm}.
# FREESPACE_BIN: the binary (default: freespace on PATH).
# Without slurm-wlm and munge they are installed with apt-get when it is there (as root);
# otherwise, or when a daemon does not start, a `SKIP slurm: why` line and exit 77
# (FREESPACE_REQUIRE_SLURM=1: a FAIL line and exit 1 instead). Failures: `FAIL slurm: step`,
# the daemons' logs, exit 1. Every wait has a deadline and names what it waited for.
set -euo pipefail
export PATH="/usr/sbin:/sbin:$PATH"
# One cluster per run: nothing from the caller's Slurm environment leaks in.
unset SLURM_CONF SLURM_JOB_ID SLURM_ARRAY_TASK_ID SLURM_ARRAY_JOB_ID FREESPACE_SHARD FREESPACE_SHARD_COUNT JOB_COMPLETION_INDEX

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
work="$(realpath "${1:?usage: test-cluster.sh WORK}")"
bin="${FREESPACE_BIN:-$(command -v freespace || true)}"
[[ -x "$bin" ]] || { echo "FAIL slurm: no freespace binary (set FREESPACE_BIN)"; exit 1; }
models="$work/models"
mkdir -p "$models" "$work/slurm"

skip() {
    if [[ "${FREESPACE_REQUIRE_SLURM:-0}" == 1 ]]; then
        echo "FAIL slurm: $* (FREESPACE_REQUIRE_SLURM=1)"
        exit 1
    fi
    echo "SKIP slurm: $*"
    exit 77
}

command -v python3 >/dev/null || skip "python3 is needed (free ports, the run logs' JSON)"
tools=(munged mungekey munge slurmctld slurmd sbatch sinfo squeue scancel scontrol)
have_all() { for t in "${tools[@]}"; do command -v "$t" >/dev/null || return 1; done; }
if ! have_all; then
    if command -v apt-get >/dev/null && [[ "$(id -u)" == 0 ]]; then
        echo "slurm: installing slurm-wlm and munge with apt-get"
        DEBIAN_FRONTEND=noninteractive timeout 900 apt-get install -y slurm-wlm munge >"$work/apt.log" 2>&1 \
            || skip "apt-get install -y slurm-wlm munge failed (see $work/apt.log: $(tail -n 1 "$work/apt.log"))"
        have_all || skip "apt-get installed slurm-wlm and munge but ${tools[*]} are not all on PATH"
    else
        skip "slurm-wlm and munge are not installed and apt-get cannot install them here (as root: apt-get install -y slurm-wlm munge)"
    fi
fi

# The cluster's files: a short path (munge's socket path is limited to 108 bytes).
cl="$(mktemp -d /tmp/freespace-slurm.XXXXXX)"
chmod 700 "$cl"
pids=()
cleanup() {
    local rc=$?
    trap - INT TERM
    # Jobs first: a task's slurmstepd is detached from slurmd and would outlive it.
    if ((${#pids[@]} == 3)) && kill -0 "${pids[1]}" 2>/dev/null; then
        scancel --quiet --user="$(id -un)" 2>/dev/null || true
        for _ in $(seq 100); do [[ -z "$(squeue -h -o %i 2>/dev/null)" ]] && break; sleep 0.2; done
    fi
    # Whatever still runs for this cluster's jobs (its steps carry SLURM_CONF and SLURM_JOB_ID).
    local d env
    for d in /proc/[0-9]*; do
        { env="$(tr '\0' '\n' <"$d/environ")"; } 2>/dev/null || continue
        if grep -qxF "SLURM_CONF=$cl/slurm.conf" <<<"$env" && grep -q '^SLURM_JOB_ID=' <<<"$env"; then
            kill -9 "${d#/proc/}" 2>/dev/null || true
        fi
    done
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    for p in "${pids[@]}"; do
        for _ in $(seq 50); do kill -0 "$p" 2>/dev/null || break; sleep 0.1; done
        kill -9 "$p" 2>/dev/null || true
        wait "$p" 2>/dev/null || true
    done
    if [[ "${FREESPACE_KEEP_CLUSTER:-0}" != 1 ]]; then rm -rf "$cl"; fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

dump() {
    for f in "$cl"/*.log; do
        [[ -f "$f" ]] || continue
        echo "---- $(basename "$f") (last 30 lines)"
        tail -n 30 "$f"
    done
}
fail() {
    echo "FAIL slurm: $*"
    dump
    exit 1
}

# wait_for WHAT SECONDS COMMAND...: polls COMMAND until it succeeds; a named failure at the deadline.
wait_for() {
    local what="$1" secs="$2"
    shift 2
    local deadline=$((SECONDS + secs))
    until "$@"; do
        ((SECONDS < deadline)) || fail "timed out after ${secs}s waiting for $what"
        sleep 0.2
    done
}

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
ctld_port="$(free_port)"
d_port="$(free_port)"
[[ "$ctld_port" != "$d_port" ]] || d_port=$((ctld_port + 1))
mem="$(slurmd -C 2>/dev/null | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' | head -n 1)"
[[ -n "$mem" ]] || skip "slurmd -C does not report this machine's memory"

mkdir -p "$cl/state" "$cl/spool"
cat >"$cl/slurm.conf" <<EOF
ClusterName=freespace-test
SlurmctldHost=localhost
SlurmctldPort=$ctld_port
SlurmdPort=$d_port
SlurmUser=$(id -un)
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$cl/munge.sock
StateSaveLocation=$cl/state
SlurmdSpoolDir=$cl/spool
SlurmctldPidFile=$cl/slurmctld.pid
SlurmdPidFile=$cl/slurmd.pid
SlurmctldLogFile=$cl/slurmctld.log
SlurmdLogFile=$cl/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
MailProg=/bin/true
ReturnToService=2
SlurmdTimeout=60
KillWait=5
MinJobAge=600
NodeName=localhost NodeAddr=127.0.0.1 CPUs=2 RealMemory=$mem State=UNKNOWN
PartitionName=test Nodes=localhost Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF="$cl/slurm.conf"

# munge: a fresh key in the cluster folder, its own socket.
mungekey --create --keyfile="$cl/munge.key" >/dev/null 2>&1 \
    || dd if=/dev/urandom of="$cl/munge.key" bs=1024 count=1 status=none
chmod 400 "$cl/munge.key"
munged -F --force --key-file="$cl/munge.key" --socket="$cl/munge.sock" --pid-file="$cl/munged.pid" \
    --log-file="$cl/munged.log" --seed-file="$cl/munged.seed" >>"$cl/munged.log" 2>&1 &
pids+=($!)
munge_ok() { munge -n -S "$cl/munge.sock" >/dev/null 2>&1; }
deadline=$((SECONDS + 20))
until munge_ok; do
    kill -0 "${pids[0]}" 2>/dev/null || skip "munged did not start: $(tail -n 1 "$cl/munged.log")"
    ((SECONDS < deadline)) || skip "munged did not answer on $cl/munge.sock within 20s"
    sleep 0.2
done

slurmctld -D -i -f "$SLURM_CONF" >>"$cl/slurmctld.log" 2>&1 &
pids+=($!)
slurmd -D -N localhost -f "$SLURM_CONF" >>"$cl/slurmd.log" 2>&1 &
pids+=($!)
node_idle() {
    for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null || return 2; done
    [[ "$(sinfo -h -N -n localhost -o %T 2>/dev/null)" == idle ]]
}
deadline=$((SECONDS + 60))
while true; do
    rc=0
    node_idle || rc=$?
    ((rc == 0)) && break
    if ((rc == 2)); then
        dump
        why="$(grep -h -m 1 'fatal' "$cl/slurmctld.log" "$cl/slurmd.log" 2>/dev/null | head -n 1)"
        skip "a Slurm daemon exited at start: ${why:-see the logs above}"
    fi
    ((SECONDS < deadline)) || { dump; skip "node localhost not idle within 60s: $(sinfo -h -N -o '%N %T %E' 2>&1 | head -n 1)"; }
    sleep 0.2
done
echo "slurm: cluster up (slurmctld :$ctld_port, slurmd :$d_port, node localhost idle)"

# sbatch with this test's knobs: 4 shards, 1 CPU and 256 MiB each (two tasks at a time on 2 CPUs);
# 300 s at most (with --wait: for the whole job; exit 124 then).
submit() { # submit INPUT OUTPUT ARRAY EXTRA_ARGS [sbatch flags...]
    local input="$1" output="$2" array="$3" extra="$4"
    shift 4
    timeout 300 env FREESPACE_INPUT="$input" FREESPACE_OUTPUT="$output" FREESPACE_MODELS="$models" FREESPACE_SHARDS=4 \
        FREESPACE_ARGS="$extra" FREESPACE_BIN="$bin" \
        sbatch --parsable --array="$array" --cpus-per-task=1 --mem=256M --time=10 \
        --output="$work/slurm/%A_%a.out" --error="$work/slurm/%A_%a.err" "$@" "$here/label.sbatch"
}

# same_masks A B: the same *.png names in both folders, each byte-identical.
same_masks() {
    local a="$1" b="$2"
    diff <(cd "$a" && ls -1 -- *.png) <(cd "$b" && ls -1 -- *.png) >/dev/null \
        || fail "mask names differ between $a and $b: $(diff <(cd "$a" && ls -1 -- *.png) <(cd "$b" && ls -1 -- *.png) | head -n 5 | tr '\n' ' ')"
    for f in "$a"/*.png; do
        cmp -s "$f" "$b/$(basename "$f")" || fail "$(basename "$f") differs between $a and $b"
    done
}

# json EXPR FILE: a Python expression over the JSON document `d`.
json() { python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(json.dumps($1, sort_keys=True))" "$2"; }

# ---- 1. four shards equal one run --------------------------------------------------------------
n_photos="$(find "$work/photos" -maxdepth 1 -name '*.png' | wc -l)"
"$bin" label "$work/photos" --out "$work/ref" --models "$models" >"$work/ref.out" 2>&1 || fail "the single label run failed: $(tail -n 3 "$work/ref.out")"
job="$(submit "$work/photos" "$work/masks" 0-3 "" --wait)" || rc=$?
[[ "${rc:-0}" == 0 ]] || fail "sbatch --wait --array=0-3 exited ${rc:-?} (124: timed out after 300s): $(cat "$work"/slurm/*.err 2>/dev/null | tail -n 5)"
job="${job%%;*}"
for i in 0 1 2 3; do
    [[ -f "$work/slurm/${job}_$i.out" && -f "$work/slurm/${job}_$i.err" ]] || fail "no ${job}_$i.out / .err in $work/slurm"
    [[ -f "$work/masks/label-log.$i-of-4.json" ]] || fail "no label-log.$i-of-4.json in $work/masks"
done
same_masks "$work/ref" "$work/masks"
"$bin" merge --json "$work/masks" >"$work/merge.json" || fail "freespace merge of the 4 logs exited $?"
"$bin" merge --json "$work/ref" >"$work/merge-ref.json" || fail "freespace merge of the single run's log exited $?"
[[ "$(json 'd["counts"]' "$work/merge.json")" == "$(json 'd["counts"]' "$work/merge-ref.json")" ]] \
    || fail "merged counts $(json 'd["counts"]' "$work/merge.json") differ from the single run's $(json 'd["counts"]' "$work/merge-ref.json")"
[[ "$(json '[d["complete"], d["items"], d["duplicates"]]' "$work/merge.json")" == "[true, $n_photos, []]" ]] \
    || fail "merge: $(json '[d["complete"], d["items"], d["duplicates"]]' "$work/merge.json"), want [true, $n_photos, []]"
echo "slurm: job $job: 4 tasks, $n_photos masks byte-identical to one run, merged counts $(json 'd["counts"]' "$work/merge.json")"

# ---- 2. a task cancelled mid-way and resubmitted -----------------------------------------------
n_big="$(find "$work/big" -maxdepth 1 -name '*.png' | wc -l)"
"$bin" label "$work/big" --out "$work/big-ref" --models "$models" >"$work/big-ref.out" 2>&1 || fail "the single label run over big failed"
job2="$(submit "$work/big" "$work/big-masks" 0-3 "--chunk 1")" || fail "sbatch --array=0-3 over big failed"
job2="${job2%%;*}"
# Task 1 running and past its first chunk: its run log is written after each published chunk.
task1_midway() {
    [[ "$(squeue -h -j "${job2}_1" -o %T 2>/dev/null)" == RUNNING ]] && [[ -f "$work/big-masks/label-log.1-of-4.json" ]]
}
wait_for "task ${job2}_1 to run and publish its first chunk" 120 task1_midway
scancel "${job2}_1" || fail "scancel ${job2}_1 exited $?"
job_gone() { [[ -z "$(squeue -h -j "$job2" -o %i 2>/dev/null)" ]]; }
wait_for "job $job2 to end after the cancel" 300 job_gone
state1="$(scontrol show job "${job2}_1" 2>/dev/null | sed -n 's/.*JobState=\([A-Z_]*\).*/\1/p' | head -n 1)"
[[ "$state1" == CANCELLED ]] || fail "task ${job2}_1 ended $state1, not CANCELLED: it finished before the cancel (give it more photos)"
[[ "$(json 'd["finished"]' "$work/big-masks/label-log.1-of-4.json")" == false ]] \
    || fail "task ${job2}_1's run log says finished although it was cancelled"
before="$(find "$work/big-masks" -maxdepth 1 -name '*.png' | wc -l)"
((before < n_big)) || fail "all $n_big masks exist after the cancel: the cancel came too late"
"$bin" merge --json "$work/big-masks" >"$work/big-merge-cancelled.json" || true
echo "slurm: merge after the cancel, before the resubmission: complete, items, counts = $(json '[d["complete"], d["items"], d["counts"]]' "$work/big-merge-cancelled.json"); task 1's log: finished = $(json 'd["finished"]' "$work/big-masks/label-log.1-of-4.json")"
job3="$(submit "$work/big" "$work/big-masks" 1 "--chunk 1" --wait)" || fail "the resubmitted task (sbatch --wait --array=1) failed: $(tail -n 5 "$work"/slurm/*_1.err)"
job3="${job3%%;*}"
same_masks "$work/big-ref" "$work/big-masks"
"$bin" merge --json "$work/big-masks" >"$work/big-merge.json" || fail "freespace merge after the resubmission exited $?"
got="$(json '[d["complete"], d["items"], d["duplicates"], d["failures"], d["counts"].get("failed", 0)]' "$work/big-merge.json")"
[[ "$got" == "[true, $n_big, [], [], 0]" ]] || fail "merge after the resubmission: $got, want [true, $n_big, [], [], 0]"
# Nothing but masks and run logs (names not starting with "."; those are never items).
extra="$(find "$work/big-masks" -mindepth 1 -maxdepth 1 ! -name '.*' ! -name '*.png' ! -name 'label-log.*-of-4.json' -printf '%f ')"
[[ -z "$extra" ]] || fail "unexpected files in the output after the resubmission: $extra"
hidden="$(find "$work/big-masks" -mindepth 1 -maxdepth 1 -name '.*' -printf '%f ')"
echo "slurm: hidden entries left in the output after the cancel: ${hidden:-none}"
echo "slurm: job $job2: task 1 cancelled with $before of $n_big masks written, job $job3 reran index 1: $n_big masks byte-identical to one run, merged counts $(json 'd["counts"]' "$work/big-merge.json")"
# ---- 3. an id outside the run's shards is refused before any work ------------------------------
rc4=0
job4="$(submit "$work/photos" "$work/guard" 4 "" --wait)" || rc4=$?
[[ "$rc4" == 2 ]] || fail "sbatch --wait --array=4 (FREESPACE_SHARDS=4) exited $rc4, want 2 (the task's exit status)"
job4="${job4%%;*}"
grep -q "not below FREESPACE_SHARDS=4" "$work/slurm/${job4}_4.err" || fail "task 4's stderr lacks the FREESPACE_SHARDS error: $(cat "$work/slurm/${job4}_4.err")"
[[ ! -e "$work/guard" ]] || fail "task 4 wrote to its output"
echo "slurm: job $job4: array id 4 of 4 shards refused: $(head -n 1 "$work/slurm/${job4}_4.err")"
echo "PASS slurm"
