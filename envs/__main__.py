"""Command line: inspect grids and measure the scripted expert.

    python -m envs list [GRID]                       # table of a grid's settings
    python -m envs expert [GRID] [--episodes N] [--setting NAME ...]   # expert success per setting
    python -m envs ecgen --grid ecgen --episodes 40 --out DIR [--workers 2] [--error-fraction F]
                                                     # EC-Gen error-recovery data (envs.ecgen_data)
"""
from __future__ import annotations

import argparse
import sys

from envs.settings import SettingsError, SettingsGrid, load_grid


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *map(fmt, rows)])


def list_grid(grid: SettingsGrid) -> str:
    rows = [[s.name, s.family, s.env_id, s.knobs(), str(s.episodes)] for s in grid.settings]
    return f"grid {grid.name}: {len(rows)} settings\n" + _table(rows, ["name", "family", "env_id", "knobs", "episodes"])


def expert_report(grid: SettingsGrid, episodes: int | None, only: list[str]) -> str:
    from envs.rollout import evaluate_expert

    rows = []
    for s in grid.settings:
        if only and s.name not in only:
            continue
        results = evaluate_expert(s, episodes)
        n, ok = len(results), sum(r.success for r in results)
        rows.append([
            s.name, s.family, f"{ok}/{n}", f"{100 * ok / n:.0f}%",
            f"{sum(r.steps for r in results) / n:.1f}", f"{sum(r.seconds for r in results) / n:.2f}",
        ])
        print(f"  {s.name}: {ok}/{n}", file=sys.stderr, flush=True)
    return _table(rows, ["name", "family", "success", "rate", "mean_steps", "s/episode"])


def ecgen_command(grid: SettingsGrid, args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from envs.ecgen import ECGenConfig
    from envs.ecgen_data import generate

    overrides = {"error_fraction": args.error_fraction, "seed": args.seed,
                 "error_types": tuple(args.error_types.split(",")) if args.error_types else None}
    try:
        cfg = ECGenConfig(**{k: v for k, v in overrides.items() if v is not None})
        settings = [grid[n] for n in args.setting] if args.setting else grid.settings
        generate(settings, args.episodes, cfg, args.out, workers=args.workers)
    except (ValidationError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m envs", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_list = sub.add_parser("list", help="print the settings of a grid")
    p_list.add_argument("grid", nargs="?", default="default", help="grid name or YAML path (default: default)")
    p_exp = sub.add_parser("expert", help="run the scripted expert on a grid's settings (CPU)")
    p_exp.add_argument("grid", nargs="?", default="default", help="grid name or YAML path (default: default)")
    p_exp.add_argument("--episodes", type=int, default=None, help="episodes per setting (default: each setting's)")
    p_exp.add_argument("--setting", action="append", default=[], help="only this setting (repeatable)")
    p_ec = sub.add_parser("ecgen", help="generate EC-Gen error-recovery data for a grid's settings (CPU)")
    p_ec.add_argument("--grid", default="ecgen", help="grid name or YAML path (default: ecgen)")
    p_ec.add_argument("--episodes", type=int, default=40, help="episode attempts per setting (default: 40)")
    p_ec.add_argument("--out", required=True, help="output directory (completed shards in it are reused)")
    p_ec.add_argument("--workers", type=int, default=2, help="worker processes (default: 2)")
    p_ec.add_argument("--error-fraction", type=float, default=None, help="share of episodes with an injected error")
    p_ec.add_argument("--error-types", default=None, help="comma-separated subset of gripper,pose,semantic")
    p_ec.add_argument("--seed", type=int, default=None, help="EC-Gen seed (default: 0)")
    p_ec.add_argument("--setting", action="append", default=[], help="only this setting (repeatable)")
    args = parser.parse_args(argv)
    try:
        grid = load_grid(args.grid)
    except SettingsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.command == "list":
        print(list_grid(grid))
    elif args.command == "ecgen":
        return ecgen_command(grid, args)
    else:
        print(expert_report(grid, args.episodes, args.setting))
    return 0


if __name__ == "__main__":
    sys.exit(main())
