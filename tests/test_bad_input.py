"""Bad input fails before any simulation or training, names the field and value, and leaves
no MLflow runs or model versions behind."""
from __future__ import annotations

import pytest
from mlflow.tracking import MlflowClient
from pydantic import ValidationError

from envs.ecgen import ECGenConfig
from envs.settings import SettingsError
from flows.pretrain import pretrain
from flows.secl import secl
from sentinel import tracking
from sentinel.config import LoopConfig, SECLConfig, TrackingConfig


@pytest.fixture
def store(tmp_path, sqlite_uri) -> TrackingConfig:
    uri = sqlite_uri(tmp_path)
    MlflowClient(uri, uri).create_experiment("bad", artifact_location=str(tmp_path / "artifacts"))
    return TrackingConfig(tracking_uri=uri, experiment="bad", model_name="bad-policy")


def nothing_logged(store: TrackingConfig) -> bool:
    c = MlflowClient(store.tracking_uri, store.tracking_uri)
    exp = c.get_experiment_by_name("bad")
    return not c.search_runs([exp.experiment_id]) and not c.search_model_versions(f"name = '{store.model_name}'")


def write(tmp_path, text: str) -> str:
    p = tmp_path / "grid.yaml"
    p.write_text(text)
    return str(p)


def test_yaml_that_does_not_parse(tmp_path, store):
    with pytest.raises(SettingsError, match="grid.yaml"):
        secl.fn("default", dict(grid=write(tmp_path, "name: x\nsettings: [\n  - {name: a"),
                                tracking=store.model_dump()))
    assert nothing_logged(store)


def test_unknown_env_id(tmp_path, store):
    grid = write(tmp_path, "name: x\nsettings:\n  - {name: a, family: pick_cube, env_id: PickCub-v1}\n")
    with pytest.raises(SettingsError, match="env_id.*PickCub-v1"):
        secl.fn("default", dict(grid=grid, tracking=store.model_dump()))
    assert nothing_logged(store)


def test_duplicate_setting_name(tmp_path, store):
    grid = write(tmp_path, "name: x\nsettings:\n  - {name: a, family: pick_cube}\n  - {name: a, family: push_cube}\n")
    with pytest.raises(SettingsError, match="duplicate.*'a'"):
        secl.fn("default", dict(grid=grid, tracking=store.model_dump()))
    assert nothing_logged(store)


def test_non_positive_episodes(tmp_path, store):
    grid = write(tmp_path, "name: x\nsettings:\n  - {name: a, family: pick_cube, episodes: 0}\n")
    with pytest.raises(SettingsError, match="episodes"):
        secl.fn("default", dict(grid=grid, tracking=store.model_dump()))
    with pytest.raises(ValidationError, match="eval_episodes"):
        LoopConfig(eval_episodes=-3)


@pytest.mark.parametrize("kw,field", [(dict(tau_low=0.9, tau_high=0.2), "tau_low"), (dict(tau_high=1.2), "tau_high"),
                                      (dict(alpha=1.5), "alpha")])
def test_bad_secl_hyper_parameters(kw, field):
    with pytest.raises(ValidationError, match=field):
        SECLConfig(**kw)


@pytest.mark.server  # the flow reaches Prefect's API (heartbeat check): an ephemeral server starts
def test_alias_that_names_no_model(store):
    with pytest.raises(tracking.TrackingError,
                       match="alias 'deployed' names no version of registered model 'bad-policy'"):
        secl.fn("default", dict(grid="smoke", tracking=store.model_dump()))
    assert nothing_logged(store)


def test_unreachable_tracking_server(store):
    cfg = store.model_copy(update={"tracking_uri": "http://127.0.0.1:9"})
    with pytest.raises(tracking.TrackingError, match="cannot reach the MLflow tracking server at 'http://127.0.0.1:9'"):
        secl.fn("default", dict(grid="smoke", tracking=cfg.model_dump()))
    with pytest.raises(tracking.TrackingError, match="tracking_uri"):
        pretrain.fn("default", dict(grid="smoke", tracking=cfg.model_dump()))


def test_pretrain_checkpoint_that_does_not_exist(store, tmp_path):
    with pytest.raises(ValueError, match="checkpoint.*nowhere"):
        pretrain.fn("default", dict(grid="smoke", checkpoint=str(tmp_path / "nowhere"), tracking=store.model_dump()))
    assert nothing_logged(store)


def test_pretrain_data_setting_not_in_grid(store):
    with pytest.raises(ValueError, match="data_settings.*'nope'"):
        pretrain.fn("default", dict(grid="smoke", data_settings=["nope"], tracking=store.model_dump()))
    assert nothing_logged(store)


def test_pretrain_semantic_errors_need_a_distractor(store):
    changes = {"grid": "smoke", "data_settings": ["pick_nominal"], "ecgen.error_types": ["semantic"],
               "tracking": store.model_dump()}
    with pytest.raises(ValueError, match="pick_nominal.*semantic|semantic.*pick_nominal"):
        pretrain.fn("default", changes)
    assert nothing_logged(store)


def test_unknown_error_type_is_named():
    with pytest.raises(ValueError, match="bogus"):
        ECGenConfig(error_types=["bogus"])
