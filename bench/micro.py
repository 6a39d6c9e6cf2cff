"""Micro-benchmarks behind single entries of bench/NOTES.md.

    python -m bench.micro

subnormal: one fused Adam step over the paper's largest layer when the optimiser state holds
subnormal floats (what a long run's second moments of tiny gradients become), with flush-to-zero
off and on (learner.td3.configure_torch turns it on).
"""

from __future__ import annotations

import statistics
import time

import torch


def adam_step_us(flush: bool, steps: int = 200) -> float:
    torch.set_flush_denormal(flush)
    params = [torch.nn.Parameter(torch.randn(400, 300)), torch.nn.Parameter(torch.randn(300, 14))]
    opt = torch.optim.Adam(params, lr=1e-3, fused=True)
    for p in params:
        p.grad = torch.full_like(p, 1e-21)  # its square, ~1e-42, is subnormal in float32
    for _ in range(20):
        opt.step()
    t0 = time.perf_counter()
    for _ in range(steps):
        opt.step()
    return (time.perf_counter() - t0) / steps * 1e6


def main() -> None:
    torch.set_num_threads(1)
    runs: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(5):
        for flush in (False, True):
            runs[flush].append(adam_step_us(flush))
    off, on = statistics.median(runs[False]), statistics.median(runs[True])
    print(f"Adam step with subnormal state (medians of 5): flush-to-zero off {off:.0f} us, on {on:.0f} us "
          f"({off / on:.1f}x)")


if __name__ == "__main__":
    main()
