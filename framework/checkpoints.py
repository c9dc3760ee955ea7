"""Checkpoints of a learned residual ``Δ̂_Θ`` (Section 5): plain-data files that never run code when read.

Format 2 (``CHECKPOINT_FORMAT``): ``{"format": 2, "meta": JSON string, "state_dict": {name: tensor}}``,
written atomically by :func:`save_checkpoint` and read back with ``torch.load(weights_only=True)`` by
:func:`load_checkpoint`, which checks the metadata, the architecture and the weights before it builds the
torch module and its CasADi twin.
"""

from __future__ import annotations

import io
import json
import math
import pickle
import warnings
from pathlib import Path

import torch

from . import __version__
from .errors import CheckpointError
from .files import write_atomic
from .residual import NeuralResidual, ResidualStructure
from .train import TrainReport

CHECKPOINT_FORMAT = 2

#: keys of the JSON metadata of a format-2 checkpoint
CHECKPOINT_META_KEYS = ("system", "structure", "m", "hidden", "activation", "periodic", "layout", "config",
                        "report", "flatres_version")


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """No file at the checkpoint's path (a :class:`CheckpointError` that is also a ``FileNotFoundError``)."""


def _ckpt_error(path: Path, why: str, hint: str = "", cls: type[CheckpointError] = CheckpointError
                ) -> CheckpointError:
    """``checkpoint PATH: WHY[; HINT]``, with ``.path`` and ``.reason`` (``WHY`` alone) set for one-line reports."""
    err = cls(f"checkpoint {path}: {why}" + (f"; {hint}" if hint else ""))
    err.path, err.reason = path, why
    return err


def periodic_layout(residual) -> dict[int, dict[int, float]] | None:
    """The periodic inputs of a learned residual ``Δ̂_Θ``: ``{block i: {input position: period}}``, or ``None``.

    Read from ``residual.periodic`` when the residual has one (inputs fed to the MLP of block ``i`` as
    ``(cos, sin)`` features, so ``Δ̂_i`` is periodic in them); an empty layout is ``None``.
    """
    p = getattr(residual, "periodic", None)
    if not p:
        return None
    return {int(i): {int(k): float(v) for k, v in dict(d).items()} for i, d in dict(p).items()}


def state_layout(residual: NeuralResidual) -> dict[str, list[int]]:
    """Names and shapes of the entries of ``residual.state_dict()``: the weights Θ and the normalisation
    ``μ_in, σ_in, μ_out, σ_out`` of every block (Section 5)."""
    return {k: list(v.shape) for k, v in residual.state_dict().items()}


def residual_architecture(residual: NeuralResidual) -> dict:
    """The architecture of ``Δ̂_Θ`` as plain JSON data: structure (Definition 1), m, hidden sizes, activation,
    periodic inputs and the state layout (:func:`state_layout`)."""
    per = periodic_layout(residual)
    return {
        "structure": residual.structure.model_dump(mode="json"),
        "m": int(residual.m),
        "hidden": [int(h) for h in residual.hidden],
        "activation": str(residual.activation),
        "periodic": None if per is None else {str(i): {str(k): v for k, v in d.items()} for i, d in per.items()},
        "layout": state_layout(residual),
    }


def _blocks_text(s: ResidualStructure) -> str:
    return "{" + ", ".join(f"{i}: {list(d)}" for i, d in sorted(s.blocks.items())) + f"}} (r = {s.r})"


def _layout_difference(found: dict, expected: dict) -> str | None:
    for name, shape in expected.items():
        if name not in found:
            return f"entry {name!r} (shape {list(shape)}) is missing"
        if list(found[name]) != list(shape):
            return f"entry {name!r} has shape {list(found[name])}, expected {list(shape)}"
    extra = [k for k in found if k not in expected]
    if extra:
        return f"unexpected entries {extra}"
    return None


