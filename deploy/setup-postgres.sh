#!/usr/bin/env bash
# Install Debian's PostgreSQL server (postgresql), as root: what the tuning test's database runs
# (tests/pgserver.py: its own data folder, its own port, stopped by its pid). A study on a real
# cluster uses the site's PostgreSQL server; this is only for the tests. A no-op when installed.
set -euo pipefail
for bin in /usr/lib/postgresql/*/bin; do
  [[ -x "$bin/initdb" && -x "$bin/postgres" ]] && exit 0
done
if [[ $EUID -ne 0 ]]; then
  echo "error: installing postgresql needs root" >&2
  exit 2
fi
export DEBIAN_FRONTEND=noninteractive
apt-get install -y -q postgresql >/dev/null 2>&1 || {
  apt-get update -q >/dev/null && apt-get install -y -q postgresql >/dev/null
}
