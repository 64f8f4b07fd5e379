#!/usr/bin/env bash
# Regenerate constraints.txt from a fresh resolve of setup.cfg's requirements (install_requires
# and the test and dev extras), ignoring what is installed: pip resolves them as it would on a
# fresh machine today (pip install --dry-run --ignore-installed --report) and the exact versions
# of every package it would install are written, the project itself left out. Run the test suite
# after (bash scripts/test.sh: it reinstalls .venv with the new constraints) and commit the file
# only when it passes. PYTHON picks the interpreter (default .venv/bin/python, else python3).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-}
if [ -z "$PY" ]; then
    if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$PY" - "$tmp/requirements.txt" <<'PYEOF'
import configparser, sys
cfg = configparser.ConfigParser()
cfg.read("setup.cfg")
lines = cfg["options"]["install_requires"].split("\n")
for extra in ("test", "dev"):
    lines += cfg["options.extras_require"].get(extra, "").split("\n")
reqs = sorted({ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")})
open(sys.argv[1], "w").write("\n".join(reqs) + "\n")
PYEOF
echo "[refresh] resolving $(wc -l < "$tmp/requirements.txt") requirements of setup.cfg" >&2
if ! "$PY" -m pip install -q --dry-run --ignore-installed --report "$tmp/report.json" -r "$tmp/requirements.txt" \
        2>"$tmp/pip.log"; then
    cat "$tmp/pip.log" >&2
    exit 1
fi
grep -v "is ignored: it is neither a file nor a directory" "$tmp/pip.log" >&2 || true
"$PY" - "$tmp/report.json" constraints.txt.new <<'PYEOF'
import json, sys
report = json.load(open(sys.argv[1]))
pins = sorted({f"{item['metadata']['name']}=={item['metadata']['version']}" for item in report["install"]
               if item["metadata"]["name"].lower().replace("_", "-") != "lsq-calib"}, key=str.lower)
header = [
    "# Exact versions the test suite passed with (a fresh resolve of setup.cfg's requirements by",
    "# scripts/refresh_constraints.sh, Python %d.%d). scripts/setup_env.sh installs with" % sys.version_info[:2],
    "# -c constraints.txt; refresh with bash scripts/refresh_constraints.sh, then run the suite.",
]
open(sys.argv[2], "w").write("\n".join(header + pins) + "\n")
print(f"[refresh] {len(pins)} pinned packages", file=sys.stderr)
PYEOF
mv constraints.txt.new constraints.txt
echo "[refresh] wrote constraints.txt; run bash scripts/test.sh before committing it" >&2
