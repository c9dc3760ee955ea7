"""``flatres reproduce SYSTEM --part curves``: how the learned model's open-loop error depends on the data.

Two sweeps of the open-loop experiment of Section 6.1 (learned ``Δ̂_Θ`` of Section 5, composed into
``(Φ̂, Ψ̂)`` by Theorem 3, rolled out on the true plant; error ``e = (1/K) Σ_k ‖y(kτ) − y_ref(kτ)‖``),
over seeds ``0 … N−1``, with the settings of the configuration's ``curves`` section
(:class:`~flatres.config.CurvesConfig`):

* **data efficiency**: ``e`` against the number of training trajectories (``curves.n_trajectories``;
  the measurement noise and the smoothing as configured);
* **noise**: ``e`` against the standard deviation ``σ`` of white noise on every recorded plant state
  (``curves.noise``, ``data.measurement_noise``: positions, velocities and angles alike), once per
  smoothing method of the residual targets (``curves.smoothing``, ``train.smoothing.method``: ``none`` is
  the paper's finite difference, ``savgol`` smooths before differencing; :func:`flatres.train.residual_targets`),
  with the configuration's number of trajectories.

Both run on the sweep layer (:func:`flatres.experiments.sweep.evaluate_settings`): one executor (local
processes or Ray), the content-addressed models of ``OUT/models`` (a point that the two sweeps share, and a
model of ``flatres sweep`` or of another curves run with the same training settings, is trained once) and
the finished evaluations of ``OUT/tasks``.  Results: ``curves.json``, ``curves.md`` (one table per sweep,
with the trajectories and transitions of every point) and one figure per sweep, ``curves_data.png`` and
``curves_noise.png`` (log axes, mean ± std over seeds, the nominal model's error as a horizontal line).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel

from .. import __version__
from ..config import ExperimentConfig, named_protocol, protocol_differences
from ..errors import UsageError
from ..files import write_atomic
from ..plugins import get_system
from .executor import Executor, job_threads
from .sweep import SweepModel, evaluate_settings, setting_configs, setting_text

#: ``--seeds`` of ``flatres reproduce SYSTEM --part curves`` unless given
CURVES_SEEDS = 5
#: the figure of each sweep
FIGURES = {"data": "curves_data.png", "noise": "curves_noise.png"}
#: the dotted keys each sweep sets
DATA_KEY, NOISE_KEY, SMOOTHING_KEY = "data.n_trajectories", "data.measurement_noise", "train.smoothing.method"

__all__ = ["CURVES_SEEDS", "FIGURES", "CurvePoint", "CurvesResults", "curves_settings", "run_curves",
           "curves_markdown", "curve_figure", "curves_figures", "retire_curve_figures", "check_curves",
           "reproduce_curves"]


class CurvePoint(BaseModel):
    """One point of a curve on one reference: the learned model's open-loop error ``e`` (Section 6.1, flat-output
    units) over seeds, with the data its models were trained on."""

    reference: str
    n_trajectories: int
    #: recorded transitions: ``n_trajectories × data.n_steps``
    n_transitions: int
    #: transitions the models were fitted on and validated on (their checkpoints' training reports)
    n_train: int | None = None
    n_val: int | None = None
    measurement_noise: float
    smoothing: str
    error_mean: float
    error_std: float
    n_seeds: int
    errors: list[float]
    saturations: int
    #: the checkpoints (``OUT/models/HASH-seedS.pt``) of each seed, in seed order
    models: list[str] = []
    ood_fraction: float | None = None
    ood_first_t: float | None = None
    ood_where: str | None = None


class CurvesResults(BaseModel):
    """Contents of ``curves.json``."""

    system: str
    part: Literal["curves"] = "curves"
    config: ExperimentConfig
    seeds: list[int]
    flat_output: list[str]
    flat_output_units: list[str]
    references: list[str]
    #: the recorded plant states, each of which gets the measurement noise
    recorded_states: list[str]
    #: the nominal flat map's open-loop error per reference (no residual: the horizontal line of the figures)
    nominal: dict[str, float]
    #: the true residual's (the integration check; empty when the plugin has none)
    true: dict[str, float] = {}
    #: the data-efficiency sweep: per value of ``curves.n_trajectories``, per reference
    data: list[CurvePoint]
    #: the noise sweep: per method of ``curves.smoothing``, per value of ``curves.noise``, per reference
    noise: list[CurvePoint]
    models: list[SweepModel]
    executor: str
    threads: int
    tasks_run: int
    tasks_cached: int
    wall_time_s: float
    command: str
    flatres_version: str = __version__
    protocol_differences: list[str] = []
    failures: list[str] = []


# --------------------------------------------------------------------------- the settings
def curves_settings(config: ExperimentConfig) -> dict[str, list[dict[str, Any]]]:
    """The dotted overrides of each sweep: ``{"data": [{data.n_trajectories: N}, …], "noise":
    [{data.measurement_noise: σ, train.smoothing.method: M}, …]}`` (smoothing methods outer, σ inner), from
    ``config.curves``."""
    c = config.curves
    return {"data": [{DATA_KEY: int(n)} for n in c.n_trajectories],
            "noise": [{NOISE_KEY: float(s), SMOOTHING_KEY: m} for m in c.smoothing for s in c.noise]}


def _configs(plugin, config: ExperimentConfig) -> tuple[list[dict], list[ExperimentConfig], list[str]]:
    """Every setting of both sweeps (each once, data first), its configuration and which sweep it is of;
    a setting whose smoothing needs longer trajectories than the data's is refused."""
    from ..train import min_samples

    settings, sweeps = [], []
    for sweep, items in curves_settings(config).items():
        settings += items
        sweeps += [sweep] * len(items)
    configs = setting_configs(plugin, config, settings, what="curves setting")
    for s, c in zip(settings, configs):
        need, have = min_samples(c.train), c.data.n_steps + 1
        if need > have:
            raise UsageError(f"curves setting {setting_text(s)}: {c.train.smoothing.method} smoothing (window "
                             f"{c.train.smoothing.window}) needs trajectories of at least {need} samples, and "
                             f"data.duration = {c.data.duration:g} s at data.dt = {c.data.dt:g} s gives {have}; "
                             "change curves.smoothing, train.smoothing.window or data.duration")
    return settings, configs, sweeps


