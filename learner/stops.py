"""How a learner's waits end other than by what they wait for."""


class PeerLost(RuntimeError):
    """The replay server or the chief is gone for longer than --peer-timeout."""


class Stopped(Exception):
    """SIGINT or SIGTERM while the learner waited: it stops where it is."""
