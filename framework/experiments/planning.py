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
import sys
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel

from .. import __version__
from ..angles import wrap
from ..config import ExperimentConfig, named_protocol, protocol_differences
from ..domain import DomainReport, aggregate, along_reference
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
    #: learned rows: the fraction of the plans' samples outside the model's training data (mean over plans), how
    #: many plans leave it, and the first time and what left (:func:`flatres.domain.along_reference`)
    ood_fraction: float | None = None
    ood_plans: int | None = None
    ood_first_t: float | None = None
    ood_where: str | None = None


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


def _within_data(plugin, config: ExperimentConfig, system):
    """``(start, goal) ↦ bool``: whether the unconstrained plan between them (the minimum of the plan's cost with its
    boundary jets, the planner's initial guess) keeps every coordinate that the learned residual reads
    (its structure, Definition 1) inside the data's sampling box ``data.x0_low … x0_high``; ``None`` when the
    residual reads no coordinate that the box bounds.  Also returns the bounded names, for messages."""
    from ..planning import _basis, _unconstrained, endpoint

    structure = plugin.residual_structure(config)
    m = system.m
    read = sorted({(j - 1) * m + c for deps in structure.blocks.values() for j in deps for c in range(m)})
    plant_names = list(system.plant_state_names)
    lo_all, hi_all = np.asarray(config.data.x0_low, float), np.asarray(config.data.x0_high, float)
    cols, lo, hi = [], [], []
    for j in read:
        name = system.state_names[j]
        if name in plant_names and plant_names.index(name) < lo_all.size:
            cols.append(j)
            lo.append(lo_all[plant_names.index(name)])
            hi.append(hi_all[plant_names.index(name)])
    if not cols:
        return None, []
    lo, hi = np.array(lo), np.array(hi)
    fm = compose(system, None)
    periods = system.periods([system.state_names[j] for j in cols])

    def inside(start: dict, goal: dict) -> bool:
        req = _request(config, start, goal)
        r = system.r
        k = req.derivative if req.derivative is not None else r
        degree = req.degree if req.degree is not None else max(r + 3, k + 1)
        try:
            jet0 = endpoint(fm, start, "start", req.singular_margin)[0]
            jetT = endpoint(fm, goal, "goal", req.singular_margin)[0]
        except (AdmissionError, ValueError):
            return False
        from ..planning import Spline

        basis = _basis(degree, req.segments)
        C = _unconstrained(basis, k, req.duration, jet0, jetT, m, r)
        t = np.linspace(0.0, req.duration, 101)
        x, _ = fm.state_and_input(Spline(basis, C, req.duration).jet(t, r))
        v = x[:, cols]
        ok_angle = periods > 0  # an angle is inside when it is inside modulo its period
        v = np.where(ok_angle, lo + np.mod(v - lo, np.where(ok_angle, periods, 1.0)), v)
        return bool(np.all(np.isfinite(v)) and np.all((v >= lo) & (v <= hi)))

    return inside, [system.state_names[j] for j in cols]


#: draws per pair that may fail :func:`_within_data` before a pair outside the data's box is taken (with a warning)
WITHIN_DATA_DRAWS = 50


def planning_pairs(plugin, config: ExperimentConfig, within_data: bool | None = None,
                   warn=None) -> list[tuple[dict, dict]]:
    """The fixed random start/goal pairs of ``config.planning`` (module docstring), deterministic in its seed.

    With ``within_data`` (default ``config.planning.within_data``) a pair is kept only when its unconstrained plan
    keeps the coordinates that the learned residual reads inside the data's sampling box (``data.x0_low …
    x0_high``): the plans then ask the learned model (Section 5) where it was trained, not to extrapolate.  When
    :data:`WITHIN_DATA_DRAWS` draws find none, the first pair in the region is taken, and ``warn`` (default: a line
    on stderr) says how many pairs leave the data's box."""
    pc = config.planning
    within_data = pc.within_data if within_data is None else within_data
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
    inside, bounded = _within_data(plugin, config, system) if within_data else (None, [])
    rng = np.random.default_rng(pc.seed)
    pairs, outside = [], 0
    for _ in range(pc.pairs):
        first, chosen, tried = None, None, 0
        for _attempt in range(1000):
            a = rng.uniform(slo, shi)
            d = rng.normal(size=len(ys))
            d /= np.linalg.norm(d)
            b = a + rng.uniform(*pc.distance) * d
            if not (np.all(b >= lo) and np.all(b <= hi)):
                continue
            start = {n: float(v) for n, v in zip(ys, a)} | dict(pc.endpoint_state)
            goal = {n: float(v) for n, v in zip(ys, b)} | dict(pc.endpoint_state)
            if pc.align is not None:
                heading = math.atan2(b[1] - a[1], b[0] - a[0])
                start[pc.align] = goal[pc.align] = heading
            if first is None:
                first = (start, goal)
            if inside is None or inside(start, goal):
                chosen = (start, goal)
                break
            tried += 1
            if tried >= WITHIN_DATA_DRAWS:
                break
        if chosen is None:
            if first is None:
                raise ValueError(f"planning: no goal at distance {pc.distance} inside the region from the start box")
            chosen, outside = first, outside + 1
        pairs.append(chosen)
    if outside:
        (warn or (lambda msg: print(f"flatres: warning: {msg}", file=sys.stderr)))(
            f"planning: for {outside} of {pc.pairs} start/goal pairs no draw ({WITHIN_DATA_DRAWS} each) gave a plan "
            f"that keeps {', '.join(bounded)} (read by the learned residual) inside the data's box data.x0_low … "
            "x0_high, so they are drawn in the region only and ask the learned model to extrapolate; another "
            "planning.distance or planning.duration may keep them inside (planning.within_data=false: no check)")
    return pairs


