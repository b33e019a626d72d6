"""Typed settings: one `Setting` is one task configuration the pipeline evaluates and learns on.

A `SettingsGrid` is a named list of settings, loaded from YAML. `load_grid("default")` reads
the grid shipped in `envs/grids/default.yaml`; any other argument is a path to a YAML file:

    name: my_grid
    defaults:            # optional, merged into every setting (a setting's own value wins)
      episodes: 20
      seed: 0
      max_episode_steps: 50
    settings:
      - name: pick_small_cube
        family: pick_cube          # env_id defaults to the family's SECL variant
        env_kwargs: {cube_half_size: 0.015}
        wrappers:
          - {name: action_disturbance, kwargs: {prob: 0.05, magnitude: 0.1}}
"""
from __future__ import annotations

import difflib
import functools
import inspect
import re
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from envs.families import INSTRUCTIONS, SECL_ENV_IDS, Family
from envs.seeds import MAX_EPISODES, SETTING_SEED_LIMIT
from envs.wrappers import WRAPPER_PARAMS

__all__ = ["GRIDS_DIR", "GridDefaults", "Setting", "SettingsError", "SettingsGrid", "WrapperSpec",
           "available_grids", "load_grid"]

GRIDS_DIR = Path(__file__).parent / "grids"
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
RESERVED_ENV_KWARGS = frozenset(
    {"obs_mode", "reward_mode", "control_mode", "sim_backend", "num_envs", "render_mode", "max_episode_steps"}
)
"""gym.make arguments that `make_env` sets itself; a setting may not override them."""


class SettingsError(ValueError):
    """A grid file that cannot be read or names an unknown grid."""


def _suggest(value: str, choices: list[str]) -> str:
    close = difflib.get_close_matches(value, choices, n=3, cutoff=0.5)
    return f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""


