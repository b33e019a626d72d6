"""The frontier stage: new settings for a round whose boundary has run dry.

    the round's measure -> proposals (`envs.frontier.propose`: mastered settings one rung harder,
    those below the band one rung easier) -> a simulator check -> screening (the sequential
    boundary test, on the frontier seed namespace) -> admitted: the settings it puts inside the
    band, measured on the evaluation seeds like the rest of the grid

Run by `run_round` between selection and collection when `frontier.min_settings` is above the
boundary's size. A proposal the simulator does not build, or whose screening fails, is reported
in `Growth.skipped` with its reason and left out: never a failed round. Screening episodes are
seeded in `envs.seeds.FRONTIER` only, so no decision reuses them and no later stage meets them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from envs import frontier, seeds
from envs.settings import Setting
from sentinel.boundary import SettingResult
from sentinel.config import LoopConfig
from sentinel.secl import measure
from sentinel.secl.executor import Executor, Model
from sentinel.secl.select import sequential_rule
from sentinel.sequential import sequential_boundary


@dataclass
class Growth:
    """What a frontier stage did: the admitted settings (each with its `Admission`), the screened
    proposals' results, and the proposals left out with why."""

    admitted: list[Setting] = field(default_factory=list)
    admissions: list[frontier.Admission] = field(default_factory=list)
    screened: list[SettingResult] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (name, reason)

    def describe(self) -> str:
        lines = [f"frontier: {len(self.screened)} proposals screened, {len(self.admitted)} admitted"]
        by = {r.setting: r for r in self.screened}
        lines += [f"  + {a.name} ({a.parent}: {a.knob} {a.before} -> {a.after}, {a.direction}): SR "
                  f"{a.screened_sr:.2f} of {a.screened_episodes}" for a in self.admissions]
        lines += [f"  - {n}: {why}" for n, why in self.skipped]
        lines += [f"  . {n}: SR {r.sr:.2f} of {r.episodes}, outside the band" for n, r in by.items()
                  if n not in {a.name for a in self.admissions}]
        return "\n".join(lines)


def held_out_settings(cfg: LoopConfig) -> list[Setting]:
    """The held-out settings of `frontier.held_out` (`envs.frontier.held_out`, from the configured
    grid, not the grown one, and `frontier.held_out_seed`): the same in every round and flow run."""
    if not cfg.frontier.held_out:
        return []
    from envs.settings import load_grid

    base = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    return frontier.held_out(base, cfg.frontier.held_out, np.random.default_rng(cfg.frontier.held_out_seed))


def buildable(setting: Setting) -> str | None:
    """None if the simulator builds and resets `setting` (one CPU env), else why not."""
    from envs.factory import make_env

    try:
        env = make_env(setting, backend="cpu")
        try:
            env.reset(seed=setting.seed)
        finally:
            env.close()
    except Exception as e:  # the simulator's own errors: any type
        return f"{type(e).__name__}: {e}"
    return None


def grow(executor: Executor, model: Model, before: list[SettingResult], settings: list[Setting], cfg: LoopConfig,
         round_: int, timeout_s: float, known: list[str] | tuple[str, ...] = (), check=None) -> Growth:
    """Propose up to `frontier.proposals` settings from the SRs in `before` (none named in `known`:
    settings admitted or screened before), screen them on the frontier namespace, and admit those
    inside [tau_low, tau_high] (`Growth.admitted`, in proposal order). Measuring them on the
    evaluation seeds, as the rest of the grid, is the caller's (`run_round`)."""
    lo, hi = cfg.secl.tau_low, cfg.secl.tau_high
    sr = {r.setting: r.sr for r in before}
    rng = np.random.default_rng([cfg.frontier.seed, round_])
    proposals = frontier.propose(settings, sr, lo, hi, cfg.frontier.proposals, rng, known)
    out = Growth()
    ready = []
    for child, e in proposals:
        if (why := (check or buildable)(child)) is not None:
            out.skipped.append((child.name, f"the simulator rejects it ({why})"))
        else:
            ready.append((child, e))
    if not ready:
        return out
    offset = seeds.FRONTIER.offset(0, max(c.episodes for c, _ in ready))
    futures = measure.submit(executor, model, [(c, offset) for c, _ in ready], cfg.rollout, sequential_rule(cfg))
    screened: list[tuple[Setting, frontier.Edit, SettingResult]] = []
    for (child, e), f in zip(ready, futures):
        try:
            screened.append((child, e, f.result(timeout=2 * timeout_s + 120)))
        except Exception as err:  # a task that failed (after its retries) skips its proposal, not the round
            out.skipped.append((child.name, f"screening failed ({type(err).__name__}: {err})"))
    out.screened = [r for _, _, r in screened]
    inside = set(sequential_boundary(out.screened, lo, hi, cfg.selection.delta, cfg.selection.alpha,
                                     {c.name: c.episodes for c, _, _ in screened}))
    for child, e, r in screened:
        if child.name in inside:
            out.admitted.append(child)
            out.admissions.append(frontier.Admission.of(e, child.name, round_, r.sr, r.episodes))
    return out
