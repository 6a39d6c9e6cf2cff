#!/usr/bin/env bash
# One run over the nodes of a Slurm allocation: from a login node it submits the run as one sbatch job;
# inside an allocation (salloc, or a batch script of one's own) it runs there. deploy/slurm.py does the
# work; deploy/slurm.sh --help lists the Slurm flags and every run flag.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/deploy/setup.sh" || { echo "error: setting up the virtualenv failed" >&2; exit 1; }
exec "$root/.venv/bin/python" "$root/deploy/slurm.py" "$@"
