"""Overrides of a named profile: "this profile, with these fields changed".

    loop_config("default", {"secl.alpha": 0.3})               # Python, Prefect's -p overrides='{...}'
    python -m bench.secl --profile default --set secl.alpha=0.3   # every CLI (value parsed as YAML)

Dotted keys (`secl.alpha`) and nested dicts (`{"secl": {"alpha": 0.3}}`) both name fields of the
profile's config tree; they are merged onto the profile's complete values, so every field not
named keeps the profile's value (never a class default). A key that names no field is refused
with the nearest valid name; a value the field refuses is an error naming the field and the
value. Nothing here knows the config classes: it walks any pydantic model.
"""
from __future__ import annotations

import argparse
import difflib
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar, get_args

import yaml
from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound=BaseModel)
Overrides = Mapping[str, Any] | Iterable[str] | None


def parse_assignments(items: Iterable[str]) -> dict[str, Any]:
    """`["secl.alpha=0.3", "gate.enabled=false"]` -> `{"secl.alpha": 0.3, "gate.enabled": False}`
    (each value parsed as YAML, so numbers, booleans, null and lists keep their types)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"overrides: expected KEY=VALUE (e.g. secl.alpha=0.3), got {item!r}")
        try:
            out[key.strip()] = yaml.safe_load(value) if value.strip() else ""
        except yaml.YAMLError as e:
            raise ValueError(f"overrides: {key.strip()}={value!r} is not a YAML value: {e}") from None
    return out


def as_mapping(overrides: Overrides) -> dict[str, Any]:
    """Overrides as a mapping: a mapping stays one, a list of `KEY=VALUE` strings is parsed."""
    if overrides is None:
        return {}
    if isinstance(overrides, Mapping):
        return dict(overrides)
    if isinstance(overrides, str):
        raise ValueError(f"overrides: expected a mapping or a list of KEY=VALUE strings, got the string {overrides!r}")
    return parse_assignments(overrides)


def section(overrides: Mapping[str, Any], name: str) -> dict[str, Any]:
    """The dotted keys of `overrides` under `name.`, without the prefix: the fields of one config
    section (`section(NO_STATE_LABELS, "collect")` -> keyword arguments of `CollectConfig`)."""
    return {k.removeprefix(f"{name}."): v for k, v in overrides.items() if k.startswith(f"{name}.")}


def model_of(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model a field holds (`SECLConfig`, or `X | None`), else None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    models = [a for a in get_args(annotation) if isinstance(a, type) and issubclass(a, BaseModel)]
    return models[0] if len(models) == 1 else None


def field_names(model: type[BaseModel], prefix: str = "") -> list[str]:
    """Every dotted field name of a config tree (groups and their leaves)."""
    names = []
    for name, info in model.model_fields.items():
        names.append(prefix + name)
        sub = model_of(info.annotation)
        if sub is not None:
            names += field_names(sub, f"{prefix}{name}.")
    return names


def _nest(model: type[BaseModel], overrides: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """Dotted keys expanded into nested dicts, each key checked against the model's fields."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        head, _, rest = str(key).partition(".")
        full = where + str(key)
        info = model.model_fields.get(head)
        if info is None:
            known = field_names(model)
            near = difflib.get_close_matches(full, [where + k for k in known], n=1, cutoff=0.6)
            hint = f"; did you mean '{near[0]}'?" if near else ""
            raise ValueError(f"overrides: unknown key '{full}'{hint} (the fields of this config: "
                             f"`python -m sentinel.config show`)")
        sub = model_of(info.annotation)
        if isinstance(value, BaseModel):
            value = value.model_dump()
        if rest or (sub is not None and isinstance(value, Mapping)):
            if sub is None:
                raise ValueError(f"overrides: '{where + head}' is a value, not a group; '{full}' names nothing")
            value = _nest(sub, {rest: value} if rest else value, f"{where}{head}.")
        if isinstance(out.get(head), dict) and isinstance(value, dict):
            value = _merge(out[head], value)
        out[head] = value
    return out


def _merge(base: dict[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in changes.items():
        out[k] = _merge(out[k], v) if isinstance(out.get(k), dict) and isinstance(v, dict) else v
    return out


def _describe(error: ValidationError) -> str:
    lines = []
    for e in error.errors():
        loc = ".".join(str(p) for p in e["loc"])
        if e["type"] == "value_error":  # a validator's own message names the fields and values
            lines.append(f"{loc}: {e['msg']}" if loc else e["msg"])
        else:
            lines.append(f"{loc}={e['input']!r}: {e['msg']}")
    return "; ".join(lines)


def apply(config: M, overrides: Overrides) -> M:
    """`config` with `overrides` merged onto its complete values, validated as a whole."""
    changes = _nest(type(config), as_mapping(overrides))
    if not changes:
        return config
    try:
        return type(config).model_validate(_merge(config.model_dump(), changes))
    except ValidationError as e:
        raise ValueError(f"overrides: {_describe(e)}") from None


def flat(overrides: Overrides, model: type[BaseModel]) -> dict[str, Any]:
    """Overrides as dotted leaf keys (what a run records as its `secl.overrides` tag)."""
    def walk(d: Mapping[str, Any], prefix: str) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            out |= walk(v, f"{prefix}{k}.") if isinstance(v, dict) and v else {prefix + k: v}
        return out
    return walk(_nest(model, as_mapping(overrides)), "")


def add_arguments(parser: argparse.ArgumentParser, profiles: list[str], default: str = "default") -> None:
    """`--profile NAME` and repeatable `--set KEY=VALUE`, the same on every CLI."""
    parser.add_argument("--profile", default=default, choices=profiles, help="named config profile")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="change one field of the profile, e.g. --set secl.alpha=0.3 (repeatable; YAML values)")