# --------------------------------------------------------------------------- the run
def run_curves(system_name: str, config: ExperimentConfig, seeds: int, out: Path, *,
               executor: Executor | None = None, threads: int | None = None, command: str = "",
               progress: bool | None = None, allow_infeasible: bool = False,
               admitted: bool = False) -> CurvesResults:
    """Run both sweeps of the module docstring over seeds ``0 … seeds−1`` on ``executor`` (default: this
    process), ``threads`` torch threads per task, and write ``curves.json``, ``curves.md``,
    ``curves_data.png`` and ``curves_noise.png`` into ``out``.  The model and references are admitted first
    (:func:`flatres.admission.admit_experiment`) unless ``admitted``; a true-residual error above
    ``open_loop.true_tolerance`` is listed in the results' ``failures``."""
    from ..admission import admit_experiment

    t_start = time.perf_counter()
    if seeds < 1:
        raise UsageError(f"--seeds must be at least 1, got {seeds}")
    threads = job_threads(threads)
    plugin = get_system(system_name)
    settings, configs, sweeps = _configs(plugin, config)
    if not admitted:  # the settings differ in their data and training only: one admission covers them
        admit_experiment(plugin, config, allow_infeasible=allow_infeasible,
                         warn=lambda msg: print(f"flatres: {msg}", file=sys.stderr))
    out = Path(out).absolute()
    run = evaluate_settings(system_name, settings, configs, seeds, out, parts=("open-loop",), executor=executor,
                            threads=threads, progress=progress, label="curves")
    sizes = {m.file.removesuffix(".pt"): (m.n_train, m.n_val) for m in run.models}
    refs = [r.name for r in plugin.references(config)]
    fixed = {(r.name, r.reference): r.error_mean for r in run.rows if r.name in ("nominal", "true")}
    points: dict[str, list[CurvePoint]] = {"data": [], "noise": []}
    for s, c, sweep in zip(settings, configs, sweeps):
        for ref in refs:
            row = next(r for r in run.rows if r.setting == s and r.reference == ref and r.name == "learned")
            fit = {sizes.get(f, (None, None)) for f in row.models}
            n_train, n_val = fit.pop() if len(fit) == 1 else (None, None)
            points[sweep].append(CurvePoint(
                reference=ref, n_trajectories=c.data.n_trajectories,
                n_transitions=c.data.n_trajectories * c.data.n_steps, n_train=n_train, n_val=n_val,
                measurement_noise=c.data.measurement_noise, smoothing=c.train.smoothing.method,
                error_mean=row.error_mean, error_std=row.error_std, n_seeds=row.n_seeds, errors=row.errors,
                saturations=row.saturations, models=row.models, ood_fraction=row.ood_fraction,
                ood_first_t=row.ood_first_t, ood_where=row.ood_where))
    tol = config.open_loop.true_tolerance
    true = {ref: fixed[("true", ref)] for ref in refs if ("true", ref) in fixed}
    failures = [f"the true residual's open-loop error on {ref} is {e:.3g}, above open_loop.true_tolerance = "
                f"{tol:g}: the plugin's model, its true plant or the integration step disagree"
                for ref, e in true.items() if not e <= tol]
    system = plugin.build(config)
    res = CurvesResults(
        system=system_name, config=config, seeds=list(range(seeds)), flat_output=list(system.substate_names[0]),
        flat_output_units=[system.units.get(n, "") for n in system.substate_names[0]], references=refs,
        recorded_states=list(system.plant_state_names), nominal={ref: fixed[("nominal", ref)] for ref in refs},
        true=true, data=points["data"], noise=points["noise"], models=run.models, executor=run.executor,
        threads=run.threads, tasks_run=run.tasks_run, tasks_cached=run.tasks_cached,
        wall_time_s=time.perf_counter() - t_start,
        command=command, protocol_differences=protocol_differences(config, named_protocol(plugin, config.name)),
        failures=failures)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "curves.json", json.dumps(res.model_dump(mode="json"), indent=2))
    write_atomic(out / "curves.md", curves_markdown(res))
    curves_figures(res, out)
    return res


