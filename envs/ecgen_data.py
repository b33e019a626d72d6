"""EC-Gen data: expert episodes with injected errors and recoveries, labelled with statuses,
thoughts and an action mask, stored in ManiSkill's trajectory format.

Layout (one folder per setting, one shard per `ECGenConfig.episodes_per_shard` attempts)::

    <out_dir>/<setting.name>/shard_<k>.h5     ManiSkill trajectories (RecordEpisode) + secl_* datasets
    <out_dir>/<setting.name>/shard_<k>.json   ManiSkill episode metadata + `secl` blocks
    <out_dir>/<setting.name>/shard_<k>.done   written last: the shard is complete (ShardStats + spec)

A shard is built in `.shard_<k>.tmp/` and moved into place only when finished, so a shard
with a `.done` file is complete and a rerun skips it; anything else is regenerated.
Only successful episodes that went through their whole recovery are written; failed ones
are counted in the stats and dropped.

h5, group `traj_<i>` (i = 0, 1, ... over the kept episodes of the shard), T = steps:

=====================  ==========  =============================================================
dataset                shape       meaning
=====================  ==========  =============================================================
obs                    (T+1, 32)   float32 state vector (layout: envs.observation.LAYOUT)
actions                (T, 4)      float32 pd_ee_delta_pos action (dx, dy, dz, gripper)
terminated/truncated   (T,)        bool, ManiSkill's
success                (T,)        bool, ManiSkill's per-step success
env_states             ...         ManiSkill's simulator states (for replay)
secl_status            (T,)        int8 status index of envs.thoughts.STATUSES
                                   (0 initial, 1 normal, 2 new_subtask, 3 error)
secl_action_mask       (T,)        float32, 0.0 on actions produced while tracking the
                                   erroneous waypoint w'_j (L_flow is masked there), else 1.0
secl_segment           (T,)        int16 index into the json's `waypoints` of the waypoint
                                   whose target produced action t
secl_thought_id        (T,)        int16 index into the json's `thoughts`; -1 = no thought
=====================  ==========  =============================================================

json: ManiSkill's `env_info`, `episodes` (episode_id, episode_seed, elapsed_steps, success,
reset_kwargs, control_mode), plus a file-level `secl` block (setting_name, family,
instruction, setting, control_mode, state_dim, state_layout, ecgen config, shard, stats) and,
in each episode entry, `secl`:

* plan: list[str], the task plan P (envs.ecgen.TASK_PLANS)
* thoughts: list[str], the distinct thought texts of the episode, indexed by secl_thought_id
  (formats: envs.thoughts.plan_thought / subtask_thought / recovery_thought)
* waypoints: list of {subtask, kind ('normal' | 'error' | 'transition'), gripper ('open' |
  'closed'), position [x, y, z] (m, world), tolerance, hold_steps}: the executed plan
* error: null for a clean episode, else {type ('gripper' | 'pose' | 'semantic'), j (index of
  w_j in the expert plan and of w'_j in `waypoints`), offset [dx, dy, dz] (Delta_pose or
  v_shift; zeros for gripper), case ('close' | 'release' for gripper), reflection,
  transition_subtask (null for semantic), recovery_plan}
"""
from __future__ import annotations

import json
import shutil
import sys
import time
import zlib
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import h5py
import numpy as np

from envs import seeds
from envs.ecgen import (
    ERROR_SITES,
    TASK_OBJECTS,
    WAYPOINT_REFERENCES,
    ECGenConfig,
    Injection,
    action_mask,
    check_plan,
    check_spec,
    gripper_changes,
    inject,
    recovery_plan,
    recovery_text,
    sample_pose_delta,
    semantic_shift,
    status_labels,
    step_thoughts,
    task_plan,
    valid_error_types,
)
from envs.observation import LAYOUT, STATE_DIM
from envs.reflections import reflection
from envs.settings import Setting

__all__ = ["ECGEN_SEED_OFFSET", "LabelledEpisode", "ShardStats", "completed_shard", "ecgen_seed", "generate",
           "generate_shard", "load_ecgen", "shard_paths", "shard_plan", "summary"]

ECGEN_SEED_OFFSET = seeds.ECGEN.start
"""EC-Gen scenes use seeds in the `ecgen` namespace (`envs.seeds`), apart from every other stage's."""
SEED_STRIDE = seeds.ECGEN_STRIDE
"""Seeds per ECGenConfig.seed value: at most this many attempts per setting and config seed."""


