#!/usr/bin/env bash
# Quick start 2: set up, then run the test suite. Real-data tests run when LSQ_CALIB_KITTI_SAMPLE and
# LSQ_CALIB_KITTI360_SAMPLE point at the shared samples (defaults: ../shared/data/kitti_raw_2011_09_26_0060
# and ../shared/data/kitti360_excerpt, where they exist).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
bash "$here/scripts/setup_env.sh"
if [ -z "${LSQ_CALIB_KITTI_SAMPLE:-}" ] && [ -d "$here/../shared/data/kitti_raw_2011_09_26_0060" ]; then
    export LSQ_CALIB_KITTI_SAMPLE="$(cd "$here/../shared/data/kitti_raw_2011_09_26_0060" && pwd)"
fi
if [ -z "${LSQ_CALIB_KITTI360_SAMPLE:-}" ] && [ -d "$here/../shared/data/kitti360_excerpt" ]; then
    export LSQ_CALIB_KITTI360_SAMPLE="$(cd "$here/../shared/data/kitti360_excerpt" && pwd)"
fi
cd "$here"
exec .venv/bin/python -m pytest "$@"
