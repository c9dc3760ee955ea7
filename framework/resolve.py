"""The configuration a run uses, resolved and validated: a named configuration or a TOML/JSON file, dotted
overrides, and the plugin's typed parameters (the settings of the paper's Sections 5 and 6 protocol)."""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from .config import ExperimentConfig, strict_numbers, with_overrides
from .errors import UsageError
from .plugins import SystemPlugin


def _validation_message(e: ValidationError, prefix: str = "") -> str:
    parts = []
    for err in e.errors()[:3]:
        loc = ".".join(str(x) for x in (prefix, *err["loc"]) if x != "")
        if err["type"] == "value_error":  # flatres' own validators name the value themselves
            parts.append(f"{loc}: {err['msg'].removeprefix('Value error, ')}")
            continue
        parts.append(f"{loc}: {err['msg']}" + (f" (got {err['input']!r})" if "input" in err and
                                                 not isinstance(err["input"], (dict, list)) else ""))
    more = f" (and {e.error_count() - 3} more)" if e.error_count() > 3 else ""
    return "; ".join(parts) + more


def validate_params(plugin: SystemPlugin, config: ExperimentConfig) -> ExperimentConfig:
    """The configuration with its ``params`` checked (and defaults filled) by the plugin's typed parameter model
    ``SystemPlugin.params_model``, when it has one; a wrong or unknown parameter is refused naming ``params.KEY``.

    Without a ``params_model`` a key that none of the plugin's named configurations defines is refused (a typo
    would otherwise be ignored).  Then the settings whose sizes depend on the system are checked against it
    (:func:`check_against_system`), so that every resolved configuration is refused before any work."""
    model = getattr(plugin, "params_model", None)
    if model is None:
        _known_params(plugin, config)
    else:
        fields = getattr(model, "model_fields", {})
        for key, value in config.params.items():
            if key in fields:
                try:
                    strict_numbers(value, fields[key].annotation)
                except ValueError as e:
                    raise UsageError(f"invalid parameters of {plugin.name}: params.{key}: {e} "
                                     f"(got {value!r})") from None
        try:
            config = plugin.typed_params(config)
        except ValidationError as e:
            raise UsageError(f"invalid parameters of {plugin.name}: {_validation_message(e, 'params')}") from None
    check_against_system(plugin, config)
    return config


def _known_params(plugin: SystemPlugin, config: ExperimentConfig) -> None:
    """Refuse a ``params`` key that none of the plugin's named configurations defines (a plugin without
    ``params_model``)."""
    try:
        known = {k for c in plugin.configs().values() for k in c.params}
    except NotImplementedError:
        return
    unknown = sorted(set(config.params) - known)
    if unknown:
        listed = ", ".join(sorted(known)) or "none"
        raise UsageError(f"invalid parameters of {plugin.name}: params.{unknown[0]}: unknown parameter "
                         f"{unknown[0]!r}; the configurations of {plugin.name} define: {listed} (a plugin declares the "
                         "parameters it takes, typed and with defaults, as a pydantic model: "
                         "`params_model = MyParams` on its SystemPlugin)")


def check_against_system(plugin: SystemPlugin, config: ExperimentConfig) -> None:
    """Refuse (:class:`~flatres.errors.UsageError`) the settings whose sizes the system fixes, before any work:
    the data boxes ``data.x0_low``/``x0_high`` (one entry per plant state) and ``data.u_low``/``u_high`` (one per
    plant input) of the sampling protocol (the paper's Appendix), the closed loop's noise standard deviations (per
    plant state, per plant input, or empty), and the references (Section 6's ``y_ref``), which are built here so
    that an unknown reference or parameter is named (:meth:`SystemPlugin.references`)."""
    system = plugin.build(config)
    states, inputs = list(system.plant_state_names), list(system.plant_input_names)
    d = config.data
    sized = [(f"data.{k}", getattr(d, k), states, "state") for k in ("x0_low", "x0_high")]
    sized += [(f"data.{k}", getattr(d, k), inputs, "input") for k in ("u_low", "u_high")]
    if config.closed_loop is not None:
        cl = config.closed_loop
        if cl.meas_noise_std:
            sized.append(("closed_loop.meas_noise_std", cl.meas_noise_std, states, "state"))
        if cl.input_noise_std:
            sized.append(("closed_loop.input_noise_std", cl.input_noise_std, inputs, "input"))
    for key, values, names, what in sized:
        if len(values) != len(names):
            raise UsageError(f"{key} = {list(values)} has {len(values)} entr{'y' if len(values) == 1 else 'ies'}; "
                             f"the plant {what} of {plugin.name} has {len(names)} ({', '.join(names)}): give one "
                             f"per plant {what}")
    plugin.references(config)


#: the largest configuration file read (``flatres config show`` writes a few kB)
CONFIG_FILE_MAX_BYTES = 1 << 24


def load_config_file(plugin: SystemPlugin, path: str | Path) -> ExperimentConfig:
    """A configuration read from a TOML (or JSON) file, validated by the plugin's configuration model; an unknown
    or mistyped key is refused with its dotted path, and a file that is not a text file or stream (a pipe,
    ``/dev/stdin``) of at most :data:`CONFIG_FILE_MAX_BYTES` (a checkpoint, a folder, a block device) is refused
    naming ``--config-file`` and the file."""
    import stat

    from .config import config_from_text

    p = Path(path)
    if str(p) != "-" and p.exists():
        mode = p.stat().st_mode
        # a regular file, or a stream (a pipe, /dev/stdin): read at most one byte beyond the limit
        if not (stat.S_ISREG(mode) or stat.S_ISFIFO(mode) or stat.S_ISCHR(mode)):
            raise UsageError(f"--config-file {path}: not a regular file or a stream; expected a TOML or JSON "
                             "configuration")
    if str(p) != "-" and p.is_file() and p.stat().st_size > CONFIG_FILE_MAX_BYTES:
        raise UsageError(f"--config-file {path}: {p.stat().st_size} bytes, more than a configuration holds (at most "
                         f"{CONFIG_FILE_MAX_BYTES}); expected a TOML or JSON configuration")
    try:
        if str(p) == "-":
            raw = sys.stdin.buffer.read(CONFIG_FILE_MAX_BYTES + 1)
        else:
            with open(p, "rb") as fh:
                raw = fh.read(CONFIG_FILE_MAX_BYTES + 1)
        if len(raw) > CONFIG_FILE_MAX_BYTES:
            raise UsageError(f"--config-file {path}: more than {CONFIG_FILE_MAX_BYTES} bytes, more than a "
                             "configuration holds; expected a TOML or JSON configuration")
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise UsageError(f"--config-file {path}: not a text file (invalid UTF-8 at byte {e.start}); expected a TOML "
                         "or JSON configuration, as `flatres config show` writes") from None
    except OSError as e:
        raise UsageError(f"--config-file {path}: cannot read ({e.strerror or e})") from None
    if "\x00" in text:
        raise UsageError(f"--config-file {path}: not a text file (it holds NUL bytes); expected a TOML or JSON "
                         "configuration, as `flatres config show` writes")
    base = plugin.config()
    try:
        cfg = config_from_text(text, type(base), str(path))
    except ValidationError as e:
        raise UsageError(f"--config-file {path}: {_validation_message(e)}") from None
    except ValueError as e:
        raise UsageError(f"--config-file {e}") from None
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