@dataclass
class ShardStats:
    """What one shard produced. `by_type` maps 'clean' / error type -> {'attempts', 'kept'}."""

    setting: str
    family: str
    shard: int
    attempts: int = 0
    kept: int = 0
    failed: int = 0
    by_type: dict[str, dict[str, int]] = field(default_factory=dict)
    reasons: dict[str, int] = field(default_factory=dict)
    """Why attempts were dropped: 'task_failed' (not successful) or 'no_recovery' (succeeded
    before the recovery waypoint w_j was reached)."""
    steps: int = 0
    seconds: float = 0.0
    skipped: bool = False
    """True when the shard was already complete and not regenerated."""


@dataclass(frozen=True)
class LabelledEpisode:
    """One EC-Gen episode; has the fields of envs.demos.Episode plus the labels."""

    obs: np.ndarray  # (T + 1, 32) float32
    actions: np.ndarray  # (T, 4) float32
    action_mask: np.ndarray  # (T,) float32
    status: np.ndarray  # (T,) int8
    segment: np.ndarray  # (T,) int16
    thoughts: tuple[str | None, ...]  # (T,)
    subtasks: tuple[str, ...]  # (T,)
    success: bool
    setting: str
    family: str
    instruction: str
    seed: int | None
    plan: tuple[str, ...]
    error: dict | None
    waypoints: tuple[dict, ...]


def ecgen_seed(setting: Setting, cfg: ECGenConfig, index: int) -> int:
    """Scene seed of attempt `index` (over all shards) of `setting`."""
    return setting.seed + seeds.ecgen_offset(cfg.seed, index)


def _choose_error(setting: Setting, cfg: ECGenConfig, rng: np.random.Generator) -> tuple[str, int] | None:
    if rng.random() >= cfg.error_fraction:
        return None
    types = [t for t in valid_error_types(setting) if t in cfg.error_types]
    error = types[int(rng.integers(len(types)))]
    sites = ERROR_SITES[setting.family][error]
    return error, int(sites[int(rng.integers(len(sites)))])


def _injection(setting: Setting, cfg: ECGenConfig, waypoints, error: str, j: int, state,
               rng: np.random.Generator) -> tuple[Injection, dict]:
    fam = setting.family
    objs, ref = TASK_OBJECTS[fam], WAYPOINT_REFERENCES[fam][j]
    offset, case, text = None, None, ""
    w = waypoints[j]
    if error == "pose":
        offset = sample_pose_delta(rng, cfg.pose_magnitude)
        text = reflection(rng, "pose", w.subtask, objs["object"], delta=offset, reference=ref)
    elif error == "semantic":
        distractor = None if state.secondary_pos is None else state.secondary_pos[0].tolist()
        offset = semantic_shift(setting, state.object_pos[0].tolist(), distractor)
        text = reflection(rng, "semantic", w.subtask, objs["object"], wrong=objs["distractor"])
    else:
        case = "close" if w.gripper == "closed" else "release"
        text = reflection(rng, "gripper", w.subtask, objs["object"], gripper_case=case)
    inj = inject(waypoints, j, error, offset, hold=cfg.error_hold, lift=cfg.transition_lift,
                 transition_subtask=f"back off from the {ref}", family=fam)
    return inj, {"case": case, "reflection": text}


