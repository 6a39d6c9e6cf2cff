"""Learner i of an IPE run: env copy, TD3 with the IPE term, and its side of the protocol."""