def _request(config: ExperimentConfig, start: dict, goal: dict) -> PlanRequest:
    return PlanRequest.model_validate({"start": start, "goal": goal, "duration": config.planning.duration,
                                       **config.planning.request})


def execution_reference(result: PlanResult, dt: float):
    """The plan as a :class:`~flatres.reference.Reference` lasting a whole number of steps ``dt``: a free final time
    ``T`` is rounded up, the spline's end piece continuing (at rest at ``T`` to the ``r``-th derivative) for less
    than one step."""
    from ..reference import Reference

    ref = result.reference()
    K = max(1, math.ceil(ref.duration / dt - 1e-9))
    if abs(K * dt - ref.duration) <= 1e-9 * max(1.0, ref.duration):
        return ref
    return Reference(ref.name, ref.m, K * dt, ref.expr, ref.description + f", run for {K} steps of {dt:g} s")


def execute(system, flat_map, true_residual, plant, result: PlanResult, config: ExperimentConfig, seed: int,
            closed_loop: bool = True) -> dict:
    """Execute a plan on the true plant: open loop (the planning model's feed-forward, Section 6.1's protocol) and,
    with closed-loop settings, closed loop (the flatness controller of Section 6.2 on that model); final and mean
    errors of each.  A free final time is rounded up to whole steps (:func:`execution_reference`)."""
    from ..integration import reference_substeps
    from ..plugins import get_system
    from .closed_loop import closed_loop_substeps, run_flat

    periods = system.periods(list(system.substate_names[0]))
    goal = np.asarray(result.goal_jet[: system.m])
    out = {}
    ref = execution_reference(result, config.open_loop.dt)
    plugin = get_system(system.name)
    ol_dt, ol_set = config.open_loop.dt, config.open_loop.plant_substeps
    S_ol = reference_substeps(plugin, config, ol_dt, ol_set, what=f"{system.name}: the plan's open loop at dt = "
                              f"{ol_dt:g} s", references=[ref])
    ol = evaluate_open_loop(system, flat_map, true_residual, ref, ol_dt, plant=plant, substeps=S_ol)
    out["open-loop"] = (float(np.linalg.norm(wrap(ol.path[-1] - goal, periods))), ol.error, ol.path)
    if closed_loop and config.closed_loop is not None:
        ref = execution_reference(result, config.closed_loop.dt)
        xp0, _ = system.pf_to_plant()(*flat_map.flat(ref.jet(0.0, system.r)[0]))
        # the true plant's sub-steps from its stiffness along the plan (a mode faster than the control rate)
        S = closed_loop_substeps(plugin, config, references=[ref])
        run, _ = run_flat(system, flat_map.residual, true_residual, ref, config.closed_loop,
                          np.asarray(xp0).ravel(), seed, plant=plant, flat_map=flat_map, substeps=S)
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
    system_name, config_json, seed, models_dir, threads, pairs = args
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
    plans, times, refused = _plan_all(fm, config, [tuple(p) for p in pairs], f"learned (seed {seed})")
    # where each plan leaves the learned model's training data (flagged as the open loop flags a reference)
    ood = [along_reference(res, fm, p.reference(), config.open_loop.dt) if p is not None else None for p in plans]
    runs = [execute(system, fm, true, plant, p, config, seed) if p is not None else None for p in plans]
    return (seed, [_pack(r) for r in runs], times, refused, [p.model_dump(mode="json") if p else None for p in plans],
            [o.model_dump() if o is not None else None for o in ood])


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
    args = [(system_name, config.model_dump_json(), s, str(models_dir), threads, pairs) for s in range(seeds)]
    results = run_seed_jobs(_seed_job, args, jobs, f"{system_name} {config.name}: planning", progress,
                            executor=executor)
    learned_runs, learned_times, n_ref, ood = [], [], 0, []
    for seed, runs, times, refused, plans, oods in results:
        ood += [DomainReport.model_validate(o) for o in oods if o is not None]
        learned_runs += [_unpack(r) for r in runs]
        learned_times += times[1:] if len(times) > 1 else times
        refusals += refused
        n_ref += len(refused)
        if seed == 0:
            paths["learned"] = [(PlanResult.model_validate(p) if p else None, _unpack(r))
                                for p, r in zip(plans, runs)][:3]
    learned = _rows("learned", learned_runs, n_ref)
    outside = aggregate(ood)
    if ood:
        outside["ood_fraction"] = float(np.mean([o.fraction for o in ood]))  # over all the learned plans
        outside["ood_plans"] = int(sum(o.fraction > 0 for o in ood))
    rows += [row.model_copy(update=outside) for row in learned]
    if outside.get("ood_plans"):
        print(f"flatres: warning: {outside['ood_plans']} of {len(ood)} learned plans leave the learned model's "
              f"training data ({100 * outside['ood_fraction']:.0f} % of their samples; first at t = "
              f"{outside['ood_first_t']:.2f} s: {outside['ood_where']}); the model extrapolates there",
              file=sys.stderr)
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
