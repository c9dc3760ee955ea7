"""Where the flatness controller's tracking error goes (``flatres reproduce SYSTEM --part controller-gap``).

For the configured flatness controller (the paper's Section 6, eq. ``flat-controller-gain``, with the
configuration's design ``closed_loop.design``) on every reference and seed, the tracking error
``e = (1/K) Σ ‖y(kτ) − y_ref(kτ)‖`` of

* ``configured`` — the learned model, the configured noise and period (what ``closed-loop`` reports);
* ``true-model`` — the same with the true residual in the controller (the learned model's share);
* ``no-noise`` — the true model without measurement and input noise (the noise's share; the same design: the
  LQG design keeps the bandwidth it chose for the noise);
* ``period/10`` — the true model, no noise, a tenth of the control period (the sample-and-hold's share; the paper's
  discrete poles moved to the shorter period, ``z ↦ z^(1/10)``; what is left is the floor of the design's
  continuous-time loop);
* ``lqg`` — the true model and the noise, with the sampled-data LQG design (``flatres.control.design``) in place of
  the configured one (the gains' share: how much an LQR-optimal design with a Kalman filter removes);
* ``nmpc`` — the strong NMPC with the true model and the noise, the target (first ``--nmpc-seeds`` seeds).

The terms are the shares of the configured error that each step removes:
``model = 1 − e_true/e_conf``, ``noise = (e_true − e_clean)/e_conf``, ``sample-hold = (e_clean − e_fine)/e_conf``,
``floor = e_fine/e_conf`` and ``gains = 1 − e_lqg/e_true``.  Writes ``controller_gap.json`` and ``controller_gap.md``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel

from .. import __version__
from ..config import ExperimentConfig
from ..flatmap import compose, is_lower_triangular
from ..plugins import closed_loop_references, get_system, real_plant, true_residual_or_none
from .reproduce import run_seed_jobs, trained_model, write_atomic

#: the variants, in the order of the table
VARIANTS = ("configured", "true-model", "no-noise", "period/10", "lqg", "nmpc")
#: the period's divisor of the sample-and-hold variant
FINE = 10


class GapRow(BaseModel):
    """One reference: the mean error of every variant over the seeds, and the shares of the configured error."""

    reference: str
    errors: dict[str, float]
    errors_per_seed: dict[str, list[float]]
    terms: dict[str, float]
    n_seeds: int


class ControllerGapResults(BaseModel):
    """Contents of ``controller_gap.json``."""

    system: str
    part: Literal["controller-gap"] = "controller-gap"
    config: ExperimentConfig
    design: str
    seeds: list[int]
    nmpc_seeds: list[int]
    rows: list[GapRow]
    command: str
    flatres_version: str = __version__


def _seed_job(args):
    system_name, config_json, seed, with_nmpc, models_dir, threads = args
    import torch

    from .closed_loop import flat_design, run_flat, run_nmpc

    torch.set_num_threads(threads)
    config = ExperimentConfig.model_validate_json(config_json)
    plugin = get_system(system_name)
    system = plugin.build(config)
    plant = real_plant(plugin, config, "the controller-gap experiment")
    true = true_residual_or_none(plugin, config)
    cl = config.closed_loop
    res, _, _ = trained_model(system_name, config, seed, Path(models_dir) if models_dir else None)
    fm, true_fm = compose(system, res), compose(system, true)
    # the same design without noise and at a tenth of the period: the paper's discrete poles moved to the shorter
    # period (z ↦ z^(1/10), the same continuous-time loop), the LQG design's bandwidth held at the configured one's
    refs = closed_loop_references(plugin, config)
    quiet = cl.model_copy(update={"meas_noise_std": [], "input_noise_std": []})
    if cl.design == "lqg":
        d = flat_design(system, cl, residual=true, references=refs, flat_map=true_fm)
        quiet = quiet.model_copy(update={"bandwidth": d.info["bandwidth"]})

    def moved(p):
        return None if p is None else [float(z) ** (1.0 / FINE) for z in p]

    fine = quiet.model_copy(update={"dt": cl.dt / FINE, "delay": cl.delay / FINE,
                                    "controller_poles": moved(cl.controller_poles),
                                    "observer_poles": moved(cl.observer_poles)})
    out = {}
    for ref in refs:
        xp0, up0 = system.pf_to_plant()(*true_fm.flat(ref.jet(0.0, system.r)[0]))
        x0, u0 = np.asarray(xp0).ravel(), np.asarray(up0).ravel()
        e = {}
        e["configured"] = run_flat(system, res, true, ref, cl, x0, seed, plant=plant, flat_map=fm)[0].error
        e["true-model"] = run_flat(system, true, true, ref, cl, x0, seed, plant=plant, flat_map=true_fm)[0].error
        e["no-noise"] = run_flat(system, true, true, ref, quiet, x0, seed, plant=plant, flat_map=true_fm)[0].error
        e["period/10"] = run_flat(system, true, true, ref, fine, x0, seed, plant=plant, flat_map=true_fm)[0].error
        e["lqg"] = run_flat(system, true, true, ref, cl, x0, seed, plant=plant, flat_map=true_fm,
                            design="lqg")[0].error
        if with_nmpc and cl.nmpc_strong is not None:
            strong = cl.model_copy(update={"nmpc": cl.nmpc_strong})
            e["nmpc"] = run_nmpc(system, true, true, ref, strong, x0, u0, seed, plant=plant, flat_map=true_fm).error
        out[ref.name] = e
    return seed, out


def _terms(e: dict[str, float]) -> dict[str, float]:
    c, t, q, f = e["configured"], e["true-model"], e["no-noise"], e["period/10"]
    terms = {"model": 1 - t / c, "noise": (t - q) / c, "sample-hold": (q - f) / c, "floor": f / c,
             "gains": 1 - e["lqg"] / t}
    if "nmpc" in e:
        terms["lqg/nmpc"] = e["lqg"] / e["nmpc"]
        terms["configured-true/nmpc"] = t / e["nmpc"]
    return terms


def run_controller_gap(system_name: str, config: ExperimentConfig, seeds: int, nmpc_seeds: int, out: Path,
                       jobs: int = 1, command: str = "", threads: int | None = None,
                       executor=None) -> ControllerGapResults:
    """The breakdown of the module docstring over seeds ``0 … seeds−1`` (the NMPC on the first ``nmpc_seeds``);
    writes ``controller_gap.json`` and ``controller_gap.md`` into ``out`` (each written whole, then renamed)."""
    from .closed_loop import with_strong_nmpc
    from .executor import job_threads

    if config.closed_loop is None:
        raise ValueError(f"configuration {config.name} of {system_name} has no closed_loop settings")
    plugin = get_system(system_name)
    true = true_residual_or_none(plugin, config)
    if true is None or not is_lower_triangular(true):
        raise ValueError(f"{system_name} {config.name}: the controller gap needs a lower-triangular true residual "
                         "(its 'true model' steps run the flatness controller on it)")
    system = plugin.build(config)
    refs = closed_loop_references(plugin, config)
    config = with_strong_nmpc(system, config, refs)
    threads = job_threads(threads)
    args = [(system_name, config.model_dump_json(), s, s < nmpc_seeds, str(out / "models"), threads)
            for s in range(seeds)]
    results = run_seed_jobs(_seed_job, args, max(1, min(jobs, seeds)), f"{system_name} {config.name}: controller gap",
                            None, executor=executor)
    rows = []
    for ref in refs:
        per = {v: [r[1][ref.name][v] for r in results if v in r[1][ref.name]] for v in VARIANTS}
        per = {k: v for k, v in per.items() if v}
        mean = {k: float(np.mean(v)) for k, v in per.items()}
        rows.append(GapRow(reference=ref.name, errors=mean, errors_per_seed=per, terms=_terms(mean),
                           n_seeds=len(per["configured"])))
    res = ControllerGapResults(system=system_name, config=config, design=config.closed_loop.design,
                               seeds=list(range(seeds)), nmpc_seeds=list(range(nmpc_seeds)), rows=rows,
                               command=command)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "controller_gap.json", json.dumps(res.model_dump(mode="json"), indent=2))
    write_atomic(out / "controller_gap.md", controller_gap_markdown(res, system))
    return res


def controller_gap_markdown(res: ControllerGapResults, system=None) -> str:
    """The breakdown as a Markdown table: the errors of every variant, then the shares of the configured error."""
    unit = ""
    if system is not None:
        units = {system.units.get(n, "") for n in system.substate_names[0]}
        unit = f" ({units.pop()})" if len(units) == 1 and "" not in units else ""
    cols = [v for v in VARIANTS if any(v in r.errors for r in res.rows)]
    lines = [f"# {res.system} ({res.config.name}): where the flatness controller's error goes", "",
             f"Command: `{res.command}`", "",
             f"Design `{res.design}`, mean tracking error{unit} over seeds {res.seeds[0]}…{res.seeds[-1]}"
             + (f" (NMPC with the true model on seeds 0…{res.nmpc_seeds[-1]})" if res.nmpc_seeds else "") + ".", "",
             "| reference | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for r in res.rows:
        lines.append(f"| {r.reference} | " + " | ".join(f"{r.errors[c]:.3g}" if c in r.errors else "" for c in cols)
                     + " |")
    tcols = ["model", "noise", "sample-hold", "floor", "gains", "lqg/nmpc", "configured-true/nmpc"]
    tcols = [c for c in tcols if any(c in r.terms for r in res.rows)]
    lines += ["", "Shares of the configured error (`gains`: what the LQG design removes from the true-model error; "
              "the ratios to the strong NMPC with the true model, same noise):", "",
              "| reference | " + " | ".join(tcols) + " |", "|---|" + "---|" * len(tcols)]
    for r in res.rows:
        lines.append(f"| {r.reference} | " + " | ".join(
            (f"{100 * r.terms[c]:.0f} %" if "/" not in c else f"{r.terms[c]:.3g}") if c in r.terms else ""
            for c in tcols) + " |")
    lines += ["", "Variants: `configured` (learned model, configured noise and period), `true-model` (the true "
              "residual in the controller), `no-noise` (and no noise), `period/10` (and a tenth of the period), "
              "`lqg` (true model, noise, the sampled-data LQG design), `nmpc` (the strong NMPC, true model, noise).",
              ""]
    return "\n".join(lines)