def _run_attempt(env, expert, setting: Setting, cfg: ECGenConfig, seed: int, rng: np.random.Generator):
    """One episode; returns (label, kept, reason, steps, episode secl dict, arrays)."""
    from envs.observation import task_state

    env.reset(seed=seed)
    expert.reset(env)
    fam, plan = setting.family, task_plan(setting.family)
    check_plan(fam, expert.waypoints)
    if tuple(gripper_changes(expert.waypoints)) != ERROR_SITES[fam]["gripper"]:
        raise ValueError(f"{fam}: gripper error sites {ERROR_SITES[fam]['gripper']} are not where the plan's "
                         f"gripper changes ({gripper_changes(expert.waypoints)})")
    choice = _choose_error(setting, cfg, rng)
    if choice is None:
        executed, kinds, error_meta, recovery, resume_at = list(expert.waypoints), ["normal"] * len(plan), None, None, 0
    else:
        inj, extra = _injection(setting, cfg, expert.waypoints, *choice, task_state(env, fam), rng)
        executed, kinds = list(inj.waypoints), list(inj.kinds)
        recovery = recovery_text(inj, plan, extra["reflection"])
        resume_at = inj.j + (2 if inj.transition is not None else 1)  # index of w_j after the recovery
        error_meta = {"type": inj.error, "j": inj.j, "offset": list(inj.offset), **extra,
                      "transition_subtask": inj.transition.subtask if inj.transition else None,
                      "recovery_plan": list(recovery_plan(inj, plan))}
    expert.waypoints = executed
    segments, done, info = [], False, {}
    while not done:
        action = expert.act(env)
        segments.append(expert.index)
        _, _, terminated, truncated, info = env.step(action)
        done = bool(terminated[0]) or bool(truncated[0])
    success = bool(info["success"][0])
    recovered = segments[-1] >= resume_at
    reason = None if success and recovered else ("task_failed" if not success else "no_recovery")
    status = status_labels(segments, kinds)
    thoughts = step_thoughts(status, segments, executed, plan, recovery)
    distinct = list(dict.fromkeys(t for t in thoughts if t is not None))
    arrays = {
        "secl_status": status,
        "secl_action_mask": action_mask(segments, kinds),
        "secl_segment": np.asarray(segments, dtype=np.int16),
        "secl_thought_id": np.array([-1 if t is None else distinct.index(t) for t in thoughts], dtype=np.int16),
    }
    meta = {
        "plan": list(plan), "thoughts": distinct, "error": error_meta,
        "waypoints": [{"subtask": w.subtask, "kind": k, "gripper": w.gripper, "position": list(w.position),
                       "tolerance": w.tolerance, "hold_steps": w.hold_steps} for w, k in zip(executed, kinds)],
    }
    label = "clean" if choice is None else choice[0]
    return label, reason, len(segments), meta, arrays


def _spec(setting: Setting, shard: int, n_episodes: int, cfg: ECGenConfig, first_seed: int | None = None) -> dict:
    return {"setting": setting.model_dump(mode="json"), "shard": shard, "n_episodes": n_episodes,
            "config": cfg.model_dump(mode="json")} | ({} if first_seed is None else {"first_seed": first_seed})


def shard_paths(out_dir: str | Path, setting: Setting, shard: int) -> dict[str, Path]:
    """The files of a shard: {'h5', 'json', 'done'} (the done marker is written last)."""
    d = Path(out_dir) / setting.name
    return {"h5": d / f"shard_{shard}.h5", "json": d / f"shard_{shard}.json", "done": d / f"shard_{shard}.done"}


def completed_shard(out_dir: str | Path, setting: Setting, shard: int, n_episodes: int,
                    cfg: ECGenConfig, first_seed: int | None = None) -> ShardStats | None:
    """The stats of a finished shard (skipped=True), or None if it is not complete.

    ValueError if the shard on disk was made with another setting, config or episode count."""
    done = shard_paths(out_dir, setting, shard)["done"]
    if not done.exists():
        return None
    data = json.loads(done.read_text())
    if data["spec"] != _spec(setting, shard, n_episodes, cfg, first_seed):
        raise ValueError(f"{done}: shard was generated with a different setting, config or episode "
                         "count; use another out_dir or delete it")
    return ShardStats(**{**data["stats"], "skipped": True})


