"""The round's videos: submitted before the evaluation, logged after it, and never a failed round."""
from pathlib import Path

import pandas as pd
import pytest

from envs.settings import load_grid
from flows.mlflow_log import MlflowRoundLog
from flows.registry import Deployed
from flows.runs import Round
from sentinel.config import loop_config
from sentinel.secl import videos
from sentinel.secl.adapt import Candidate
from sentinel.video import Video


class FakeClient:
    def __init__(self):
        self.tags: dict[str, str] = {}
        self.files: dict[str, list[str]] = {}

    def set_tag(self, run_id, key, value):
        self.tags[key] = value

    def log_artifacts(self, run_id, local_dir, artifact_path):
        self.files[artifact_path] = sorted(p.name for p in Path(local_dir).iterdir())


class Done:
    def __init__(self, value=None, error=None):
        self.value, self.error = value, error

    def result(self, timeout=None):
        if self.error is not None:
            raise self.error
        return self.value


@pytest.fixture
def round_parts():
    settings = [s for s in load_grid("default").settings if s.name in ("pick_nominal", "stack_nominal")]
    deployed = Deployed("3", 2, "ckpt-a", "da", "runs:/a", pd.DataFrame(), {})
    candidate = Candidate("ckpt-b", "db", "runs:/b", {})
    client, cfg = FakeClient(), loop_config("default")
    log = MlflowRoundLog(client, Round("run", 3, "parent"), deployed, cfg)
    return client, log, deployed, candidate, settings, cfg


def video(name: str, success: bool) -> Video:
    return Video(name, 0, success, 10, 5, 0.1, b"mp4")


def test_videos_are_submitted_longest_first_and_logged_in_settings_order(round_parts):
    client, log, deployed, candidate, settings, cfg = round_parts
    submitted = []

    class FakeExecutor:
        def submit(self, kind, models, setting, seed, rollout):
            assert kind == "video" and models == [deployed.model, candidate.model] and seed == setting.seed
            submitted.append(setting.name)
            return Done([video(setting.name, True), video(setting.name, False)])

    pending = videos.submit(FakeExecutor(), deployed.model, candidate.model, settings, cfg.rollout, log)
    assert submitted == ["stack_nominal", "pick_nominal"]  # 100-step stack episodes before 50-step picks
    assert videos.finish(pending, settings, cfg.timeouts.task_s, log) == 4
    assert client.files["videos"] == ["pick_nominal__after__failure.mp4", "pick_nominal__before-v3__success.mp4",
                                      "stack_nominal__after__failure.mp4", "stack_nominal__before-v3__success.mp4"]
    assert "secl.video_error" not in client.tags


def test_a_video_that_cannot_be_submitted_is_a_tagged_warning(round_parts):
    client, log, deployed, candidate, settings, cfg = round_parts

    class Broken:
        def submit(self, kind, **args):
            raise RuntimeError("no renderer")

    assert videos.submit(Broken(), deployed.model, candidate.model, settings, cfg.rollout, log) is None
    assert videos.finish(None, settings, cfg.timeouts.task_s, log) == 0
    assert client.tags["secl.video_error"] == "RuntimeError: no renderer" and not client.files


def test_a_video_task_that_fails_is_a_tagged_warning_and_logs_nothing(round_parts):
    client, log, deployed, candidate, settings, cfg = round_parts
    pending = [Done([video("pick_nominal", True)] * 2), Done(error=TimeoutError("video-stack_nominal hung"))]
    assert videos.finish(pending, settings, cfg.timeouts.task_s, log) == 0
    assert client.tags["secl.video_error"] == "TimeoutError: video-stack_nominal hung" and not client.files
