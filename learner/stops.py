"""How a learner's waits end other than by what they wait for."""


class PeerLost(RuntimeError):
    """The replay server or the chief is gone for longer than --peer-timeout."""


class Stopped(Exception):
    """SIGINT or SIGTERM while the learner waited: it stops where it is."""


class NoBatchYet(Exception):
    """No mini-batch came within the patience asked for (D may be empty: the caller stores what it has
    first, then asks again)."""
