"""Functions that run where the fan-out sends them (a Dask worker process, or in-process).

Each takes plain, picklable inputs (a checkpoint directory, a Setting, a config) and returns
plain results, so Prefect tasks stay one-liners and tests call these directly. A worker keeps
the deployed policy it loaded, keyed by checkpoint directory, across tasks.
"""
from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from envs.factory import make_env
from envs.observation import LAYOUT
from envs.seeds import namespace_of
from envs.settings import Setting
from envs.subtasks import LABELLED_FAMILIES, state_labels
from sentinel.boundary import SettingResult
from sentinel.checkpoint import load_deployed
from sentinel.config import CollectConfig, RolloutConfig
from sentinel.controller import SentinelController
from sentinel.policy import SentinelPolicy
from sentinel.rollout import EnvBatch, Rollout, StartState, evaluate, run_episodes, sampler_seed

_POLICIES: dict[str, SentinelPolicy] = {}


def _threads() -> None:
    # one simulation + one small model per process: extra BLAS threads only contend
    torch.set_num_threads(int(os.environ.get("SECL_TORCH_THREADS", "1")))


def deployed_policy(checkpoint: str | Path) -> SentinelPolicy:
    key = str(Path(checkpoint).resolve())
    if key not in _POLICIES:
        _threads()
        _POLICIES[key] = load_deployed(key)
    return _POLICIES[key]


# Envs are kept per worker process and setting, across tasks: building K envs costs 1.7-2.2 s
# (and closing them 1.3 s), as much as the episodes of a small task; 152 kept envs (19 settings
# x 8) hold about 1 GB. A reused env's scene is rebuilt at its first reset in the task (0.05 s; see
# `sentinel.rollout`), so what a task measures never depends on what ran before it in the process.
_POOLS: OrderedDict[str, list] = OrderedDict()
MAX_POOLS = int(os.environ.get("SECL_ENV_POOLS", "32"))
_POOL_LOCK = threading.Lock()


def use_gpu(rollout: RolloutConfig) -> bool:
    if rollout.backend == "gpu" and not torch.cuda.is_available():
        raise ValueError("rollout.backend: 'gpu' needs CUDA, but torch.cuda.is_available() is False on "
                         f"{os.uname().nodename}")
    return rollout.backend == "gpu" or (rollout.backend == "auto" and torch.cuda.is_available())


@contextmanager
def env_batch(setting: Setting, rollout: RolloutConfig, episodes: int):
    """The envs a task runs `episodes` of `setting` in: on GPU one physx_cuda env of `episodes`
    sub-envs, on CPU K = rollout.envs_per_worker envs; taken from this worker's pool and put
    back after use (a task running beside it in another thread builds its own)."""
    gpu = use_gpu(rollout)
    k = episodes if gpu else min(rollout.envs_per_worker, episodes)
    key = f"{'gpu' if gpu else 'cpu'}:{k if gpu else ''}:{setting.model_dump_json()}"
    with _POOL_LOCK:
        pool = _POOLS.pop(key, [])
    if gpu and not pool:
        pool = [make_env(setting, backend="gpu", num_envs=k)]
    used = len(pool)
    while not gpu and len(pool) < k:
        pool.append(make_env(setting, backend="cpu"))
    yield EnvBatch(pool if gpu else pool[:k], rollout.fresh_scene,
                   rebuild_first=() if gpu else [j < used for j in range(k)])
    with _POOL_LOCK:
        spare = _POOLS.pop(key, [])
        _POOLS[key] = pool
        while len(_POOLS) > MAX_POOLS:
            spare += _POOLS.popitem(last=False)[1]
    for env in spare:
        env.close()


def controller(policy: SentinelPolicy, setting: Setting, rollout: RolloutConfig,
               temperature: float = 1.0, kind: type[SentinelController] = SentinelController,
               **extra) -> SentinelController:
    """The deployed inference of `rollout` for `setting`; `kind` (a SentinelController subclass, with its
    own `extra` arguments) changes one part of it (e.g. bench.reasoner's state-subtask memory)."""
    return kind(policy, policy.cfg, setting.instruction, temperature=temperature,
                precision=rollout.precision, thought_reuse=rollout.thought_reuse,
                stale_errors=rollout.stale_errors, flow_steps=rollout.flow_steps,
                solver=rollout.solver, engine=rollout.engine, batch_rows=rollout.envs_per_worker, **extra)


