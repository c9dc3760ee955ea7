"""Online adaptation under a drifting truth (``flatres reproduce SYSTEM --part adaptation``).

For every drift of the configuration's ``adaptation`` settings (:class:`~flatres.config.DriftConfig`: the true
plant's parameters moving from ``before`` to ``after`` during the run, :class:`flatres.adapt.DriftingPlant`), every
reference and seed, the closed loop of Section 6.2 with

* ``flat-nominal`` — the LQG flatness controller on the nominal model;
* ``flat-learned`` — the same on the trained residual ``Δ̂_Θ``, frozen (the paper's controller);
* ``flat-adaptive`` — the same with ``θ`` (the last layers) estimated online (:mod:`flatres.adapt`);
* ``nmpc`` — the strong NMPC (``closed_loop.nmpc_strong``, the closed-loop part's ``nmpc``) with the frozen
  learned model (first ``--nmpc-seeds`` seeds).

Each row gives the tracking error ``(1/K) Σ ‖y(kτ) − y_ref(kτ)‖`` over the part of the run after the change
(``t ≥ t_start``) and over the whole run, the runs that diverged, the median time per update, and for
``flat-adaptive`` how far ``θ`` went (in units of its scale, against its bound).  ``ratios`` holds
``flat-learned / flat-adaptive`` after the change, per seed and its mean, measured in the same runs.  Writes
``adaptation.json``, ``adaptation.md`` and ``adaptation.png`` (seed 0: the error over time, and ``θ(t)``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel

from .. import __version__
from ..config import DriftConfig, ExperimentConfig
from ..errors import UsageError
from ..flatmap import compose
from ..plugins import closed_loop_references, get_system, real_plant
from ..resolve import validate_params
from .reproduce import run_seed_jobs, trained_model, write_atomic

#: the controllers of the part, in the order of the table
CONTROLLERS = ("flat-nominal", "flat-learned", "flat-adaptive", "nmpc")


class AdaptationRow(BaseModel):
    """One (reference, drift, controller): errors over the seeds (mean and standard deviation of the runs that
    did not diverge), after the change and over the whole run."""

    reference: str
    drift: str
    controller: str
    error_after_mean: float
    error_after_std: float
    error_mean: float
    errors_after: list[float]
    diverged: int
    n_seeds: int
    update_us_median: float
    #: flat-adaptive: the largest |θ − θ_0| / scale over the run and the seeds, and the bound it is kept within
    theta_moved_max: float | None = None
    theta_bound: float | None = None
    #: the biases' bound when it differs from the weights' (``AdaptationConfig.bias_bound``), else None
    theta_bias_bound: float | None = None


class AdaptationResults(BaseModel):
    """Contents of ``adaptation.json``."""

    system: str
    part: Literal["adaptation"] = "adaptation"
    config: ExperimentConfig
    seeds: list[int]
    nmpc_seeds: list[int]
    rows: list[AdaptationRow]
    #: per ``REFERENCE/DRIFT``: ``flat-learned / flat-adaptive`` after the change, the mean over the seeds of the
    #: per-seed ratios, and the per-seed ratios
    ratios: dict[str, dict[str, float | list[float]]]
    #: seed 0, per ``REFERENCE/DRIFT``: t (every tenth update), each controller's error averaged over the ten
    #: updates before it, and θ's moves at t (in scales) — the figure's data
    traces: dict[str, dict[str, list]]
    command: str
    flatres_version: str = __version__


def drift_config(plugin, config: ExperimentConfig, params: dict) -> ExperimentConfig:
    """The configuration with the drift's parameters (``DriftConfig.before`` or ``after``), checked by the plugin's
    parameter model (an unknown or wrong parameter names ``params.KEY``)."""
    if not params:
        return config
    return validate_params(plugin, config.model_copy(update={"params": {**config.params, **params}}))


def drifting_plant(plugin, config: ExperimentConfig, system, drift: DriftConfig, duration: float):
    """The true plant of ``drift`` over a run of ``duration`` s (:class:`flatres.adapt.DriftingPlant`); the
    configuration's own real plant for a drift with neither ``before`` nor ``after``."""
    from ..adapt import DriftingPlant
    from ..plant import is_external

    if not drift.before and not drift.after:
        return real_plant(plugin, config, f"drift {drift.name}")
    before = real_plant(plugin, drift_config(plugin, config, drift.before), f"drift {drift.name}")
    after = real_plant(plugin, drift_config(plugin, config, drift.after), f"drift {drift.name}")
    if is_external(before) or is_external(after):
        raise UsageError(f"drift {drift.name}: the true plant of {plugin.name} is an external plant; a drift blends "
                         "two CasADi plants (use the configuration's plant_conditions for an external one)")
    t_end = duration if drift.t_end is None else drift.t_end
    return DriftingPlant(system, before, after, drift.t_start, max(t_end, drift.t_start),
                         description=f"{plugin.name}: {drift.name}")


