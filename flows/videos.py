"""The round's videos in MLflow: the MP4s of `sentinel.secl.videos`' jobs in the round run's
`videos/` (`<setting>__before-v<k>__<outcome>.mp4`, `<setting>__after__<outcome>.mp4`); a video
that cannot be made is tag `secl.video_error` and a warning, never a failed round."""
from __future__ import annotations

import tempfile
from pathlib import Path

from mlflow.tracking import MlflowClient

from flows.runs import Round


def log_videos(client: MlflowClient, rnd: Round, deployed_version: str, settings: list, results: list) -> int:
    n = 0
    with tempfile.TemporaryDirectory() as tmp:
        for s, videos in zip(settings, results):
            for label, v in zip((f"before-v{deployed_version}", "after"), videos):
                path = Path(tmp) / f"{s.name}__{label}__{'success' if v.success else 'failure'}.mp4"
                path.write_bytes(v.mp4)
                n += 1
        client.log_artifacts(rnd.run_id, tmp, "videos")
    print(f"videos: {n} episodes of {len(settings)} boundary settings logged to videos/")
    return n


def video_error(client: MlflowClient, rnd: Round, e: Exception) -> None:
    client.set_tag(rnd.run_id, "secl.video_error", f"{type(e).__name__}: {e}"[:4000])
    print(f"WARNING: no videos this round ({type(e).__name__}: {e})")
