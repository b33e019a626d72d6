"""Measuring models: a round's measure and evaluation, the boundary's top-up, and the benchmarks'
and the ablation's held-out evaluation of a checkpoint (optionally cached on disk).

Evaluation seeds start at 0 (held out: selection and collection use their own blocks). One job per
(setting, first seed), submitted longest first (`executor.submit_all`), so the same model's
top-up is a job of its own and the next round's "before" reuses this round's "after".
"""
from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

from envs.settings import Setting, SettingsGrid
from sentinel.boundary import SettingResult
from sentinel.config import RolloutConfig
from sentinel.secl.executor import Executor, Model, gather, submit_all


def grid_settings(grid: SettingsGrid, episodes: int | None) -> list[Setting]:
    """The settings a round measures: the grid's, each with `episodes` evaluation episodes if given."""
    if episodes is None:
        return list(grid.settings)
    return [s.model_copy(update={"episodes": episodes}) for s in grid.settings]


def submit(executor: Executor, model: Model, jobs: list[tuple[Setting, int]], rollout: RolloutConfig | None = None,
           rule: dict | None = None) -> list:
    """One `measure` job per (setting, first seed offset), of the setting's episodes; the futures, in job order."""
    return submit_all(executor, "measure", [dict(model=model, setting=s, episodes=s.episodes, seed_offset=offset,
                                                 rollout=rollout, rule=rule) for s, offset in jobs])


def describe(results: list[SettingResult]) -> None:
    """The results as the flow log shows them: SR, interval, reasoning share, first thoughts."""
    for r in results:
        print(f"  {r.describe()}; reasoned on {r.reasoning_fraction:.0%} of calls")
        for line in r.thoughts[:6]:
            print(f"      {line}")


def measure(executor: Executor, model: Model, settings: list[Setting], timeout_s: float,
            rollout: RolloutConfig | None = None, rule: dict | None = None,
            seed_offset: int = 0) -> list[SettingResult]:
    """SR per setting; with a sequential `rule`, each setting stops once its boundary class is decided."""
    return gather(submit(executor, model, [(s, seed_offset) for s in settings], rollout, rule), timeout_s)


def extension_jobs(have: dict[str, int], settings: list[Setting], names: list[str],
                   episodes: int) -> list[tuple[Setting, int]]:
    """The top-up of each setting in `names` from the `have[name]` evaluation episodes it has to
    `episodes`: the seeds right after those (a setting with enough already needs none)."""
    return [(s.model_copy(update={"episodes": episodes - have[s.name]}), have[s.name]) for s in settings
            if s.name in names and have[s.name] < episodes]


def merge_extensions(results: list[SettingResult], more: list[SettingResult]) -> list[SettingResult]:
    extra = {r.setting: r for r in more}
    return [r.merged(extra[r.setting]) if r.setting in extra else r for r in results]


def boundary_budget(boundary_episodes: int, boundary_pairs: int, size: int) -> int:
    """Evaluation episodes of each of `size` boundary settings (`verdict.boundary_episodes`, or with
    `verdict.boundary_pairs` > 0 that pooled count spread over them, at most `boundary_episodes`;
    a setting never gets fewer than the grid's count: `extension_jobs` tops up only what is short)."""
    if not boundary_pairs or not size:
        return boundary_episodes
    return min(boundary_episodes, -(-boundary_pairs // size))


def submit_topup(executor: Executor, model: Model, before: list[SettingResult], settings: list[Setting],
                 names: list[str], episodes: int, rollout: RolloutConfig | None = None) -> list:
    """The deployed model's extra "before" episodes: the settings in `names` topped up to `episodes`."""
    return submit(executor, model, extension_jobs({r.setting: r.episodes for r in before}, settings, names, episodes),
                  rollout)


def evaluate(executor: Executor, model: Model, settings: list[Setting], names: list[str], episodes: int,
             timeout_s: float, rollout: RolloutConfig | None = None) -> list[SettingResult]:
    """`measure` of every setting, and the settings in `names` topped up to `episodes` evaluation
    episodes (the seeds right after the grid's), all submitted at once."""
    jobs = [(s, 0) for s in settings]
    ext = extension_jobs({s.name: s.episodes for s in settings}, settings, names, episodes)
    done = gather(submit(executor, model, jobs + ext, rollout), timeout_s)
    return merge_extensions(done[: len(jobs)], done[len(jobs):])


def extend_pairs(executor: Executor, models: list[Model], results: list[list[SettingResult]],
                 settings: list[Setting], names: list[str], episodes: int, timeout_s: float,
                 rollout: RolloutConfig | None = None) -> list[list[SettingResult]]:
    """`episodes` more of each setting in `names` for every model, on the same seeds for all (right
    after the ones each has; they must agree), all submitted at once: the gate's next look."""
    have = {r.setting: r.episodes for r in results[0]}
    for model, res in zip(models[1:], results[1:], strict=True):
        other = {r.setting: r.episodes for r in res}
        if any(other[n] != have[n] for n in names):
            raise ValueError(f"extend_pairs: {model.checkpoint} has other episode counts than {models[0].checkpoint} "
                             f"on {names}: {[other[n] for n in names]} vs {[have[n] for n in names]}")
    jobs = [(s.model_copy(update={"episodes": episodes}), have[s.name]) for s in settings if s.name in names]
    futures = [submit(executor, model, jobs, rollout) for model in models]
    return [merge_extensions(res, gather(f, timeout_s)) for res, f in zip(results, futures, strict=True)]


def measure_budget(executor: Executor, checkpoint: str, settings: list[Setting], budget: dict[str, int],
                   rollout: RolloutConfig, seed_offset: int = 0, rule: dict | None = None,
                   cache: str | Path | None = None, repeat: int = 0, timeout_s: float = 24 * 3600,
                   temperature: float = 1.0) -> list:
    """`budget[name]` episodes of each setting from `seed_offset` (the evaluation block by default),
    in `settings` order: bench.strategies' measurements, bench.frontier's and the ablation's final
    evaluation. With `cache`, the results are kept in that directory by checkpoint digest, budget, seed offset,
    rollout config and code version; `repeat` > 0 is another run of the same model (the A/A arm),
    never served from the first one's cache. `temperature`: the flow's sampling temperature (the
    sharpening control; 1 everywhere else)."""
    path = None
    if cache is not None:
        from sentinel import codeversion
        from sentinel.checkpoint import checkpoint_digest

        evaluated = sorted((s.name, budget[s.name]) for s in settings)  # a subset of the budget is its own entry
        key = hashlib.sha256(json.dumps([checkpoint_digest(checkpoint), evaluated,
                                         rollout.model_dump(mode="json"), codeversion.current()[0],
                                         repeat, seed_offset] + ([temperature] if temperature != 1.0 else [])
                                        ).encode()).hexdigest()[:16]
        path = Path(cache) / f"{key}.pkl"
        if path.exists():
            print(f"final evaluation of {checkpoint}: cached ({path.name})", flush=True)
            return pickle.loads(path.read_bytes())
    model = Model(str(checkpoint))
    futures = submit_all(executor, "measure", [dict(model=model, setting=s, episodes=budget[s.name],
                                                    seed_offset=seed_offset, rollout=rollout, rule=rule,
                                                    **({"temperature": temperature} if temperature != 1.0 else {}))
                                               for s in settings])
    results = gather(futures, timeout_s)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.with_suffix(".tmp").write_bytes(pickle.dumps(results))
        path.with_suffix(".tmp").replace(path)
    return results
