"""Data files shipped with BronchoConsole, and the config reading both processes use.

Files are found next to this module, which holds for a checkout, an installed wheel and a
PyInstaller bundle alike (the spec copies this folder whole).
"""

from __future__ import annotations

import re
import tomllib
import typing
from pathlib import Path
from typing import Any, TypeVar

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


def convert(raw: dict[str, Any], kind: type[T], where: str = "") -> T:
    """`raw` as `kind`, a msgspec Struct that states each key's type and range (an int is taken where a
    float is asked for; nothing else is coerced) and whose __post_init__ raises "key: problem" for what
    relates its keys. Anything else is a ConfigError naming the key."""
    try:
        return msgspec.convert(raw, kind)
    except msgspec.ValidationError as exc:
        problem, _, at = str(exc).partition(" - at `$")
        key = ".".join(part for part in (where, at.rstrip("`").lstrip(".")) if part)
        unknown = re.fullmatch(r"Object contains unknown field `(.+)`", problem)
        if unknown:
            name = ".".join(part for part in (key, unknown[1]) if part)
            known = ", ".join(_fields_at(kind, key[len(where):].lstrip(".")))
            raise ConfigError(f"unknown config key {name!r} (known here: {known})") from None
        missing = re.fullmatch(r"Object missing required field `(.+)`", problem)
        if missing:
            raise ConfigError(f"config key {'.'.join(p for p in (key, missing[1]) if p)!r} is missing") from None
        own = re.fullmatch(r"([\w.]+): (.+)", problem)  # a Struct's own check: "key: problem"
        if own:
            key, problem = ".".join(part for part in (key, own[1]) if part), own[2]
        problem = problem.replace("`object`", "a table").replace("`array`", "a list")
        raise ConfigError(f"config key {key!r}: {problem[0].lower()}{problem[1:]}") from None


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
