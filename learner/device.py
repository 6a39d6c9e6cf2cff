"""A learner process's torch settings and its device (shared by the learner, its child processes and
the benchmark's tight loop, so that all of them run the update alike)."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

# torch is imported inside the functions: check_device runs in deploy/launch.py before anything starts,
# and importing torch there would cost seconds of CPU for a check that needs it only for --device cuda.


def configure_torch(threads: int) -> None:
    """Per-process torch settings of a learner (and of the benchmark's tight loop: same settings).

    One intra-op thread by default, so N learners on a box never oversubscribe its cores.
    Subnormals flushed to zero: after a few thousand updates Adam's second moments of tiny
    gradients fall into the subnormal range, where x86 arithmetic is ~100x slower; measured at
    +10% updates/s in a running learner (bench/NOTES.md). No effect on the values that matter:
    anything below 1e-38 is zero to an Adam step of lr 1e-3.
    """
    import torch

    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)


def check_device(device: str) -> None:
    """ValueError for a --device this machine cannot give: only cuda can be refused (auto falls back
    to the CPU), so only it imports torch."""
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            import os

            where = f" on Slurm node {os.environ['SLURMD_NODENAME']}" if "SLURMD_NODENAME" in os.environ else ""
            given = os.environ.get("CUDA_VISIBLE_DEVICES")
            raise ValueError(f"--device cuda, but torch sees no CUDA device{where}"
                             + (f" (CUDA_VISIBLE_DEVICES={given})" if given is not None else "")
                             + " (use --device auto or cpu)")


def resolve_device(device: str) -> torch.device:
    """--device auto|cpu|cuda: auto takes CUDA when torch sees a GPU, else the CPU."""
    import torch

    check_device(device)
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)
