"""Loading `ml_collections` config files with typed command-line overrides.

A config is a Python file with `get_config(arg: str | None = None) -> ConfigDict`. Every entry point
takes `--config configs/x.py[:arg]` and any number of `--config.a.b=value` overrides. Overrides are
parsed with the type of the field they replace (int, float, bool, str, tuple/list, dict, None ->
Python literal); a key that the config does not have is an error naming the key.
"""

from __future__ import annotations

import ast
import importlib.util
import os
import sys
from collections.abc import Sequence
from typing import Any

import ml_collections

OVERRIDE_PREFIX = "--config."


class ConfigError(ValueError):
    """A config file or override that cannot be applied."""


def load_config_file(spec: str) -> ml_collections.ConfigDict:
    """Imports `path.py[:arg]` and returns its `get_config(arg)`."""
    path, _, arg = spec.partition(":")
    if not os.path.isfile(path):
        raise ConfigError(f"config file {path!r} does not exist")
    name = "_sinvig_config_" + os.path.splitext(os.path.basename(path))[0]
    module_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config file {path!r} has no get_config()")
    config = module.get_config(arg) if arg else module.get_config()
    if not isinstance(config, ml_collections.ConfigDict):
        config = ml_collections.ConfigDict(config)
    return config


def _parse_value(key: str, text: str, current: Any) -> Any:
    try:
        if isinstance(current, bool):
            low = text.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(f"{text!r} is not a boolean")
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float):
            return float(text)
        if isinstance(current, str):
            return text
        if isinstance(current, (tuple, list, dict, ml_collections.ConfigDict)) or current is None:
            try:
                value = ast.literal_eval(text)
            except (ValueError, SyntaxError):
                if current is None:
                    return text  # a None default accepts a bare string
                raise
            if isinstance(current, tuple) and isinstance(value, list):
                value = tuple(value)
            if isinstance(current, (tuple, list)) and not isinstance(value, (tuple, list)):
                raise ValueError(f"expected a sequence, got {value!r}")
            if isinstance(current, (dict, ml_collections.ConfigDict)) and not isinstance(value, dict):
                raise ValueError(f"expected a dict, got {value!r}")
            return value
    except ValueError as e:
        raise ConfigError(f"--config.{key}: cannot parse {text!r} as {type(current).__name__} ({e})") from e
    raise ConfigError(f"--config.{key}: cannot override a field of type {type(current).__name__}")


def apply_override(config: ml_collections.ConfigDict, key: str, text: str) -> None:
    """Sets config[key] (a dotted path) from its command-line text, keeping the field's type."""
    node = config
    parts = key.split(".")
    for i, part in enumerate(parts[:-1]):
        if not isinstance(node, ml_collections.ConfigDict) or part not in node:
            raise ConfigError(f"unknown config key {'.'.join(parts[:i + 1])!r} (in override --config.{key})")
        node = node[part]
    leaf = parts[-1]
    if not isinstance(node, ml_collections.ConfigDict) or leaf not in node:
        known = ", ".join(sorted(node.keys())) if isinstance(node, ml_collections.ConfigDict) else ""
        raise ConfigError(f"unknown config key {key!r}" + (f"; known here: {known}" if known else ""))
    value = _parse_value(key, text, node[leaf])
    if isinstance(value, dict) and isinstance(node[leaf], ml_collections.ConfigDict):
        value = ml_collections.ConfigDict(value)
    with node.ignore_type():
        node[leaf] = value


def load_config(spec: str, overrides: Sequence[str] = ()) -> ml_collections.ConfigDict:
    """Loads a config file and applies `--config.a.b=value` (or `a.b=value`) overrides."""
    config = load_config_file(spec)
    for item in overrides:
        body = item[len(OVERRIDE_PREFIX):] if item.startswith(OVERRIDE_PREFIX) else item
        key, eq, text = body.partition("=")
        if not eq or not key:
            raise ConfigError(f"override {item!r} must look like --config.a.b=value")
        apply_override(config, key, text)
    config.lock()
    return config


def split_config_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Separates `--config.x=v` overrides from the other command-line arguments.

    `--config.x v` (value as the next argument) is accepted too.
    """
    rest, overrides = [], []
    argv = list(argv)
    i = 0
    while i < len(argv):
        a = argv[i]
        if a.startswith(OVERRIDE_PREFIX):
            if "=" not in a:
                if i + 1 >= len(argv):
                    raise ConfigError(f"override {a!r} has no value")
                a = f"{a}={argv[i + 1]}"
                i += 1
            overrides.append(a)
        else:
            rest.append(a)
        i += 1
    return rest, overrides


def config_from_cli(config_spec: str, overrides: Sequence[str]) -> ml_collections.ConfigDict:
    """`load_config` for entry points: prints the problem and exits 2 instead of a traceback."""
    try:
        return load_config(config_spec, overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e


# Switches removed after they were measured not to help (docs/EXPERIMENTS.md), with the value that
# meant off. A checkpoint's saved config may still hold them: `drop_removed` takes them out.
REMOVED_FIELDS: dict[str, dict[str, Any]] = {
    "data": {"hflip": 0.0, "negation_guesser_weight": 1.0, "near_words": "labels"},
    "train": {"task_loss_weights": {}, "ema_decay": 0.0},
    "optim": {"muon_weight_decay": 0.0},
}
# Removed model switches change the model when on (all but attention_dropout its parameters): such a
# checkpoint is refused, since today's code cannot rebuild what trained it.
REMOVED_MODEL_FIELDS: dict[str, Any] = {
    "coord_channels": False, "attention_dropout": 0.0, "image_layers": 0, "attribute_heads": "final",
    "turn_embed": 0, "question_embed": False, "reply_words": False, "context_close": (),
}


def is_off(value: Any, off: Any) -> bool:
    """Whether a removed switch's saved `value` is its `off` value (an empty sequence or mapping, or None,
    where off is one of those; a value as read back from JSON)."""
    empty = (None, (), [], {})
    return value == off or (off in empty and value in empty)


def drop_removed(config: dict[str, Any], where: str) -> dict[str, Any]:
    """`config` (a saved config as a nested dict, e.g. a checkpoint's) without the removed switches
    (`REMOVED_FIELDS`, `REMOVED_MODEL_FIELDS`), with one warning line naming those it held. A removed
    model switch that was on is a ConfigError: its parameters have no place in today's model. A
    removed data / train / optim switch that was on is dropped too (it shaped the training, not the
    weights), and the warning gives its value."""
    import logging

    out = {k: dict(v) if isinstance(v, dict) else v for k, v in config.items()}
    dropped = []
    for section, fields in (*REMOVED_FIELDS.items(), ("model", REMOVED_MODEL_FIELDS)):
        node = out.get(section)
        if not isinstance(node, dict):
            continue
        for key, off in fields.items():
            if key not in node:
                continue
            value = node.pop(key)
            if section == "model" and not is_off(value, off):
                raise ConfigError(f"{where}: its config has model.{key}={value!r}, a switch this version removed "
                                  "(measured not to help, docs/EXPERIMENTS.md): its parameters do not fit today's "
                                  "model; load it with the version that trained it")
            dropped.append(f"{section}.{key}" + ("" if is_off(value, off) else f"={value!r}"))
    if dropped:
        logging.getLogger("sinvig_jax.config_lib").warning(
            "%s: dropping removed config fields %s (switches measured not to help)", where, ", ".join(dropped))
    return out
