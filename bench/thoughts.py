"""How the reasoner reads the state, offline: each checkpoint's status monitor and thought head on the
decision rows of collected rollouts, labelled from their states.

    python -m bench.thoughts --dataset DIR/boundary_successes.npz [--checkpoint A ...] [--settings a,b,...]
    python -m bench.thoughts --dataset HELD_OUT.npz --train ROUND.npz [--variant 'default:train.steps=3000']
                             [--alphas 0.5,0] [--relabel] [--out DIR]

`--dataset` is a round's collection (`boundary_successes.npz` in a `bench.secl` store's
`work/<lineage>/from-v*`) that the checkpoints did not train on, e.g. another replicate's round-1
collection. Every rollout of a family with a state labeller is labelled from its states as
`collect.state_labels` labels it (`envs.subtasks.state_labels`, at the checkpoint's decision steps):
Normal, or New-subtask with the subtask an expert would be in, where that is not the labelled
memory's. Each row is encoded with its labelled memory, as a reasoner that had tracked the state so
far would hold it, and the checkpoint is asked what it would do next:

- `normal_kept`: the share of Normal rows whose monitor says Normal (the rest would think for
  nothing, and a thought there can move the memory on early);
- `new_found`: the share of New-subtask rows whose monitor says New-subtask;
- `next`, `skip`, `back`: on New-subtask rows, given that status, the share whose greedy thought
  names the labelled subtask, by how the label moves in the task plan: one subtask on, more than one
  on, or back to an earlier one (the object dropped or let go); `n_next`, `n_skip`, `n_back` count
  them.

With `--train`, the first checkpoint (W_base by default) first trains a round's online adapter on
that collection as the `--variant` (an ablation arm with `field=value` overrides, as in `bench.train`;
default `default`) would, the collection's rollouts labelled from their states where they carry no
labels, and the fused models at each of `--alphas` (the variant's `secl.fusion`) are read beside it:
what one round teaches the reasoner, in minutes and without a simulator. `--relabel` labels every
rollout of the training collection from its states again with today's labeller (the labels it was
collected with are replaced; a failure kept for the reasoner alone keeps its empty action mask), to
read a labeller change without collecting again. `--out DIR` keeps the trained online adapter
(`DIR/online`, for `bench.frontier --online`) and the fused checkpoints (`DIR/alpha_<a>`).

No simulator runs. Last line: one JSON object, `rows` per checkpoint and family.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from sentinel.config import SMOKE_CHECKPOINT

CHUNK = 512
"""Rows encoded at a time."""


def move(plan: list[str], memory: str, label: str) -> str:
    """'next', 'skip' or 'back': how the labelled subtask moves from the memory's in the plan."""
    if memory not in plan or label not in plan:
        return "skip"
    k = plan.index(label) - plan.index(memory)
    return "next" if k == 1 else "back" if k < 0 else "skip"


def read_rows(policy, data, plan: list[str]) -> dict:
    """The monitor's and thought head's answers on `data`'s rows (a `build_dataset`), as counts."""
    from bench.anatomy import now_subtask
    from envs.thoughts import NEW_SUBTASK, NORMAL

    tok = policy.tokenizer
    counts = {"normal": 0, "normal_kept": 0, "new": 0, "new_found": 0,
              **{f"n_{k}": 0 for k in ("next", "skip", "back")}, **{k: 0 for k in ("next", "skip", "back")}}
    with torch.inference_mode():
        for lo in range(0, len(data), CHUNK):
            idx = torch.arange(lo, min(lo + CHUNK, len(data)))
            status = data.status[idx]
            _, ctx = policy.encode(data.state[idx], policy.prefix_tokens(data.instr[idx],
                                                                         data.memories[data.mem_in[idx]]))
            said = policy.status_logits(ctx).argmax(-1)
            normal, new = status == NORMAL, status == NEW_SUBTASK
            counts["normal"] += int(normal.sum())
            counts["normal_kept"] += int((said[normal] == NORMAL).sum())
            counts["new"] += int(new.sum())
            counts["new_found"] += int((said[new] == NEW_SUBTASK).sum())
            rows = new.nonzero().flatten()
            if not len(rows):
                continue
            thoughts = policy.generate_thought([c.rows(rows) for c in ctx], status[rows])
            for j, r in enumerate(idx[rows].tolist()):
                memory = now_subtask(tok.decode(data.memories[data.mem_in[r]].tolist()))
                label = now_subtask(tok.decode(data.memories[data.mem_out[r]].tolist()))
                kind = move(plan, memory, label)
                counts[f"n_{kind}"] += 1
                counts[kind] += int(now_subtask(tok.decode(thoughts[j])) == label)
    return counts


def shares(c: dict) -> dict:
    out = {"normal_rows": c["normal"], "normal_kept": round(c["normal_kept"] / max(c["normal"], 1), 3),
           "new_rows": c["new"], "new_found": round(c["new_found"] / max(c["new"], 1), 3)}
    for k in ("next", "skip", "back"):
        out[f"n_{k}"] = c[f"n_{k}"]
        out[k] = round(c[k] / c[f"n_{k}"], 3) if c[f"n_{k}"] else None
    return out


