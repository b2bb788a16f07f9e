#!/usr/bin/env bash
# The whole test suite, as CI and the Dockerfile's test stage run it:
#   1. scripts/setup.sh (idempotent: ONNX Runtime, release build, models);
#   2. test-only tools: the wasm32 target, the Python `rosbags` writer for robot-log fixtures,
#      PyPI `cyclonedds` (an independent DDS implementation the ROS 2 node is tested against),
#      PyPI `kubernetes-validate` (the Kubernetes schemas deploy/k8s is checked against), PyPI
#      `moto[server]` + `boto3` (the loopback S3 server of the object-store tests); the Slurm
#      test installs Debian's slurm-wlm + munge itself (deploy/slurm/test-cluster.sh);
#   3. `cargo test --workspace --release --no-fail-fast` (reuses the release build: every test
#      binary runs even when one fails) and the wasm32 build;
#   4. the headless-Chromium end-to-end test of the browser demo (FREESPACE_SKIP_BROWSER=1 skips it);
#   5. a summary: what ran, what was skipped and why (tests that need data or models that are not
#      there skip with a `SKIP` line instead of failing), the failed tests and steps, closing with
#      `summary: N passed, N failed, N skipped` — printed whatever failed; the exit status is then
#      non-zero when any step failed.
# Extra arguments go to setup.sh (e.g. --models DIR, --from DIR, --no-from, --offline); the models
# directory chosen there is exported as FREESPACE_MODELS for the tests and the e2e server.
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PYTHON="${PYTHON:-python3}"
cd "$REPO"

