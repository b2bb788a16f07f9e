#!/usr/bin/env bash
# Reproduces the ablation / mode / k tables of docs/results.md on ../shared/data/hospital with the
# development probe (labeller/examples/probe.rs): model outputs are cached at the 512 px working
# resolution in $CACHE (first run ~2 min), then each configuration is scored in seconds.
#   scripts/ablate-hospital.sh [DATA_DIR] [CACHE_DIR]
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DATA="${1:-$REPO/../shared/data/hospital}"
CACHE="${2:-${TMPDIR:-/tmp}/freespace-probe-cache}"
[[ -d "$DATA/images" ]] || { echo "ablate-hospital.sh: $DATA/images not found (needs ../shared/data)"; exit 1; }
cargo build --release -q -p freespace-labeller --example probe
P="$REPO/target/release/examples/probe"
CFG="$(mktemp -d)"
trap 'rm -rf "$CFG"' EXIT
run() { # name json env...
    local name="$1" json="$2"; shift 2
    echo "$json" > "$CFG/p.json"
    printf '%s | ' "$name"
    env "$@" "$P" "$DATA" "$CACHE" "$CFG/p.json" | tail -1
}
run "default (depth + semantic prior)" '{}' X=1
run "default, no semantic prior" '{}' PROBE_NO_SEMANTIC=1
run "default, no depth" '{}' PROBE_NO_DEPTH=1
run "semantic prior only, superpixel snapped" '{"cues":{"semantic_weight":1.0}}' X=1
run "default + keep only bottom-connected" '{"cues":{"anchor_bottom_with_semantic":true}}' X=1
run "default without the normal cue" '{"cues":{"normal_cos_floor":0.0}}' X=1
run "default without the empty-prior fallback" '{"cues":{"semantic_min_fraction":0.0}}' X=1
run "paper mode, depth+normal descriptors" '{"mode":"paper"}' PROBE_NO_SEMANTIC=1
run "paper mode, EfficientNet s8 features" '{"mode":"paper"}' PROBE_NO_SEMANTIC=1 PROBE_FEATURES=1
run "tsutsui mode, colour" '{"mode":"tsutsui","kmeans":{"k":4}}' PROBE_NO_SEMANTIC=1 PROBE_NO_DEPTH=1
run "tsutsui mode, EfficientNet s8 features" '{"mode":"tsutsui","kmeans":{"k":4}}' PROBE_NO_SEMANTIC=1 PROBE_NO_DEPTH=1 PROBE_FEATURES=1
for k in 2 3 4 5 6 7; do
    run "paper mode k=$k (EfficientNet s8)" "{\"mode\":\"paper\",\"kmeans\":{\"k\":$k}}" PROBE_NO_SEMANTIC=1 PROBE_FEATURES=1
done
for k in 2 3 4 5 6 7; do
    run "default, no semantic prior, k=$k" "{\"kmeans\":{\"k\":$k}}" PROBE_NO_SEMANTIC=1
done
