#!/usr/bin/env bash
# Quick start 1: set up, then run the main job (the embedded synthetic scene when no dataset is given).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
bash "$here/scripts/setup_env.sh"
exec "$here/.venv/bin/python" -m lsq_calib "$@"
