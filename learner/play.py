"""ipe-play [RUN_OR_FILE] (python -m learner.play): play a saved policy (proto/policyfile.py) for K episodes with
deterministic actions, print each return and the mean; `--video FILE.mp4` records them.

RUN_OR_FILE is a policy file (`.safetensors` or its `.json`), a run folder (its `policies/best`), or a
run's name under `--run-dir`. By default the episodes are those of the evaluation the policy was saved
at (its reset seeds), so the returns printed are that evaluation's. Nothing of a run needs to be up.

Video needs MuJoCo's offscreen rendering: on a machine without a display set MUJOCO_GL=egl (a GPU
or Mesa's EGL) or MUJOCO_GL=osmesa (software); this command sets egl when MUJOCO_GL is unset.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Annotated, Any

import tyro

from proto.runtime import EXIT_BAD_INPUT, EXIT_OK, fail


@dataclass
class PlayConfig:
    target: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="RUN_OR_FILE")] = "latest"
    """A policy file, a run folder, or a run's name under --run-dir (default: latest, the newest run)."""
    episodes: int | None = None
    """Episodes to play (default: as many as the evaluation the policy was saved at)."""
    seed: int | None = None
    """Reset seed of the first episode; episode e uses seed + e (default: the evaluation's)."""
    video: str | None = None
    """Record the episodes into this .mp4 (MuJoCo offscreen rendering: MUJOCO_GL=egl unless set)."""
    run_dir: str = "runs"
    """Where run names are looked up."""
    fps: int | None = None
    """Frames per second of the video (default: the env's)."""


def play(cfg: PlayConfig) -> list[float]:
    import numpy as np
    import torch

    from learner.algorithm import build_acting
    from learner.envs import action_scale, make_env
    from learner.evaluator import run_episodes
    from proto import RunConfig, policyfile
    from proto.envspec import EnvDims

    params, meta = policyfile.read(cfg.target, cfg.run_dir)
    run = RunConfig.from_dict(meta["config"])
    dims = EnvDims(meta["obs_dim"], meta["act_dim"], meta["n_actions"])
    acting = build_acting(run, dims)
    policy = acting.make_policy()
    policy.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in params.items()})
    policy.eval()
    env: Any = make_env(meta["env"], meta["algo"], render_mode="rgb_array" if cfg.video else None)
    scale = action_scale(env.action_space)
    episodes = cfg.episodes if cfg.episodes is not None else meta.get("eval_episodes", 10)
    seed = cfg.seed if cfg.seed is not None else meta.get("eval_seed", 0)
    frames: list = []
    if cfg.video:
        try:
            env.reset(seed=seed)
            env.render()
        except Exception as exc:
            env.close()
            raise NoRendering(f"cannot record a video: MuJoCo's offscreen rendering did not start with "
                              f"MUJOCO_GL={os.environ.get('MUJOCO_GL')} ({type(exc).__name__}: {exc}); set "
                              f"MUJOCO_GL=egl or MUJOCO_GL=osmesa where that library is installed, or play "
                              f"without --video") from None
        env = _Recorder(env, frames)
    try:
        returns = run_episodes(env, acting, policy, scale, seed, episodes)
    finally:
        env.close()
    if cfg.video:
        import imageio.v2 as imageio

        fps = cfg.fps or int(env.metadata.get("render_fps", 30))
        imageio.mimsave(cfg.video, frames, fps=fps, macro_block_size=1)
    return returns


class NoRendering(RuntimeError):
    """This machine cannot render MuJoCo offscreen."""


class _Recorder:
    """The env, with every rendered frame kept (reset and each step)."""

    def __init__(self, env, frames: list):
        self.env, self.frames = env, frames
        self.metadata = env.metadata

    def reset(self, **kw):
        out = self.env.reset(**kw)
        self.frames.append(self.env.render())
        return out

    def step(self, action):
        out = self.env.step(action)
        self.frames.append(self.env.render())
        return out

    def close(self) -> None:
        self.env.close()


def main(args: list[str] | None = None) -> int:
    cfg = tyro.cli(PlayConfig, args=args, description=__doc__.split("\n\n")[0], prog="ipe-play")
    if cfg.video:
        os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        returns = play(cfg)
    except (FileNotFoundError, NoRendering) as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    except Exception as exc:  # an unusable file or a renderer that cannot start: one line, not a traceback
        fail(f"cannot play {cfg.target}: {type(exc).__name__}: {exc}", EXIT_BAD_INPUT)
    for e, r in enumerate(returns):
        print(f"episode {e}: return {r:.1f}")
    print(f"mean return {sum(returns) / len(returns):.1f} over {len(returns)} episodes")
    if cfg.video:
        print(f"video: {cfg.video}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