def measure_setting(checkpoint: str | Path, setting: Setting, episodes: int | None = None,
                    seed_offset: int = 0, rollout: RolloutConfig | None = None, rule=None,
                    temperature: float = 1.0) -> SettingResult:
    """SR of the deployed policy in one setting, over seeded episodes (stopped early by a
    sequential `rule` once it decides), sampling at `temperature` (the pipeline measures at 1)."""
    rollout = rollout or RolloutConfig()
    policy = deployed_policy(checkpoint)
    n = episodes or setting.episodes
    with env_batch(setting, rollout, n) as envs:
        return evaluate(envs, controller(policy, setting, rollout, temperature), setting, n, seed_offset, rule=rule)


@dataclass
class CollectStats:
    setting: str
    strategy: str
    starts: int
    attempts: int
    successes: int
    kept: int
    varying_start_fraction: float | None  # starts whose outcome changed across attempts
    always_success_starts: int
    never_success_starts: int
    seconds: float
    rollouts: list[Rollout] = field(default_factory=list, repr=False)  # the kept rollouts
    kept_failures: int = 0  # 'advantage': failures among the kept rollouts
    # (env seed, its seed namespace, success) of every attempt
    episodes: list[tuple[int, str, bool]] = field(default_factory=list, repr=False)

    @property
    def relabelled(self) -> int:
        """`collect.hindsight`: kept failures relabelled as successes for the goal they reached."""
        return sum(r.relabelled for r in self.rollouts)

    @property
    def reasoner_failures(self) -> int:
        """`collect.reasoner_failures`: failed attempts kept for the reasoner alone (labelled from their states,
        their actions not imitated)."""
        return sum(not r.success and r.advantage is None and not r.self_labelled for r in self.rollouts)

    @property
    def branched(self) -> int:
        """`collect.reverse_starts` / `branch_failures`: kept successes that started from a point of
        another episode (its recorded state, or its replay)."""
        return sum(r.start_step > 0 for r in self.rollouts)


def collect_rollout(cfg: CollectConfig, rollout: RolloutConfig) -> RolloutConfig:
    """The rollout settings collection runs with: the deployed model's, with `collect.flow_steps` if set."""
    return rollout if cfg.flow_steps is None else rollout.model_copy(update={"flow_steps": cfg.flow_steps})


