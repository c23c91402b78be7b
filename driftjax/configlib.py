"""Configs as Python files with `get_config()`, overridable from the command line.

    python -m driftjax.train --config tabletop.py --config.train.steps=1000 --config.method=flow

A bare name (``tabletop`` or ``tabletop.py``) resolves to the project's ``configs/``; a path
works too. An override of a key that does not exist is an error that names the valid keys,
and values are parsed to the type of the existing entry (so ``--config.train.steps=1e3``
is an error rather than a silent float).
"""

from __future__ import annotations

import ast
import difflib
import importlib.util
import pathlib
from typing import Any, Sequence

import ml_collections

CONFIGS_DIR = pathlib.Path(__file__).resolve().parents[1] / "configs"


class ConfigError(ValueError):
    """A config file or an override that cannot be applied."""


def resolve_config_path(name: str) -> pathlib.Path:
    """Maps ``tabletop``, ``tabletop.py`` or a path to an existing config file."""
    candidates = [pathlib.Path(name)]
    if not name.endswith(".py"):
        candidates.append(pathlib.Path(name + ".py"))
    candidates += [CONFIGS_DIR / c.name for c in list(candidates)]
    for path in candidates:
        if path.is_file():
            return path.resolve()
    available = sorted(p.stem for p in CONFIGS_DIR.glob("*.py") if not p.stem.startswith("_"))
    raise ConfigError(f"config {name!r} not found (as a path or in {CONFIGS_DIR}); available: {available}")


def load_config_file(name: str, arg: str | None = None) -> ml_collections.ConfigDict:
    """Imports a config file and calls its ``get_config()`` (with ``arg`` if given)."""
    path = resolve_config_path(name)
    spec = importlib.util.spec_from_file_location(f"driftjax_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{path} has no get_config()")
    config = module.get_config(arg) if arg is not None else module.get_config()
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"{path}: get_config() must return an ml_collections.ConfigDict")
    return config


def _valid_keys(config: ml_collections.ConfigDict, prefix: str = "") -> list[str]:
    keys = []
    for key, value in config.items():
        full = f"{prefix}{key}"
        keys.append(full)
        if isinstance(value, ml_collections.ConfigDict):
            keys += _valid_keys(value, full + ".")
    return keys


def _parse_value(text: str, current: Any, key: str) -> Any:
    if isinstance(current, str) or current is None:
        if current is None:
            try:
                return ast.literal_eval(text)
            except (ValueError, SyntaxError):
                return text
        return text
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        if isinstance(current, bool) and text.lower() in ("true", "false"):
            return text.lower() == "true"
        raise ConfigError(f"--config.{key}={text!r}: cannot parse as {type(current).__name__}")
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"--config.{key}={text!r}: expected a bool (True/False)")
        return value
    if isinstance(current, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"--config.{key}={text!r}: expected an int")
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"--config.{key}={text!r}: expected a float")
        return float(value)
    if isinstance(current, (tuple, list)):
        if not isinstance(value, (tuple, list)):
            value = (value,)
        return type(current)(value)
    return value


def apply_override(config: ml_collections.ConfigDict, key: str, text: str) -> None:
    """Sets ``config.<key>`` (dotted) from its command-line text, checking the key exists."""
    node = config
    parts = key.split(".")
    for i, part in enumerate(parts):
        if not isinstance(node, ml_collections.ConfigDict) or part not in node:
            valid = _valid_keys(config)
            near = difflib.get_close_matches(key, valid, n=3)
            hint = f" Did you mean {near}?" if near else ""
            raise ConfigError(f"unknown config key {key!r}.{hint} Valid keys: {valid}")
        if i < len(parts) - 1:
            node = node[part]
    leaf = parts[-1]
    if isinstance(node[leaf], ml_collections.ConfigDict):
        raise ConfigError(f"--config.{key} names a group; set one of its keys: {list(node[leaf])}")
    node[leaf] = _parse_value(text, node[leaf], key)


def parse_config_args(argv: Sequence[str]) -> tuple[ml_collections.ConfigDict, list[str]]:
    """Parses ``--config NAME[:ARG]`` and ``--config.a.b=value`` from argv.

    Returns the config (with overrides applied, then locked) and the remaining arguments.
    """
    name, rest, overrides = None, [], []
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        if arg == "--config" and i + 1 < len(args):
            name, i = args[i + 1], i + 2
            continue
        if arg.startswith("--config="):
            name, i = arg.split("=", 1)[1], i + 1
            continue
        if arg.startswith("--config."):
            body = arg[len("--config.") :]
            if "=" in body:
                key, value = body.split("=", 1)
                i += 1
            elif i + 1 < len(args):
                key, value, i = body, args[i + 1], i + 2
            else:
                raise ConfigError(f"{arg} needs a value")
            overrides.append((key, value))
            continue
        rest.append(arg)
        i += 1
    if name is None:
        raise ConfigError("missing --config NAME (a file in configs/ or a path)")
    config_name, _, config_arg = name.partition(":")
    config = load_config_file(config_name, config_arg or None)
    for key, value in overrides:
        apply_override(config, key, value)
    config.lock()
    return config, rest
