"""The run configuration shared by every process of a run.

Every process (replay server, chief, learners) parses the same flat dataclass, so that
`deploy/local.sh` can pass any flag through to all of them and every process agrees on the run's
parameters. Defaults are the paper's (section 4.1: TD3 and IPE-TD3 hyperparameters). The field
docstrings are the `--help` text.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass
class RunFlags:
    """The run: what it learns, on what, how long, and its name."""

    config: str | None = None
    """A TOML, YAML or JSON file of flags (a run folder's config.json is one): its values over the presets,
    the flags given here over it (proto/configfile.py)."""
    run: str = ""
    """Run name: every key of the run lives under ipe/<run>/, its files under <run-dir>/<run>/. Default:
    <env>__<algo>-<method>__s<seed>, and deploy/local.sh adds __<date>-<time> so that no two runs share one."""
    env: str = "Hopper-v5"
    """Gymnasium environment id (continuous action space for td3)."""
    learners: int = 4
    """N: number of learner slots; learner ids are 0..N-1 (paper: N = 4)."""
    env_steps: int = 1_000_000
    """Budget in environment steps, summed over learners (environment steps = N * t)."""
    seed: int = 0
    """Run seed: networks are initialised identically from it; learner i derives its own."""
    algo: Literal["td3", "sac", "dqn"] = "td3"
    """Base algorithm: td3 (eq. 5-6), sac (Appendix C, eq. 16-18), dqn (Appendix E, eq. 19; discrete envs).
    Its defaults (networks, lr, B, T_initial, M, d_search) are the paper's for that algorithm (PRESETS)."""
    method: Literal["ipe", "reload", "eso", "drl", "single"] = "ipe"
    """Parallel method (section 4.3): ipe (guide + IPE term), reload (copy phi^b into every learner every M
    time steps; default M = 5000), eso (shared buffer only), drl (learner 0 updates, the others act with
    its policy), single (one learner, the base algorithm alone)."""


@dataclass
class AlgoFlags:
    """The base algorithm and its updates: TD3's values (section 4.1); the --algo, --method and --env
    presets (PRESETS) change some."""

    hidden: tuple[int, ...] = (400, 300)
    """Hidden layer sizes of the Q networks and the policy (ReLU; tanh on the policy output)."""
    lr: float = 1e-3
    """Adam learning rate for the critics and the policy."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Target smoothing factor, eq. (10)."""
    policy_delay: int = 2
    """d: the policy and targets are updated every d-th gradient update of the critics."""
    batch_size: int = 100
    """B: mini-batch size."""
    expl_noise: float = 0.1
    """sigma: std of the Gaussian exploration noise, in units of half the action range."""
    target_noise: float = 0.2
    """sigma~: std of the target policy smoothing noise, eq. (5)."""
    noise_clip: float = 0.5
    """c: clip of the target policy smoothing noise."""
    t_initial: int = 250
    """T_initial: time steps of random actions before any update and the first period step (presets: 250;
    2500 on HalfCheetah and Ant, section 4.1; TD3 alone 1000 and 10000, SAC alone 1000)."""
    updates_per_step: int | None = None
    """Gradient updates per time step per learner (default: N, as in Algorithm 1)."""
    distance: Literal["sum", "mean"] = "sum"
    """Policy distance, eq. (4): 'sum' = 1/2 sum over action dims (paper); 'mean' = per-dimension mean (P3S code)."""
    distance_batches: int = 10
    """Mini-batches of states from D used for each distance report, eq. (3)."""
    sac_variant: Literal["v1", "v2"] = "v1"
    """SAC: v1 = the paper's (Appendix A.2: V net and its target, fixed temperature as a reward scale);
    v2 = the later SAC (no V net, target Q nets, learned temperature with target entropy -act_dim)."""
    reward_scale: float | None = None
    """SAC: the 1/alpha of eq. (17), Q regresses onto scale * r (default: 10 for Humanoid envs, as D.1; 5 otherwise)."""
    train_freq: int = 1
    """DQN f: one gradient update every f update opportunities (N per time step, Algorithm 3 lines 17-21;
    tuned here)."""
    target_update: int = 100
    """DQN d: the target Q net is a copy of the Q net every d time steps (Algorithm 3, line 24; Appendix E
    gives none: tuned on CartPole-v1)."""
    eps_start: float = 1.0
    """DQN: epsilon of epsilon-greedy acting at T_initial (linear schedule; SB3 rl-zoo)."""
    eps_end: float = 0.04
    """DQN: epsilon after --eps-decay time steps (SB3 rl-zoo)."""
    eps_decay: int = 8000
    """DQN: time steps over which epsilon falls linearly from --eps-start to --eps-end (SB3 rl-zoo)."""
    capacity: int = 1_000_000
    """Replay buffer capacity in transitions (FIFO ring)."""


@dataclass
class MethodFlags:
    """The parallel method (section 4.3), the chief's rules (section 3.1) and the evaluation (section 4.2)."""

    period: int = 250
    """M: best-policy and beta update period, in time steps."""
    recent_episodes: int = 10
    """E_r: the best learner is the one with the highest mean of its last E_r episodic rewards."""
    d_search: float = 0.04
    """d_search of eq. (2)."""
    rho: float = 2.0
    """rho of eq. (2)."""
    beta_init: float = 1.0
    """Initial beta (Algorithm 1, line 2)."""
    beta_min: float = 1e-3
    """Lower clamp of beta."""
    beta_max: float = 1e3
    """Upper clamp of beta."""
    barrier: bool = True
    """Period barrier: a learner at t = kM waits for guide k (faithful). --no-barrier never waits."""
    reload_reset_optimizer: bool = True
    """reload: a learner that receives phi^b also starts a fresh Adam state for its policy (its moments
    belong to the parameters it had). Its Q networks, their targets and optimiser are kept."""
    actor_sync: int = 1
    """drl: learner 0 publishes its policy every this many time steps; an actor at time step t acts with
    a policy of time step t - actor_sync or later (1: the learner's current policy, as one shared policy)."""
    eval_every: int = 4000
    """R_eval: evaluate every this many environment steps (0 disables)."""
    eval_episodes: int = 10
    """Deterministic episodes per evaluation, on a separate env copy."""


@dataclass
class TransportFlags:
    """How this process reaches the run (Zenoh) and how long it waits for its peers: its own."""

    endpoint: str = DEFAULT_ENDPOINT
    """The run's Zenoh endpoint: the replay server (a Zenoh router) listens here, the others connect."""
    listen: list[str] | None = None
    """Override: endpoints this process listens on (default: the endpoint for the replay server, none otherwise)."""
    connect: list[str] | None = None
    """Override: endpoints this process connects to (default: the endpoint, none for the replay server)."""
    zenoh_config: str | None = None
    """A Zenoh JSON5 config file, or a folder of one per role (replay.json5, chief.json5, learner<i>.json5 or
    learner.json5, watch.json5; deploy/secure.py writes one): TLS, credentials, access control. The role's
    mode, endpoints and lease apply where the file does not set them; --listen/--connect always apply."""
    status_period: float = 0.5
    """Seconds between status messages of every process."""
    barrier_timeout: float = 60.0
    """Seconds a learner waits for guide k, and the chief for period k's reports, before going on."""
    start_timeout: float = 120.0
    """Seconds the chief waits for all N learners before starting with those present."""
    peer_timeout: float = 60.0
    """Seconds a process waits for the replay server and the chief to appear before giving up (exit 3)."""


@dataclass
class DeploymentFlags:
    """Where and how this process runs, its files and its faults: its own."""

    run_dir: str = "runs"
    """Folder under which <run>/ holds logs, the resolved config and the learning curve."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where a learner's networks live: auto = CUDA when torch sees a GPU, else the CPU."""
    torch_threads: int = 1
    """torch intra-op threads per learner (1 keeps N learners from oversubscribing the cores)."""
    env_process: Literal["auto", "on", "off"] = "auto"
    """Act and step each learner's env copy in a child process, overlapped with the updates.
    auto: on where the machine has 2 cores per learner of the run."""
    prefetch: int = 2
    """Sample queries each learner keeps in flight, so compute never waits on the network."""
    eval_inline: bool = False
    """Run evaluations in the learner's own loop instead of its evaluation child process."""
    serial: bool = False
    """deploy/local.sh: run the N learners and the chief in one process, in lock-step, with no transport
    (Algorithm 1 as printed; deterministic; N times slower: experiments/serial.py)."""
    resume: bool = False
    """Start from the run folder's checkpoints (each process its own: the buffer's snapshot, the chief's and
    each learner's checkpoint) instead of afresh; a process without one starts afresh."""
    checkpoint_steps: int = 5000
    """Learners checkpoint at every time step t that is a multiple of this (at a period end, after its guide);
    the chief at every period end."""
    snapshot_every: float = 300.0
    """Seconds between snapshots of the buffer in the run folder (0: only at a clean stop); each compacts the
    insert log."""
    journal: bool = True
    """The replay server's insert log (checkpoints/replay-log), on disk within a second of each insert: a
    restarted server rebuilds D from the last snapshot and the log. --no-journal: the snapshots alone."""
    local_learners: int | None = None
    """deploy/local.sh: start only learners 0..K-1 on this machine; the others join from other machines
    (docs/machines.md ("Running across machines")). All N by default."""
    wandb: str = ""
    """Send the chief's scalars (TensorBoard's keys, environment steps as x), the resolved config and the
    saved policies to this Weights & Biases project (chief/tracking.py; WANDB_MODE=offline for no network).
    Off by default; wandb is imported only when set."""
    wandb_entity: str = ""
    """--wandb: the W&B entity (team or user); W&B's default if empty."""
    wandb_group: str = ""
    """--wandb: the W&B group of the run (e.g. a grid's name), to compare its seeds together."""
    restarts: int = 3
    """deploy/local.sh: a process that dies abnormally is started again from its checkpoint, at most this
    many times per process (with a backoff of 1, 2, 4, ... s)."""


@dataclass
class RunConfig(DeploymentFlags, TransportFlags, MethodFlags, AlgoFlags, RunFlags):
    """Every flag of a run, by concern (the sections above): one flat set of flags every process parses."""

    def validate(self) -> None:
        """Raise ValueError with one clear message for a configuration that cannot run."""
        if self.learners < 1:
            raise ValueError(f"--learners must be at least 1, got {self.learners}")
        for name in ("env_steps", "batch_size", "period", "recent_episodes", "capacity",
                     "policy_delay", "prefetch", "torch_threads", "distance_batches"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.updates_per_step is not None and self.updates_per_step < 0:
            raise ValueError("--updates-per-step must be >= 0")
        if self.t_initial < 0 or self.eval_every < 0 or self.eval_episodes < 1:
            raise ValueError("--t-initial and --eval-every must be >= 0, --eval-episodes >= 1")
        if not (0 < self.beta_min <= self.beta_init <= self.beta_max):
            raise ValueError("need 0 < --beta-min <= --beta-init <= --beta-max")
        if not self.run or self.run == "latest" or any(c in self.run for c in "/*$?# "):
            raise ValueError(f"--run must be a non-empty name other than 'latest' (the link to the newest run), "
                             f"without '/', '*', '$', '?', '#' or spaces: {self.run!r}")
        for preset in PRESETS:  # the presets that are the method, not a default (single: one learner)
            if preset.fixed and preset.matches(self.algo, self.method, self.env):
                for key, value in preset.values.items():
                    if getattr(self, key) != value:
                        raise ValueError(f"{preset.fixed}: --{key.replace('_', '-')} must be {value}, "
                                         f"got {getattr(self, key)}")
        for name in ("train_freq", "target_update", "actor_sync"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if not (0.0 <= self.eps_end <= 1.0 and 0.0 <= self.eps_start <= 1.0) or self.eps_decay < 0:
            raise ValueError("--eps-start and --eps-end must be in [0, 1], --eps-decay >= 0")
        if self.reward_scale is not None and not self.reward_scale > 0:
            raise ValueError(f"--reward-scale must be > 0, got {self.reward_scale}")
        if self.local_learners is not None and not 0 <= self.local_learners <= self.learners:
            raise ValueError(f"--local-learners must be in 0..--learners ({self.learners}), got {self.local_learners}")
        if self.snapshot_every < 0 or self.checkpoint_steps < 1 or self.restarts < 0:
            raise ValueError("--snapshot-every and --restarts must be >= 0, --checkpoint-steps >= 1")
        if not any(ch.isalnum() for ch in self.run):
            raise ValueError(f"--run needs at least one letter or digit: {self.run!r}")

    @property
    def sac_reward_scale(self) -> float:
        """--reward-scale, or D.1's 10 for Humanoid and the SAC paper's 5 for the other MuJoCo tasks."""
        if self.reward_scale is not None:
            return self.reward_scale
        return 10.0 if "humanoid" in self.env.lower() else 5.0

    @property
    def n_updates(self) -> int:
        """Updates per time step: N by default (Algorithm 1, line 17)."""
        return self.learners if self.updates_per_step is None else self.updates_per_step

    @property
    def first_period(self) -> int:
        """The first period k whose end t = kM takes the period step (report, best learner, beta).

        Algorithm 1-3, line 13: while t < T_initial the loop `continue`s before lines 25-29, so no
        best learner is selected and beta is not adapted in the random phase. The first period step
        is at the first t = kM >= T_initial: k = max(1, ceil(T_initial / M)); guide 0 holds until then.
        """
        return max(1, -(-self.t_initial // self.period))

    @property
    def time_steps(self) -> int:
        """T: the time-step budget when all N learners run (environment steps = N * t)."""
        return -(-self.env_steps // self.learners)

    def run_fields(self) -> dict:
        """What makes the run the run: every field but each process's own (PROCESS_FIELDS), as JSON values."""
        run = {k: v for k, v in sorted(dataclasses.asdict(self).items()) if k not in PROCESS_FIELDS}
        return json.loads(json.dumps(run, default=str))

    def digest(self) -> str:
        """A fingerprint of run_fields(): processes of one run, and a checkpoint and the run that loads it,
        must agree on it."""
        import hashlib

        return hashlib.sha256(json.dumps(self.run_fields(), sort_keys=True).encode()).hexdigest()[:16]

    def differences(self, theirs: dict) -> list[str]:
        """The run fields in which this config differs from `theirs` (another process's run_fields()),
        as flags: '--period 500 (the run: 250)'."""
        mine = self.run_fields()
        out = []
        for k in sorted(set(mine) | set(theirs)):
            if mine.get(k) != theirs.get(k):
                flag = "--" + k.replace("_", "-")
                out.append(f"{flag} {_show(mine.get(k, '(unknown)'))} (the run: {_show(theirs.get(k, '(unknown)'))})")
        return out

    def run_path(self) -> Path:
        return Path(self.run_dir) / self.run

    def default_run_name(self) -> str:
        """The run name when --run is not given: what runs and on what, as CleanRL names its runs."""
        return f"{self.env.replace('/', '-')}__{self.algo}-{self.method}__s{self.seed}"

    def to_dict(self) -> dict:
        """Every field but `config` and `resume`: a resolved config.json holds the values, not where they came
        from, and given as --config it starts the run again rather than resuming it unasked."""
        out = dataclasses.asdict(self)
        out.pop("config", None)
        out.pop("resume", None)
        return out

    def write(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")

    @classmethod
    def from_dict(cls, values: dict) -> RunConfig:
        """The config a to_dict (a run's config.json, a policy file's metadata) holds; keys that are no
        field (a file of another version) are left out, missing ones take their defaults."""
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in fields})


def _show(v) -> str:
    return " ".join(map(str, v)) if isinstance(v, list) else str(v)


# Fields that are one process's own business: they may differ between the processes of one run, and
# between a run and its resumption (RunConfig.digest leaves them out): the transport and deployment
# sections, the --config file and a learner's --id.
PROCESS_FIELDS = frozenset({"config", "id", *(f.name for cls in (TransportFlags, DeploymentFlags)
                                               for f in dataclasses.fields(cls))})


@dataclass(frozen=True)
class Preset:
    """Defaults for the runs an (algo, method, env) pattern matches; `env` is an fnmatch pattern."""

    values: dict
    source: str
    algo: str = "*"
    method: str = "*"
    env: str = "*"
    fixed: str = ""
    """Not a default but what the method is: a run may not change these values (the error says why)."""

    def matches(self, algo: str, method: str, env: str) -> bool:
        return (fnmatch.fnmatchcase(algo, self.algo) and fnmatch.fnmatchcase(method, self.method)
                and fnmatch.fnmatchcase(env, self.env))


# Every default that is not RunConfig's own (the paper's IPE-TD3, section 4.1), and its source. Every
# preset that matches a run applies, later rows over earlier ones; a flag given on the command line
# still wins (proto/runtime.py). docs/configuration.md ("Presets") shows this table.
#
# T_initial: IPE-TD3's 250 / 2500 time steps (section 4.1) are, with N = 4, TD3's own 1,000 / 10,000
# random environment steps (Fujimoto et al. 2018, 6.1), which single takes: every TD3 method of a
# comparison starts from the same random environment steps. Other envs take Hopper's value.
_HEAVY = ("HalfCheetah-v*", "Ant-v*")
PRESETS: tuple[Preset, ...] = (
    # Appendix D.1: 256-256 ReLU nets, Adam 3e-4, tau 5e-3, B = 256; IPE-SAC: T_initial = 250, M = 500,
    # d_search = 0.01 (rho = 2, E_r = 10, N = 4 as for TD3).
    Preset({"hidden": (256, 256), "lr": 3e-4, "tau": 5e-3, "batch_size": 256, "t_initial": 250, "period": 500,
            "d_search": 0.01}, "Appendix D.1 (SAC; IPE-SAC's T_initial, M, d_search)", algo="sac"),
    # Appendix E gives no values. These (with RunConfig's DQN-only fields: f, d, the epsilon schedule)
    # make single-learner DQN solve CartPole-v1 (greedy return >= 475) within 8k-22k env steps over six
    # seeds: 64-64 (SB3's DQN net_arch); lr 1e-3 (tuned here); B = 128 (CleanRL; rl-zoo's 64 learnt
    # slower here); T_initial = 1000 and a 10^5 buffer (SB3 rl-zoo).
    Preset({"env": "CartPole-v1", "hidden": (64, 64), "lr": 1e-3, "batch_size": 128, "t_initial": 1000,
            "capacity": 100_000},
           "Appendix E gives none: tuned on CartPole-v1 (SB3 rl-zoo, CleanRL where they fit)", algo="dqn"),
    Preset({"period": 5000}, "section 4.3: M' = 5000 for Re-TD3", method="reload"),
    Preset({"learners": 1}, "section 4.3: TD3 with one learner", method="single",
           fixed="--method single is one learner alone"),
    *(Preset({"t_initial": 2500}, "section 4.1: T_initial = 2500 for HalfCheetah and Ant", algo="td3", env=e)
      for e in _HEAVY),
    Preset({"t_initial": 1000}, "Fujimoto et al. 2018, section 6.1: 1,000 random steps", algo="td3",
           method="single"),
    *(Preset({"t_initial": 10000}, "Fujimoto et al. 2018, section 6.1: 10,000 random steps on HalfCheetah "
             "and Ant", algo="td3", method="single", env=e) for e in _HEAVY),
    Preset({"t_initial": 1000}, "Appendix D.1: SAC's T_initial = 1000", algo="sac", method="single"),
)


def presets_table() -> str:
    """PRESETS as the Markdown table of docs/configuration.md ("Presets") (a test keeps the two the same)."""
    def flag(k: str, v) -> str:
        v = " ".join(map(str, v)) if isinstance(v, tuple) else v
        return f"`--{k.replace('_', '-')} {v}`"

    rows = ["| --algo | --method | --env | defaults | source |", "|---|---|---|---|---|"]
    rows += [f"| {p.algo} | {p.method} | {p.env} | {' '.join(flag(k, v) for k, v in p.values.items())} | {p.source} |"
             for p in PRESETS]
    return "\n".join(rows)


def preset_values(algo: str, method: str, env: str | None) -> dict:
    """The defaults of a run of `algo` and `method` on `env` (None: the algorithm's default env)."""
    out: dict = {}
    for p in PRESETS:
        if p.matches(algo, method, "*") and p.env == "*" and "env" in p.values:
            out["env"] = p.values["env"]
    env = env or out.get("env") or RunConfig.env
    for p in PRESETS:
        if p.matches(algo, method, env):
            out.update(p.values)
    return out


@dataclass
class LearnerConfig(RunConfig):
    id: int = field(default=0)
    """This learner's index i in 0..N-1."""

    def validate(self) -> None:
        super().validate()
        if not 0 <= self.id < self.learners:
            raise ValueError(f"--id must be in 0..{self.learners - 1} for --learners {self.learners}, got {self.id}")


@dataclass
class WatchConfig:
    target: Annotated[tyro.conf.Positional[str | None], tyro.conf.arg(metavar="[RUN]")] = None
    """The run to watch: its folder, or its name under --run-dir (whose config.json says its endpoint), or
    the name of a run elsewhere (with --endpoint). Default: <run-dir>/latest, the newest run started here."""
    run: str | None = None
    """The run's name (the form for a run on another machine: --run NAME --endpoint tcp/HOST:PORT)."""
    run_dir: str = "runs"
    """Where run names are looked up."""
    endpoint: str | None = None
    """The run's Zenoh endpoint (default: the run folder's, else tcp/127.0.0.1:7447)."""
    connect: list[str] | None = None
    """Override: endpoints to connect to."""
    listen: list[str] | None = None
    """Override: endpoints to listen on (none by default)."""
    zenoh_config: str | None = None
    """A Zenoh JSON5 config file, or a folder with a watch.json5 (as for a run)."""
    once: bool = False
    """Print one table as soon as the chief's status arrives, then exit (for scripts)."""
    timeout: float = 30.0
    """With --once: seconds to wait for the first status before exiting with code 3."""

    def locate(self) -> Path | None:
        """Fill `run` and `endpoint` from the run's folder; the folder (None: a run known by name only).
        ValueError says what was looked for."""
        folder: Path | None = None
        if self.target is not None:
            for cand in (Path(self.target), Path(self.run_dir) / self.target):
                if (cand / "config.json").is_file():
                    folder = cand
                    break
            else:
                if "/" in self.target or self.target in (".", ".."):
                    raise ValueError(f"no run folder at {self.target} (no config.json there)")
                self.run = self.target  # a run by name: on another machine, or started without a folder here
        elif self.run is None:
            latest = Path(self.run_dir) / "latest"
            if not (latest / "config.json").is_file():
                raise ValueError(f"no run to watch: {latest} does not exist; name a run folder or a run, "
                                 f"or start one with deploy/local.sh")
            folder = latest
        elif (Path(self.run_dir) / self.run / "config.json").is_file():
            folder = Path(self.run_dir) / self.run
        if folder is not None:
            try:
                saved = json.loads((folder / "config.json").read_text())
                run, endpoint = str(saved["run"]), str(saved["endpoint"])
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{folder / 'config.json'} is not a run's configuration ({exc})") from None
            self.run = self.run or run
            self.endpoint = self.endpoint or endpoint
        self.endpoint = self.endpoint or DEFAULT_ENDPOINT
        return folder
