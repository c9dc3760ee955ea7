"""``flatres reproduce SYSTEM --part open-loop``: the paper's open-loop experiment (Section 6.1, Table 1) over seeds.

For each seed ``s``: sample the plant data with seed ``s`` (Appendix protocol), train
``Δ̂_Θ`` with seed ``s`` (Section 5), compose ``(Φ̂, Ψ̂)`` (Theorem 3) and evaluate it
open loop on every reference; the nominal and true-residual maps are evaluated
once (they do not depend on the seed).  Results go to ``open_loop.json``,
``open_loop.md`` and ``open_loop.png`` in the output folder, written all or none
(:func:`flatres.files.all_or_none`).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from ..acceptance import Acceptance, accept_model
from ..admission import admit_experiment
from ..checkpoints import architecture_difference, compatibility_difference, load_checkpoint, save_checkpoint
from ..config import ExperimentConfig, named_protocol, protocol_differences
from ..domain import aggregate, along_reference
from ..errors import CheckpointError
from ..files import all_or_none, write_atomic
from ..flatmap import compose
from ..integration import data_substeps
from ..plant import describe_plant
from ..plugins import evaluation_params, get_system, plant_cases, real_plant, true_residual_or_none, true_rows_absent
from ..residual import NeuralResidual
from ..sampling import sample_data
from ..train import residual_skeleton, train_residual
from .executor import Executor, LocalExecutor, job_threads
from .open_loop import evaluate_open_loop, mean_to, open_loop_protocol, open_loop_reference, path_errors
from .results import OpenLoopResults, OpenLoopRow

MODELS = ("nominal", "true", "learned")
__all__ = ["write_atomic", "trained_model", "sample_data", "run_seed_jobs", "run_open_loop", "OpenLoopResults",
           "OpenLoopRow"]  # write_atomic, sample_data and the result models: re-exports


def _training_key(cfg: dict) -> dict:
    """The parts of a configuration that determine a trained model (not the evaluation settings): its system,
    params (without the plugin's ``evaluation_params``, which set only the evaluation), residual, data, train."""
    key = {k: cfg.get(k) for k in ("system", "params", "residual", "data", "train")}
    skip = evaluation_params(key["system"])
    if skip and isinstance(key["params"], dict):
        key["params"] = {k: v for k, v in key["params"].items() if k not in skip}
    return key


#: a models folder holding this file names its checkpoints by the hash of their training key
#: (``HASH-seedS.pt``, :func:`training_key_hash`) instead of by configuration name (``CONFIG-seedS.pt``)
HASHED_MODELS_MARKER = ".flatres-models-by-training-key"


def training_key_hash(config: ExperimentConfig | dict) -> str:
    """The content address of the models a configuration trains: the first 16 hex digits of the SHA-256 of its
    training key (system, params, residual, data, train; canonical JSON).  With the seed it names one model
    ``Δ̂_Θ`` (Section 5): two configurations with the same hash train bit-identical models for a seed."""
    import hashlib

    cfg = config.model_dump(mode="json") if isinstance(config, ExperimentConfig) else config
    text = json.dumps(_training_key(cfg), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def init_hashed_models(models_dir: str | Path) -> Path:
    """Create ``models_dir`` (if needed) as a content-addressed model cache (:data:`HASHED_MODELS_MARKER`):
    :func:`trained_model` then keeps the model of a configuration and seed in ``HASH-seedS.pt``."""
    models_dir = Path(models_dir)
    marker = models_dir / HASHED_MODELS_MARKER
    if not marker.is_file():
        write_atomic(marker, "flatres: the checkpoints in this folder are named HASH-seedS.pt, HASH the first 16 "
                             "hex digits of the SHA-256 of their training settings (system, params, residual, "
                             "data, train) as canonical JSON\n")
    return models_dir


def model_path(models_dir: str | Path, config: ExperimentConfig, seed: int) -> Path:
    """Where :func:`trained_model` keeps the model of ``config`` and ``seed`` in ``models_dir``:
    ``HASH-seedS.pt`` in a content-addressed folder (:func:`init_hashed_models`), else ``CONFIG-seedS.pt``."""
    models_dir = Path(models_dir)
    if (models_dir / HASHED_MODELS_MARKER).is_file():
        return models_dir / f"{training_key_hash(config)}-seed{seed}.pt"
    return models_dir / f"{config.name}-seed{seed}.pt"


def _first_difference(a, b, where: str = "") -> str | None:
    """The first place (``data.n_trajectories``) where two JSON values differ, with both values."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            sub = f"{where}.{k}" if where else str(k)
            if k not in a or k not in b:
                return f"{sub} only in the {'configuration' if k in b else 'checkpoint'}"
            d = _first_difference(a[k], b[k], sub)
            if d is not None:
                return d
        return None
    if a != b:
        return f"{where or 'value'}: {json.dumps(a)} in the checkpoint, {json.dumps(b)} in the configuration"
    return None


def _reuse_difference(res, meta: dict, plugin, config: ExperimentConfig, system, expected, seed: int,
                      by_training_key: bool = False) -> str | None:
    """Why the checkpoint ``(res, meta)`` may not stand for the model this configuration trains with ``seed``, or
    ``None``: its system, its seed (of the training and of the sampled data), its architecture, what
    :func:`flatres.checkpoints.compatibility_difference` compares (the configuration's name, except in a folder
    named by training key, whose models are shared by configurations with the same training settings; params;
    residual structure) and its training settings (system, params, residual, data, train) must all match."""
    cfg_dump = config.model_dump(mode="json")
    if meta.get("system") != plugin.name:
        return f"system {meta.get('system')!r} in the checkpoint, {plugin.name!r} in the configuration"
    report = meta.get("report") if isinstance(meta.get("report"), dict) else {}
    found = report.get("seed")
    if not isinstance(found, int) or isinstance(found, bool):
        return f"it records no seed; seed {seed} is wanted"
    if found != seed:
        return f"seed {found} in the checkpoint, {seed} wanted (a copy of another seed's model)"
    d = architecture_difference(res, expected)
    if d is not None:
        return d
    d = compatibility_difference(meta, plugin, config, system, check_name=not by_training_key, hints=False)
    if d is not None:
        return f"it {d}"
    d = _first_difference(_training_key(meta["config"]), _training_key(cfg_dump))
    if d is not None:
        return f"training setting {d}"
    wall = report.get("wall_time_s")
    if not isinstance(wall, (int, float)) or not math.isfinite(wall):
        return "it records no training time"
    return None


def reusable_model(system_name: str, config: ExperimentConfig, seed: int, models_dir: Path | None
                   ) -> tuple[NeuralResidual | None, dict | None, str | None]:
    """The checkpoint of ``config`` and ``seed`` in ``models_dir`` (:func:`model_path`) when it may be reused:
    ``(residual, metadata, None)``; ``(None, None, WHY)`` when there is one that may not (``WHY`` the line
    :func:`trained_model` prints), ``(None, None, None)`` when there is none."""
    if models_dir is None:
        return None, None, None
    ckpt = model_path(models_dir, config, seed)
    if not (ckpt.exists() or ckpt.is_symlink()):
        return None, None, None
    try:
        res, meta = load_checkpoint(ckpt)
    except CheckpointError as e:
        return None, None, f"checkpoint {ckpt} unreadable ({getattr(e, 'reason', str(e))}); retraining"
    plugin = get_system(system_name)
    system = plugin.build(config)
    expected = residual_skeleton(system, plugin.residual_structure(config), config.train)
    by_key = (Path(models_dir) / HASHED_MODELS_MARKER).is_file()
    diff = _reuse_difference(res, meta, plugin, config, system, expected, seed, by_key)
    if diff is not None:
        return None, None, f"checkpoint {ckpt} differs from the configuration ({diff}); retraining"
    return res, meta, None


def trained_model(system_name: str, config: ExperimentConfig, seed: int, models_dir: Path | None,
                  progress: bool = False):
    """Train the residual ``Δ̂_Θ`` of ``seed`` (Section 5), or reload it from ``models_dir``: the file
    ``NAME-seedS.pt``, or in a content-addressed folder (:func:`init_hashed_models`, the sweeps' cache)
    ``HASH-seedS.pt`` with ``HASH`` = :func:`training_key_hash` of the configuration (:func:`model_path`).

    A checkpoint is reused only when its system, seed (recorded in its training report), configuration name
    (except in a content-addressed folder), training settings (system, params, residual, data, train) and
    architecture (residual structure of Definition 1, hidden sizes, activation, periodic inputs, normalisation
    layout) all match (:func:`reusable_model`).  Otherwise, or when it cannot be read, one line goes to stderr
    (``checkpoint PATH unreadable (WHY); retraining`` or ``checkpoint PATH differs from the configuration (WHAT);
    retraining``) and the model is retrained and the checkpoint overwritten.  Returns ``(residual, training wall
    time in s, reused?)``.
    """
    res, meta, why = reusable_model(system_name, config, seed, models_dir)
    if res is not None:
        return res, float(meta["report"]["wall_time_s"]), True
    if why is not None:
        print(why, file=sys.stderr)
    plugin = get_system(system_name)
    system = plugin.build(config)
    data = sample_data(plugin, config, seed)
    res, report = train_residual(system, data, plugin.residual_structure(config), config.train, seed,
                                 progress=progress, desc=f"seed {seed}")
    if models_dir is not None:
        save_checkpoint(model_path(models_dir, config, seed), res, system=system_name,
                        config=config.model_dump(mode="json"), report=report)
    return res, report.wall_time_s, False


def _seed_job(args) -> tuple[int, dict[str, float], dict[str, int], dict[str, list], float, dict, Acceptance]:
    system_name, config_json, seed, models_dir, threads = args
    import torch

    torch.set_num_threads(threads)
    config = ExperimentConfig.model_validate_json(config_json)
    plugin = get_system(system_name)
    system = plugin.build(config)
    res, t_train, _ = trained_model(system_name, config, seed, Path(models_dir) if models_dir else None)
    acc = accept_model(plugin, config, res, seed)
    fm = compose(system, res)
    true = true_residual_or_none(plugin, config)
    base_plant = real_plant(plugin, config, "the open-loop experiment")
    substeps = open_loop_protocol(plugin, config).substeps
    errs, sats, paths, ood = {}, {}, {}, {}
    for ref, plant in plant_cases(plugin, config, base_plant, seed):
        ref = open_loop_reference(ref, config)
        r = evaluate_open_loop(system, fm, true, ref, config.open_loop.dt, plant=plant, substeps=substeps)
        errs[ref.name], sats[ref.name], paths[ref.name] = r.error, r.saturations, r.path.tolist()
        ood[ref.name] = along_reference(res, fm, ref, config.open_loop.dt)
    return seed, errs, sats, paths, t_train, ood, acc


def run_seed_jobs(job, args: list, jobs: int, desc: str, progress: bool | None,
                  executor: Executor | None = None) -> list:
    """Run ``job(a)`` for every per-seed argument tuple with a progress bar; results sorted by seed (the first
    element each job returns).  The jobs run on ``executor`` (:mod:`flatres.experiments.executor`), by
    default a :class:`~flatres.experiments.executor.LocalExecutor` of ``jobs`` spawned processes."""
    if executor is None:
        with LocalExecutor(max(1, jobs)) as ex:
            results = ex.map(job, args, desc, "seed", progress)
    else:
        results = executor.map(job, args, desc, "seed", progress)
    return sorted(results, key=lambda r: r[0])


def run_open_loop(system_name: str, config: ExperimentConfig, seeds: int, out: Path, jobs: int = 1,
                  command: str = "", progress: bool | None = None, allow_infeasible: bool = False,
                  admitted: bool = False, threads: int | None = None, executor: Executor | None = None
                  ) -> OpenLoopResults:
    """Run the open-loop experiment over seeds ``0 … seeds−1`` and write the results into ``out``.

    ``jobs`` seeds run at once in spawned processes, each with ``threads`` torch threads (default
    :data:`~flatres.experiments.executor.DEFAULT_THREADS`).

    Before any training, the model and every reference are admitted
    (:func:`flatres.admission.admit_experiment`; ``admitted=True`` when the caller already did).
    A ``true`` row above ``config.open_loop.true_tolerance`` is listed in the results' ``failures``.
    """
    if seeds < 1:
        raise ValueError(f"--seeds must be at least 1, got {seeds}")
    plugin = get_system(system_name)
    if not admitted:
        admit_experiment(plugin, config, allow_infeasible=allow_infeasible,
                         warn=lambda msg: print(msg, file=sys.stderr))
    system = plugin.build(config)
    plant = real_plant(plugin, config, "the open-loop experiment")
    true = true_residual_or_none(plugin, config)
    if true is None:
        print(f"flatres: system {system.name} gives no true_residual: the open loop's 'true' rows (the flat map "
              "of f̄ + Δ) are left out", file=sys.stderr)
    cases = [(open_loop_reference(ref, config), p) for ref, p in plant_cases(plugin, config, plant)]
    refs = [ref for ref, _ in cases]
    proto = open_loop_protocol(plugin, config, warn=lambda msg: print(f"flatres: warning: {msg}", file=sys.stderr))
    dt = config.open_loop.dt

    def scored(ref, full: list[float], ps: list) -> tuple[list[float], dict[str, list[float]]]:
        """Per-seed errors at the protocol's horizon (the whole duration: as evaluated) and at further horizons."""
        errs = [path_errors(system, p, paths[(ref.name, "reference")]) for p in ps]
        at = {f"{h:g}": [mean_to(e, h, dt) for e in errs] for h in proto.horizons[ref.name]}
        if proto.horizon[ref.name] >= ref.duration - 1e-9:
            return list(full), at
        return [mean_to(e, proto.horizon[ref.name], dt) for e in errs], at

    rows: list[OpenLoopRow] = []
    paths: dict[tuple[str, str], np.ndarray] = {}
    from ..flatmap import is_lower_triangular

    with_true = true is not None and is_lower_triangular(true)  # beyond Definition 1 the true model has no flat map
    for label, res in (("nominal", None), ("true", true)) if with_true else (("nominal", None),):
        fm = compose(system, res)
        for ref, plant_r in cases:
            r = evaluate_open_loop(system, fm, true, ref, dt, plant=plant_r, substeps=proto.substeps)
            paths[(ref.name, label)] = r.path
            paths[(ref.name, "reference")] = r.reference
            e, at = scored(ref, [r.error], [r.path])
            rows.append(OpenLoopRow(reference=ref.name, model=label, error_mean=e[0], error_std=0.0, n_seeds=1,
                                    errors=e, saturations=r.saturations, horizon_s=proto.horizon[ref.name],
                                    errors_at=at))
    models_dir = out / "models"
    jobs = max(1, min(jobs, seeds))
    threads = job_threads(threads)
    args = [(system_name, config.model_dump_json(), s, str(models_dir), threads) for s in range(seeds)]
    results = run_seed_jobs(_seed_job, args, jobs, f"{system_name} {config.name}: train + open loop", progress,
                            executor=executor)
    for ref in refs:
        e, at = scored(ref, [r[1][ref.name] for r in results], [r[3][ref.name] for r in results])
        e = np.array(e)
        rows.append(OpenLoopRow(reference=ref.name, model="learned", error_mean=float(e.mean()),
                                error_std=float(e.std(ddof=1)) if e.size > 1 else 0.0, n_seeds=e.size,
                                errors=e.tolist(), saturations=int(sum(r[2][ref.name] for r in results)),
                                horizon_s=proto.horizon[ref.name], errors_at=at,
                                **aggregate([r[5][ref.name] for r in results])))
        # the representative learned path: the seed with the median error
        med = int(np.argsort(e)[len(e) // 2])
        paths[(ref.name, "learned")] = np.asarray(results[med][3][ref.name])
        paths[(ref.name, "learned-seed")] = np.array([results[med][0]])
    tol = config.open_loop.true_tolerance
    failures = [f"the true residual's open-loop error on {r.reference} is {r.error_mean:.3g}, above "
                f"open_loop.true_tolerance = {tol:g}: the plugin's model, its true plant or the integration step "
                "disagree" for r in rows if r.model == "true" and not r.error_mean <= tol]
    out_res = OpenLoopResults(system=system_name, config=config, seeds=list(range(seeds)),
                              flat_output=list(system.substate_names[0]),
                              flat_output_units=[system.units.get(n, "") for n in system.substate_names[0]], rows=rows,
                              train_time_s=[r[4] for r in results], command=command, failures=failures,
                              protocol_differences=protocol_differences(config, named_protocol(plugin, config.name)),
                              horizon_rule=proto.rule, plant=describe_plant(plant),
                              true_rows_absent=true_rows_absent(plugin, config),
                              plant_substeps={"data": data_substeps(plugin, config), "open_loop": proto.substeps},
                              acceptance=[r[6] for r in results])
    for a in out_res.acceptance:
        if not a.accepted:
            print(f"flatres: warning: {a.message}", file=sys.stderr)
    from .report import open_loop_figure, open_loop_markdown

    out.mkdir(parents=True, exist_ok=True)
    with all_or_none(out, ["open_loop"]):  # a full disk or an interrupt leaves the earlier files, not a mix
        write_atomic(out / "open_loop.json", json.dumps(out_res.model_dump(mode="json"), indent=2))
        write_atomic(out / "open_loop.md", open_loop_markdown(out_res))
        open_loop_figure(out_res, paths, out / "open_loop.png")
    return out_res
