"""``flatres sweep``: the paper's experiments (Section 6) over a grid of settings × seeds, on one executor.

A sweep takes a base configuration and a grid of dotted overrides (``--grid train.epochs=5,10,20``, keys
as ``--set``), and runs, for every setting of the grid's product and every seed ``0 … N−1``, the
existing per-seed jobs of ``flatres reproduce``: the open loop of Section 6.1 (``_seed_job`` of
:mod:`flatres.experiments.reproduce`: sample the data, train ``Δ̂_Θ``, compose ``(Φ̂, Ψ̂)`` of
Theorem 3, roll out every reference) and the closed loop of Section 6.2 (``_seed_job`` of
:mod:`flatres.experiments.closed_loop`).  The nominal and true-residual open loops run once per setting.

Everything runs on an :class:`~flatres.experiments.executor.Executor` (local processes or Ray) in two
rounds: first each model ``Δ̂_Θ`` that the sweep needs and that is not in the cache is trained once
(several settings, and both parts, may share one), then every evaluation.  What is kept in ``OUT``:

* ``OUT/models/HASH-seedS.pt``: the content-addressed model cache (``HASH`` =
  :func:`~flatres.experiments.reproduce.training_key_hash`, the hash of the training settings), so a
  setting that differs only in its evaluation settings reuses the models of another, and an interrupted
  sweep resumes without retraining;
* ``OUT/tasks/HASH.json``: each finished evaluation (the hash of its kind, configuration but for its
  ``curves`` settings, seed and flatres version), so a finished sweep re-runs in seconds and an interrupted
  one redoes only what was not done;
* ``OUT/sweep.json``, ``OUT/sweep.md``: one row per (setting, reference, model or controller);
* ``OUT/sweep_KEY.png``: for each swept key, the error against the key's value (mean ± std over seeds).

The results do not depend on the executor: the tasks are deterministic for their seed and thread
count, and their results are gathered in the order of the grid, not in the order they finished.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel

from .. import __version__
from ..config import ExperimentConfig, _parse_value
from ..errors import UsageError
from ..files import all_or_none, write_atomic
from ..plugins import get_system
from .closed_loop import CONTROLLERS, TimingStats
from .executor import Executor, LocalExecutor, job_threads
from .reproduce import init_hashed_models, reusable_model, training_key_hash
from .results import Measure

PARTS = ("open-loop", "closed-loop", "all")

__all__ = ["SweepRow", "SweepModel", "SweepResults", "SettingsRun", "parse_grid", "grid_settings", "setting_configs",
           "evaluate_settings", "run_sweep", "sweep_markdown", "sweep_figures", "figure_name"]


# --------------------------------------------------------------------------- results
class SweepRow(BaseModel):
    """One (setting, reference, model or controller) of a sweep: the error ``e`` of Section 6 (flat-output
    units) over seeds; ``time_per_update_s`` (closed loop) is a wall time, the one field that differs between
    two runs of the same sweep."""

    setting: dict[str, Any]
    part: Literal["open-loop", "closed-loop"]
    reference: str
    #: open loop: ``nominal``, ``true``, ``learned``; closed loop: ``flat-nominal``, ``flat-learned``, ``nmpc``,
    #: and with the true residual ``flat-true``, ``nmpc-true``
    name: str
    error_mean: Measure
    error_std: Measure
    n_seeds: int
    errors: list[Measure]
    saturations: int
    #: the checkpoints (``HASH-seedS``) of the learned model of each seed, in seed order
    models: list[str] = []
    solver_failures: int | None = None
    nonfinite_events: int = 0
    backend: str = ""
    time_per_update_s: TimingStats | None = None
    #: rows with a learned model: where the reference leaves its training domain (the largest fraction of the
    #: samples outside over the seeds, the earliest time, what left first; :mod:`flatres.domain`)
    ood_fraction: float | None = None
    ood_first_t: float | None = None
    ood_where: str | None = None


class SweepModel(BaseModel):
    """One trained model ``Δ̂_Θ`` of the sweep: its file in ``OUT/models``, and whether this run trained it."""

    file: str
    seed: int
    training_key: str
    trained_now: bool
    wall_time_s: float | None = None
    #: the transitions it was fitted on and validated on (its checkpoint's training report)
    n_train: int | None = None
    n_val: int | None = None


class SweepResults(BaseModel):
    """Contents of ``sweep.json``."""

    system: str
    part: Literal["open-loop", "closed-loop", "all"]
    #: the base configuration (every override of the command line applied, the grid not)
    config: ExperimentConfig
    grid: dict[str, list[Any]]
    settings: list[dict[str, Any]]
    #: the training key hash of each setting (settings with the same one share their models)
    training_keys: list[str]
    seeds: list[int]
    nmpc_seeds: list[int]
    flat_output: list[str]
    flat_output_units: list[str]
    rows: list[SweepRow]
    models: list[SweepModel]
    executor: str
    threads: int
    tasks_run: int
    tasks_cached: int
    wall_time_s: float
    command: str
    flatres_version: str = __version__
    failures: list[str] = []


# --------------------------------------------------------------------------- the grid
def _split_values(text: str) -> list[str]:
    """``1,2,[32,32],"a,b"`` → ``["1", "2", "[32,32]", '"a,b"']``: commas inside brackets, braces or quotes
    do not split."""
    out, depth, quote, start = [], 0, False, 0
    for i, ch in enumerate(text):
        if quote:
            if ch == "\\":
                continue
            if ch == '"' and text[i - 1] != "\\":
                quote = False
        elif ch == '"':
            quote = True
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(text[start:i])
            start = i + 1
    out.append(text[start:])
    return out


def parse_grid(items: Sequence[str]) -> dict[str, list[Any]]:
    """The grid of ``--grid KEY=V1,V2,…`` items: ``{dotted key: [values]}`` in the order given, each value parsed
    as a ``--set`` value (JSON, else a string; ``[32,32]`` stays one value).  A key given twice, an empty or
    repeated value, or an item without ``=`` is refused naming it."""
    grid: dict[str, list[Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key or not text.strip():
            raise UsageError(f"--grid expects KEY=V1,V2,… with a dotted KEY (for example train.epochs=5,10,20), "
                             f"got {item!r}")
        if key in grid:
            raise UsageError(f"--grid gives {key} twice; give all its values in one --grid {key}=V1,V2,…")
        parts = _split_values(text)
        values, seen = [], set()
        for p in parts:
            if not p.strip():
                raise UsageError(f"--grid {item}: an empty value (two commas, or one at an end)")
            v = _parse_value(p.strip())
            canon = json.dumps(v, sort_keys=True)
            if canon in seen:
                raise UsageError(f"--grid {item}: the value {p.strip()} is given twice")
            seen.add(canon)
            values.append(v)
        grid[key] = values
    if not grid:
        raise UsageError("a sweep needs at least one --grid KEY=V1,V2,…")
    return grid


def grid_settings(grid: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """The product of the grid's values, the last key varying fastest: ``[{key: value, …}, …]``."""
    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def setting_text(setting: Mapping[str, Any]) -> str:
    """``train.epochs=5, train.lr=0.001``: a setting as it is written in messages and tables."""
    return ", ".join(f"{k}={json.dumps(v)}" for k, v in setting.items())