def _seed_job(args):
    system_name, config_json, seed, with_nmpc, models_dir, threads = args
    import torch

    from ..adapt import AdaptiveFlatnessController
    from .closed_loop import flat_design

    torch.set_num_threads(threads)
    config = ExperimentConfig.model_validate_json(config_json)
    plugin = get_system(system_name)
    system = plugin.build(config)
    cl = config.closed_loop.model_copy(update={"design": "lqg"})
    res, _, _ = trained_model(system_name, config, seed, Path(models_dir) if models_dir else None)
    fm, nominal = compose(system, res), compose(system, None)
    refs = _references(plugin, config)
    models = {"res": res, "fm": fm, "nominal": nominal,
              "d_learned": flat_design(system, cl, residual=res, references=refs, flat_map=fm),
              "d_nominal": flat_design(system, cl, residual=None, references=refs, flat_map=nominal)}
    models["adaptive"] = AdaptiveFlatnessController(system, res, models["d_learned"], config.adaptation.estimator,
                                                    cl.meas_noise_std, cl.backend, on_nonfinite=cl.on_nonfinite)
    out = {}
    for ref in refs:
        for drift in config.adaptation.drifts:
            plant = drifting_plant(plugin, config, system, drift, ref.duration)
            out[f"{ref.name}/{drift.name}"] = _case(system, cl, models, ref, drift, plant, seed, with_nmpc)
    return seed, out


def _case(system, cl, models, ref, drift: DriftConfig, plant, seed: int, with_nmpc: bool) -> dict:
    """Every controller of :data:`CONTROLLERS` on one reference under one drift: the errors after the change and
    over the run, the median update time, and (seed 0) the error over time and ``θ(t)``."""
    from ..errors import DivergedError
    from .closed_loop import run_adaptive, run_flat, run_nmpc

    K = int(round(ref.duration / cl.dt))
    t_err = cl.dt * np.arange(1, K + 1)  # the error's times (Section 6.2: after each update's hold)
    y_ref = ref.jet(t_err, 0)
    after = t_err >= drift.t_start
    res, fm, adaptive = models["res"], models["fm"], models["adaptive"]
    xp0, up0 = system.pf_to_plant()(*fm.flat(ref.jet(0.0, system.r)[0]))
    x0, u0 = np.asarray(xp0).ravel(), np.asarray(up0).ravel()
    thetas: list[np.ndarray] = []

    runs = {"flat-nominal": lambda: run_flat(system, None, None, ref, cl, x0, seed, plant=plant,
                                             flat_map=models["nominal"], design=models["d_nominal"])[0],
            "flat-learned": lambda: run_flat(system, res, None, ref, cl, x0, seed, plant=plant, flat_map=fm,
                                             design=models["d_learned"])[0],
            "flat-adaptive": lambda: run_adaptive(system, adaptive, ref, cl, x0, seed, plant=plant,
                                                  on_step=lambda c: thetas.append(c.theta))}
    if with_nmpc:  # the strong NMPC (closed_loop.nmpc_strong, as the closed-loop part's row "nmpc")
        strong = cl.model_copy(update={"nmpc": cl.nmpc_strong}) if cl.nmpc_strong is not None else cl
        runs["nmpc"] = lambda: run_nmpc(system, res, None, ref, strong, x0, u0, seed, plant=plant, flat_map=fm)
    cell = {}
    for name, fn in runs.items():
        try:
            run = fn()
        except DivergedError as e:
            print(f"flatres: warning: seed {seed}, {ref.name}/{drift.name}, {name}: {e}", file=sys.stderr)
            cell[name] = {"after": float("nan"), "all": float("nan"), "us": float("nan"), "e_t": None}
            continue
        e_t = _error_over_time(system, run.path[1: K + 1], y_ref)
        cell[name] = {"after": float(np.mean(e_t[after])), "all": float(np.mean(e_t)),
                      "us": float(np.median(run.times_ns) / 1e3),
                      "e_t": _tenths(e_t).tolist() if seed == 0 else None}
    if thetas:
        signed = (np.array(thetas) - adaptive.adaptive.theta0) / adaptive.adaptive.scales
        moved = np.abs(signed)
        cell["flat-adaptive"]["theta_moved"] = float(moved.max())
        if seed == 0:
            cell["flat-adaptive"]["theta_t"] = moved[9::10].max(axis=1).tolist()
            top = np.argsort(-moved.max(axis=0))[:5]
            cell["flat-adaptive"]["theta_top"] = signed[9::10][:, top].T.tolist()
    return cell


