#!/usr/bin/env bash
# Install Debian's Slurm and MUNGE (slurm-wlm, munge), as root: what the tests' local cluster runs
# (tests/slurmcluster.py: munged, slurmctld and three slurmd on this machine). A real cluster has its
# own Slurm; ipe-slurm needs only its sbatch, srun and scontrol on the PATH. A no-op when installed.
set -euo pipefail
if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null; then
  exit 0
fi
if [[ $EUID -ne 0 ]]; then
  echo "error: installing slurm-wlm and munge needs root" >&2
  exit 2
fi
export DEBIAN_FRONTEND=noninteractive
apt-get install -y -q slurm-wlm munge >/dev/null 2>&1 || {
  apt-get update -q >/dev/null && apt-get install -y -q slurm-wlm munge >/dev/null
}
