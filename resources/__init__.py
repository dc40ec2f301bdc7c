"""Data files shipped with BronchoConsole, and the strict config merge both processes use.

Files are found next to this module, which holds for a checkout, an installed wheel and a
PyInstaller bundle alike (the spec copies this folder whole).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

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


def merge_strict(defaults: dict[str, Any], overrides: dict[str, Any], where: str = "") -> dict[str, Any]:
    """Defaults updated by overrides; an unknown key or a value of the wrong type is a ConfigError.

    Types follow the defaults: an int is accepted where a float is expected.
    """
    merged = dict(defaults)
    for key, value in overrides.items():
        name = f"{where}.{key}" if where else key
        if key not in defaults:
            known = ", ".join(sorted(defaults))
            raise ConfigError(f"unknown config key {name!r} (known here: {known})")
        default = defaults[key]
        if isinstance(default, dict):
            if not isinstance(value, dict):
                raise ConfigError(f"config key {name!r} must be a table")
            merged[key] = merge_strict(default, value, name)
        elif isinstance(default, bool) or isinstance(value, bool):
            if type(value) is not type(default):
                raise ConfigError(f"config key {name!r} must be {type(default).__name__}, got {value!r}")
            merged[key] = value
        elif isinstance(default, float) and isinstance(value, int):
            merged[key] = float(value)
        elif not isinstance(value, type(default)):
            raise ConfigError(f"config key {name!r} must be {type(default).__name__}, got {value!r}")
        else:
            merged[key] = value
    return merged


def load_config(default_name: str, override_file: str | Path | None) -> dict[str, Any]:
    """The default config resource, with an optional user file merged over it strictly."""
    config = load_toml(path(default_name))
    if override_file is not None:
        config = merge_strict(config, load_toml(override_file), "")
    return config