def collect_setting(checkpoint: str | Path, setting: Setting, cfg: CollectConfig,
                    rollout: RolloutConfig | None = None, seed_offset: int = 0) -> CollectStats:
    """Successful rollouts of the deployed policy in a boundary setting, on env seeds from
    `setting.seed + seed_offset` (a collection block, `envs.seeds.collection_offset`); returned,
    not written: the worker may be on another machine."""
    t0 = time.perf_counter()
    if cfg.strategy == "expert":
        return collect_expert(setting, cfg, t0, seed_offset)
    rollout = collect_rollout(cfg, rollout or RolloutConfig())
    policy = deployed_policy(checkpoint)
    ctl = controller(policy, setting, rollout, cfg.temperature)
    base = setting.seed + seed_offset
    if cfg.strategy == "successes":
        seeds = [base + i for i in range(cfg.starts * cfg.attempts)]
        with env_batch(setting, rollout, len(seeds)) as envs:
            rolls = run_episodes(envs, ctl, setting, seeds, record=True, states=bool(cfg.hindsight))
            relabelled = hindsight(envs, setting, rolls, cfg)
        branched = forked = []
        kept = [r for r in rolls if r.success]
        per_start = [[r.success] for r in rolls]
    else:
        seeds = [base + i for i in range(cfg.starts) for _ in range(cfg.attempts)]
        atts = [a for _ in range(cfg.starts) for a in range(cfg.attempts)]
        long_task = setting.family in cfg.branch_families
        reverse = cfg.reverse_starts > 0 and long_task
        with env_batch(setting, rollout, len(seeds)) as envs:
            rolls = run_episodes(envs, ctl, setting, seeds, atts, record=True, states=bool(cfg.hindsight) or reverse)
            branched = reverse_rollouts(envs, ctl, setting, rolls, cfg) if reverse else []
            forked = failure_branches(envs, ctl, setting, rolls, atts, cfg) if cfg.branch_failures and long_task else []
            relabelled = hindsight(envs, setting, rolls, cfg)
        groups = [rolls[i:i + cfg.attempts] for i in range(0, len(rolls), cfg.attempts)]
        per_start = [[r.success for r in g] for g in groups]
        varying_groups = [g for g in groups if 0 < sum(r.success for r in g) < len(g)]
        if cfg.strategy == "advantage":
            kept = advantage_rollouts(varying_groups, cfg.budget)
        else:
            kept = [r for g in varying_groups for r in g if r.success]
    if cfg.strategy != "advantage":
        kept = kept[: cfg.budget]
    kept = [dataclasses.replace(r, states=None) for r in kept + kept_branches(branched, cfg)] + relabelled
    kept += [r for r in forked if r.success]
    if cfg.state_labels and setting.family in LABELLED_FAMILIES:
        failed = [dataclasses.replace(r, states=None) for r in rolls if not r.success][: cfg.reasoner_failures]
        kept = [state_labelled(r, setting.family, policy.cfg.execute) for r in kept] + \
            [state_labelled(r, setting.family, policy.cfg.execute, imitate=False) for r in failed]
    varying = [0 < sum(s) < len(s) for s in per_start] if cfg.strategy != "successes" else None
    return CollectStats(
        setting=setting.name, strategy=cfg.strategy, starts=len(per_start),
        attempts=cfg.attempts if cfg.strategy in ("multi_attempt", "advantage") else 1,
        successes=sum(r.success for r in rolls), kept=len(kept),
        varying_start_fraction=(sum(varying) / len(varying)) if varying else None,
        always_success_starts=sum(all(s) for s in per_start),
        never_success_starts=sum(not any(s) for s in per_start),
        seconds=time.perf_counter() - t0, rollouts=kept,
        kept_failures=sum(not r.success and r.advantage is not None for r in kept),
        episodes=[(r.env_seed, namespace_of(r.env_seed - setting.seed), r.success) for r in rolls + branched + forked],
    )  # the recorded simulator states stay in the worker


def state_labelled(r: Rollout, family: str, execute: int, imitate: bool = True) -> Rollout:
    """`r` with its statuses and thoughts labelled from its states (`envs.subtasks.state_labels`, at the
    policy's decision steps every `execute` steps), so its rows train the monitor and the thoughts; with
    `imitate=False` (a failure kept for the reasoner alone) none of its actions is imitated."""
    status, thoughts = state_labels(family, r.obs, r.steps, execute)
    mask = r.action_mask if imitate else np.zeros(r.steps, np.float32)
    return dataclasses.replace(r, status=status, label_thoughts=tuple(thoughts), action_mask=mask)


REVERSE_FRACTIONS = (0.75, 0.5, 0.25)
"""Where along a successful episode a reverse-curriculum start lies (share of its steps), nearest
the goal first."""


def reverse_starts(rolls: list[Rollout], n: int) -> list[tuple[Rollout, int]]:
    """Up to `n` (episode, step) start points along the successful episodes of `rolls` (with
    recorded states): every fraction of `REVERSE_FRACTIONS` of the first success, then of the
    next one, so the starts spread over episodes and over the remaining horizon."""
    out = []
    for r in (r for r in rolls if r.success and r.states is not None):
        for f in REVERSE_FRACTIONS:
            if len(out) < n and (t := int(f * r.steps)) >= 1:
                out.append((r, t))
    return out


def reverse_rollouts(envs: EnvBatch, ctl, setting: Setting, rolls: list[Rollout], cfg: CollectConfig) -> list[Rollout]:
    """The reverse curriculum (`collect.reverse_starts`): from states along the policy's own
    successful episodes of this task, `cfg.attempts` new attempts each (own sampler seeds), each
    given the steps its source had left; every attempt, with `start_step` set (on `cpu_batch`)."""
    starts = reverse_starts(rolls, cfg.reverse_starts)
    if not starts:
        return []
    each = [(r, t) for r, t in starts for _ in range(cfg.attempts)]  # start-major, `attempts` per start
    grasped = LAYOUT["is_grasped"].start
    atts = [cfg.attempts * (1 + i) + a for i in range(len(starts)) for a in range(cfg.attempts)]
    with cpu_batch(envs, setting) as cpu:
        out = run_episodes(cpu, ctl, setting, [r.env_seed for r, _ in each], atts, record=True,
                           start_states=[StartState(r.states[t], bool(r.obs[t, grasped] > 0.5)) for r, t in each],
                           limits=[setting.max_episode_steps - t for _, t in each])
    return [dataclasses.replace(r, start_step=t) for r, (_, t) in zip(out, each)]


