"""Data files shipped with BronchoConsole, and the config reading both processes use.

Files are found next to this module, which holds for a checkout, an installed wheel and a
PyInstaller bundle alike (the spec copies this folder whole).
"""

from __future__ import annotations

import re
import tomllib
import typing
from pathlib import Path
from typing import Annotated, Any, TypeVar

import msgspec

T = TypeVar("T")

HERE = Path(__file__).resolve().parent


class ConfigError(ValueError):
    """A configuration problem; the message names the offending key."""


def path(name: str) -> Path:
    p = HERE / name
    if not p.exists():
        raise FileNotFoundError(f"resource {name!r} not found in {HERE}")
    return p


def load_toml(file: str | Path) -> dict[str, Any]:
    try:
        with open(file, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{file}: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config {file}: {exc.strerror}") from None


def merge(defaults: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Defaults updated by overrides, table by table (what each key may hold is `convert`'s to check)."""
    merged = dict(defaults)
    for key, value in overrides.items():
        default = defaults.get(key)
        merged[key] = merge(default, value) if isinstance(default, dict) and isinstance(value, dict) else value
    return merged


Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Vector = Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]  # [x, y, z]


class ConfigSection(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A table of a config file: its keys' types and ranges in its annotations (read by `convert`)."""


def _dotted(*parts: str) -> str:
    return ".".join(part for part in parts if part)


def located(exc: msgspec.ValidationError) -> tuple[str, str]:
    """msgspec's validation error as (the field's dotted path, the problem); a missing field is
    named itself, with the problem "missing"; a Struct's own check raises "key: problem"."""
    problem, _, at = str(exc).partition(" - at `$")
    field = at.rstrip("`").lstrip(".")
    missing = re.fullmatch(r"Object missing required field `(.+)`", problem)
    if missing:
        return _dotted(field, missing[1]), "missing"
    own = re.fullmatch(r"([\w.]+): (.+)", problem)
    if own:
        return _dotted(field, own[1]), own[2]
    return field, problem[0].lower() + problem[1:]


def convert(raw: dict[str, Any], kind: type[T], where: str = "") -> T:
    """`raw` as `kind`, a ConfigSection (an int is taken where a float is asked for; nothing else is
    coerced) whose __post_init__ raises "key: problem" for what relates its keys. Anything else is a
    ConfigError naming the key, `where` in front of it."""
    try:
        return msgspec.convert(raw, kind)
    except msgspec.ValidationError as exc:
        field, problem = located(exc)
        unknown = re.fullmatch(r"object contains unknown field `(.+)`", problem)
        if unknown:
            known = ", ".join(_fields_at(kind, field))
            raise ConfigError(f"unknown config key {_dotted(where, field, unknown[1])!r} (known here: {known})") from None
        problem = problem.replace("`object`", "a table").replace("`array`", "a list")
        raise ConfigError(f"config key {_dotted(where, field)!r}: {problem}") from None


def _fields_at(kind: type, path: str) -> tuple[str, ...]:
    """The keys a Struct takes at `path` (dotted) below `kind`."""
    for name in filter(None, path.split(".")):
        kind = typing.get_type_hints(kind, include_extras=True)[name]
        kind = typing.get_args(kind)[0] if typing.get_origin(kind) is typing.Annotated else kind
    fields = getattr(kind, "__struct_fields__", ())
    return tuple(sorted(set(fields) - set(getattr(kind, "set_by_load", ()))))


def load_config(default_name: str, override_file: str | Path | None) -> dict[str, Any]:
    """The default config resource, with an optional user file merged over it strictly."""
    config = load_toml(path(default_name))
    if override_file is not None:
        config = merge(config, load_toml(override_file))
    return config
