"""Wire formats, key expressions, the shared run config and the Zenoh session helpers of IPE."""

from proto import policyfile
from proto.codec import SCHEMA_VERSION, DecodeError, Message, RejectCounter, layout_mismatch, params_digest
from proto.config import DEFAULT_ENDPOINT, LearnerConfig, RunConfig, WatchConfig
from proto.keys import Keys
from proto.messages import (
    Budget,
    ChiefStatus,
    Control,
    DistanceReport,
    EpisodeReward,
    EvalAck,
    EvalResult,
    Guide,
    LearnerRow,
    LearnerStatus,
    PolicyReply,
    ReplayStatus,
    RunIdentity,
    SampleReply,
    SampleRequest,
    Steps,
    StepsAck,
    TrainStats,
    Transitions,
)

IS_IPE_PROTO = True  # lets a test tell this package from the third-party `proto` (proto-plus)

__all__ = [
    "DEFAULT_ENDPOINT", "LearnerConfig", "RunConfig", "WatchConfig", "Keys", "SCHEMA_VERSION",
    "Budget", "ChiefStatus", "Control", "DecodeError", "DistanceReport", "EpisodeReward", "EvalAck", "EvalResult",
    "Guide", "LearnerRow", "LearnerStatus", "Message", "PolicyReply", "RejectCounter",
    "ReplayStatus", "RunIdentity", "SampleReply", "SampleRequest", "Steps", "StepsAck", "TrainStats", "Transitions",
    "layout_mismatch",
    "params_digest",
    "IS_IPE_PROTO", "policyfile",
]