def generate_shard(setting: Setting, shard: int, n_episodes: int, cfg: ECGenConfig, out_dir: str | Path,
                   first_seed: int | None = None) -> ShardStats:
    """Run `n_episodes` EC-Gen attempts of `setting` into shard `shard` (skipped if already complete).
    Attempt `index` (over all shards) resets with `ecgen_seed`, or with `first_seed + index` when given
    (the expert control collects in the collection namespace)."""
    from envs.experts import make_expert
    from envs.factory import CONTROL_MODE, make_env

    if not 0 < n_episodes <= cfg.episodes_per_shard:
        raise ValueError(f"n_episodes must be in [1, episodes_per_shard={cfg.episodes_per_shard}] "
                         f"(shards own disjoint seeds), got {n_episodes}")
    check_spec(cfg, [setting])
    if (stats := completed_shard(out_dir, setting, shard, n_episodes, cfg, first_seed)) is not None:
        return stats
    paths, spec = shard_paths(out_dir, setting, shard), _spec(setting, shard, n_episodes, cfg, first_seed)
    tmp = paths["done"].parent / f".shard_{shard}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    stats, start = ShardStats(setting.name, setting.family, shard), time.perf_counter()
    expert, env = make_expert(setting.family), make_env(setting, backend="cpu", record_dir=str(tmp))
    kept_meta, kept_arrays = [], []
    try:
        for k in range(n_episodes):
            index = shard * cfg.episodes_per_shard + k
            rng = np.random.default_rng([cfg.seed, setting.seed, zlib.crc32(setting.name.encode()), shard, k])
            label, reason, steps, meta, arrays = _run_attempt(env, expert, setting, cfg,
                                                              ecgen_seed(setting, cfg, index) if first_seed is None
                                                              else first_seed + index, rng)
            env.flush_trajectory(save=reason is None)
            counts = stats.by_type.setdefault(label, {"attempts": 0, "kept": 0})
            counts["attempts"] += 1
            stats.attempts, stats.steps = stats.attempts + 1, stats.steps + steps
            if reason is None:
                counts["kept"] += 1
                stats.kept += 1
                kept_meta.append(meta)
                kept_arrays.append(arrays)
            else:
                stats.failed += 1
                stats.reasons[reason] = stats.reasons.get(reason, 0) + 1
    finally:
        env.close()
    stats.seconds = round(time.perf_counter() - start, 3)
    _annotate(tmp / f"{setting.name}.h5", kept_meta, kept_arrays, setting, cfg, shard, stats, CONTROL_MODE)
    (tmp / f"{setting.name}.h5").replace(paths["h5"])
    (tmp / f"{setting.name}.json").replace(paths["json"])
    shutil.rmtree(tmp, ignore_errors=True)
    paths["done"].write_text(json.dumps({"spec": spec, "stats": asdict(stats)}, indent=2))
    return stats


def _annotate(h5_path: Path, metas: list[dict], arrays: list[dict], setting: Setting, cfg: ECGenConfig,
              shard: int, stats: ShardStats, control_mode: str) -> None:
    json_path = h5_path.with_suffix(".json")
    data = json.loads(json_path.read_text())
    if len(data["episodes"]) != len(metas):
        raise RuntimeError(f"{json_path}: {len(data['episodes'])} recorded episodes but {len(metas)} kept")
    with h5py.File(h5_path, "a") as f:
        for ep, meta, arr in zip(data["episodes"], metas, arrays):
            group = f[f"traj_{ep['episode_id']}"]
            if group["actions"].shape[0] != len(arr["secl_status"]):
                raise RuntimeError(f"{h5_path}: traj_{ep['episode_id']} has {group['actions'].shape[0]} actions "
                                   f"but {len(arr['secl_status'])} labels")
            for name, values in arr.items():
                group.create_dataset(name, data=values)
            ep["secl"] = meta
    data["source_type"] = "secl_ecgen"
    data["secl"] = {
        "setting_name": setting.name, "family": setting.family, "instruction": setting.instruction,
        "setting": setting.model_dump(mode="json"), "control_mode": control_mode, "state_dim": STATE_DIM,
        "state_layout": {k: [s.start, s.stop] for k, s in LAYOUT.items()},
        "ecgen": cfg.model_dump(mode="json"), "shard": shard, "stats": asdict(stats),
    }
    json_path.write_text(json.dumps(data, indent=2))


def shard_plan(settings: list[Setting], episodes_per_setting: int, cfg: ECGenConfig) -> list[tuple[Setting, int, int]]:
    """(setting, shard index, attempts) of every shard: cfg.episodes_per_shard attempts each, the last one less."""
    out = []
    for s in settings:
        for k, start in enumerate(range(0, episodes_per_setting, cfg.episodes_per_shard)):
            out.append((s, k, min(cfg.episodes_per_shard, episodes_per_setting - start)))
    return out