# --------------------------------------------------------------------------- table
def _sigma(s: float) -> str:
    """A noise level as written in the tables and figures: ``0``, ``1e-4``, ``2.5e-3``, ``0.05``."""
    if s == 0:
        return "0"
    return np.format_float_scientific(s, precision=3, trim="-", exp_digits=1) if s < 0.01 else f"{s:.3g}"


def _cell(p: CurvePoint) -> str:
    from .report import _fmt

    text = _fmt(p.error_mean) + (f" ± {_fmt(p.error_std)}" if p.n_seeds > 1 else "")
    return text + (" ⚠" if p.ood_fraction else "")


def _transitions(p: CurvePoint) -> str:
    fit = f" ({p.n_train} / {p.n_val})" if p.n_train is not None and p.n_val is not None else ""
    return f"{p.n_transitions}{fit}"


def _table(res: CurvesResults, points: list[CurvePoint], lead: list[str], cells) -> list[str]:
    """Rows of one point each (its ``lead`` cells, the data, one error per reference), then the nominal row."""
    from .report import _fmt

    head = [*lead, "trajectories", "transitions (fit / validation)", *res.references]
    blank = len(head) - len(res.references) - 1
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    keys = list(dict.fromkeys((p.n_trajectories, p.measurement_noise, p.smoothing) for p in points))
    for key in keys:
        by_ref = {p.reference: p for p in points if (p.n_trajectories, p.measurement_noise, p.smoothing) == key}
        p0 = by_ref[res.references[0]]
        lines.append("| " + " | ".join([*cells(p0), str(p0.n_trajectories), _transitions(p0),
                                        *(_cell(by_ref[r]) for r in res.references)]) + " |")
    lines.append("| " + " | ".join(["nominal (no residual)", *([""] * blank),
                                    *(_fmt(res.nominal[r]) for r in res.references)]) + " |")
    return lines


