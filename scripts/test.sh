#!/usr/bin/env bash
# Quick start 2: set up, then run the test suite. Real-KITTI tests run when LSQ_CALIB_KITTI_SAMPLE
# points at the shared sample (defaults to ../shared/data/kitti_raw_2011_09_26_0060 if it exists).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
bash "$here/scripts/setup_env.sh"
if [ -z "${LSQ_CALIB_KITTI_SAMPLE:-}" ] && [ -d "$here/../shared/data/kitti_raw_2011_09_26_0060" ]; then
    export LSQ_CALIB_KITTI_SAMPLE="$(cd "$here/../shared/data/kitti_raw_2011_09_26_0060" && pwd)"
fi
cd "$here"
exec .venv/bin/python -m pytest "$@"
