"""Policy rollouts in a setting: the measure, collect and evaluate stages all run through here.

Episodes run K at a time: K separate CPU envs in this process (ManiSkill has no CPU
vectorisation), or one GPU-simulated env of K sub-envs. At every env step the states of the
running episodes are stacked into one controller call, so monitor, thoughts and action chunks
are batched; an episode that ends leaves the batch. Episode i of a setting resets with env seed
`setting.seed + offset + i` and its own sampler seed derived from it, and the controller keeps
each row's state apart, so the same model in the same setting sees the same starts and the same
flow noise whatever K is (`tests/test_rollout_sim.py` checks K = 1 against K = 8): evaluations
are reproducible and comparable across rounds.

CPU PhysX keeps solver state that a reset does not clear (contact and constraint bookkeeping inside
the engine; moving every body apart and stepping once before the reset does not clear it either):
on a reused PushCube scene the same seed's episode drifts by about 1e-4 at the first gripper-cube
contact and sometimes ends differently. So a task starts from a freshly built scene: a pooled
CPU env is rebuilt (ManiSkill's reconfigure, about 0.05 s) at its first reset in a task
(`EnvBatch(rebuild_first=...)`), and an episode depends only on its seed, the model, K and the
earlier episodes of the same task on the same env, never on what another task or stage ran
before it in that process (`tests/test_rollout_sim.py`). `fresh_scene=True` rebuilds at every
reset and makes each episode independent of the task too.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from envs.seeds import namespace_of
from sentinel.boundary import Episode, SettingResult
from sentinel.controller import SentinelController


@dataclass
class Rollout:
    setting: str
    instruction: str
    env_seed: int
    sampler_seed: int
    success: bool
    steps: int
    obs: np.ndarray = field(repr=False)      # (steps + 1, 32)
    actions: np.ndarray = field(repr=False)  # (steps, 4)
    status: np.ndarray = field(default=None, repr=False)  # (steps,) int8: status the action was conditioned on
    step_memory: tuple[str, ...] = field(default=(), repr=False)  # thought memory in effect per step
    thoughts: tuple[str, ...] = field(default=(), repr=False)  # readable thought log ("step k [status] text")
    action_mask: np.ndarray | None = field(default=None, repr=False)  # (steps,) 0: not imitated (None: all 1)
    advantage: float | None = None  # 'advantage' collection: success minus its start's success rate
    relabelled: bool = False  # a failure relabelled with the goal it reached (`sentinel.hindsight`)
    states: np.ndarray | None = field(default=None, repr=False)  # (steps + 1, D) env.get_state() (`states=True`)
    start_step: int = 0  # > 0: started from this step of another episode's recorded state (`collect.reverse_starts`)
    label_thoughts: tuple[str | None, ...] | None = field(default=None, repr=False)
    """`collect.state_labels`: the thought of each step from the state (`envs.subtasks.state_labels`, None: no
    thought), with `status` then the matching labels; None: `status` and `step_memory` are the policy's own."""

    @property
    def self_labelled(self) -> bool:
        """Statuses and memories are the policy's own, not labels (they train no reasoner loss)."""
        return self.label_thoughts is None


@dataclass(frozen=True)
class StartState:
    """A recorded point of an episode to start another from: the simulator state (`get_state`) and
    whether the gripper held the primary object there (a reset runs no physics step, so the
    contact query cannot tell)."""

    state: np.ndarray
    is_grasped: bool


def sampler_seed(env_seed: int, attempt: int = 0) -> int:
    return (env_seed * 1_000_003 + attempt * 7919) % (2**31 - 1)