def setting_configs(plugin, base: ExperimentConfig, settings: Sequence[Mapping[str, Any]],
                    what: str = "--grid setting") -> list[ExperimentConfig]:
    """The configuration of each setting: ``base`` with the setting's dotted overrides (as ``--set``), validated
    with the plugin's parameters; a bad key or value is refused naming the setting (``what`` starts the message)."""
    from ..resolve import _apply, validate_params

    out = []
    for s in settings:
        try:
            out.append(validate_params(plugin, _apply(base, dict(s))))
        except UsageError as e:
            raise UsageError(f"{what} {setting_text(s)}: {str(e).replace('--set ', '')}") from None
    return out


def figure_name(key: str) -> str:
    """The file of a swept key's figure: ``sweep_KEY.png`` (characters other than letters, digits, ``._-``
    replaced by ``_``)."""
    safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in key)
    return f"sweep_{safe}.png"


# --------------------------------------------------------------------------- tasks
def _digest(obj) -> str:
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:20]


def _task_key(kind: str, system_name: str, config_json: str, seed: int | None, nmpc: bool) -> str:
    """The content address of one evaluation: its kind, the whole configuration, the seed, NMPC or not, and the
    flatres version."""
    return _digest({"kind": kind, "system": system_name, "config": json.loads(config_json), "seed": seed,
                    "nmpc": nmpc, "flatres": __version__})