def _tenths(e: np.ndarray) -> np.ndarray:
    """The mean of every ten consecutive errors (the figure's curves: 0.1 s at 100 Hz, not one sample in ten)."""
    n = e.size // 10 * 10
    return e[:n].reshape(-1, 10).mean(axis=1)


def _error_over_time(system, path: np.ndarray, y_ref: np.ndarray) -> np.ndarray:
    """``‖y(kτ) − y_ref(kτ)‖`` with the flat outputs' angles wrapped (the error of Section 6.2 at each step)."""
    from ..angles import wrap

    return np.linalg.norm(wrap(path - y_ref, system.periods(list(system.substate_names[0]))), axis=1)


def _references(plugin, config: ExperimentConfig):
    refs = closed_loop_references(plugin, config)  # started from rest when closed_loop.lead_in says so
    wanted = config.adaptation.references
    if not wanted:
        return refs
    known = {r.name: r for r in refs}
    missing = [w for w in wanted if w not in known]
    if missing:
        raise UsageError(f"adaptation.references: {missing} are not references of {config.name} "
                         f"(it has {sorted(known)})")
    return [known[w] for w in wanted]


def run_adaptation(system_name: str, config: ExperimentConfig, seeds: int, nmpc_seeds: int, out: Path,
                   jobs: int = 1, command: str = "", threads: int | None = None, executor=None,
                   progress: bool | None = None) -> AdaptationResults:
    """The experiment of the module docstring over seeds ``0 … seeds−1`` (the NMPC on the first ``nmpc_seeds``);
    writes ``adaptation.json``, ``adaptation.md`` and ``adaptation.png`` into ``out`` (each written whole, then
    renamed)."""
    from .executor import job_threads

    if config.closed_loop is None:
        raise UsageError(f"configuration {config.name} of {system_name} has no closed_loop settings")
    if config.adaptation is None:
        raise UsageError(f"configuration {config.name} of {system_name} has no adaptation settings (the drifts of "
                         "--part adaptation: set adaptation.drifts)")
    plugin = get_system(system_name)
    system = plugin.build(config)
    refs = _references(plugin, config)
    for drift in config.adaptation.drifts:  # refused before any training
        for ref in refs:
            if drift.t_start >= ref.duration:
                raise UsageError(f"drift {drift.name} starts at t = {drift.t_start:g} s, not before the end of "
                                 f"reference {ref.name} ({ref.duration:g} s): nothing would be measured after the "
                                 f"change; give the references a --duration above {drift.t_start:g} s, or set "
                                 f"adaptation.drifts.N.t_start")
            drifting_plant(plugin, config, system, drift, ref.duration)
    from .closed_loop import with_strong_nmpc

    config = with_strong_nmpc(system, config, refs)
    threads = job_threads(threads)
    args = [(system_name, config.model_dump_json(), s, s < nmpc_seeds, str(out / "models"), threads)
            for s in range(seeds)]
    results = run_seed_jobs(_seed_job, args, max(1, min(jobs, seeds)), f"{system_name} {config.name}: adaptation",
                            progress, executor=executor)
    rows, ratios, traces = [], {}, {}
    est = config.adaptation.estimator
    bound = est.bound
    bias_bound = est.bias_bound if est.bias_bound not in (None, est.bound) else None
    for ref in refs:
        for drift in config.adaptation.drifts:
            key = f"{ref.name}/{drift.name}"
            for c in CONTROLLERS:
                cells = [r[1][key][c] for r in results if c in r[1][key]]
                if not cells:
                    continue
                after = np.array([x["after"] for x in cells])
                ok = np.isfinite(after)
                row = AdaptationRow(
                    reference=ref.name, drift=drift.name, controller=c,
                    error_after_mean=float(np.mean(after[ok])) if ok.any() else float("nan"),
                    error_after_std=float(np.std(after[ok])) if ok.any() else float("nan"),
                    error_mean=float(np.mean([x["all"] for x, g in zip(cells, ok) if g])) if ok.any() else float("nan"),
                    errors_after=after.tolist(), diverged=int((~ok).sum()), n_seeds=len(cells),
                    update_us_median=float(np.nanmedian([x["us"] for x in cells])) if ok.any() else float("nan"))
                if c == "flat-adaptive":
                    row.theta_moved_max = float(max(x.get("theta_moved", 0.0) for x in cells))
                    row.theta_bound = bound
                    row.theta_bias_bound = bias_bound
                rows.append(row)
            per = [r[1][key]["flat-learned"]["after"] / r[1][key]["flat-adaptive"]["after"] for r in results]
            ratios[key] = {"flat-learned/flat-adaptive": float(np.mean(per)), "per_seed": [float(p) for p in per]}
            c0 = results[0][1][key]
            dt = config.closed_loop.dt
            traces[key] = {"t": (dt * np.arange(10, int(round(ref.duration / dt)) + 1, 10)).tolist(),
                           **{c: c0[c]["e_t"] for c in CONTROLLERS if c in c0 and c0[c]["e_t"] is not None},
                           "theta_max": c0["flat-adaptive"].get("theta_t", []),
                           "theta_top": c0["flat-adaptive"].get("theta_top", []),
                           "t_start": [drift.t_start]}
    res = AdaptationResults(system=system_name, config=config, seeds=list(range(seeds)),
                            nmpc_seeds=list(range(nmpc_seeds)), rows=rows, ratios=ratios, traces=traces,
                            command=command)
    out.mkdir(parents=True, exist_ok=True)
    adaptation_figure(res, system, out / "adaptation.png")
    write_atomic(out / "adaptation.json", json.dumps(res.model_dump(mode="json"), indent=2))
    write_atomic(out / "adaptation.md", adaptation_markdown(res, system))
    return res