BRANCH_FRACTION = 0.2
"""Where a failure branch leaves its source episode: this share of the setting's step limit. Chosen
on W_base's stack_nominal failures on dev seeds, continued from 20, 30 and 50 steps: the longer a
failure has run, the fewer of its branches recover (its memory is stuck by then; `failure_branches`)."""
BRANCH_BLOCK = 257
"""Failure branches sample as attempts `attempts * (BRANCH_BLOCK + i) + k` of their env seed: after
the first attempts and the reverse curriculum's (at most 256 starts), so no two runs share noise."""


def failure_branches(envs: EnvBatch, ctl, setting: Setting, rolls: list[Rollout], attempts: list[int],
                     cfg: CollectConfig) -> list[Rollout]:
    """Branches from the policy's own failures (`collect.branch_failures`): the first failed
    attempts of `rolls` (made as `attempts`) that ran past the branch step t are each run again
    `cfg.attempts` times, replayed to t (the same simulator and controller state, memory and status
    included: the context the failure was in) and from t on sampled with fresh noise. Every branch,
    cut to its steps from t (`start_step` t)."""
    execute = ctl.cfg.execute
    t = int(BRANCH_FRACTION * setting.max_episode_steps) // execute * execute  # on a policy call
    sources = [(r, a) for r, a in zip(rolls, attempts) if not r.success and r.steps > t][: cfg.branch_failures]
    if not sources or t < execute:
        return []
    each = [(r, a) for r, a in sources for _ in range(cfg.attempts)]
    new = [cfg.attempts * (BRANCH_BLOCK + i) + k for i in range(len(sources)) for k in range(cfg.attempts)]
    out = run_episodes(envs, ctl, setting, [r.env_seed for r, _ in each], [a for _, a in each], record=True,
                       reseed=[(t, n) for n in new])
    return [branch_suffix(r, t, sampler_seed(r.env_seed, n)) for r, n in zip(out, new)]


def branch_suffix(r: Rollout, t: int, seed: int) -> Rollout:
    """The part of a branched episode from its branch step t on (what its own noise decided)."""
    return dataclasses.replace(r, sampler_seed=seed, steps=r.steps - t, obs=r.obs[t:], actions=r.actions[t:],
                               status=r.status[t:], step_memory=r.step_memory[t:], states=None, start_step=t)


def kept_branches(branched: list[Rollout], cfg: CollectConfig) -> list[Rollout]:
    """The reverse-curriculum successes kept: those of start points whose outcome varies across
    their attempts (as `multi_attempt` keeps them)."""
    groups = [branched[i:i + cfg.attempts] for i in range(0, len(branched), cfg.attempts)]
    return [r for g in groups if 0 < sum(x.success for x in g) < len(g) for r in g if r.success]


class SimTask:
    """`sentinel.hindsight.Task` on a CPU env of the setting (`envs.goals`): its goal support and
    its own success function at a recorded state. It leaves the env in the last state it checked."""

    def __init__(self, env, family: str):
        from envs import goals

        self.env, self.family, self._goals = env, family, goals

    def inside(self, goal: np.ndarray) -> bool:
        return self._goals.inside_support(self.env, self.family, goal)

    def success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        return self._goals.success_at(self.env, self.family, state, goal)


@contextmanager
def cpu_batch(envs: EnvBatch, setting: Setting):
    """`envs` when they are CPU envs, else (a GPU batch) one CPU env of the setting for the task,
    closed after: what restoring a recorded simulator state needs."""
    if not envs.vector:
        yield envs
        return
    env = make_env(setting, backend="cpu")
    try:
        yield EnvBatch([env])
    finally:
        env.close()


