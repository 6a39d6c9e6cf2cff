"""The shared replay-buffer server of an IPE run."""
