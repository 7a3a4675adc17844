#!/usr/bin/env bash
# Runs the GPU test binaries that `cargo xtask gpu-tests --no-run` put in one folder (with this
# script and MANIFEST), on a machine with a Vulkan driver and no Rust toolchain:
#   cd <that folder> && bash gpu-tests.sh
# Each binary runs with SHELLMARCH_REQUIRE_GPU=1 (a GPU must be found; a missing feature is a
# SKIP), its output goes to $GPU_TESTS_LOG_DIR/<binary>.log (default ./logs), and a summary lists
# per binary: passed / failed, and every SKIP, XFAIL (expected failure on this driver, listed in
# tests/gpu-expected-failures.toml) and XPASS line. Exit status 1 if any binary failed or timed
# out (GPU_TESTS_TIMEOUT_S per binary, default 600).
set -uo pipefail
cd "$(dirname "$0")"
export SHELLMARCH_REQUIRE_GPU="${SHELLMARCH_REQUIRE_GPU:-1}"
logs="${GPU_TESTS_LOG_DIR:-logs}"
mkdir -p "$logs"
limit="${GPU_TESTS_TIMEOUT_S:-600}"
if [ ! -f MANIFEST ]; then
  echo "gpu-tests: no MANIFEST here ($(pwd)); build with cargo xtask gpu-tests --no-run" >&2
  exit 2
fi
if command -v vulkaninfo >/dev/null 2>&1; then
  vulkaninfo --summary 2>/dev/null | grep -E 'deviceName|driverName|driverInfo|apiVersion' | sort -u
fi
if command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
fi
failed=0
summary=""
while read -r bin; do
  [ -n "$bin" ] || continue
  log="$logs/$bin.log"
  start=$(date +%s)
  timeout "$limit" "./$bin" >"$log" 2>&1
  rc=$?
  secs=$(( $(date +%s) - start ))
  result=$(grep -E '^test result:' "$log" | tail -1)
  case $rc in
    0) state="ok" ;;
    124) state="TIMED OUT after ${limit}s"; failed=1 ;;
    *) state="FAILED (exit $rc)"; failed=1 ;;
  esac
  summary+="== $bin: $state, ${secs}s; ${result:-no test result line}"$'\n'
  summary+="$(grep -E '^(SKIP|XFAIL|XPASS) ' "$log" | sed 's/^/   /')"$'\n'
  if [ $rc -ne 0 ]; then
    summary+="$(grep -E '^test .* FAILED$|panicked at' "$log" | head -20 | sed 's/^/   /')"$'\n'
  fi
done < MANIFEST
printf '%s' "$summary" | grep -v '^$'
if [ $failed -ne 0 ]; then
  echo "gpu-tests: FAILED (logs in $logs/)"
  exit 1
fi
echo "gpu-tests: all binaries passed (logs in $logs/)"