def trained(checkpoint: str, path: str, cfg, alphas: list[float], family: dict[str, str], relabel: bool = False,
            out: Path | None = None) -> list[str]:
    """Checkpoints fused from an online adapter trained from `checkpoint` on the collection `path` as a
    round of `cfg` would train it (unlabelled rollouts of a labelled family labelled from their states;
    with `relabel`, every rollout of a labelled family), written under `out` (default: a new temporary
    directory)."""
    import tempfile

    from envs.subtasks import LABELLED_FAMILIES
    from sentinel import learn, workers
    from sentinel.checkpoint import read_meta, save_adapter_dir

    execute = read_meta(checkpoint)["policy"]["execute"]
    rolls = [workers.state_labelled(r, family[r.setting], execute)
             if family.get(r.setting) in LABELLED_FAMILIES and (relabel or r.self_labelled) else r
             for r in workers.load_rollouts(path)]
    t0 = time.perf_counter()
    model, _ = learn.train_online_adapter(checkpoint, rolls, cfg.lora, cfg.train, cfg.secl.beta, progress=None,
                                          rows=cfg.collect.rows)
    print(f"trained an online adapter on {len(rolls)} rollouts in {time.perf_counter() - t0:.0f} s", flush=True)
    out = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="thoughts-"))
    online = save_adapter_dir(model, "online", out / "online")
    fused = []
    for a in alphas:
        ckpt, _ = learn.fuse_into_checkpoint(checkpoint, learn.load_with_online(checkpoint, online), a,
                                             cfg.secl.rank_cap, out / f"alpha_{a}", 1, rule=cfg.secl.fusion)
        fused.append(str(ckpt))
    return fused


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.thoughts", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, help="a boundary_successes.npz the checkpoints did not train on")
    ap.add_argument("--checkpoint", action="append", help=f"repeatable; default {SMOKE_CHECKPOINT}")
    ap.add_argument("--grid", default="default", help="the grid that names the rollouts' settings")
    ap.add_argument("--settings", default="", help="only these settings' rollouts (default: every labelled one)")
    ap.add_argument("--train", help="a round's collection to train an online adapter on first (see above)")
    ap.add_argument("--variant", default="default", help="with --train: arm[:field=value,...]")
    ap.add_argument("--alphas", default="", help="with --train: fusion alphas (default: the variant's secl.alpha, 0)")
    ap.add_argument("--relabel", action="store_true", help="with --train: label every rollout of the training "
                    "collection from its states again (today's labeller)")
    ap.add_argument("--out", default=None, help="with --train: keep the online adapter and the fused checkpoints here")
    args = ap.parse_args(argv)
    for name in ("dataset", "train"):
        if getattr(args, name) is not None and not Path(getattr(args, name)).is_file():
            ap.error(f"--{name}: no file {getattr(args, name)!r}")
    cfg = None
    if args.train:
        from bench.train import variant_config
        try:
            cfg = variant_config(args.variant)
            alphas = [float(a) for a in args.alphas.split(",") if a] or [cfg.secl.alpha, 0.0]
        except ValueError as e:
            ap.error(f"--variant/--alphas: {e}")
        if cfg.lora.scope != "all" or any(not 0 <= a <= 1 for a in alphas):
            ap.error(f"--variant must train every layer (lora.scope 'all', got {cfg.lora.scope!r}) and --alphas lie "
                     f"in [0, 1] (got {alphas}): an action-only round leaves the reasoner as it was")

    from envs.ecgen import TASK_PLANS
    from envs.settings import load_grid
    from envs.subtasks import LABELLED_FAMILIES
    from sentinel import workers
    from sentinel.data import build_dataset
    from sentinel.policy import core_policy

    family = {s.name: s.family for s in load_grid(args.grid).settings}
    wanted = [n for n in args.settings.split(",") if n]
    if bad := [n for n in wanted if n not in family]:
        ap.error(f"--settings: not in grid {args.grid!r}: {bad}")
    rolls = [r for r in workers.load_rollouts(args.dataset) if (not wanted or r.setting in wanted)]
    if unknown := sorted({r.setting for r in rolls} - set(family)):
        ap.error(f"--grid {args.grid!r} does not name the dataset's settings {unknown}")
    rolls = [r for r in rolls if family[r.setting] in LABELLED_FAMILIES]
    if not rolls:
        ap.error(f"--dataset/--settings: no rollout of a family with a state labeller in {args.dataset!r}")
    t0 = time.perf_counter()
    ckpts = args.checkpoint or [SMOKE_CHECKPOINT]
    if cfg is not None:
        ckpts += trained(ckpts[0], args.train, cfg, alphas, family, args.relabel,
                         Path(args.out) if args.out else None)
    out_rows = []
    labelled: dict[tuple[str, int], list] = {}    # (family, execute) -> its rollouts labelled from their states
    for ckpt in ckpts:
        policy = core_policy(workers.deployed_policy(ckpt))
        for fam in sorted({family[r.setting] for r in rolls}):
            key = (fam, policy.cfg.execute)
            if key not in labelled:
                labelled[key] = [workers.state_labelled(r, fam, key[1]) for r in rolls if family[r.setting] == fam]
            mine = labelled[key]
            data = build_dataset(mine, policy.tokenizer, policy.cfg, rows="decisions")
            row = {"model": ckpt, "family": fam, "rollouts": len(mine),
                   **shares(read_rows(policy, data, [p.lower() for p in TASK_PLANS[fam]]))}
            out_rows.append(row)
            fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
            print(f"{ckpt} {fam} ({len(mine)} rollouts): monitor keeps {row['normal_kept']:.2f} of "
                  f"{row['normal_rows']} Normal rows, finds {row['new_found']:.2f} of {row['new_rows']} New-subtask "
                  f"rows; thought names the subtask: next {fmt(row['next'])} ({row['n_next']}), skip "
                  f"{fmt(row['skip'])} ({row['n_skip']}), back {fmt(row['back'])} ({row['n_back']})", flush=True)
    out = {"dataset": args.dataset, "rows": out_rows, "minutes": round((time.perf_counter() - t0) / 60, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
