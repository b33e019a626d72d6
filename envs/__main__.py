"""Command line: inspect grids and measure the scripted expert.

    python -m envs list [GRID]                       # table of a grid's settings
    python -m envs expert [GRID] [--episodes N] [--setting NAME ...]   # expert success per setting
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m envs", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p_list = sub.add_parser("list", help="print the settings of a grid")
    p_list.add_argument("grid", nargs="?", default="default", help="grid name or YAML path (default: default)")
    p_exp = sub.add_parser("expert", help="run the scripted expert on a grid's settings (CPU)")
    p_exp.add_argument("grid", nargs="?", default="default", help="grid name or YAML path (default: default)")
    p_exp.add_argument("--episodes", type=int, default=None, help="episodes per setting (default: each setting's)")
    p_exp.add_argument("--setting", action="append", default=[], help="only this setting (repeatable)")
    args = parser.parse_args(argv)
    try:
        grid = load_grid(args.grid)
    except SettingsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.command == "list":
        print(list_grid(grid))
    else:
        print(expert_report(grid, args.episodes, args.setting))
    return 0


if __name__ == "__main__":
    sys.exit(main())
