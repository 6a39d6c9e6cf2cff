"""Launching runs: deploy/local.sh (launch.py), the secure setup (secure.py)."""