def curves_markdown(res: CurvesResults) -> str:
    """``curves.md``: one table per sweep (a row per point with its trajectories and transitions, an error
    column per reference as mean ± std over seeds, and the nominal model's row), with the command and the
    settings that every row shares."""
    from .report import _fmt

    cfg = res.config
    units = ", ".join(f"{n} in {u}" if u else n for n, u in zip(res.flat_output, res.flat_output_units))
    d, sm = cfg.data, cfg.train.smoothing
    proto = (f"the `{cfg.name}` protocol" if not res.protocol_differences else
             f"configuration `{cfg.name}`, which differs from its named protocol in "
             + ", ".join(res.protocol_differences))
    n = len(res.seeds)
    flagged = any(p.ood_fraction for p in res.data + res.noise)
    lines = [
        f"# Data and noise curves, {res.system}, configuration `{cfg.name}`",
        "",
        f"Command: `{res.command}`" if res.command else "",
        "",
        f"The learned model's open-loop error e = mean_k ‖y(kτ) − y_ref(kτ)‖ (Section 6.1; {units}; "
        f"τ = {cfg.open_loop.dt} s) for {proto}: mean ± std over seeds {res.seeds[0]}…{res.seeds[-1]} "
        f"({n} model{'s' if n > 1 else ''} per point), each seed sampling its own data and training its own model. "
        f"Every trajectory lasts {d.duration:g} s at {d.dt:g} s: {d.n_steps} transitions; a fraction "
        f"{cfg.train.val_fraction:g} of the transitions is held out for validation. Targets "
        f"{cfg.train.targets}, {cfg.train.epochs} epoch{'s' if cfg.train.epochs > 1 else ''}."
        + (" ⚠: the reference leaves the region of the training data (see below)." if flagged else ""),
        "",
        f"Ran on {res.executor}, {res.threads} torch thread(s) per task: {res.tasks_run} evaluations run, "
        f"{res.tasks_cached} taken from `tasks/`; {sum(m.trained_now for m in res.models)} of {len(res.models)} "
        f"models trained by this run (the others from `models/`); {res.wall_time_s:.1f} s.",
        "",
        "## Data efficiency",
        "",
        f"Measurement noise σ = {_sigma(d.measurement_noise)}, smoothing `{sm.method}` (the configuration's).",
        "",
        *_table(res, res.data, [], lambda p: []),
        "",
        "## Measurement noise",
        "",
        "White noise of standard deviation σ on every recorded plant state, the same σ on each "
        f"({', '.join(res.recorded_states)}; `data.measurement_noise`), {d.n_trajectories} trajectories; targets "
        f"by the plain finite difference (`none`) or smoothed before the difference (`savgol`: window "
        f"{sm.window}, degree {sm.order}; `spline`: a cubic smoothing spline).",
        "",
        *_table(res, res.noise, ["σ", "smoothing"], lambda p: [_sigma(p.measurement_noise), p.smoothing]),
        "",
    ]
    if res.true:
        lines += ["The true residual's flat map (the integration check): "
                  + ", ".join(f"{r} e = {_fmt(e)}" for r, e in res.true.items()) + ".", ""]
    outside = [(sweep, p) for sweep, pts in (("data", res.data), ("noise", res.noise)) for p in pts
               if p.ood_fraction]
    if outside:
        lines += ["## Out of the training data", "",
                  *(f"* {sweep}: {p.n_trajectories} trajectories, σ = {_sigma(p.measurement_noise)}, "
                    f"{p.smoothing}, {p.reference}: outside the region the data covered "
                    f"{100 * p.ood_fraction:.0f} % of the time, first at t = {p.ood_first_t:.2f} s "
                    f"({p.ood_where}); the error there is extrapolation." for sweep, p in outside), ""]
    if res.failures:
        lines += ["## Failures", "", *(f"* {f}" for f in res.failures), ""]
    lines += [f"Figures: `{FIGURES['data']}`, `{FIGURES['noise']}`, made by the command above.", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- figures
def _log_ok(values) -> bool:
    return all(np.isfinite(v) and v > 0 for v in values)


def curve_figure(res: CurvesResults, sweep: Literal["data", "noise"]):
    """The figure of one sweep (not saved): a panel per reference with the learned error (mean ± std over seeds,
    one line per smoothing method in the noise sweep) against the number of trajectories or the noise σ, and the
    nominal model's error as a horizontal line; logarithmic axes (σ = 0 on the linear stretch of a symmetric-log
    axis below the smallest σ > 0)."""
    import matplotlib.pyplot as plt

    from .report import _fmt

    points = res.data if sweep == "data" else res.noise
    unit = res.flat_output_units[0] if len(set(res.flat_output_units)) == 1 else ""
    n = len(res.references)
    fig, axes = plt.subplots(1, n, figsize=(4.8 * n, 3.9), squeeze=False)
    d = res.config.data
    for ax, ref in zip(axes[0], res.references):
        mine = [p for p in points if p.reference == ref]
        groups = dict.fromkeys(p.smoothing for p in mine) if sweep == "noise" else {"": None}
        ys = [res.nominal[ref]]
        for ci, method in enumerate(groups):
            pts = [p for p in mine if sweep == "data" or p.smoothing == method]
            x = [p.n_trajectories if sweep == "data" else p.measurement_noise for p in pts]
            m = np.array([p.error_mean for p in pts])
            s = np.array([p.error_std for p in pts])
            lower = np.minimum(s, np.where(m > 0, 0.9 * m, s))  # a log axis has no room below zero
            label = (f"learned (σ = {_sigma(d.measurement_noise)}, {res.config.train.smoothing.method})"
                     if sweep == "data" else f"learned, smoothing {method}")
            ax.errorbar(x, m, yerr=[lower, s], color=f"C{ci}", marker="os^vD"[ci % 5], capsize=3, label=label)
            ys += list(m)
        ax.axhline(res.nominal[ref], color="0.35", linestyle="--", linewidth=1.2,
                   label=f"nominal (no residual): {_fmt(res.nominal[ref])}")
        if _log_ok(ys):
            ax.set_yscale("log")
        if sweep == "data":
            xs = sorted({p.n_trajectories for p in mine})
            if len(xs) > 1:
                ax.set_xscale("log")
            ax.set_xticks(xs, [str(v) for v in xs])
            if len(xs) > 1:  # the end points off the frame
                ax.set_xlim(xs[0] / 1.4, xs[-1] * 1.4)
            ax.xaxis.set_minor_locator(plt.NullLocator())
            ax.set_xlabel(f"training trajectories ({d.n_steps} transitions each)")
        else:
            xs = sorted({p.measurement_noise for p in mine})
            positive = [v for v in xs if v > 0]
            if positive and 0 in xs:
                ax.set_xscale("symlog", linthresh=min(positive))
            elif len(positive) > 1:
                ax.set_xscale("log")
            ax.set_xticks(xs, [_sigma(v) for v in xs])
            if positive and 0 in xs:  # the end points off the frame
                ax.set_xlim(-0.5 * min(positive), max(positive) * 1.6)
            elif len(positive) > 1:
                ax.set_xlim(min(positive) / 1.6, max(positive) * 1.6)
            ax.xaxis.set_minor_locator(plt.NullLocator())
            ax.set_xlabel(f"measurement noise σ ({d.n_trajectories} trajectories)")
        ax.set_ylabel(f"open-loop error e ({unit})" if unit else "open-loop error e")
        ax.set_title(ref)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    what = "training trajectories" if sweep == "data" else "measurement noise"
    fig.suptitle(f"{res.system} ({res.config.name}): learned open-loop error against {what}, mean ± std over "
                 f"{len(res.seeds)} seed(s)", fontsize=10)
    return fig


def curves_figures(res: CurvesResults, out: Path) -> list[Path]:
    """``curves_data.png`` and ``curves_noise.png`` (:func:`curve_figure`), each with the command that made it."""
    from .report import _save

    written = []
    for sweep, name in FIGURES.items():
        fig = curve_figure(res, sweep)
        _save(fig, Path(out) / name, res.command)
        written.append(Path(out) / name)
    return written


# --------------------------------------------------------------------------- the command
def retire_curve_figures(out: Path, dest: Path | None = None) -> list[Path]:
    """Move the figures of an earlier curves run (``curves_*.png``, which the result family ``curves`` of
    :func:`flatres.files.retire_stale` does not cover) into ``dest`` (the folder the rest of the stale results
    went to) or a fresh ``OUT/stale/<time>/``; returns their new paths."""
    from ..files import _stale_folder

    figures = sorted(p for p in Path(out).glob("curves_*.png") if p.is_file())
    if not figures:
        return []
    dest = Path(dest) if dest is not None else _stale_folder(Path(out))
    moved = []
    for p in figures:
        os.rename(p, dest / p.name)
        moved.append(dest / p.name)
    return moved


def check_curves(plugin, config: ExperimentConfig, args) -> None:
    """Refuse, before any work, what ``flatres reproduce SYSTEM --part curves`` cannot run: ``--nmpc-seeds`` (the
    curves are open loop), ``--executor ray`` without Ray, ``--address`` without it or with ``--jobs``, a curves
    setting that does not validate or whose smoothing needs longer trajectories, and data or evaluations above
    the memory budget (the largest setting, times the tasks that run at once)."""
    from ..budget import estimate_data, estimate_references, require_budget

    if args.nmpc_seeds is not None:
        raise UsageError("--nmpc-seeds is the closed loop's; --part curves runs the open loop only")
    from .executor import check_executor_options

    check_executor_options(args.executor, args.address, args.jobs)
    _, configs, _ = _configs(plugin, config)
    if args.executor == "local":
        from .executor import default_jobs

        at_once = args.jobs or default_jobs()
    else:
        at_once = 1 if args.address else max(1, (args.jobs or os.cpu_count() or 1) // (args.threads or 1))
    at_once = min(at_once, args.seeds * len(configs))
    big = max(configs, key=lambda c: c.data.n_trajectories * c.data.n_steps)
    system = plugin.build(big)
    require_budget(f"the data of {system.name} ({big.data.n_trajectories} trajectories of {big.data.n_steps} "
                    "steps, the largest curves setting)", estimate_data(system, big) * at_once, args,
                    "use smaller curves.n_trajectories or fewer --jobs")
    require_budget("the reference evaluations", estimate_references(system, big) * at_once, args,
                    "use a shorter --duration")


def reproduce_curves(plugin, config: ExperimentConfig, args, out: Path, command: str,
                     moved: list[Path] | None = None) -> CurvesResults:
    """The curves part of ``flatres reproduce`` (inside its lock, after its stale results were moved, to the
    folder of ``moved``): move the earlier figures there too, run :func:`run_curves` on ``--executor``
    (``--jobs``, ``--address``, ``--threads``), print the table and the files written."""
    from .executor import make_executor

    figures = retire_curve_figures(out, moved[0].parent) if moved else []  # kept with their curves.json
    if figures:
        print(f"flatres: moved {len(figures)} earlier figure(s) into {figures[0].parent}", file=sys.stderr)
    with make_executor(args.executor, jobs=args.jobs, address=args.address, threads=args.threads) as ex:
        res = run_curves(plugin.name, config, args.seeds, out, executor=ex, threads=args.threads, command=command,
                         admitted=True)
    print((out / "curves.md").read_text())
    print(f"wrote {out / 'curves.json'}, {out / 'curves.md'}, "
          + ", ".join(str(out / f) for f in FIGURES.values()))
    return res


def nonfinite_points(res: CurvesResults) -> list[str]:
    """The points whose error is not finite, named for a message."""
    return [f"curves {sweep} {p.reference} ({p.n_trajectories} trajectories, σ = {_sigma(p.measurement_noise)}, "
            f"{p.smoothing})" for sweep, pts in (("data", res.data), ("noise", res.noise)) for p in pts
            if not math.isfinite(p.error_mean)]