class EnvBatch:
    """K episodes side by side: a list of single CPU envs, or one env with num_envs = K (GPU)."""

    def __init__(self, envs, fresh_scene: bool = False, rebuild_first: Sequence[bool] = ()):
        """`rebuild_first[j]`: rebuild CPU env j's scene at its first reset here (a pooled env that ran
        episodes before this batch; see the module docstring)."""
        self.envs = list(envs) if isinstance(envs, (list, tuple)) else [envs]
        self.vector = len(self.envs) == 1 and getattr(self.envs[0].unwrapped, "num_envs", 1) > 1
        self.size = self.envs[0].unwrapped.num_envs if self.vector else len(self.envs)
        self.fresh_scene = fresh_scene
        self._rebuild = [bool(r) for r in rebuild_first] + [False] * (len(self.envs) - len(rebuild_first))

    def reset(self, seeds: Sequence[int], states: Sequence[StartState | None] | None = None) -> torch.Tensor:
        """Reset episode j with env seed `seeds[j]`; with `states[j]`, the episode starts from that
        recorded state instead of the task's initial one (ManiSkill's `reset_to_env_states`; the
        seed still seeds the wrappers' noise)."""
        def opts(rebuild: bool, start: StartState | None) -> dict | None:
            o = {"reconfigure": True} if rebuild or self.fresh_scene else {}
            if start is not None:
                state = torch.as_tensor(np.asarray(start.state, np.float32)).reshape(1, -1)
                o |= {"reset_to_env_states": {"env_states": state}, "is_grasped": [bool(start.is_grasped)]}
            return o or None

        states = list(states) if states is not None else [None] * len(seeds)
        if self.vector:
            if any(x is not None for x in states):
                raise NotImplementedError("EnvBatch.reset: starting from recorded states runs on CPU envs only")
            obs, _ = self.envs[0].reset(seed=list(seeds) + [seeds[0]] * (self.size - len(seeds)),
                                        options=opts(False, None))
            return torch.as_tensor(obs)[: len(seeds)].cpu()
        out = []
        for j, s in enumerate(seeds):
            rebuild, self._rebuild[j] = self._rebuild[j], False
            out.append(torch.as_tensor(self.envs[j].reset(seed=int(s), options=opts(rebuild, states[j]))[0]).cpu())
        return torch.cat(out)

    def states(self, rows: torch.Tensor) -> np.ndarray:
        """(len(rows), D) simulator states (ManiSkill `get_state`) of the episodes `rows`."""
        if self.vector:
            return self.envs[0].unwrapped.get_state()[rows].cpu().numpy()
        return np.concatenate([self.envs[int(r)].unwrapped.get_state().cpu().numpy() for r in rows])

    def step(self, actions: torch.Tensor, rows: torch.Tensor):
        """Step the episodes `rows` with `actions` (len(rows), 4) -> obs, success, done of those rows."""
        if self.vector:
            full = torch.zeros(self.size, actions.shape[1])
            full[rows] = actions
            obs, _, term, trunc, info = self.envs[0].step(full.to(self.envs[0].unwrapped.device))
            pick = lambda x: torch.as_tensor(x).reshape(self.size, -1)[rows].cpu()  # noqa: E731
            success = pick(info["success"]).reshape(-1)
            return pick(obs), success, success | pick(term).reshape(-1) | pick(trunc).reshape(-1)
        out = [self.envs[int(r)].step(actions[i:i + 1]) for i, r in enumerate(rows)]
        obs = torch.cat([torch.as_tensor(o[0]).cpu() for o in out])
        success = torch.cat([torch.as_tensor(o[4]["success"]).reshape(-1).cpu() for o in out])
        done = success | torch.cat([torch.as_tensor(o[2]).reshape(-1).cpu() | torch.as_tensor(o[3]).reshape(-1).cpu()
                                    for o in out])
        return obs, success, done


def run_episodes(
    envs,
    controller: SentinelController,
    setting,
    env_seeds: list[int],
    attempts: list[int] | None = None,
    record: bool = False,
    fresh_scene: bool = False,
    states: bool = False,
    start_states: list[StartState | None] | None = None,
    limits: list[int] | None = None,
    reseed: list[tuple[int, int] | None] | None = None,
) -> list[Rollout]:
    """One episode per env seed, K = len(envs) (or the GPU env's num_envs) at a time, in seed order;
    `record`: keep observations and actions; `states`: also every step's simulator state (ManiSkill's
    `get_state`), for checking a relabelled goal with the task's own success function.
    `start_states[i]`: episode i starts from that recorded state (CPU envs), `limits[i]`: it runs
    at most that many steps (default: the setting's step limit). `reseed[i] = (t, attempt)`: from
    its step t on, episode i draws its sampler noise as `attempt` would (a branch of the episode
    its first attempt runs: the same states, memory and status up to t)."""
    attempts = attempts if attempts is not None else [0] * len(env_seeds)
    reseed = reseed if reseed is not None else [None] * len(env_seeds)
    start_states = start_states if start_states is not None else [None] * len(env_seeds)
    limits = limits if limits is not None else [setting.max_episode_steps] * len(env_seeds)
    batch = envs if isinstance(envs, EnvBatch) else EnvBatch(envs, fresh_scene)
    out: list[Rollout] = []
    for start in range(0, len(env_seeds), batch.size):
        group = slice(start, start + batch.size)
        out += _run_group(batch, controller, setting, env_seeds[group], attempts[group], record, states,
                          start_states[group], limits[group], reseed[group])
    return out