MODELS="${FREESPACE_MODELS:-$REPO/models}"
args=("$@")
for ((i = 0; i < ${#args[@]}; i++)); do
    if [[ "${args[$i]}" == "--models" && $((i + 1)) -lt ${#args[@]} ]]; then MODELS="${args[$((i + 1))]}"; fi
done

"$REPO/scripts/setup.sh" "$@"
mkdir -p "$MODELS"
export FREESPACE_MODELS="$(cd "$MODELS" && pwd)"

if command -v rustup >/dev/null 2>&1 && ! rustup target list --installed | grep -qx wasm32-unknown-unknown; then
    echo "test.sh: adding the wasm32-unknown-unknown target"
    rustup target add wasm32-unknown-unknown
fi
if ! "$PYTHON" -c "import rosbags, PIL" >/dev/null 2>&1; then
    echo "test.sh: installing the rosbags fixture writer (PyPI)"
    "$PYTHON" -m pip install --quiet "rosbags==0.11.9" pillow
fi
if ! "$PYTHON" -c "import cyclonedds" >/dev/null 2>&1; then
    echo "test.sh: installing Eclipse Cyclone DDS for the ROS 2 interoperability tests (PyPI)"
    "$PYTHON" -m pip install --quiet "cyclonedds==11.0.1"
fi
if ! "$PYTHON" -c "import moto.server, boto3" >/dev/null 2>&1; then
    echo "test.sh: installing moto's S3 server for the object-store tests (PyPI)"
    "$PYTHON" -m pip install --quiet "moto[server]==5.2.1" "boto3==1.43.11"
fi
if ! "$PYTHON" -c "import kubernetes_validate, yaml" >/dev/null 2>&1; then
    echo "test.sh: installing kubernetes-validate for the deploy/k8s schema test (PyPI)"
    "$PYTHON" -m pip install --quiet "kubernetes-validate==1.37.0"
fi
# The deploy/k8s schema test (server/tests/deploy.rs) fails instead of skipping.
export FREESPACE_REQUIRE_K8S="${FREESPACE_REQUIRE_K8S:-1}"
# The ROS 2 node's tests against Cyclone DDS (loopback only) fail instead of skipping.
export FREESPACE_REQUIRE_ROS2_INTEROP="${FREESPACE_REQUIRE_ROS2_INTEROP:-1}"

LOG_DIR="$REPO/target/test-logs"
mkdir -p "$LOG_DIR"
CARGO_LOG="$LOG_DIR/cargo-test.log"

# Tests that need ONNX Runtime fail (instead of skipping) once set-up has provided it.
export FREESPACE_REQUIRE_ORT=1
echo "test.sh: cargo test --workspace --release (models: $FREESPACE_MODELS; full log: $CARGO_LOG)"
# --show-output prints what passing tests wrote, so each test's `SKIP name: why` line reaches the log.
# A failed step is recorded and the next one runs; the summary names them and sets the exit status.
failed_steps=()
status=0
cargo test --workspace --release --no-fail-fast -- --show-output 2>&1 | tee "$CARGO_LOG" \
    | grep -v -E '^(---- .* stdout ----|successes:|    [A-Za-z0-9_:]+)$' || status=$?
if [[ $status -ne 0 ]]; then
    echo "test.sh: cargo test failed (exit $status); the other steps still run"
    failed_steps+=("cargo test (exit $status)")
fi
echo "test.sh: wasm32 build of the browser bindings"
cargo build -p freespace-wasm --target wasm32-unknown-unknown --release || failed_steps+=("wasm32 build (exit $?)")

# >>> HTTP server + browser demo: wasm-bindgen-cli (setup.sh), Debian chromium, playwright-core,
# then the browser end-to-end test (tests/browser/e2e.mjs: upload a generated scene with its
# label and sensor depth, wait for the overlay, compare the IoU shown with the API's, check that
# DASP ran in the browser, save screenshots to tests/browser/out/).
BROWSER="skipped (FREESPACE_SKIP_BROWSER=1)"
if [[ "${FREESPACE_SKIP_BROWSER:-0}" != "1" ]]; then
    if [[ ! -x /usr/bin/chromium ]]; then
        echo "test.sh: installing Debian chromium"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver
    fi
    if [[ ! -d "$REPO/tests/browser/node_modules/playwright-core" ]]; then
        echo "test.sh: installing playwright-core (npm; the browser is Debian's, never downloaded)"
        (cd "$REPO/tests/browser" && npm install --no-audit --no-fund)
    fi
    echo "test.sh: browser end-to-end test"
    if node "$REPO/tests/browser/e2e.mjs"; then
        BROWSER="passed"
    else
        BROWSER="FAILED (exit $?)"
        failed_steps+=("browser e2e")
    fi
fi
# <<< HTTP server + browser demo

# Summary from the cargo log: libtest's result lines, and the SKIP lines tests print.
read -r passed failed ignored < <(awk '/^test result:/ {
        for (i = 1; i <= NF; i++) {
            if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i; if ($(i+1) ~ /^ignored/) g += $i
        }
    } END { print p + 0, f + 0, g + 0 }' "$CARGO_LOG")
skips="$(grep -E '^SKIP(PED)?[ :]' "$CARGO_LOG" | sort -u || true)"
nskip=0
[[ -n "$skips" ]] && nskip="$(printf '%s\n' "$skips" | wc -l)"
echo "test.sh: ran cargo tests ($passed passed, $ignored ignored by design), the wasm32 build, browser e2e $BROWSER; models: $(ls "$FREESPACE_MODELS" 2>/dev/null | tr '\n' ' ')"
if [[ $nskip -gt 0 ]]; then
    echo "test.sh: $nskip tests skipped their checks (they passed without running them), and why:"
    printf '%s\n' "$skips" | sed 's/^/  /'
fi
failed_tests="$(grep -E '^test .* \.\.\. FAILED$' "$CARGO_LOG" | sed -E 's/^test (.*) \.\.\. FAILED$/\1/' | sort -u || true)"
if [[ -n "$failed_tests" ]]; then
    echo "test.sh: failed tests (details in $CARGO_LOG):"
    printf '%s\n' "$failed_tests" | sed 's/^/  /'
fi
if [[ ${#failed_steps[@]} -gt 0 ]]; then
    echo "test.sh: failed steps: $(IFS=';'; echo "${failed_steps[*]}" | sed 's/;/; /g')"
fi
# A failed step without a failed test of its own (a build error, the wasm32 build, the browser
# e2e) counts as one failure, so the summary never reads "0 failed" when a step failed.
extra=${#failed_steps[@]}
if [[ $status -ne 0 && -n "$failed_tests" ]]; then extra=$((extra - 1)); fi
failed=$((failed + extra))
echo "summary: $passed passed, $failed failed, $nskip skipped"
[[ ${#failed_steps[@]} -eq 0 ]] || exit 1
