"""The round's videos: submitted before the evaluation, logged after it, and never a failed round."""
from pathlib import Path

import pandas as pd
import pytest

from envs.settings import load_grid
from flows import stages
from sentinel.config import loop_config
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
    deployed = stages.Deployed("3", 2, "ckpt-a", "da", "runs:/a", pd.DataFrame(), {})
    candidate = stages.Candidate("ckpt-b", "db", "runs:/b", {})
    return stages.Round("run", 3, "parent"), deployed, candidate, settings, loop_config("default")


def video(name: str, success: bool) -> Video:
    return Video(name, 0, success, 10, 5, 0.1, b"mp4")


def test_videos_are_submitted_longest_first_and_logged_in_settings_order(round_parts, monkeypatch):
    rnd, deployed, candidate, settings, cfg = round_parts
    submitted = []

    class FakeTask:
        def submit(self, checkpoints, digests, setting, seed, *rest):
            submitted.append(setting.name)
            return Done([video(setting.name, True), video(setting.name, False)])

    monkeypatch.setattr(stages.tasks, "bounded", lambda task_, timeout_s: FakeTask())
    client = FakeClient()
    pending = stages.submit_videos(client, rnd, deployed, candidate, settings, cfg)
    assert submitted == ["stack_nominal", "pick_nominal"]  # 100-step stack episodes before 50-step picks
    assert stages.log_videos(client, rnd, deployed, settings, pending, cfg) == 4
    assert client.files["videos"] == ["pick_nominal__after__failure.mp4", "pick_nominal__before-v3__success.mp4",
                                      "stack_nominal__after__failure.mp4", "stack_nominal__before-v3__success.mp4"]
    assert "secl.video_error" not in client.tags


def test_a_video_that_cannot_be_submitted_is_a_tagged_warning(round_parts, monkeypatch):
    rnd, deployed, candidate, settings, cfg = round_parts

    def broken(task_, timeout_s):
        raise RuntimeError("no renderer")

    monkeypatch.setattr(stages.tasks, "bounded", broken)
    client = FakeClient()
    assert stages.submit_videos(client, rnd, deployed, candidate, settings, cfg) is None
    assert stages.log_videos(client, rnd, deployed, settings, None, cfg) == 0
    assert client.tags["secl.video_error"] == "RuntimeError: no renderer" and not client.files


def test_a_video_task_that_fails_is_a_tagged_warning_and_logs_nothing(round_parts):
    rnd, deployed, candidate, settings, cfg = round_parts
    client = FakeClient()
    pending = [Done([video("pick_nominal", True)] * 2), Done(error=TimeoutError("video-stack_nominal hung"))]
    assert stages.log_videos(client, rnd, deployed, settings, pending, cfg) == 0
    assert client.tags["secl.video_error"] == "TimeoutError: video-stack_nominal hung" and not client.files