def architecture_difference(found: NeuralResidual, expected: NeuralResidual) -> str | None:
    """What differs between two learned residuals' architectures, as a phrase; ``None`` when they match.

    Compared in order: residual structure (Definition 1), m, hidden sizes, activation, periodic inputs,
    normalisation layout (the names and shapes of the state entries).
    """
    if found.structure != expected.structure:
        return (f"residual structure {_blocks_text(found.structure)} in the checkpoint, "
                f"{_blocks_text(expected.structure)} in the configuration")
    if found.m != expected.m:
        return f"m = {found.m} in the checkpoint, {expected.m} in the configuration"
    if list(found.hidden) != list(expected.hidden):
        return f"hidden sizes {list(found.hidden)} in the checkpoint, {list(expected.hidden)} in the configuration"
    if found.activation != expected.activation:
        return f"activation {found.activation!r} in the checkpoint, {expected.activation!r} in the configuration"
    pf, pe = periodic_layout(found), periodic_layout(expected)
    if pf != pe:
        return f"periodic inputs {pf} in the checkpoint, {pe} in the configuration"
    d = _layout_difference(state_layout(found), state_layout(expected))
    if d is not None:
        return f"normalisation layout: {d}"
    return None


def save_checkpoint(path: str | Path, residual: NeuralResidual, *, system: str, config: dict,
                    report: TrainReport | None = None) -> Path:
    """Write a checkpoint of ``Δ̂_Θ`` (Section 5) atomically, mode ``0o666 & ~umask``; returns ``path``.

    Format 2 (``CHECKPOINT_FORMAT``) is plain data, read back with ``torch.load(weights_only=True)``:
    ``{"format": 2, "meta": JSON string, "state_dict": {name: tensor}}``.  The JSON holds the system
    name, the residual structure, m, hidden sizes, activation, periodic inputs, the state layout (names
    and shapes of the state entries), ``config``, ``report`` (with the seed) and the flatres version.
    ``path`` must be new or a regular file; a full disk raises :class:`~flatres.errors.FlatresError`
    ``cannot write PATH: no space left on device …`` (:func:`flatres.files.write_atomic`), with ``path``
    left as it was.
    """
    path = Path(path)
    dom = getattr(residual, "domain", None)
    meta = {"system": str(system), **residual_architecture(residual), "config": config,
            "domain": dom.model_dump(mode="json") if dom is not None else None,
            "report": report.model_dump(mode="json") if report is not None else None,
            "flatres_version": __version__}
    try:
        meta_json = json.dumps(meta)
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint {path}: config and report must be plain JSON data ({e})") from None
    state = {k: v.detach().cpu().clone().contiguous() for k, v in residual.state_dict().items()}
    payload = {"format": CHECKPOINT_FORMAT, "meta": meta_json, "state_dict": state}
    buf = io.BytesIO()  # serialised in memory: a full disk then fails in write_atomic, which names the path
    torch.save(payload, buf)
    write_atomic(path, buf.getbuffer())
    return path


def _first_sentence(e: BaseException, limit: int = 160) -> str:
    text = (str(e).strip().splitlines() or [""])[0].split(". ")[0]
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _torch_load_plain(path: Path):
    """``torch.load(weights_only=True)``: only tensors and plain containers, never code; errors explained."""
    try:
        size = path.stat().st_size
    except OSError as e:
        raise _ckpt_error(path, f"cannot be read: {e.strerror or e}") from None
    if size == 0:
        raise _ckpt_error(path, "the file is empty")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e)
        detail = next((ln.strip().rstrip(".") for ln in text.splitlines()
                       if "GLOBAL" in ln or "global" in ln or "Unsupported operand" in ln), "")
        why = ("not a plain-data checkpoint: loading it would need to run code, or it is not a torch file"
               + (f" ({detail})" if detail else ""))
        raise _ckpt_error(path, why, "flatres reads only plain-data checkpoints and never unpickles code") from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, IndexError, TypeError, AttributeError,
            ImportError, MemoryError, OverflowError, UnicodeDecodeError) as e:
        first = _first_sentence(e)
        why = f"truncated or not a torch file ({type(e).__name__}{': ' + first if first else ''})"
        raise _ckpt_error(path, why) from None


