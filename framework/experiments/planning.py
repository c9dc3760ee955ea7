"""Planning with the learned model, executed on the true plant: ``flatres plan`` and ``reproduce --part planning``.

For each of ``PlanningConfig.pairs`` fixed random start/goal pairs, a plan is made (``flatres.planning``) with the
nominal, the true and each seed's learned flat map, and executed on the true plant open loop (the feed-forward
``Ψ̂`` of the model that planned it, Section 6.1's protocol) and closed loop (the flatness controller of Section 6.2
on that model).  Reported per model and mode: the final flat-output error ``‖y(T) − y_goal‖`` and the mean tracking
error ``mean_k ‖y(kτ) − y_plan(kτ)‖``; and the planning time (median, 95th percentile).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel

from .. import __version__
from ..angles import wrap
from ..config import ExperimentConfig, named_protocol, protocol_differences
from ..errors import AdmissionError
from ..files import write_atomic
from ..flatmap import compose
from ..planning import PlanRequest, PlanResult, plan
from ..plugins import get_system, real_plant, true_residual_or_none
from .open_loop import evaluate_open_loop


class PlanningRow(BaseModel):
    """One (model, mode) cell: final and mean errors over every executed plan, in flat-output units."""

    model: str
    mode: Literal["open-loop", "closed-loop"]
    final_error_mean: float
    final_error_median: float
    final_error_max: float
    tracking_error_mean: float
    n_plans: int
    refused: int
    final_errors: list[float]


class PlanningResults(BaseModel):
    """Contents of ``planning.json``."""

    system: str
    part: Literal["planning"] = "planning"
    config: ExperimentConfig
    seeds: list[int]
    pairs: list[dict]
    flat_output: list[str]
    flat_output_units: list[str]
    rows: list[PlanningRow]
    plan_time_s: dict[str, dict[str, float]]
    refusals: list[str]
    command: str
    flatres_version: str = __version__
    protocol_differences: list[str] = []


def planning_pairs(plugin, config: ExperimentConfig) -> list[tuple[dict, dict]]:
    """The fixed random start/goal pairs of ``config.planning`` (module docstring), deterministic in its seed."""
    pc = config.planning
    system = plugin.build(config)
    ys = list(system.substate_names[0])
    region = plugin.check_region(config)
    lo = np.array([region[n][0] for n in ys], float)
    hi = np.array([region[n][1] for n in ys], float)
    if pc.start_box:
        unknown = [k for k in pc.start_box if k not in ys]
        if unknown:
            raise ValueError(f"planning.start_box names {unknown}; the flat output of {system.name} is {ys}")
        slo = np.array([pc.start_box.get(n, (lo[i], hi[i]))[0] for i, n in enumerate(ys)])
        shi = np.array([pc.start_box.get(n, (lo[i], hi[i]))[1] for i, n in enumerate(ys)])
    else:
        c, w = 0.5 * (lo + hi), 0.25 * (hi - lo)
        slo, shi = c - w, c + w
    rng = np.random.default_rng(pc.seed)
    pairs = []
    for _ in range(pc.pairs):
        for _attempt in range(1000):
            a = rng.uniform(slo, shi)
            d = rng.normal(size=len(ys))
            d /= np.linalg.norm(d)
            b = a + rng.uniform(*pc.distance) * d
            if np.all(b >= lo) and np.all(b <= hi):
                break
        else:
            raise ValueError(f"planning: no goal at distance {pc.distance} inside the region from the start box")
        start = {n: float(v) for n, v in zip(ys, a)} | dict(pc.endpoint_state)
        goal = {n: float(v) for n, v in zip(ys, b)} | dict(pc.endpoint_state)
        if pc.align is not None:
            heading = math.atan2(b[1] - a[1], b[0] - a[0])
            start[pc.align] = goal[pc.align] = heading
        pairs.append((start, goal))
    return pairs


def _request(config: ExperimentConfig, start: dict, goal: dict) -> PlanRequest:
    return PlanRequest.model_validate({"start": start, "goal": goal, "duration": config.planning.duration,
                                       **config.planning.request})


def execute(system, flat_map, true_residual, plant, result: PlanResult, config: ExperimentConfig, seed: int,
            closed_loop: bool = True) -> dict:
    """Execute a plan on the true plant: open loop (the planning model's feed-forward) and, with closed-loop
    settings, closed loop (the flatness controller on that model); final and mean errors of each."""
    from .closed_loop import run_flat

    ref = result.reference()
    periods = system.periods(list(system.substate_names[0]))
    goal = np.asarray(result.goal_jet[: system.m])
    out = {}
    ol = evaluate_open_loop(system, flat_map, true_residual, ref, config.open_loop.dt, plant=plant)
    out["open-loop"] = (float(np.linalg.norm(wrap(ol.path[-1] - goal, periods))), ol.error, ol.path)
    if closed_loop and config.closed_loop is not None:
        xp0, _ = system.pf_to_plant()(*flat_map.flat(ref.jet(0.0, system.r)[0]))
        run, _ = run_flat(system, flat_map.residual, true_residual, ref, config.closed_loop,
                          np.asarray(xp0).ravel(), seed, plant=plant)
        out["closed-loop"] = (float(np.linalg.norm(wrap(run.path[-1] - goal, periods))), run.error, run.path)
    return out


def _plan_all(fm, config, pairs, label):
    plans, times, refused = [], [], []
    for i, (start, goal) in enumerate(pairs):
        t0 = time.perf_counter()
        try:
            res = plan(fm, _request(config, start, goal), label)
        except AdmissionError as e:
            refused.append(f"{label}, pair {i}: {e}")
            plans.append(None)
            continue
        times.append(time.perf_counter() - t0)
        plans.append(res)
    return plans, times, refused


def _seed_job(args):
    system_name, config_json, seed, models_dir, threads = args
    import torch

    from .reproduce import trained_model

    torch.set_num_threads(threads)
    config = ExperimentConfig.model_validate_json(config_json)
    plugin = get_system(system_name)
    system = plugin.build(config)
    true = true_residual_or_none(plugin, config)
    plant = real_plant(plugin, config, "the planning experiment")
    res, _, _ = trained_model(system_name, config, seed, Path(models_dir) if models_dir else None)
    fm = compose(system, res)
    pairs = planning_pairs(plugin, config)
    plans, times, refused = _plan_all(fm, config, pairs, f"learned (seed {seed})")
    runs = [execute(system, fm, true, plant, p, config, seed) if p is not None else None for p in plans]
    return seed, [_pack(r) for r in runs], times, refused, [p.model_dump(mode="json") if p else None for p in plans]


def _pack(run):
    if run is None:
        return None
    return {mode: (f, e, path.tolist()) for mode, (f, e, path) in run.items()}


def _rows(label: str, runs: list, refused: int) -> list[PlanningRow]:
    rows = []
    for mode in ("open-loop", "closed-loop"):
        cells = [r[mode] for r in runs if r is not None and mode in r]
        if not cells:
            continue
        f = np.array([c[0] for c in cells])
        e = np.array([c[1] for c in cells])
        rows.append(PlanningRow(model=label, mode=mode, final_error_mean=float(f.mean()),
                                final_error_median=float(np.median(f)), final_error_max=float(f.max()),
                                tracking_error_mean=float(e.mean()), n_plans=len(cells), refused=refused,
                                final_errors=f.tolist()))
    return rows


def _timing(ts: list[float]) -> dict[str, float]:
    if not ts:
        return {"median": float("nan"), "p95": float("nan"), "n": 0}
    a = np.asarray(ts)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "n": int(a.size)}


def run_planning(system_name: str, config: ExperimentConfig, seeds: int, out: Path, jobs: int = 1,
                 command: str = "", progress: bool | None = None, threads: int | None = None,
                 executor=None) -> PlanningResults:
    """The planning experiment (module docstring) over seeds ``0 … seeds−1``; writes ``planning.json``,
    ``planning.md`` and ``planning.png`` into ``out``.  Each job uses ``threads`` torch threads (default 1)."""
    from .executor import job_threads
    from .reproduce import run_seed_jobs

    if seeds < 1:
        raise ValueError(f"--seeds must be at least 1, got {seeds}")
    plugin = get_system(system_name)
    system = plugin.build(config)
    true = true_residual_or_none(plugin, config)
    plant = real_plant(plugin, config, "the planning experiment")
    pairs = planning_pairs(plugin, config)
    rows, timing, refusals, paths = [], {}, [], {}
    maps = {"nominal": compose(system, None)}
    from ..flatmap import is_lower_triangular

    if true is not None and is_lower_triangular(true):
        maps["true"] = compose(system, true)
    for label, fm in maps.items():
        plans, times, refused = _plan_all(fm, config, pairs, label)
        runs = [execute(system, fm, true, plant, p, config, 0) if p is not None else None for p in plans]
        rows += _rows(label, runs, len(refused))
        timing[label] = _timing(times[1:] if len(times) > 1 else times)  # after the first call (the build)
        refusals += refused
        paths[label] = [(p, r) for p, r in zip(plans, runs)][:3]
    models_dir = out / "models"
    jobs = max(1, min(jobs, seeds))
    threads = job_threads(threads)
    args = [(system_name, config.model_dump_json(), s, str(models_dir), threads) for s in range(seeds)]
    results = run_seed_jobs(_seed_job, args, jobs, f"{system_name} {config.name}: planning", progress,
                            executor=executor)
    learned_runs, learned_times, n_ref = [], [], 0
    for seed, runs, times, refused, plans in results:
        learned_runs += [_unpack(r) for r in runs]
        learned_times += times[1:] if len(times) > 1 else times
        refusals += refused
        n_ref += len(refused)
        if seed == 0:
            paths["learned"] = [(PlanResult.model_validate(p) if p else None, _unpack(r))
                                for p, r in zip(plans, runs)][:3]
    rows += _rows("learned", learned_runs, n_ref)
    timing["learned"] = _timing(learned_times)
    res = PlanningResults(
        system=system_name, config=config, seeds=list(range(seeds)),
        pairs=[{"start": a, "goal": b} for a, b in pairs], flat_output=list(system.substate_names[0]),
        flat_output_units=[system.units.get(n, "") for n in system.substate_names[0]], rows=rows,
        plan_time_s=timing, refusals=refusals, command=command,
        protocol_differences=protocol_differences(config, named_protocol(plugin, config.name)))
    from .report import planning_figure, planning_markdown

    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "planning.json", json.dumps(res.model_dump(mode="json"), indent=2))
    write_atomic(out / "planning.md", planning_markdown(res))
    planning_figure(res, paths, out / "planning.png")
    return res


def _unpack(r):
    if r is None:
        return None
    return {mode: (f, e, np.asarray(p)) for mode, (f, e, p) in r.items()}