def _fixed_job(args) -> dict:
    """The open loop of Section 6.1 for the nominal flat map and, when the plugin has one, the true residual's:
    ``{reference: {model: [error, saturations]}}`` (no seed: no model is learned)."""
    from ..flatmap import compose
    from ..plugins import real_plant, true_residual_or_none
    from .open_loop import evaluate_open_loop

    system_name, config_json = args
    config = ExperimentConfig.model_validate_json(config_json)
    plugin = get_system(system_name)
    system = plugin.build(config)
    plant = real_plant(plugin, config, "the open-loop experiment")
    true = true_residual_or_none(plugin, config)
    out: dict[str, dict[str, list]] = {}
    models = (("nominal", None), ("true", true)) if true is not None else (("nominal", None),)
    for label, res in models:
        fm = compose(system, res)
        for ref in plugin.references(config):
            r = evaluate_open_loop(system, fm, true, ref, config.open_loop.dt, plant=plant)
            out.setdefault(ref.name, {})[label] = [r.error, r.saturations]
    return out


def _train_job(args) -> list:
    """Train (or find in the cache) the model of one configuration and seed: ``[hash, seed, wall time, reused]``."""
    import torch

    from .reproduce import trained_model

    system_name, config_json, seed, models_dir, threads = args
    torch.set_num_threads(threads)
    config = ExperimentConfig.model_validate_json(config_json)
    _, wall, reused = trained_model(system_name, config, seed, Path(models_dir))
    return [training_key_hash(config), seed, float(wall), bool(reused)]


def _plain(v):
    """A job's value as JSON data (a pydantic report, e.g. the out-of-domain one, as its dict)."""
    return v.model_dump(mode="json") if isinstance(v, BaseModel) else v


def _compact(kind: str, result) -> dict | list:
    """What a sweep keeps of a per-seed job's result: errors, saturations, the closed loop's cells without their
    paths, the out-of-domain reports; JSON data, small."""
    if kind == "open-loop":  # (seed, errors, saturations, paths, training time, out-of-domain reports)
        ood = result[5] if len(result) > 5 else {}
        return {"errors": result[1], "saturations": result[2], "ood": {k: _plain(v) for k, v in ood.items()}}
    if kind == "closed-loop":  # (seed, {reference: {controller: cell tuple, "backend": str, "ood": report}})
        return {ref: {name: ([c[0], None, *c[2:]] if isinstance(c, (tuple, list)) else _plain(c))
                      for name, c in cells.items()} for ref, cells in result[1].items()}
    return result


def _task(spec) -> dict | list:
    """One evaluation of the sweep (``spec = (kind, args, cache file or None)``); its result is also written
    to the cache file, atomically, before it is returned."""
    kind, args, cache = spec
    if kind == "fixed":
        result = _fixed_job(args)
    elif kind == "open-loop":
        from .reproduce import _seed_job

        result = _compact(kind, _seed_job(args))
    elif kind == "closed-loop":
        from .closed_loop import _seed_job as closed_seed_job

        result = _compact(kind, closed_seed_job(args))
    else:
        raise ValueError(f"unknown sweep task {kind!r}")
    if cache is not None:
        write_atomic(cache, json.dumps({"kind": kind, "result": result}))
    return result