def _unit(system) -> str:
    units = {system.units.get(n, "") for n in system.substate_names[0]}
    return f" ({units.pop()})" if len(units) == 1 and "" not in units else ""


def adaptation_markdown(res: AdaptationResults, system=None) -> str:
    """The rows as Markdown: per reference and drift, every controller's error after the change (mean ± std over
    the seeds), over the run, divergences, time per update; then the ratios ``flat-learned / flat-adaptive``."""
    unit = _unit(system) if system is not None else ""
    lines = [f"# {res.system} ({res.config.name}): online adaptation under drift", "",
             f"Command: `{res.command}`", "",
             f"Tracking error{unit} after the change (t ≥ t_start) and over the whole run, seeds "
             f"{res.seeds[0]}…{res.seeds[-1]}" + (f", NMPC (frozen learned model) on seeds 0…{res.nmpc_seeds[-1]}"
                                                   if res.nmpc_seeds else "") + ".", "",
             "| reference | drift | controller | after the change | whole run | diverged | update (µs) | "
             "max abs(θ−θ₀)/scale |", "|---|---|---|---|---|---|---|---|"]
    for r in res.rows:
        th = (f"{r.theta_moved_max:.3g} (bound {r.theta_bound:g}"
              + (f", biases {r.theta_bias_bound:g}" if r.theta_bias_bound is not None else "") + ")"
              if r.theta_moved_max is not None else "")
        lines.append(f"| {r.reference} | {r.drift} | {r.controller} | {r.error_after_mean:.3g} ± "
                     f"{r.error_after_std:.2g} | {r.error_mean:.3g} | {r.diverged}/{r.n_seeds} | "
                     f"{r.update_us_median:.3g} | {th} |")
    lines += ["", "`flat-learned / flat-adaptive` after the change (mean of the per-seed ratios; min … max):", "",
              "| reference/drift | ratio | per seed |", "|---|---|---|"]
    for k, v in res.ratios.items():
        per = v["per_seed"]
        lines.append(f"| {k} | {v['flat-learned/flat-adaptive']:.3g} | {min(per):.3g} … {max(per):.3g} |")
    lines += ["", "![adaptation](adaptation.png)", ""]
    return "\n".join(lines)