def generate(settings: list[Setting], episodes_per_setting: int, cfg: ECGenConfig, out_dir: str | Path,
             workers: int = 2, progress: bool = True) -> list[ShardStats]:
    """EC-Gen data for every setting: `episodes_per_setting` attempts each, completed shards skipped,
    the rest run in `workers` spawned processes. Prints a one-line summary when `progress`."""
    if episodes_per_setting <= 0:
        raise ValueError(f"episodes_per_setting must be > 0, got {episodes_per_setting}")
    if episodes_per_setting > SEED_STRIDE:
        raise ValueError(f"episodes_per_setting must be <= {SEED_STRIDE} (seed stride), got {episodes_per_setting}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    check_spec(cfg, settings)
    out_dir, start = Path(out_dir), time.perf_counter()
    results, todo = [], []
    for s, k, n in shard_plan(list(settings), episodes_per_setting, cfg):
        done = completed_shard(out_dir, s, k, n, cfg)
        (results.append(done) if done is not None else todo.append((s, k, n)))
    from tqdm import tqdm

    bar = tqdm(total=sum(n for *_, n in todo), unit="ep", desc="ec-gen", disable=not progress or not todo,
               file=sys.stderr)
    if todo and workers == 1:
        for s, k, n in todo:
            results.append(generate_shard(s, k, n, cfg, out_dir))
            bar.update(n)
    elif todo:
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(generate_shard, s, k, n, cfg, out_dir): n for s, k, n in todo}
            for fut in as_completed(futures):
                results.append(fut.result())
                bar.update(futures[fut])
    bar.close()
    results.sort(key=lambda r: (r.setting, r.shard))
    if progress:
        print(summary(results, time.perf_counter() - start), file=sys.stderr)
    return results


def summary(stats: list[ShardStats], wall_seconds: float | None = None) -> str:
    """One line: kept/attempts overall and per setting and type (clean or error type), and
    attempts per second of wall time (of the shards generated now, when `wall_seconds` is given)."""
    per: dict[str, Counter] = {}
    for s in stats:
        c = per.setdefault(s.setting, Counter())
        for t, v in s.by_type.items():
            c[f"{t}_attempts"] += v["attempts"]
            c[f"{t}_kept"] += v["kept"]
    kept, attempts = sum(s.kept for s in stats), sum(s.attempts for s in stats)
    fresh = sum(s.attempts for s in stats if not s.skipped)
    parts = []
    for name, c in per.items():
        types = sorted({k.rsplit("_", 1)[0] for k in c})
        parts.append(f"{name} " + " ".join(f"{t} {c[t + '_kept']}/{c[t + '_attempts']}" for t in types))
    rate = (f", {fresh} attempts in {wall_seconds:.0f} s ({fresh / wall_seconds:.2f}/s)" if fresh and wall_seconds
            else "")
    skipped = sum(s.skipped for s in stats)
    return (f"ec-gen: kept {kept}/{attempts} ({100 * kept / max(attempts, 1):.0f}%), {skipped} shards reused{rate} | "
            + " | ".join(parts))


def load_ecgen(out_dir: str | Path) -> list[LabelledEpisode]:
    """Every episode of the completed shards under `out_dir` (setting name, shard, episode order)."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise ValueError(f"load_ecgen: {out_dir} is not a directory")
    dones = sorted(out_dir.glob("*/shard_*.done"), key=lambda p: (p.parent.name, int(p.stem.split("_")[1])))
    episodes: list[LabelledEpisode] = []
    for done in dones:
        meta = json.loads(done.with_suffix(".json").read_text())
        secl = meta["secl"]
        with h5py.File(done.with_suffix(".h5"), "r") as f:
            for ep in meta["episodes"]:
                g, e = f[f"traj_{ep['episode_id']}"], ep["secl"]
                ids, seg = np.asarray(g["secl_thought_id"]), np.asarray(g["secl_segment"])
                episodes.append(LabelledEpisode(
                    obs=np.asarray(g["obs"], dtype=np.float32), actions=np.asarray(g["actions"], dtype=np.float32),
                    action_mask=np.asarray(g["secl_action_mask"], dtype=np.float32),
                    status=np.asarray(g["secl_status"], dtype=np.int8), segment=seg,
                    thoughts=tuple(None if i < 0 else e["thoughts"][i] for i in ids),
                    subtasks=tuple(e["waypoints"][i]["subtask"] for i in seg),
                    success=bool(ep.get("success", False)), setting=secl["setting_name"], family=secl["family"],
                    instruction=secl["instruction"], seed=ep.get("episode_seed"), plan=tuple(e["plan"]),
                    error=e["error"], waypoints=tuple(e["waypoints"]),
                ))
    return episodes