def _check_meta(path: Path, meta) -> dict:
    if not isinstance(meta, dict):
        raise _ckpt_error(path, "its metadata is not a JSON object")
    missing = [k for k in CHECKPOINT_META_KEYS if k not in meta]
    if missing:
        raise _ckpt_error(path, f"its metadata lacks the keys {missing}")
    types = {"system": str, "m": int, "hidden": list, "activation": str, "layout": dict, "structure": dict}
    for k, t in types.items():
        if not isinstance(meta[k], t) or isinstance(meta[k], bool):
            raise _ckpt_error(path, f"metadata {k!r} is {meta[k]!r}, expected a {t.__name__}")
    if not all(isinstance(h, int) and not isinstance(h, bool) for h in meta["hidden"]):
        raise _ckpt_error(path, f"metadata 'hidden' is {meta['hidden']!r}, expected a list of layer widths")
    for k in ("config", "report"):
        if meta[k] is not None and not isinstance(meta[k], dict):
            raise _ckpt_error(path, f"metadata {k!r} is not a JSON object")
    return meta


def _periodic_from_json(path: Path, p) -> dict[int, dict[int, float]] | None:
    if p is None or p == {}:
        return None
    try:
        out = {int(i): {int(k): float(v) for k, v in d.items()} for i, d in p.items()}
    except (AttributeError, TypeError, ValueError):
        raise _ckpt_error(path, f"metadata 'periodic' is {p!r}, expected {{block: {{input: period}}}}") from None
    if not all(math.isfinite(v) and v > 0 for d in out.values() for v in d.values()):
        raise _ckpt_error(path, f"metadata 'periodic' has a period that is not a positive number: {p!r}")
    return out


def _layout_bytes(layout: dict) -> float:
    """Bytes of the float64 tensors a declared state layout (``{name: shape}``) describes."""
    total = 0.0
    for shape in layout.values():
        if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) for d in shape):
            continue  # the layout comparison names a malformed entry
        total += 8.0 * math.prod(max(d, 0) for d in shape)
    return total


def _check_size(path: Path, meta: dict, structure: ResidualStructure, periodic, memory_budget_gb: float | None):
    """Refuse, before the network is built, an architecture or a declared layout above the memory budget."""
    from .budget import MEMORY_BUDGET_GB, estimate_residual_bytes, gib

    budget = memory_budget_gb or MEMORY_BUDGET_GB
    need = max(estimate_residual_bytes(structure, meta["m"], meta["hidden"], periodic),
               3 * _layout_bytes(meta["layout"]))
    if need > budget * 2**30:
        raise _ckpt_error(path, f"its architecture (m = {meta['m']}, hidden {meta['hidden']}) needs about {gib(need)} "
                                f"of memory to build, above the budget of {budget:g} GiB",
                          "it is not a checkpoint flatres wrote, or raise --memory-budget")


def _check_normalisation(path: Path, state: dict) -> None:
    """Refuse a normalisation standard deviation ``σ_in`` or ``σ_out`` (Section 5) that is not positive: ``Δ̂_i``
    divides by ``σ_in``, and the trainer never writes one below 1e-8."""
    for k, v in state.items():
        if k.rsplit(".", 1)[-1] in ("in_std", "out_std") and v.numel() and not bool((v > 0).all()):
            bad = v.flatten()[(v.flatten() > 0).logical_not()]
            raise _ckpt_error(path, f"its normalisation entry {k!r} holds {float(bad[0]):g}, expected a standard "
                                    "deviation > 0", "it was not written by flatres train or was altered")


