"""The configuration a run uses, resolved and validated: a named configuration or a TOML/JSON file, dotted
overrides, and the plugin's typed parameters (the settings of the paper's Sections 5 and 6 protocol)."""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from .config import ExperimentConfig, with_overrides
from .errors import UsageError
from .plugins import SystemPlugin


def _validation_message(e: ValidationError, prefix: str = "") -> str:
    parts = []
    for err in e.errors()[:3]:
        loc = ".".join(str(x) for x in (prefix, *err["loc"]) if x != "")
        parts.append(f"{loc}: {err['msg']}" + (f" (got {err['input']!r})" if "input" in err and
                                                 not isinstance(err["input"], (dict, list)) else ""))
    more = f" (and {e.error_count() - 3} more)" if e.error_count() > 3 else ""
    return "; ".join(parts) + more


def validate_params(plugin: SystemPlugin, config: ExperimentConfig) -> ExperimentConfig:
    """The configuration with its ``params`` checked (and defaults filled) by the plugin's typed parameter model
    ``SystemPlugin.params_model``, when it has one; a wrong or unknown parameter is refused naming ``params.KEY``."""
    if getattr(plugin, "params_model", None) is None:
        return config
    try:
        return plugin.typed_params(config)
    except ValidationError as e:
        raise UsageError(f"invalid parameters of {plugin.name}: {_validation_message(e, 'params')}") from None


def load_config_file(plugin: SystemPlugin, path: str | Path) -> ExperimentConfig:
    """A configuration read from a TOML (or JSON) file, validated by the plugin's configuration model; an unknown
    or mistyped key is refused with its dotted path."""
    from .config import config_from_text

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8") if str(p) != "-" else sys.stdin.read()
    except OSError as e:
        raise UsageError(f"--config-file {path}: cannot read ({e.strerror or e})") from None
    base = plugin.config()
    try:
        cfg = config_from_text(text, type(base), str(path))
    except ValidationError as e:
        raise UsageError(f"--config-file {path}: {_validation_message(e)}") from None
    if cfg.system != plugin.name:
        raise UsageError(f"--config-file {path} is a configuration of system {cfg.system!r}, not {plugin.name!r}")
    return cfg


def resolve_config(plugin: SystemPlugin, config: str | None = None, *, config_file: str | Path | None = None,
                   overrides: Mapping[str, Any] | None = None) -> ExperimentConfig:
    """The configuration a run uses: the named one (or the plugin's default, or a file), with dotted overrides
    (``{"train.lr": 1e-3, "references.1.period": 5}``) applied and the plugin's parameters validated."""
    if config is not None and config_file is not None:
        raise UsageError("give a configuration name or a configuration file, not both")
    if config_file is not None:
        cfg = load_config_file(plugin, config_file)
    else:
        try:
            cfg = plugin.config(config)
        except KeyError as e:
            raise UsageError(e.args[0] if e.args else str(e)) from None
    return validate_params(plugin, _apply(cfg, overrides))


def apply_overrides(cfg: ExperimentConfig, overrides: Mapping[str, Any] | None) -> ExperimentConfig:
    """``cfg`` with dotted overrides (``{"train.lr": 1e-3}``, as ``--set``) applied and validated; a bad key or value
    is refused (:class:`~flatres.errors.UsageError`) with its dotted path."""
    if not overrides:
        return cfg
    try:
        return with_overrides(cfg, dict(overrides))
    except ValidationError as e:
        raise UsageError(f"invalid configuration: {_validation_message(e)}") from None
    except ValueError as e:
        raise UsageError(str(e)) from None


_apply = apply_overrides  # the name the command line and the sweeps used