def adaptation_figure(res: AdaptationResults, system, path: Path) -> None:
    """Seed 0: for each reference and drift, the tracking error over time of every controller (top) and how far
    ``θ`` moved (bottom: the largest entry in scales, and the five entries that moved most, signed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .report import _save

    keys = list(res.traces)
    ncol = min(3, len(keys))
    nrow = -(-len(keys) // ncol)
    fig, axes = plt.subplots(2 * nrow, ncol, figsize=(4.6 * ncol, 5.2 * nrow), squeeze=False)
    unit = _unit(system)
    for j, key in enumerate(keys):
        tr = res.traces[key]
        t = np.asarray(tr["t"])
        row, col = 2 * (j // ncol), j % ncol
        ax = axes[row, col]
        for c in CONTROLLERS:
            if c in tr:
                ax.semilogy(t[: len(tr[c])], tr[c], label=c, lw=1.0)
        ax.axvline(tr["t_start"][0], color="0.5", ls=":", lw=0.8)
        ax.set_title(key, fontsize=9)
        if col == 0:
            ax.set_ylabel(f"‖y − y_ref‖{unit}, 0.1 s means")
        ax.legend(fontsize=7)
        ax = axes[row + 1, col]
        if tr["theta_max"]:
            ax.plot(t[: len(tr["theta_max"])], tr["theta_max"], color="k", lw=1.2, label="max |θ−θ₀|/scale")
            for line in tr["theta_top"]:
                ax.plot(t[: len(line)], line, lw=0.7)
            est = res.config.adaptation.estimator
            ax.axhline(est.bound, color="r", ls="--", lw=0.8, label="bound")
            ax.axhline(-est.bound, color="r", ls="--", lw=0.8)
            if est.bias_bound not in (None, est.bound):
                ax.axhline(est.bias_bound, color="m", ls=":", lw=0.8, label="biases' bound")
                ax.axhline(-est.bias_bound, color="m", ls=":", lw=0.8)
        ax.axvline(tr["t_start"][0], color="0.5", ls=":", lw=0.8)
        ax.set_xlabel("t (s)")
        if col == 0:
            ax.set_ylabel("(θ − θ₀) / scale")
            ax.legend(fontsize=7)
    for j in range(len(keys), nrow * ncol):
        axes[2 * (j // ncol), j % ncol].axis("off")
        axes[2 * (j // ncol) + 1, j % ncol].axis("off")
    fig.suptitle(f"{res.system} ({res.config.name}): adaptation, seed 0", fontsize=9)
    _save(fig, path, res.command)
