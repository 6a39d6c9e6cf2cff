#!/usr/bin/env bash
# Run a whole IPE job on this box: the replay server (the run's Zenoh router), the chief and N
# learners, each a separate process, files under <run-dir>/<run>/ (runs/latest: the newest run). Ctrl-C stops every process.
# Exit code: the chief's, 0 only if the run spent its environment-step budget.
# deploy/local.sh --help lists every flag with its default; deploy/launch.py does the work.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/deploy/setup.sh" || { echo "error: setting up the virtualenv failed" >&2; exit 1; }
# Paths (--run-dir, --config, --zenoh-config) are the caller's: relative ones are from where it was run.
exec "$root/.venv/bin/python" "$root/deploy/launch.py" "$@"
