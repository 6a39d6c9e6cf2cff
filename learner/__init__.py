"""Learner i of an IPE run: its env copy, its base algorithm (TD3, SAC or DQN) with the IPE term of its
method, and its side of the protocol."""