def hindsight(envs: EnvBatch, setting: Setting, rolls: list[Rollout], cfg: CollectConfig) -> list[Rollout]:
    """The relabelled failures of a collection task (`cfg.hindsight` of them at most), checked by
    the task on a CPU env of the batch (`cpu_batch`); run after the task's episodes, inside
    `env_batch`, since the check moves the env's state."""
    if not cfg.hindsight or setting.family == "stack_cube":
        return []
    with cpu_batch(envs, setting) as cpu:
        return hindsight_rollouts(rolls, setting.family, cfg, SimTask(cpu.envs[0], setting.family))


def hindsight_rollouts(rolls: list[Rollout], family: str, cfg: CollectConfig, task=None) -> list[Rollout]:
    """At most `cfg.hindsight` failures of `rolls` (start-major, `cfg.attempts` per start)
    relabelled as successes for the goal they reached, confirmed by `task` (`sentinel.hindsight`),
    taken attempt by attempt across the starts, so they spread over as many starts as possible;
    `cfg.hindsight_placebo`: the same ones labelled with goals they did not reach."""
    from sentinel import hindsight as her

    per = cfg.attempts if cfg.strategy != "successes" else 1
    order = sorted(range(len(rolls)), key=lambda i: (i % per, i))
    out: list[Rollout] = []
    for i in order:
        if len(out) >= cfg.hindsight:
            break
        if not rolls[i].success and (r := her.relabel(rolls[i], family, task, support=cfg.hindsight_support)):
            out.append(r)
    return her.placebo(out, [r for r in rolls if not r.success], task) if cfg.hindsight_placebo else out


def advantage_rollouts(groups: list[list[Rollout]], budget: int) -> list[Rollout]:
    """Every attempt of the given starts (each a list of attempts whose outcome varies), with
    advantage = success - the start's success rate, until `budget` successes are kept (a start is
    kept whole, so each start's advantages sum to 0)."""
    out: list[Rollout] = []
    successes = 0
    for g in groups:
        if successes >= budget:
            break
        rate = sum(r.success for r in g) / len(g)
        out += [dataclasses.replace(r, advantage=float(r.success) - rate) for r in g]
        successes += sum(r.success for r in g)
    return out