def _run_group(batch: EnvBatch, controller, setting, seeds, attempts, record, states, start_states,
               limits, reseed) -> list[Rollout]:
    n = len(seeds)
    obs = batch.reset(seeds, start_states)
    limit = torch.as_tensor(limits)
    state_hist: list[list[np.ndarray]] = [[x] for x in batch.states(torch.arange(n))] if states else [[]] * n
    controller.reset([sampler_seed(s, a) for s, a in zip(seeds, attempts)])
    active = torch.arange(n)
    success = torch.zeros(n, dtype=torch.bool)
    steps = torch.zeros(n, dtype=torch.long)
    obs_hist: list[list[np.ndarray]] = [[obs[i].numpy()] for i in range(n)]
    act_hist: list[list[np.ndarray]] = [[] for _ in range(n)]
    status_hist: list[list[int]] = [[] for _ in range(n)]
    mem_hist: list[list[str]] = [[] for _ in range(n)]
    branches = {r: x for r, x in enumerate(reseed) if x is not None}  # row -> (step, attempt)
    for _ in range(setting.max_episode_steps):
        for r, (t, attempt) in list(branches.items()):
            if int(steps[r]) == t:
                controller.reseed(r, sampler_seed(seeds[r], attempt))
                del branches[r]
        action = controller.act(obs[active], active)
        for r, st, mem in zip(active.tolist(), controller.step_status, controller.step_memory):
            status_hist[r].append(st)
            mem_hist[r].append(mem)
        o, s, d = batch.step(action, active)
        steps[active] += 1
        d = d | (steps[active] >= limit[active])
        success[active] |= s
        if record:
            for i, r in enumerate(active.tolist()):
                obs_hist[r].append(o[i].numpy())
                act_hist[r].append(action[i].numpy())
        if states:
            for r, x in zip(active.tolist(), batch.states(active)):
                state_hist[r].append(x)
        obs = obs.clone()
        obs[active] = o
        active = active[~d]
        if not len(active):
            break
    res = []
    for i in range(n):
        T = int(steps[i])
        o = np.stack(obs_hist[i][: T + 1]) if record else np.zeros((0, 32), np.float32)
        a = np.stack(act_hist[i][:T]) if record and T else np.zeros((0, 4), np.float32)
        log = tuple(r.line() for r in controller.log if r.env == i and r.step < T)
        res.append(Rollout(setting.name, setting.instruction, seeds[i], sampler_seed(seeds[i], attempts[i]),
                           bool(success[i]), T, o.astype(np.float32), a.astype(np.float32),
                           np.array(status_hist[i][:T], np.int8), tuple(mem_hist[i][:T]), log,
                           states=np.stack(state_hist[i][: T + 1]).astype(np.float32) if states else None))
    return res


def evaluate(envs, controller, setting, episodes: int, seed_offset: int = 0, fresh_scene: bool = False,
             rule=None) -> SettingResult:
    """Success rate of the controller's policy over `episodes` seeded episodes; with a
    sequential `rule` (`sentinel.sequential.SequentialRule`), stopped as soon as it decides."""
    t0 = time.perf_counter()
    seeds = [setting.seed + seed_offset + i for i in range(episodes)]
    batch = envs if isinstance(envs, EnvBatch) else EnvBatch(envs, fresh_scene)
    calls = reasoning = 0
    rolls: list[Rollout] = []

    def stop(done: list[Rollout]) -> bool:
        return rule is not None and rule.decide(sum(r.success for r in done), len(done)) is not None

    for start in range(0, len(seeds), batch.size):  # one group at a time, to count its policy calls
        rolls += run_episodes(batch, controller, setting, seeds[start:start + batch.size])
        calls, reasoning = calls + controller.calls, reasoning + controller.reasoning_calls
        if stop(rolls):
            break
    return SettingResult(
        setting=setting.name,
        successes=sum(r.success for r in rolls),
        episodes=len(rolls),
        mean_steps=float(np.mean([r.steps for r in rolls])),
        seconds=time.perf_counter() - t0,
        reasoning_fraction=reasoning / max(calls, 1),
        thoughts=list(rolls[0].thoughts) if rolls else [],
        outcomes=[Episode(seed=r.env_seed, success=r.success, steps=r.steps,
                          reasoning=decision_reasoning(r.status, controller.cfg.execute),
                          namespace=namespace_of(r.env_seed - setting.seed)) for r in rolls],
    )


def decision_reasoning(status: np.ndarray, execute: int) -> float:
    """Share of an episode's policy calls (every `execute` steps) made with a non-Normal status."""
    from envs.thoughts import NORMAL

    calls = np.asarray(status)[::execute]
    return float((calls != NORMAL).mean()) if len(calls) else 0.0
