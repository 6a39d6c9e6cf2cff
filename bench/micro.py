"""Micro-benchmarks behind single entries of bench/NOTES.md.

    python -m bench.micro

subnormal: one fused Adam step over the paper's largest layer when the optimiser state holds
subnormal floats (what a long run's second moments of tiny gradients become), with flush-to-zero
off and on (learner.td3.configure_torch turns it on).

twin critics: TD3's and SAC's whole update with the twin Q critics as two MLPs (learner.nets.Critic)
and as one batched network (TwinCritic, the default), at the paper's batch sizes and at B = 1,
interleaved, medians of 5.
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


def update_ms(algo: str, batched: bool, batch: int, n: int = 60) -> float:
    from learner import sac, td3
    from learner.nets import Batch

    model: td3.TD3 | sac.SAC
    if algo == "td3":  # the paper's TD3 (section 4.1) on Hopper-v5's shapes
        model = td3.TD3(11, 3, td3.TD3Params((400, 300), 1e-3, 0.99, 0.005, 2, 0.2, 0.5, "sum", batched), 0, 1)
    else:  # the paper's SAC (Appendix D.1)
        model = sac.SAC(11, 3, sac.SACParams((256, 256), 3e-4, 0.99, 5e-3, 5.0, "sum", batched), 0, 1)
    b = Batch(torch.randn(batch, 11), torch.rand(batch, 3) * 2 - 1, torch.randn(batch), torch.randn(batch, 11),
              torch.zeros(batch))
    for _ in range(10):
        model.update(b, 1.0, True)
    t0 = time.perf_counter()
    for _ in range(n):
        model.update(b, 1.0, True)
    return (time.perf_counter() - t0) / n * 1e3


def twin_critics() -> None:
    for algo, paper_b in (("td3", 100), ("sac", 256)):
        for batch in (paper_b, 1):
            runs: dict[bool, list[float]] = {False: [], True: []}
            for _ in range(5):
                for batched in (False, True):
                    runs[batched].append(update_ms(algo, batched, batch))
            two, one = statistics.median(runs[False]), statistics.median(runs[True])
            print(f"{algo} update, B = {batch}: two MLPs {two:.2f} ms, batched {one:.2f} ms ({two / one:.3f}x)")


def main() -> None:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    twin_critics()
    runs: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(5):
        for flush in (False, True):
            runs[flush].append(adam_step_us(flush))
    off, on = statistics.median(runs[False]), statistics.median(runs[True])
    print(f"Adam step with subnormal state (medians of 5): flush-to-zero off {off:.0f} us, on {on:.0f} us "
          f"({off / on:.1f}x)")


if __name__ == "__main__":
    main()
