"""What flatness costs and buys: ``flatres reproduce SYSTEM --part baselines``.

For every seed, two learned models are trained on the same data with the same network and budget
(Section 5): the lower-triangular residual of the configuration (Definition 1: the model stays flat,
Theorem 2) and the structure-agnostic baseline ``Δ̂(x_p, u_p)`` (:mod:`flatres.baselines`), which reads every
plant state and input and so loses flatness.  On held-out data of the same protocol, the one-step error of
every model; along each reference, the open loop of the lower-triangular model's flat feed-forward on the
true plant and how well each model *predicts* that rollout; in closed loop on the true plant, on every reference
and under every plant condition of the configuration (``plant_conditions``, e.g. ``circle+wind``), the flatness
controller (lower-triangular model), the strong NMPC on the lower-triangular, the agnostic and the true model,
with the time per update; and the time to plan a manoeuvre through the lower-triangular model's flat map
(the agnostic model has none).  Writes ``baselines.json``, ``baselines.md`` and ``baselines.png``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel

from .. import __version__
from ..config import ExperimentConfig, named_protocol, protocol_differences
from ..files import write_atomic
from ..flatmap import compose, is_lower_triangular
from ..plugins import closed_loop_references, get_system, plant_cases, real_plant, true_residual_or_none
from ..simulate import rollout_staged
from .open_loop import evaluate_open_loop, open_loop_reference

MODELS = ("nominal", "lower-triangular", "agnostic", "true")


class BaselineRow(BaseModel):
    """One measured quantity of one model (or controller) on one reference (or held-out data): mean ± std."""

    quantity: Literal["one-step error", "open-loop error", "prediction error", "closed-loop error",
                      "time per update", "plan time"]
    reference: str
    model: str
    controller: str = ""
    mean: float | None
    std: float | None
    n_seeds: int
    values: list[float | None]
    note: str = ""


class BaselineResults(BaseModel):
    """Contents of ``baselines.json``."""

    system: str
    part: Literal["baselines"] = "baselines"
    config: ExperimentConfig
    seeds: list[int]
    nmpc_seeds: list[int]
    true_lower_triangular: bool | None
    flat_output: list[str]
    flat_output_units: list[str]
    rows: list[BaselineRow]
    command: str
    flatres_version: str = __version__
    protocol_differences: list[str] = []


def _prediction_error(system, model_plant, true_plant, fm, ref, dt: float) -> float:
    """Mean flat-output distance between a model's and the true plant's rollouts of the feed-forward ``Ψ̂(jet)``
    of the flat map ``fm`` (Section 6.1's protocol), from the same start: how well the model predicts."""
    K = int(round(ref.duration / dt))
    ts = (dt * np.arange(K)[:, None] + np.array([0.0, dt / 2, dt])[None, :]).ravel()
    x, u = fm.along(ref, ts)
    xp, up = (np.asarray(a).T for a in system.pf_to_plant().map(ts.size)(x.T, u.T))
    lo, hi = system.plant_input_bounds
    up = np.clip(up, lo, hi).reshape(K, 3, -1)
    Xt = rollout_staged(true_plant, dt, xp[0], up)
    Xm = rollout_staged(model_plant, dt, xp[0], up)
    obs = system.observe().map(K + 1)
    Yt = np.asarray(obs(Xt.T, np.vstack([up[:, 0], up[-1:, 0]]).T)).T[:, : system.m]
    Ym = np.asarray(obs(Xm.T, np.vstack([up[:, 0], up[-1:, 0]]).T)).T[:, : system.m]
    d = np.linalg.norm(Ym - Yt, axis=1)
    return float(np.mean(d[1:])) if np.all(np.isfinite(d)) else float("nan")


def _seed_job(args):
    system_name, config_json, seed, run_nmpc_too, models_dir, threads = args
    import torch

    from ..acceptance import held_out_data, one_step_errors, rate_scale
    from ..baselines import train_agnostic
    from ..control.nmpc import with_model_substeps
    from ..planning import PlanRequest, plan
    from .closed_loop import run_flat, run_nmpc
    from .planning import planning_pairs
    from .reproduce import sample_data, trained_model

    torch.set_num_threads(threads)
    config = ExperimentConfig.model_validate_json(config_json)
    plugin = get_system(system_name)
    system = plugin.build(config)
    true = true_residual_or_none(plugin, config)
    plant = real_plant(plugin, config, "the baselines experiment")
    lt, _, _ = trained_model(system_name, config, seed, Path(models_dir) if models_dir else None)
    t0 = time.perf_counter()
    ag, _ = train_agnostic(system, sample_data(plugin, config, seed), sorted(lt.structure.blocks), config.train, seed)
    t_ag = time.perf_counter() - t0
    models = {"nominal": None, "lower-triangular": lt, "agnostic": ag}
    if true is not None:
        models["true"] = true
    out: dict = {"agnostic_train_s": t_ag}
    held = held_out_data(plugin, config, seed)
    scale = rate_scale(system, held)
    out["one-step"] = {k: float(np.sqrt(np.mean(one_step_errors(system, held, r, scale) ** 2)))
                       for k, r in models.items()}
    fm = compose(system, lt)
    cl = config.closed_loop
    strong = cl.model_copy(update={"nmpc": cl.nmpc_strong}) if cl is not None and cl.nmpc_strong else None
    start_map = compose(system, true) if true is not None and is_lower_triangular(true) else compose(system, None)
    for ref in plugin.references(config):
        cell: dict = {}
        ol_ref = open_loop_reference(ref, config)
        cell["open-loop"] = evaluate_open_loop(system, fm, true, ol_ref, config.open_loop.dt, plant=plant).error
        cell["prediction"] = {k: _prediction_error(system, system.plant_dynamics(r), plant, fm, ol_ref,
                                                   config.open_loop.dt) for k, r in models.items()}
        out[ref.name] = cell
    # the closed loops on every reference under every plant condition (``plant_conditions``: ``circle+wind``), as
    # the closed-loop part flies them
    cases = plant_cases(plugin, config, plant, seed, references=closed_loop_references(plugin, config)) \
        if cl is not None else ()
    for ref, case_plant in cases:
        xp0, up0 = system.pf_to_plant()(*start_map.flat(ref.jet(0.0, system.r)[0]))
        x0, u0 = np.asarray(xp0).ravel(), np.asarray(up0).ravel()
        runs = {}
        runs["flat/lower-triangular"], _ = run_flat(system, lt, true, ref, cl, x0, seed, plant=case_plant)
        if run_nmpc_too and strong is not None:
            for k in ("lower-triangular", "agnostic", "true"):
                if k in models:
                    own = strong.model_copy(update={"nmpc": with_model_substeps(system, strong.nmpc, [ref],
                                                                                 models[k])})
                    runs[f"nmpc/{k}"] = run_nmpc(system, models[k], true, ref, own, x0, u0, seed, plant=case_plant)
        out.setdefault(ref.name, {})["closed-loop"] = {
            k: (v.error, float(np.median(v.times_ns)) * 1e-9, v.solver_failures) for k, v in runs.items()}
    # what flatness buys beyond control: planning through the lower-triangular model's flat map
    (a, b), = planning_pairs(plugin, config.model_copy(update={"planning": config.planning.model_copy(
        update={"pairs": 1})}))
    req = PlanRequest.model_validate({"start": a, "goal": b, "duration": config.planning.duration,
                                      **config.planning.request})
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        try:
            plan(fm, req, "lower-triangular")
        except Exception:  # noqa: BLE001 - a refused plan is reported, not fatal
            times.append(float("nan"))
            break
        times.append(time.perf_counter() - t0)
    out["plan"] = float(np.median(times[1:])) if len(times) > 1 else float("nan")
    return seed, out


def _stat(vals) -> tuple[float | None, float | None]:
    v = np.array([x for x in vals if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return None, None
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def run_baselines(system_name: str, config: ExperimentConfig, seeds: int, nmpc_seeds: int, out: Path,
                  jobs: int = 1, command: str = "", progress: bool | None = None,
                  threads: int | None = None, executor=None) -> BaselineResults:
    """The baselines experiment (module docstring) over seeds ``0 … seeds−1`` (NMPCs on the first ``nmpc_seeds``)."""
    from .closed_loop import with_strong_nmpc
    from .executor import job_threads
    from .reproduce import run_seed_jobs

    if seeds < 1:
        raise ValueError(f"--seeds must be at least 1, got {seeds}")
    plugin = get_system(system_name)
    system = plugin.build(config)
    refs = plugin.references(config)
    differences = protocol_differences(config, named_protocol(plugin, config.name))
    config = with_strong_nmpc(system, config, closed_loop_references(plugin, config))
    true = true_residual_or_none(plugin, config)
    args = [(system_name, config.model_dump_json(), s, s < nmpc_seeds, str(out / "models"), job_threads(threads))
            for s in range(seeds)]
    results = run_seed_jobs(_seed_job, args, max(1, min(jobs, seeds)), f"{system_name} {config.name}: baselines",
                            progress, executor=executor)
    rows: list[BaselineRow] = []
    outs = [r[1] for r in results]
    models = [k for k in MODELS if k in outs[0]["one-step"]]
    for k in models:
        vals = [o["one-step"][k] for o in outs]
        m, sd = _stat(vals)
        rows.append(BaselineRow(quantity="one-step error", reference="held-out data", model=k, mean=m, std=sd,
                                n_seeds=len(vals), values=vals,
                                note="RMS of the one-step rate error, each coordinate divided by its rate's std"))
    for ref in refs:
        vals = [o[ref.name]["open-loop"] for o in outs]
        m, sd = _stat(vals)
        rows.append(BaselineRow(quantity="open-loop error", reference=ref.name, model="lower-triangular",
                                mean=m, std=sd, n_seeds=len(vals), values=vals,
                                note="the flat feed-forward Ψ̂ of the lower-triangular model on the true plant"))
        for k in models:
            vals = [o[ref.name]["prediction"][k] for o in outs]
            m, sd = _stat(vals)
            rows.append(BaselineRow(quantity="prediction error", reference=ref.name, model=k, mean=m, std=sd,
                                    n_seeds=len(vals), values=vals,
                                    note="the model's rollout of that feed-forward against the true plant's"))
    # the references with their plant conditions, as the seeds' jobs flew them (circle, …, circle+wind, …)
    cases = [k for k, v in outs[0].items() if isinstance(v, dict) and "closed-loop" in v]
    for case in cases:
        names = list(dict.fromkeys(k for o in outs for k in o[case]["closed-loop"]))
        for name in names:
            ctrl, model = name.split("/")
            cells = [o[case]["closed-loop"][name] for o in outs if name in o[case]["closed-loop"]]
            m, sd = _stat([c[0] for c in cells])
            controller = "flatness controller" if ctrl == "flat" else "strong NMPC"
            rows.append(BaselineRow(quantity="closed-loop error", reference=case, model=model,
                                    controller=controller, mean=m, std=sd, n_seeds=len(cells),
                                    values=[c[0] for c in cells],
                                    note=f"solver failures {sum(c[2] or 0 for c in cells)}"
                                    if ctrl == "nmpc" else ""))
            m, sd = _stat([c[1] for c in cells])
            rows.append(BaselineRow(quantity="time per update", reference=case, model=model,
                                    controller=controller, mean=m, std=sd, n_seeds=len(cells),
                                    values=[c[1] for c in cells], note="median per run, seconds"))
    vals = [o["plan"] for o in outs]
    m, sd = _stat(vals)
    rows.append(BaselineRow(quantity="plan time", reference="one manoeuvre", model="lower-triangular", mean=m,
                            std=sd, n_seeds=len(vals), values=vals,
                            note="flat-space plan through Φ̂/Ψ̂ (after the first, which builds the solver); the "
                                 "agnostic model has no flat map to plan with"))
    res = BaselineResults(system=system_name, config=config, seeds=list(range(seeds)),
                          nmpc_seeds=list(range(nmpc_seeds)),
                          true_lower_triangular=None if true is None else is_lower_triangular(true),
                          flat_output=list(system.substate_names[0]),
                          flat_output_units=[system.units.get(n, "") for n in system.substate_names[0]],
                          rows=rows, command=command, protocol_differences=differences)
    from .report import baselines_figure, baselines_markdown

    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "baselines.json", json.dumps(res.model_dump(mode="json"), indent=2))
    write_atomic(out / "baselines.md", baselines_markdown(res))
    baselines_figure(res, out / "baselines.png")
    print(f"agnostic models trained in {np.median([o['agnostic_train_s'] for o in outs]):.1f} s each (median)",
          file=sys.stderr)
    return res