def _cached(path: Path, kind: str):
    """A cached evaluation's result, or ``None`` when there is none or it cannot be read."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("kind") != kind or "result" not in data:
        return None
    return data["result"]


# --------------------------------------------------------------------------- the sweep
def _stats(e: np.ndarray) -> tuple[float, float]:
    return float(e.mean()), float(e.std(ddof=1)) if e.size > 1 else 0.0


@dataclass
class SettingsRun:
    """What :func:`evaluate_settings` computed: the rows (one per setting, reference, model or controller), the
    models ``Δ̂_Θ`` they used, the training key hash of each setting, how many evaluations ran and how many were
    found in ``OUT/tasks``, where they ran, and the settings whose true-residual open loop is off tolerance."""

    rows: list[SweepRow]
    models: list[SweepModel]
    training_keys: list[str]
    tasks_run: int
    tasks_cached: int
    executor: str
    threads: int
    failures: list[str]


def _model_sizes(path: Path) -> tuple[int | None, int | None]:
    """The transitions a cached model was fitted on and validated on (its checkpoint's training report)."""
    from ..checkpoints import load_checkpoint
    from ..errors import CheckpointError

    try:
        report = load_checkpoint(path)[1].get("report") or {}
    except CheckpointError:
        return None, None
    n_train, n_val = report.get("n_train"), report.get("n_val")
    return (n_train if isinstance(n_train, int) else None), (n_val if isinstance(n_val, int) else None)


def evaluate_settings(system_name: str, settings: Sequence[Mapping[str, Any]], configs: Sequence[ExperimentConfig],
                      seeds: int, out: Path, *, parts: Sequence[str] = ("open-loop",), nmpc_seeds: int | None = None,
                      executor: Executor | None = None, threads: int | None = None, progress: bool | None = None,
                      label: str = "sweep") -> SettingsRun:
    """The experiments of Section 6 for every setting (``configs[i]`` is ``settings[i]`` applied to the base) and
    seed ``0 … seeds−1``, on ``executor`` (default: this process), with the caches of ``out`` (module docstring):
    round 1 trains each model ``Δ̂_Θ`` that is not in ``OUT/models``, once per training key and seed; round 2
    runs each evaluation that is not in ``OUT/tasks``.  ``parts``: ``open-loop`` (Section 6.1) and/or
    ``closed-loop`` (Section 6.2; NMPC on the first ``nmpc_seeds`` seeds, default all).  Writes no result
    files (:func:`run_sweep` and :func:`flatres.experiments.curves.run_curves` do); ``label`` names the
    progress bars.  The settings are not admitted here (:func:`admit_settings`)."""
    threads = job_threads(threads)
    nmpc_seeds = seeds if nmpc_seeds is None else nmpc_seeds
    plugin = get_system(system_name)
    out = Path(out).absolute()  # the tasks may run in another working folder (a Ray worker)
    models_dir = init_hashed_models(out / "models")
    tasks_dir = out / "tasks"
    tasks_dir.mkdir(parents=True, exist_ok=True)
    own = executor is None
    executor = executor if executor is not None else LocalExecutor(1)
    try:
        # ---- the evaluations, and which of them are already done
        cfg_json = [c.model_dump_json() for c in configs]
        keys = [training_key_hash(c) for c in configs]
        # each evaluation by its cache file: settings that would repeat one share it
        specs: dict[Path, tuple[str, tuple]] = {}  # cache file -> (kind, job arguments)
        where: dict[tuple, Path] = {}  # (setting index, kind, seed) -> cache file

        def add(i: int, kind: str, seed: int | None, args: tuple, nmpc: bool = False) -> None:
            # what an evaluation reads: not the curves' settings; the nominal and true-residual open loops
            # not the data or training settings either
            drop = ("curves", "data", "train") if kind == "fixed" else ("curves",)
            cfg = json.dumps({k: v for k, v in json.loads(cfg_json[i]).items() if k not in drop})
            cache = tasks_dir / f"{_task_key(kind, system_name, cfg, seed, nmpc)}.json"
            specs.setdefault(cache, (kind, args))
            where[(i, kind, seed)] = cache

        for i, cj in enumerate(cfg_json):
            if "open-loop" in parts:
                add(i, "fixed", None, (system_name, cj))
                for s in range(seeds):
                    add(i, "open-loop", s, (system_name, cj, s, str(models_dir), threads))
            if "closed-loop" in parts:
                for s in range(seeds):
                    add(i, "closed-loop", s, (system_name, cj, s, s < nmpc_seeds, str(models_dir), threads),
                        s < nmpc_seeds)
        found: dict[Path, Any] = {}
        todo: list[tuple[Path, tuple[str, tuple]]] = []
        for cache, (kind, args) in specs.items():
            hit = _cached(cache, kind)
            if hit is not None:
                found[cache] = hit
            else:
                todo.append((cache, (kind, args)))
        # ---- round 1: every model the remaining evaluations need, trained once
        need: dict[tuple[str, int], tuple[str, int, ExperimentConfig]] = {}
        for _, (kind, args) in todo:
            if kind != "fixed":
                cfg = configs[cfg_json.index(args[1])]
                need.setdefault((training_key_hash(cfg), args[2]), (args[1], args[2], cfg))
        # a checkpoint is trained again unless it may stand for the model (its seed, training settings and
        # architecture match: reusable_model); the evaluations then load it instead of training it each
        train = [(system_name, cj, s, str(models_dir), threads) for cj, s, cfg in need.values()
                 if reusable_model(system_name, cfg, s, models_dir)[0] is None]
        trained: dict[tuple[str, int], tuple[float, bool]] = {}
        if train:
            for key, s, wall, reused in executor.map(_train_job, train, f"{system_name} {label}: train", "model",
                                                     progress):
                trained[(key, s)] = (wall, not reused)
        # ---- round 2: the evaluations
        if todo:
            done = executor.map(_task, [(kind, args, cache) for cache, (kind, args) in todo],
                                f"{system_name} {label}: evaluate", "task", progress)
            for (cache, _), r in zip(todo, done):
                found[cache] = json.loads(json.dumps(r))  # the form a cached result has
        results = {w: found[cache] for w, cache in where.items()}
    finally:
        if own:
            executor.close()
    rows = _rows(plugin, settings, configs, keys, results, parts, seeds)
    used = sorted({(keys[i], s) for i in range(len(settings)) for s in range(seeds)})
    models = []
    for k, s in used:
        n_train, n_val = _model_sizes(models_dir / f"{k}-seed{s}.pt")
        models.append(SweepModel(file=f"{k}-seed{s}.pt", seed=s, training_key=k,
                                 trained_now=trained.get((k, s), (0, False))[1],
                                 wall_time_s=trained[(k, s)][0] if (k, s) in trained else None,
                                 n_train=n_train, n_val=n_val))
    tolerance = {json.dumps(st, sort_keys=True): c.open_loop.true_tolerance for st, c in zip(settings, configs)}
    failures = []
    for r in rows:
        tol = tolerance[json.dumps(r.setting, sort_keys=True)]
        if r.part == "open-loop" and r.name == "true" and not r.error_mean <= tol:
            failures.append(f"setting {setting_text(r.setting)}: the true residual's open-loop error on {r.reference} "
                            f"is {r.error_mean:.3g}, above open_loop.true_tolerance = {tol:g}: the plugin's model, "
                            "its true plant or the integration step disagree")
    return SettingsRun(rows=rows, models=models, training_keys=keys, tasks_run=len(todo),
                       tasks_cached=len(specs) - len(todo), executor=executor.describe(), threads=threads,
                       failures=failures)


def run_sweep(system_name: str, base: ExperimentConfig, grid: Mapping[str, Sequence[Any]], seeds: int, out: Path, *,
              part: str = "open-loop", nmpc_seeds: int | None = None, executor: Executor | None = None,
              threads: int | None = None, command: str = "", progress: bool | None = None,
              allow_infeasible: bool = False, admitted: bool = False) -> SweepResults:
    """Run the sweep of ``grid`` over ``base`` with seeds ``0 … seeds−1`` on ``executor`` (default: this process)
    and write ``sweep.json``, ``sweep.md`` and a figure per swept key into ``out`` (module docstring).

    ``part``: ``open-loop`` (Section 6.1), ``closed-loop`` (Section 6.2; NMPC on the first ``nmpc_seeds``
    seeds, default all) or ``all``.  Every setting is admitted first
    (:func:`flatres.admission.admit_experiment`) unless ``admitted``.  Each job uses ``threads`` torch threads
    (default :data:`~flatres.experiments.executor.DEFAULT_THREADS`).  The work is :func:`evaluate_settings`.
    """
    t_start = time.perf_counter()
    if part not in PARTS:
        raise UsageError(f"part must be one of {', '.join(PARTS)}, got {part!r}")
    if seeds < 1:
        raise UsageError(f"--seeds must be at least 1, got {seeds}")
    nmpc_seeds = seeds if nmpc_seeds is None else nmpc_seeds
    if not 0 <= nmpc_seeds <= seeds:
        raise UsageError(f"--nmpc-seeds must be between 0 and --seeds = {seeds}, got {nmpc_seeds}")
    threads = job_threads(threads)
    plugin = get_system(system_name)
    grid = {k: list(v) for k, v in grid.items()}
    settings = grid_settings(grid)
    configs = setting_configs(plugin, base, settings)
    parts = ("open-loop", "closed-loop") if part == "all" else (part,)
    if "closed-loop" in parts:
        for s, c in zip(settings, configs):
            if c.closed_loop is None:
                raise UsageError(f"--grid setting {setting_text(s)}: configuration {c.name} has no closed_loop "
                                 "settings; use --part open-loop")
    if not admitted:
        admit_settings(plugin, settings, configs, allow_infeasible)
    out = Path(out).absolute()
    run = evaluate_settings(system_name, settings, configs, seeds, out, parts=parts, nmpc_seeds=nmpc_seeds,
                            executor=executor, threads=threads, progress=progress)
    system = plugin.build(base)
    res = SweepResults(
        system=system_name, part=part, config=base, grid=grid, settings=settings, training_keys=run.training_keys,
        seeds=list(range(seeds)), nmpc_seeds=list(range(nmpc_seeds)) if "closed-loop" in parts else [],
        flat_output=list(system.substate_names[0]),
        flat_output_units=[system.units.get(n, "") for n in system.substate_names[0]],
        rows=run.rows, models=run.models, executor=run.executor, threads=run.threads, tasks_run=run.tasks_run,
        tasks_cached=run.tasks_cached, wall_time_s=time.perf_counter() - t_start, command=command,
        failures=run.failures)
    out.mkdir(parents=True, exist_ok=True)
    with all_or_none(out, ["sweep"]):  # sweep.json, sweep.md and every sweep_KEY.png, or none of them
        write_atomic(out / "sweep.json", json.dumps(res.model_dump(mode="json"), indent=2))
        write_atomic(out / "sweep.md", sweep_markdown(res))
        sweep_figures(res, out)
    return res


def retire_sweep(out: Path, config_json: str, run: dict | None = None, say=None) -> list[Path]:
    """:func:`flatres.files.retire_stale` for a sweep: the family ``sweep`` (``sweep.json``, ``sweep.md`` and the
    figures ``sweep_KEY.png``) of an earlier sweep goes into ``OUT/stale/<time>/`` when it was made with other
    settings (the base configuration ``config_json``, and ``run``: the grid, the part, the seeds); the other
    families, and the model and task caches, stay.  ``say`` is told what was moved and why.  Returns the moved
    files."""
    from ..files import retire_stale

    return retire_stale(out, ["sweep"], config_json, run, say=say)


def admit_settings(plugin, settings, configs, allow_infeasible: bool = False) -> None:
    """:func:`flatres.admission.admit_experiment` for every setting whose model or references differ (settings
    that differ only in their ``data`` or ``train`` entries are admitted once); a refusal names the setting."""
    from ..admission import admit_experiment
    from ..errors import AdmissionError

    seen = set()
    for s, c in zip(settings, configs):
        d = c.model_dump(mode="json")
        key = json.dumps({k: v for k, v in d.items() if k not in ("data", "train")}, sort_keys=True)
        if key in seen:
            continue
        seen.add(key)
        try:
            admit_experiment(plugin, c, allow_infeasible=allow_infeasible,
                             warn=lambda msg, s=s: print(f"flatres: --grid setting {setting_text(s)}: {msg}",
                                                         file=sys.stderr))
        except AdmissionError as e:
            raise AdmissionError(f"--grid setting {setting_text(s)}: {e}", getattr(e, "report", None)) from None


def _reports(items) -> list:
    """Out-of-domain reports back from their JSON form (``None`` where a model carries no training domain)."""
    from ..domain import DomainReport

    return [DomainReport.model_validate(d) if isinstance(d, dict) else None for d in items]


def _rows(plugin, settings, configs, keys, results, parts, seeds) -> list[SweepRow]:
    from ..domain import aggregate
    from .closed_loop import _row

    rows: list[SweepRow] = []
    for i, (setting, cfg) in enumerate(zip(settings, configs)):
        refs = [r.name for r in plugin.references(cfg)]
        files = [f"{keys[i]}-seed{s}" for s in range(seeds)]
        if "open-loop" in parts:
            fixed = results[(i, "fixed", None)]
            learned = [results[(i, "open-loop", s)] for s in range(seeds)]
            for ref in refs:
                for label in ("nominal", "true"):
                    if label in fixed[ref]:
                        e, sat = fixed[ref][label]
                        rows.append(SweepRow(setting=setting, part="open-loop", reference=ref, name=label,
                                             error_mean=float(e), error_std=0.0, n_seeds=1, errors=[float(e)],
                                             saturations=int(sat)))
                e = np.array([r["errors"][ref] for r in learned], float)
                mean, std = _stats(e)
                rows.append(SweepRow(setting=setting, part="open-loop", reference=ref, name="learned",
                                     error_mean=mean, error_std=std, n_seeds=int(e.size), errors=e.tolist(),
                                     saturations=int(sum(r["saturations"][ref] for r in learned)), models=files,
                                     **aggregate(_reports(r.get("ood", {}).get(ref) for r in learned))))
        if "closed-loop" in parts:
            per_seed = [results[(i, "closed-loop", s)] for s in range(seeds)]
            for ref in refs:
                backend = per_seed[0][ref]["backend"]
                for name, label in [(c, c) for c in CONTROLLERS] + [("true:flat", "flat-true"),
                                                                     ("true:nmpc", "nmpc-true")]:
                    cells = [r[ref][name] for r in per_seed if name in r[ref]]
                    if not cells:
                        continue
                    # the rows that use the learned model
                    learned = name in ("flat-learned", "flat-lqg", "flat-mpc", "nmpc", "nmpc-fast")
                    ood = _reports(r[ref].get("ood") for r in per_seed if name in r[ref]) if learned else None
                    row = _row(ref, label, cells, cells[0][5] if "nmpc" in name else backend, ood)
                    rows.append(SweepRow(
                        setting=setting, part="closed-loop", reference=ref, name=label, error_mean=row.error_mean,
                        error_std=row.error_std, n_seeds=row.n_seeds, errors=row.errors, saturations=row.saturations,
                        models=files[: row.n_seeds] if learned else [], solver_failures=row.solver_failures,
                        nonfinite_events=row.nonfinite_events, backend=row.backend,
                        time_per_update_s=row.time_per_update_s, ood_fraction=row.ood_fraction,
                        ood_first_t=row.ood_first_t, ood_where=row.ood_where))
    return rows


# --------------------------------------------------------------------------- tables and figures
def _value_text(v) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def sweep_markdown(res: SweepResults) -> str:
    """The sweep's table: one line per (setting, reference, model or controller), errors as mean ± std over
    seeds in flat-output units, with the grid, the seeds and where the tasks ran."""
    from .report import _fmt

    keys = list(res.grid)
    units = ", ".join(f"{n} in {u}" if u else n for n, u in zip(res.flat_output, res.flat_output_units))
    lines = [
        f"# Sweep of {res.system}, configuration `{res.config.name}`",
        "",
        f"Command: `{res.command}`" if res.command else "",
        "",
        "Grid: " + "; ".join(f"`{k}` ∈ {{{', '.join(_value_text(v) for v in vals)}}}" for k, vals in res.grid.items())
        + f" ({len(res.settings)} settings); seeds {res.seeds[0]}…{res.seeds[-1]}"
        + (f", NMPC on seeds {res.nmpc_seeds[0]}…{res.nmpc_seeds[-1]}" if res.nmpc_seeds else "")
        + f"; {len(res.models)} models.",
        "",
        f"Error e = mean_k ‖y(kτ) − y_ref(kτ)‖ of the flat output ({units}); mean ± std over the seeds.",
        f"Ran on {res.executor}, {res.threads} torch thread(s) per task: {res.tasks_run} tasks run, "
        f"{res.tasks_cached} taken from `tasks/` (an earlier run of the same settings); {res.wall_time_s:.1f} s.",
        "",
    ]
    for part, title in (("open-loop", "Open loop (Section 6.1)"), ("closed-loop", "Closed loop (Section 6.2)")):
        rows = [r for r in res.rows if r.part == part]
        if not rows:
            continue
        closed = part == "closed-loop"
        head = [*(f"`{k}`" for k in keys), "reference", "controller" if closed else "model", "error", "seeds",
                "saturations"]
        if closed:
            head += ["time per update: median", "solver failures"]
        lines += [f"## {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in rows:
            err = _fmt(r.error_mean) + (f" ± {_fmt(r.error_std)}" if r.n_seeds > 1 else "")
            cells = [*(_value_text(r.setting[k]) for k in keys), r.reference, r.name, err, str(r.n_seeds),
                     str(r.saturations)]
            if closed:
                t = r.time_per_update_s.median if r.time_per_update_s is not None else float("nan")
                cells += [f"{t * 1e6:.3g} µs" if t < 1e-3 else f"{t * 1e3:.3g} ms",
                          "" if r.solver_failures is None else str(r.solver_failures)]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    outside = [r for r in res.rows if r.ood_fraction and r.name in ("learned", "flat-learned")]
    if outside:
        lines += ["## Out of the training data", "",
                  *(f"* {setting_text(r.setting)}, {r.part}, {r.reference}: the learned model is evaluated outside "
                    f"the region its data covered {100 * r.ood_fraction:.0f} % of the time, first at "
                    f"t = {r.ood_first_t:.2f} s ({r.ood_where}); its error there is extrapolation."
                    for r in outside), ""]
    if res.failures:
        lines += ["## Failures", "", *(f"* {f}" for f in res.failures), ""]
    lines += ["Figures: " + ", ".join(f"`{figure_name(k)}`" for k in keys) + ", made by the command above.", ""]
    return "\n".join(lines)


#: the rows drawn in the figures (the true-residual rows check the integration, and stay in the tables)
PLOTTED = {"open-loop": ("nominal", "learned"), "closed-loop": ("flat-nominal", "flat-learned", "nmpc")}


def _numeric(values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)


def sweep_figures(res: SweepResults, out: Path) -> list[Path]:
    """For each swept key, ``sweep_KEY.png``: the error (mean ± std over seeds) against the key's value, a panel
    per (part, reference), a line per model or controller and per value of the other swept keys; logarithmic
    axes where the values span more than a decade."""
    import matplotlib.pyplot as plt

    from .report import _save

    written = []
    layout = [(p, list(dict.fromkeys(r.reference for r in res.rows if r.part == p)))
              for p in ("open-loop", "closed-loop") if any(r.part == p for r in res.rows)]
    n_rows, n_cols = max(1, len(layout)), max([1, *(len(refs) for _, refs in layout)])
    unit = res.flat_output_units[0] if len(set(res.flat_output_units)) == 1 else ""
    for key, values in res.grid.items():
        others = [k for k in res.grid if k != key]
        numeric = _numeric(values)
        xs = list(values) if numeric else list(range(len(values)))
        fig, axes = plt.subplots(n_rows, n_cols, figsize=(4.8 * n_cols, 3.6 * n_rows + 0.4), squeeze=False)
        for ax in axes.flat:
            ax.set_visible(False)
        panels = [(axes[i, j], part, ref) for i, (part, refs) in enumerate(layout) for j, ref in enumerate(refs)]
        for ax, part, ref in panels:
            ax.set_visible(True)
            means_all = []
            for ci, name in enumerate(PLOTTED[part]):
                combos = dict.fromkeys(json.dumps([r.setting[k] for k in others]) for r in res.rows
                                       if r.part == part and r.reference == ref and r.name == name)
                for li, combo in enumerate(combos):
                    fixed = dict(zip(others, json.loads(combo)))
                    by_value = {}
                    for r in res.rows:
                        if (r.part == part and r.reference == ref and r.name == name
                                and all(r.setting[k] == v for k, v in fixed.items())):
                            by_value[json.dumps(r.setting[key])] = r
                    pts = [(x, by_value[json.dumps(v)]) for x, v in zip(xs, values) if json.dumps(v) in by_value]
                    if not pts:
                        continue
                    m = np.array([p[1].error_mean for p in pts])
                    s = np.array([p[1].error_std for p in pts])
                    lower = np.minimum(s, np.where(m > 0, 0.9 * m, s))  # a log axis has no room below zero
                    label = name + (f" ({setting_text(fixed)})" if fixed else "")
                    ax.errorbar([p[0] for p in pts], m, yerr=[lower, s], color=f"C{ci}",
                                linestyle=("-", "--", ":", "-.")[li % 4], marker="os^vD"[li % 5], capsize=3,
                                label=label)
                    means_all += [v for v in m if np.isfinite(v)]
            pos = [v for v in means_all if v > 0]
            if pos and len(pos) == len(means_all) and max(pos) / min(pos) > 10:
                ax.set_yscale("log")
            if numeric and min(values) > 0 and max(values) / min(values) >= 10:
                ax.set_xscale("log")
            if not numeric:
                ax.set_xticks(xs, [_value_text(v) for v in values])
            elif all(isinstance(v, int) for v in values):
                ax.set_xticks(xs, [str(v) for v in values])
            ax.set_xlabel(key)
            ax.set_ylabel(f"error e ({unit})" if unit else "error e")
            ax.set_title(f"{part}, {ref}")
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=7)
        fig.suptitle(f"{res.system} ({res.config.name}): error against {key}, mean ± std over "
                     f"{len(res.seeds)} seed(s)", fontsize=10)
        path = out / figure_name(key)
        _save(fig, path, res.command)
        written.append(path)
    return written
