"""The layers: envs <- sentinel <- {flows, reports, bench}. No module imports a layer above its
own (function-level imports included), so the core runs without Prefect's flows, the report or
the benchmarks, and there is no cycle between packages."""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ALLOWED = {  # package -> the project packages it may import
    "envs": {"envs"},
    "sentinel": {"envs", "sentinel"},
    "reports": {"envs", "sentinel", "reports"},
    "flows": {"envs", "sentinel", "reports", "flows"},
    "bench": {"envs", "sentinel", "reports", "flows", "bench"},
}


def imported_packages(path: Path) -> set[tuple[str, int]]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {(a.name.split(".")[0], node.lineno) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add((node.module.split(".")[0], node.lineno))
    return out


def test_no_module_imports_a_layer_above_its_own():
    bad = []
    for package, allowed in ALLOWED.items():
        for path in sorted((REPO / package).rglob("*.py")):
            for name, line in imported_packages(path):
                if name in ALLOWED and name not in allowed:
                    bad.append(f"{path.relative_to(REPO)}:{line} imports {name}")
    assert not bad, "\n".join(bad)


def test_bench_uses_no_flow_internals_but_the_flows_themselves():
    """bench/ may run a flow (`flows.secl.secl`, `flows.pretrain.pretrain`, `flows.ablation`) as a
    user does and read the ablation's public table of arms, but measures with the core's functions,
    not a flow's private helpers."""
    bad = []
    for path in sorted((REPO / "bench").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("flows"):
                names = {a.name for a in node.names}
                if node.module not in ("flows.secl", "flows.pretrain", "flows.ablation") or \
                        names - {"secl", "pretrain", "ablation", "ARMS", "ARM_CHANGES", "check_arms"}:
                    bad.append(f"{path.relative_to(REPO)}:{node.lineno} from {node.module} import {sorted(names)}")
    assert not bad, "\n".join(bad)