@functools.lru_cache(maxsize=1)
def _registry() -> dict[str, Any]:
    """ManiSkill's env registry, with the SECL variants registered."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    import envs.variants  # noqa: F401  (registers SECL-*-v1)

    return REGISTERED_ENVS


def _accepted_kwargs(cls: type) -> set[str]:
    """Constructor keyword names of `cls`, following **kwargs up the MRO."""
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(vars(klass)["__init__"]).parameters.values()
        names |= {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            break
    return names - {"self"}


class WrapperSpec(BaseModel):
    """A wrapper applied on top of the state observation (see `envs.wrappers`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: Literal["action_disturbance", "observation_noise"] = Field(
        ..., description="Which wrapper: Sentinel-VLA action disturbance or Gaussian observation noise."
    )
    kwargs: dict[str, Any] = Field(default_factory=dict, description="Constructor arguments of the wrapper.")

    @model_validator(mode="after")
    def _check_kwargs(self) -> WrapperSpec:
        try:
            WRAPPER_PARAMS[self.name].model_validate(self.kwargs)
        except ValidationError as e:
            problems = "; ".join(f"{'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors())
            raise ValueError(f"wrappers: bad kwargs {self.kwargs!r} for {self.name!r}: {problems}") from None
        return self


class Setting(BaseModel):
    """One task configuration: a ManiSkill env, its knobs, wrappers and evaluation budget."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(..., description="Unique identifier (lowercase letters, digits, '_'), used in file and metric "
                      "names.")
    family: Family = Field(..., description="Task family; fixes the instruction, the expert and the observation "
                           "adapter.")
    env_id: str = Field("", description="Registered ManiSkill env id; empty means the family's SECL variant "
                        "(SECL-<Task>-v1).")
    env_kwargs: dict[str, Any] = Field(default_factory=dict, description="Task knobs passed to gym.make "
                                       "(cube_half_size, spawn_half_size, goal_thresh/goal_radius, cube_density, "
                                       "distractor, robot_init_qpos_noise).")
    wrappers: list[WrapperSpec] = Field(default_factory=list, description="Wrappers applied, in order, on top of the "
                                        "state observation.")
    episodes: int = Field(20, description="Number of evaluation episodes (at most 10,000: the dev seed namespace "
                          "holds every evaluation, its top-ups and the gate's extensions).")
    seed: int = Field(0, description="The setting's base seed: every env seed of the setting is this plus an offset "
                      "in a stage's seed namespace (`envs.seeds`; the dev evaluation's episode i: seed + i). "
                      "Below 2**20.")
    max_episode_steps: int = Field(50, description="Time limit (control steps at 20 Hz).")

    @field_validator("name")
    @classmethod
    def _check_name(cls, v: str) -> str:
        if not _NAME_RE.match(v):
            raise ValueError(f"name must match {_NAME_RE.pattern} (identifier-like, lowercase), got {v!r}")
        return v

    @model_validator(mode="before")
    @classmethod
    def _default_env_id(cls, data: Any) -> Any:
        if isinstance(data, dict) and not data.get("env_id") and data.get("family") in SECL_ENV_IDS:
            data = {**data, "env_id": SECL_ENV_IDS[data["family"]]}
        return data

    @model_validator(mode="after")
    def _check(self) -> Setting:
        who = f"for setting {self.name!r}"
        for field in ("episodes", "max_episode_steps"):
            if getattr(self, field) <= 0:
                raise ValueError(f"{field} must be > 0, got {getattr(self, field)} {who}")
        if not 0 <= self.seed < SETTING_SEED_LIMIT:
            raise ValueError(f"seed must be in [0, {SETTING_SEED_LIMIT}), got {self.seed} {who}")
        if self.episodes > MAX_EPISODES:
            raise ValueError(f"episodes must be <= {MAX_EPISODES}, got {self.episodes} {who}")
        registry = _registry()
        if self.env_id not in registry:
            raise ValueError(
                f"env_id {self.env_id!r} is not a registered ManiSkill env {who}"
                + _suggest(self.env_id, sorted(registry))
            )
        from envs.variants import BASE_CLASSES

        env_cls = registry[self.env_id].cls
        if not issubclass(env_cls, BASE_CLASSES[self.family]):
            raise ValueError(
                f"env_id {self.env_id!r} is not a {self.family} task (not derived from "
                f"{BASE_CLASSES[self.family].__name__}) {who}"
            )
        accepted = _accepted_kwargs(env_cls) - RESERVED_ENV_KWARGS
        for key in self.env_kwargs:
            if key in RESERVED_ENV_KWARGS:
                raise ValueError(f"env_kwargs key {key!r} is set by make_env and may not be overridden {who}")
            if key not in accepted:
                raise ValueError(
                    f"env_kwargs key {key!r} is not accepted by {self.env_id} {who}" + _suggest(key, sorted(accepted))
                )
        return self

    @property
    def instruction(self) -> str:
        """The family's language instruction."""
        return INSTRUCTIONS[self.family]

    def episode_seed(self, i: int) -> int:
        """Seed of episode i."""
        return self.seed + i

    def knobs(self) -> str:
        """A short human-readable summary of the non-default knobs and wrappers."""
        parts = [f"{k}={v}" for k, v in self.env_kwargs.items()]
        parts += [f"{w.name}({', '.join(f'{k}={v}' for k, v in w.kwargs.items())})" for w in self.wrappers]
        return " ".join(parts) or "nominal"


class GridDefaults(BaseModel):
    """Grid-level defaults merged into every setting of a YAML grid (a setting's own value wins)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    episodes: int | None = Field(None, description="Default number of evaluation episodes.")
    seed: int | None = Field(None, description="Default seed of episode 0.")
    max_episode_steps: int | None = Field(None, description="Default time limit.")


class SettingsGrid(BaseModel):
    """A named list of settings with unique names."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(..., description="Grid name (the YAML file's stem for shipped grids).")
    settings: list[Setting] = Field(..., min_length=1, description="The settings, in evaluation order.")

    @model_validator(mode="after")
    def _unique_names(self) -> SettingsGrid:
        seen: set[str] = set()
        for s in self.settings:
            if s.name in seen:
                raise ValueError(f"settings: duplicate setting name {s.name!r} in grid {self.name!r}")
            seen.add(s.name)
        return self

    def __getitem__(self, name: str) -> Setting:
        for s in self.settings:
            if s.name == name:
                return s
        raise KeyError(f"no setting {name!r} in grid {self.name!r}" + _suggest(name, [s.name for s in self.settings]))

    @property
    def families(self) -> list[str]:
        """Families covered, in first-appearance order."""
        return list(dict.fromkeys(s.family for s in self.settings))


def available_grids() -> list[str]:
    """Names of the grids shipped in envs/grids/."""
    return sorted(p.stem for p in GRIDS_DIR.glob("*.yaml"))


def _resolve(name_or_path: str) -> Path:
    if name_or_path.endswith((".yaml", ".yml")) or "/" in name_or_path:
        return Path(name_or_path)
    path = GRIDS_DIR / f"{name_or_path}.yaml"
    if not path.exists():
        grids = available_grids()
        raise SettingsError(
            f"unknown grid {name_or_path!r}{_suggest(name_or_path, grids)} (available: {', '.join(grids)})"
        )
    return path


def load_grid(name_or_path: str) -> SettingsGrid:
    """Load a shipped grid by name ("default", "smoke") or a YAML grid file by path."""
    path = _resolve(name_or_path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise SettingsError(f"grid file {str(path)!r} does not exist") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise SettingsError(f"{path}:{where}: not valid YAML: {getattr(e, 'problem', e)}") from None
    if not isinstance(raw, dict) or "settings" not in raw:
        raise SettingsError(f"{path}: a grid file is a mapping with 'settings' (and optional 'name', 'defaults')")
    try:
        defaults = GridDefaults.model_validate(raw.get("defaults") or {}).model_dump(exclude_none=True)
        settings = raw["settings"]
        if not isinstance(settings, list):
            raise SettingsError(f"{path}: 'settings' must be a list, got {type(settings).__name__}")
        merged = [{**defaults, **s} if isinstance(s, dict) else s for s in settings]
        return SettingsGrid(name=raw.get("name", path.stem), settings=merged)
    except ValidationError as e:
        raise SettingsError(f"{path}: {_describe(e)}") from e


def _describe(error: ValidationError) -> str:
    """One line per problem: 'settings.3.episodes: must be ...'."""
    lines = []
    for err in error.errors():
        loc = ".".join(map(str, err["loc"])) or "grid"
        lines.append(f"{loc}: {err['msg'].removeprefix('Value error, ')}")
    return "; ".join(lines)
