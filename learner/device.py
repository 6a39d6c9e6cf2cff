"""A learner process's torch settings and its device (shared by the learner, its child processes and
the benchmark's tight loop, so that all of them run the update alike)."""

from __future__ import annotations

import torch


def configure_torch(threads: int) -> None:
    """Per-process torch settings of a learner (and of the benchmark's tight loop: same settings).

    One intra-op thread by default, so N learners on a box never oversubscribe its cores.
    Subnormals flushed to zero: after a few thousand updates Adam's second moments of tiny
    gradients fall into the subnormal range, where x86 arithmetic is ~100x slower; measured at
    +10% updates/s in a running learner (bench/NOTES.md). No effect on the values that matter:
    anything below 1e-38 is zero to an Adam step of lr 1e-3.
    """
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)


def resolve_device(device: str) -> torch.device:
    """--device auto|cpu|cuda: auto takes CUDA when torch sees a GPU, else the CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda, but torch sees no CUDA device (use --device auto or cpu)")
    return torch.device(device)