def collect_expert(setting: Setting, cfg: CollectConfig, t0: float | None = None,
                   seed_offset: int = 0) -> CollectStats:
    """The positive control: `cfg.starts` EC-Gen attempts in `setting` (on env seeds from
    `setting.seed + seed_offset`, the round's collection block), kept when the task succeeded, as
    rollouts whose memory per step is EC-Gen's label
    (what W_base was pretrained on) and whose actions are the expert's, the injected erroneous
    segment masked out as in pretraining (the recovery after it is imitated)."""
    import tempfile

    from envs.ecgen import ECGenConfig
    from envs.ecgen_data import generate_shard, load_ecgen
    from sentinel.data import step_labels

    t0 = time.perf_counter() if t0 is None else t0
    ecgen = ECGenConfig()
    episodes = []
    with tempfile.TemporaryDirectory() as tmp:
        for shard in range(-(-cfg.starts // ecgen.episodes_per_shard)):
            n = min(ecgen.episodes_per_shard, cfg.starts - shard * ecgen.episodes_per_shard)
            generate_shard(setting, shard, n, ecgen, tmp, first_seed=setting.seed + seed_offset)
        episodes = load_ecgen(tmp)
    kept, succeeded = [], {int(ep.seed) for ep in episodes if ep.seed is not None}
    for ep in episodes[: cfg.budget]:
        status, _, _, after, _ = step_labels(ep)
        T = len(ep.actions)
        kept.append(Rollout(setting.name, ep.instruction, int(ep.seed or 0), 0, True, T, ep.obs, ep.actions,
                            status.astype(np.int8), tuple(after), action_mask=ep.action_mask))
    return CollectStats(setting=setting.name, strategy="expert", starts=cfg.starts, attempts=1,
                        successes=len(episodes), kept=len(kept), varying_start_fraction=None,
                        always_success_starts=len(episodes), never_success_starts=cfg.starts - len(episodes),
                        seconds=time.perf_counter() - t0, rollouts=kept,
                        episodes=[(setting.seed + seed_offset + i, namespace_of(seed_offset + i),
                                   setting.seed + seed_offset + i in succeeded) for i in range(cfg.starts)])


def save_rollouts(rolls: list[Rollout], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    obs = np.concatenate([r.obs for r in rolls]) if rolls else np.zeros((0, 32), np.float32)
    act = np.concatenate([r.actions for r in rolls]) if rolls else np.zeros((0, 4), np.float32)
    labelled = {"label_thoughts": np.array([json.dumps(r.label_thoughts) for r in rolls])} \
        if any(r.label_thoughts is not None for r in rolls) else {}  # absent: a dataset's digest as before
    np.savez_compressed(
        path, obs=obs, actions=act, steps=np.array([r.steps for r in rolls], np.int64),
        env_seed=np.array([r.env_seed for r in rolls], np.int64),
        sampler_seed=np.array([r.sampler_seed for r in rolls], np.int64),
        setting=np.array([r.setting for r in rolls]), instruction=np.array([r.instruction for r in rolls]),
        status=np.concatenate([r.status for r in rolls]) if rolls else np.zeros(0, np.int8),
        step_memory=np.array([json.dumps(r.step_memory) for r in rolls]),
        thoughts=np.array([json.dumps(r.thoughts) for r in rolls]),
        action_mask=np.concatenate([np.ones(r.steps, np.float32) if r.action_mask is None else
                                    np.asarray(r.action_mask, np.float32) for r in rolls]) if rolls
        else np.zeros(0, np.float32),
        success=np.array([r.success for r in rolls], bool),
        advantage=np.array([np.nan if r.advantage is None else r.advantage for r in rolls], np.float64),
        relabelled=np.array([r.relabelled for r in rolls], bool),
        start_step=np.array([r.start_step for r in rolls], np.int64),
        **labelled,
    )
    return path


def load_rollouts(path: str | Path) -> list[Rollout]:
    with np.load(path) as f:  # each array read once: an NpzFile decompresses an array again at every lookup
        z = {k: f[k] for k in f.files}
    out, o, a = [], 0, 0
    for i, T in enumerate(z["steps"]):
        T = int(T)
        adv = float(z["advantage"][i]) if "advantage" in z else float("nan")
        out.append(Rollout(str(z["setting"][i]), str(z["instruction"][i]), int(z["env_seed"][i]),
                           int(z["sampler_seed"][i]), bool(z["success"][i]) if "success" in z else True, T,
                           z["obs"][o:o + T + 1], z["actions"][a:a + T],
                           z["status"][a:a + T], tuple(json.loads(str(z["step_memory"][i]))),
                           tuple(json.loads(str(z["thoughts"][i]))),
                           z["action_mask"][a:a + T] if "action_mask" in z else None,
                           None if np.isnan(adv) else adv,
                           bool(z["relabelled"][i]) if "relabelled" in z else False,
                           start_step=int(z["start_step"][i]) if "start_step" in z else 0,
                           label_thoughts=_saved_label_thoughts(z, i)))
        o, a = o + T + 1, a + T
    return out


def _saved_label_thoughts(z: dict, i: int) -> tuple[str | None, ...] | None:
    """Rollout i's `label_thoughts` from a saved dataset's arrays (None: the policy's own labels)."""
    got = json.loads(str(z["label_thoughts"][i])) if "label_thoughts" in z else None
    return None if got is None else tuple(got)


def resolve_checkpoint(checkpoint: str | Path, digest: str, artifact_uri: str | None = None) -> Path:
    """The checkpoint on this machine: the given path if it holds exactly that checkpoint (same
    host or a shared disk; checked by content digest), else downloaded once from MLflow
    (`artifact_uri`: a model URI or an artifact URI) into a per-digest cache."""
    from sentinel.checkpoint import checkpoint_digest

    p = Path(checkpoint)
    if (p / "policy.json").exists() and (artifact_uri is None or checkpoint_digest(p) == digest):
        return p
    if artifact_uri is None:
        raise FileNotFoundError(f"checkpoint '{checkpoint}' is not on this machine ({os.uname().nodename}, "
                                f"cwd {os.getcwd()}) and no MLflow URI was given to fetch it from")
    from sentinel.tracking import cache_dir, fetch_checkpoint  # MLflow only where a fetch is needed

    return fetch_checkpoint(artifact_uri, cache_dir() / "checkpoints" / digest)
