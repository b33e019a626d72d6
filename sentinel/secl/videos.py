"""The round's videos: the first held-out episode of each boundary setting, deployed model then
candidate (sentinel/video.py). Submitted just before the evaluation, so these long jobs (a
worker's first rendering env takes seconds to start) run beside it rather than after it. A video
that cannot be made is a warning (`log.video_error`), never a failed round."""
from __future__ import annotations

from envs.settings import Setting
from sentinel.config import RolloutConfig
from sentinel.secl.executor import Executor, Model, gather, submit_all
from sentinel.secl.log import RoundLog


def submit(executor: Executor, deployed: Model, candidate: Model, settings: list[Setting],
           rollout: RolloutConfig | None, log: RoundLog) -> list | None:
    """One `video` job per setting; None where they cannot be submitted."""
    try:
        return submit_all(executor, "video", [dict(models=[deployed, candidate], setting=s, seed=s.seed,
                                                   rollout=rollout) for s in settings])
    except Exception as e:  # noqa: BLE001
        log.video_error(e)
        return None


def finish(pending: list | None, settings: list[Setting], timeout_s: float, log: RoundLog) -> int:
    """Wait for `submit`'s jobs and hand their MP4s to `log`; the number of videos logged."""
    if pending is None:
        return 0
    try:
        results = gather(pending, timeout_s)
    except Exception as e:  # noqa: BLE001
        log.video_error(e)
        return 0
    return log.videos(settings, results) or 0
