#!/usr/bin/env bash
# Create or refresh the project's virtualenv in .venv (idempotent: a no-op when it is up to date).
# Usage: deploy/setup.sh        PYTHON=python3.11 deploy/setup.sh
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="$root/.venv"
stamp="$venv/.ipe-installed"
want="$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)"
if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
  exit 0
fi
py="${PYTHON:-python3}"
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 10))' 2>/dev/null; then
  echo "error: need Python >= 3.10 ($py); set PYTHON=/path/to/python3" >&2
  exit 2
fi
echo "setting up $venv (first run only; takes a minute or two)" >&2
[[ -x "$venv/bin/python" ]] || "$py" -m venv "$venv"
log="$venv/setup.log"
if ! { "$venv/bin/python" -m pip install -q --upgrade pip &&
       "$venv/bin/python" -m pip install -q -c constraints.txt -e ".[test,bench,report,track,docs,tune]"; } >"$log" 2>&1; then
  echo "error: installing the project failed; the last lines of $log:" >&2
  tail -n 20 "$log" >&2
  exit 1
fi
echo "$want" > "$stamp"
echo "set up $venv" >&2
