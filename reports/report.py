"""Write the HTML report of an experiment (all its lineages, or some) to a directory."""
from __future__ import annotations

from pathlib import Path

from mlflow.tracking import MlflowClient

from reports import gather, html

FILENAME = "secl_report.html"


def write(client: MlflowClient, experiment: str, out_dir: str | Path, alias: str = "deployed",
          lineages: list[str] | None = None, videos: bool = True) -> Path:
    """Gather from the tracking server and write `out_dir/secl_report.html`; returns its path."""
    report = gather.gather(client, experiment, alias, lineages, videos)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / FILENAME
    path.write_text(html.render(report), encoding="utf-8")
    return path