def load_checkpoint(path: str | Path, memory_budget_gb: float | None = None) -> tuple[NeuralResidual, dict]:
    """Reload a format-2 checkpoint into a :class:`NeuralResidual` ``Δ̂_Θ`` (torch module and CasADi twin).

    Loading never runs code (``torch.load(weights_only=True)``, JSON metadata).  Returns the residual
    and the metadata (``system``, ``config``, ``report``, ``structure``, ``m``, ``hidden``, ``activation``,
    ``periodic``, ``layout``, ``flatres_version``).  Every failure (missing, empty, truncated or foreign
    file, a pickle that would need code, format 1, missing keys, an architecture whose network would need
    more than ``memory_budget_gb`` GiB (default :data:`flatres.budget.MEMORY_BUDGET_GB`; checked before it
    is built), weights that do not fit the declared architecture, non-finite weights, a normalisation
    standard deviation ``σ_in``/``σ_out`` that is not positive) raises :class:`~flatres.errors.CheckpointError`
    naming the path and the reason; ``.reason`` holds the reason alone.
    """
    path = Path(path)
    if not path.exists():
        raise _ckpt_error(path, "no such file", cls=CheckpointNotFoundError)
    if not path.is_file():
        raise _ckpt_error(path, "not a regular file")
    payload = _torch_load_plain(path)
    if not isinstance(payload, dict) or "format" not in payload:
        raise _ckpt_error(path, "not a flatres checkpoint (no 'format' entry)")
    fmt = payload["format"]
    if fmt == 1:
        raise _ckpt_error(path, "format 1, a pickle written by flatres 0.1.0 that can run code when loaded",
                          f"this flatres reads only format {CHECKPOINT_FORMAT}: delete it and retrain")
    if fmt != CHECKPOINT_FORMAT:
        raise _ckpt_error(path, f"not a flatres checkpoint of format {CHECKPOINT_FORMAT} (format {fmt!r})")
    if not isinstance(payload.get("meta"), str) or not isinstance(payload.get("state_dict"), dict):
        raise _ckpt_error(path, "not a flatres checkpoint: it lacks the 'meta' text or the 'state_dict' tensors")
    try:
        meta = json.loads(payload["meta"])
    except ValueError as e:
        raise _ckpt_error(path, f"its metadata is not valid JSON ({e})") from None
    meta = _check_meta(path, meta)
    try:
        structure = ResidualStructure.model_validate(meta["structure"])
    except ValueError as e:
        msg = e.errors()[0]["msg"] if hasattr(e, "errors") else str(e)
        raise _ckpt_error(path, f"its residual structure {meta['structure']!r} is invalid ({msg})") from None
    periodic = _periodic_from_json(path, meta["periodic"])
    _check_size(path, meta, structure, periodic, memory_budget_gb)
    kwargs = {} if periodic is None else {"periodic": periodic}
    try:
        res = NeuralResidual(structure, meta["m"], meta["hidden"], meta["activation"], **kwargs)
    except TypeError as e:
        if periodic is not None:
            raise _ckpt_error(path, "it declares periodic inputs, which this flatres's NeuralResidual does not "
                                    "support") from None
        raise _ckpt_error(path, f"its architecture cannot be built ({e})") from None
    except ValueError as e:
        raise _ckpt_error(path, f"its architecture cannot be built ({e})") from None
    state = payload["state_dict"]
    bad = [k for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise _ckpt_error(path, f"its state_dict has entries that are not named tensors: {bad[:3]}")
    arch = (f"structure {_blocks_text(structure)}, m = {meta['m']}, hidden {meta['hidden']}, "
            f"activation {meta['activation']!r}" + (f", periodic {periodic}" if periodic else ""))
    stored = {k: list(v.shape) for k, v in state.items()}
    for found, expected, what in ((stored, meta["layout"], "its declared layout"),
                                  (stored, state_layout(res), f"the declared architecture ({arch})")):
        d = _layout_difference(found, expected)
        if d is not None:
            raise _ckpt_error(path, f"its state_dict does not fit {what}: {d}")
    nonfloat = [k for k, v in state.items() if not v.is_floating_point()]
    if nonfloat:
        raise _ckpt_error(path, f"its state_dict entries {nonfloat[:3]} are not floating-point tensors")
    nonfinite = [k for k, v in state.items() if not bool(torch.isfinite(v).all())]
    if nonfinite:
        raise _ckpt_error(path, f"its state_dict entries {nonfinite[:3]} hold NaN or infinite values")
    _check_normalisation(path, state)
    res.module.double()
    try:
        res.load_state_dict({k: v.double() for k, v in state.items()})
    except (RuntimeError, ValueError, KeyError) as e:
        raise _ckpt_error(path, f"its state_dict does not fit the declared architecture ({_first_sentence(e)})"
                          ) from None
    res.module.eval()
    if meta.get("domain") is not None:
        from .domain import TrainingDomain

        try:
            res.domain = TrainingDomain.model_validate(meta["domain"])
        except ValueError as e:
            raise _ckpt_error(path, f"its training domain is malformed ({_first_sentence(e)})") from None
    return res, meta


# --------------------------------------------------------------------------- what a checkpoint may be used for
def compatibility_difference(meta: dict, plugin, config, system=None, check_name: bool = True,
                             hints: bool = True) -> str | None:
    """Why a checkpoint (its metadata ``meta``) is not a model ``Δ̂_Θ`` of ``plugin`` with the configuration
    ``config``, as a phrase; ``None`` when it is.

    Compared in order: the system, that the checkpoint records its configuration, the configuration's name, the
    nominal parameters (``params``: the flat map of Theorem 3 composes ``Δ̂_Θ`` with this ``f̄``; a parameter
    the checkpoint does not record counts at the plugin's default; the plugin's ``evaluation_params`` are not
    compared), the residual
    structure of Definition 1 and ``m``.  The network's own sizes (hidden widths, activation) are the checkpoint's
    and are not compared.  ``system`` is ``plugin.build(config)`` when the caller has it.  ``check_name=False``
    leaves the name out (a folder of models named by their training settings shares them between
    configurations); ``hints=False`` leaves out what to do about it.
    """
    if meta.get("system") != plugin.name:
        return f"is a model of system {meta.get('system')!r}, not {plugin.name!r}"
    cfg = meta.get("config")
    if not isinstance(cfg, dict) or not isinstance(cfg.get("name"), str) or not isinstance(cfg.get("params"), dict):
        return ("records no configuration (its name and params), so it cannot be checked against configuration "
                f"{config.name}" + ("; save it with config=CONFIG.model_dump(mode='json')" if hints else ""))
    if check_name and cfg["name"] != config.name:
        return (f"was trained with configuration {cfg['name']!r}, not {config.name!r}"
                + (f" (choose --config {cfg['name']}, or train a model of {config.name})" if hints else ""))
    trained, now = dict(cfg["params"]), dict(config.params)
    # a parameter that the plugin added after the checkpoint was saved counts at its default (quad2d's wind)
    fields = getattr(getattr(plugin, "params_model", None), "model_fields", {})
    for k, f in fields.items():
        if k not in trained and k in now and not f.is_required():
            trained[k] = f.default
    skip = frozenset(getattr(plugin, "evaluation_params", ()))  # any object with the plugin's attributes
    diff = sorted(k for k in set(trained) | set(now) if k not in skip and trained.get(k) != now.get(k))
    if diff:
        return ("was trained on the nominal model with " + ", ".join(f"{k}={trained.get(k)!r}" for k in diff)
                + f"; configuration {config.name} has " + ", ".join(f"{k}={now.get(k)!r}" for k in diff)
                + (" (choose its --config, or --set params.KEY=VALUE)" if hints else ""))
    expected = plugin.residual_structure(config)
    try:
        found = ResidualStructure.model_validate(meta.get("structure"))
    except ValueError:
        return f"has an invalid residual structure {meta.get('structure')!r}"
    if found != expected:
        return (f"has the residual structure {_blocks_text(found)}; configuration {config.name} has "
                f"{_blocks_text(expected)}")
    m = (system if system is not None else plugin.build(config)).m
    if meta.get("m") != m:
        return f"has m = {meta.get('m')} inputs; {plugin.name} has m = {m}"
    return None


def check_compatible(meta: dict, plugin, config, what: str = "--checkpoint", system=None) -> None:
    """Refuse (:class:`~flatres.errors.CheckpointError`, exit code 2) a checkpoint that is not a model of ``plugin``
    with ``config`` (:func:`compatibility_difference`): ``WHAT is a model of system 'unicycle', not 'quad2d'``,
    ``WHAT was trained with configuration 'paper-text', not 'paper' …``.  ``what`` names the checkpoint in the
    message (``--checkpoint PATH``).  Every command and API call that takes a checkpoint calls it."""
    why = compatibility_difference(meta, plugin, config, system)
    if why is not None:
        raise CheckpointError(f"{what} {why}")
