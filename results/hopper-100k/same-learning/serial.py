"""One --serial run (deterministic) of the checkout on PYTHONPATH; with `plain` first, TD3's twin
critics as the plain two MLPs that every commit before the batched critic had (results/README.md,
"Checks before reading the runs of seeds 3-8 with those of 0-2").

    cd CHECKOUT && PYTHONPATH=$PWD python serial.py plain|batched --env ... --run NAME --run-dir DIR
"""
import dataclasses
import sys

plain = sys.argv[1] == "plain"
if plain:
    import learner.td3 as td3
    if hasattr(td3, "params_of"):
        orig = td3.params_of
        td3.params_of = lambda cfg: dataclasses.replace(orig(cfg), batched_critic=False)
from experiments import serial  # noqa: E402  (after the patch above, which it must see)

raise SystemExit(serial.main(sys.argv[2:]))
