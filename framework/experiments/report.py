"""Tables and figures of the experiments: markdown beside the paper's figures, PNG like the paper's Figure 2."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..files import write_atomic  # noqa: E402
from .results import OpenLoopResults  # noqa: E402


def _fmt(x: float) -> str:
    if x == 0:
        return "0"
    return f"{x:.4g}" if (abs(x) >= 1e-3) else f"{x:.2e}"


def _sig(x: float) -> str:
    """A number of a figure's legend: 3 significant digits, one format for every size (``0.00252``, ``6.14e-05``)."""
    return "nan" if not np.isfinite(x) else f"{float(x):.3g}"


def _plain(v) -> str:
    """A configuration value as text: numbers at 6 significant digits (``10.791``, not ``10.791000000000002``),
    numpy scalars as plain numbers (not ``np.float64(1.0)``), lists and mappings element by element."""
    if isinstance(v, bool | np.bool_):
        return str(bool(v)).lower()
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return f"{float(v):.6g}"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_plain(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list | tuple | np.ndarray):
        return "[" + ", ".join(_plain(x) for x in v) + "]"
    return str(v)


def _box(low, high) -> str:
    """A box of the configuration as a product of intervals: ``[8.829, 10.791] × [-0.5, 0.5]``."""
    return " × ".join(f"[{_plain(lo)}, {_plain(hi)}]" for lo, hi in zip(low, high))


def _unit(units) -> str:
    """The unit of an error over the flat output (`` m``), when every component has the same one; else ``""``."""
    units = set(units or [])
    return f" {units.pop()}" if len(units) == 1 and "" not in units else ""


def _horizon_cell(v: np.ndarray) -> str:
    """A cell ``e(T)`` of the open-loop table over the seeds' errors ``v``: mean ± std of the finite ones; a rollout
    that diverged before ``T`` (a non-finite error, ``null`` in the JSON) is counted, never averaged as NaN."""
    if v.size == 0:
        return ""
    ok = np.isfinite(v)
    if not ok.any():
        return "diverged" if v.size == 1 else f"diverged ({v.size} of {v.size})"
    f = v[ok]
    text = _fmt(float(f.mean())) + (f" ± {_fmt(float(f.std(ddof=1)))}" if f.size > 1 else "")
    return text if ok.all() else f"{text} ({int((~ok).sum())} of {v.size} diverged)"


def open_loop_markdown(res: OpenLoopResults) -> str:
    """Table 1 of the paper beside flatres' figures, with the configuration written next to it."""
    cfg = res.config
    lines = [
        f"# Open-loop error, {res.system}, configuration `{cfg.name}`",
        "",
        f"Command: `{res.command}`" if res.command else "",
        "",
        f"Error e = mean_k ‖y(kτ) − y_ref(kτ)‖ in {_unit(res.flat_output_units).strip() or 'flat-output units'}, "
        f"τ = {_plain(cfg.open_loop.dt)} s; "
        f"learned: mean ± std over seeds {res.seeds[0]}…{res.seeds[-1]} ({len(res.seeds)} models).",
        "",
    ]
    figs = {}
    models = {r.model for r in res.rows}
    comparable = not res.protocol_differences
    paper_figures = cfg.paper_figures if comparable else []
    for pf in [f for f in paper_figures if f.model in models]:
        figs.setdefault((pf.reference, pf.model), []).append(pf)
    sources = sorted({pf.source for pf in paper_figures if pf.model in models})
    extra = sorted({h for r in res.rows for h in r.errors_at}, key=float)
    if res.horizon_rule:
        note = " Columns `e(T)`: the error over the first T s." if extra else ""
        lines += [f"Horizon: {res.horizon_rule}.{note}", ""]
    if getattr(res, "plant", "casadi") != "casadi":
        lines += [f"True plant: {res.plant} (an external plant, stepped by its own integrator).", ""]
    if getattr(res, "true_rows_absent", ""):
        lines += [res.true_rows_absent[0].upper() + res.true_rows_absent[1:] + ".", ""]
    head = ("| reference | model | flatres |" + "".join(f" e({h} s) |" for h in extra)
            + "".join(f" {s} |" for s in sources))
    lines += [head, "|" + "---|" * (3 + len(extra) + len(sources))]
    failed = [a for a in res.acceptance if not a.accepted]
    for row in res.rows:
        ours = _fmt(row.error_mean)
        if row.n_seeds > 1:
            ours += f" ± {_fmt(row.error_std)} (n={row.n_seeds})"
        if row.model == "learned" and failed:
            ours += f" ⚠ {len(failed)} failed fit{'s' if len(failed) > 1 else ''}"
        for h in extra:
            ours += " | " + _horizon_cell(np.asarray(row.errors_at.get(h, []), dtype=float))
        cells = []
        for src in sources:
            hit = [pf for pf in figs.get((row.reference, row.model), []) if pf.source == src]
            if hit:
                pf = hit[0]
                cells.append(_fmt(pf.mean) + (f" ± {_fmt(pf.std)}" if pf.std is not None else ""))
            else:
                cells.append("")
        lines.append(f"| {row.reference} | {row.model} | {ours} |" + "".join(f" {c} |" for c in cells))
    sat = sum(r.saturations for r in res.rows)
    t = np.array(res.train_time_s)
    if res.acceptance:
        ratios = np.array([a.ratio for a in res.acceptance])
        lines += ["", f"Model acceptance (held-out one-step error, learned / nominal): median {np.median(ratios):.3g} "
                      f"(max {ratios.max():.3g}) over {len(ratios)} models, "
                      f"{res.acceptance[0].n_trajectories} held-out trajectories each; accepted below "
                      f"{res.acceptance[0].accept_ratio:g}."]
        lines += [f"**Warning: {a.message}.**" for a in failed]
    lines += _ood_lines(res.rows)
    lines += _not_comparable(res)
    lines += [
        "",
        f"Input saturations during the open-loop rollouts: {sat}.",
        f"Training time per model: median {np.median(t):.1f} s (min {t.min():.1f}, max {t.max():.1f}) "
        f"for {cfg.data.n_trajectories * cfg.data.n_steps} transitions"
        + (f" ({(1 + cfg.train.augment) * cfg.data.n_trajectories * cfg.data.n_steps} with their images under the "
           "symmetries)" if cfg.train.augment else "") + f", {cfg.train.epochs} epochs.",
        "",
        "## Configuration",
        "",
        *([cfg.description, ""] if cfg.description else []),
        *([f"* parameters: {', '.join(f'{k} = {_plain(v)}' for k, v in cfg.params.items())}"] if cfg.params else []),
        f"* data: {cfg.data.n_trajectories} trajectories of {_plain(cfg.data.duration)} s at dt = "
        f"{_plain(cfg.data.dt)} s; x0 in {_box(cfg.data.x0_low, cfg.data.x0_high)}, u in "
        f"{_box(cfg.data.u_low, cfg.data.u_high)}",
        f"* model: hidden {_plain(cfg.train.hidden)}, {cfg.train.activation}; Adam lr {_plain(cfg.train.lr)}, "
        f"weight decay {_plain(cfg.train.weight_decay)}, batch {cfg.train.batch_size}, {cfg.train.epochs} epochs, "
        f"validation fraction {_plain(cfg.train.val_fraction)}, targets `{cfg.train.targets}`"
        + (f"; every trajectory also added {cfg.train.augment} times under random elements of the system's "
           "symmetries (`train.augment`)" if cfg.train.augment else ""),
        "",
        "Figure: `open_loop.png`, made by the command above.",
        "",
    ]
    return "\n".join(lines)


def _ood_lines(rows) -> list[str]:
    """A warning for each row whose reference leaves the learned model's training data."""
    out = []
    for r in rows:
        if r.ood_fraction:
            out.append(f"**Warning: out of the training data.** On {r.reference} the learned model is evaluated "
                       f"outside the region its data covered {100 * r.ood_fraction:.0f} % of the time, first at "
                       f"t = {r.ood_first_t:.2f} s ({r.ood_where}); its error there is extrapolation.")
    return ([""] + out) if out else []


def _not_comparable(res) -> list[str]:
    """A note where the run's settings differ from its named protocol (no paper figures are printed then)."""
    if not res.protocol_differences or not res.config.paper_figures:
        return []
    return ["", f"Not comparable with the published figures of configuration `{res.config.name}`: this run differs "
            f"from its protocol in {', '.join(res.protocol_differences)}, so no paper column is printed."]


def _save(fig, path: Path, command: str) -> None:
    """Write a figure as PNG atomically, with the command that made it in its footer."""
    if command:
        fig.text(0.01, 0.01, f"made by: {command}", fontsize=7, color="0.4")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130)
    plt.close(fig)
    write_atomic(Path(path), buf.getvalue())


def _label(res: OpenLoopResults, i: int) -> str:
    unit = res.flat_output_units[i]
    return f"{res.flat_output[i]} ({unit})" if unit else res.flat_output[i]


JOINT_COLOURS = plt.get_cmap("tab10").colors


#: units of length: a flat output whose first three components share one of them is a position in space
LENGTH_UNITS = ("m", "mm", "cm", "km")


def _spatial(res) -> bool:
    """Whether the flat output starts with a position in space: three components in one unit of length."""
    units = list(res.flat_output_units)[:3]
    return len(units) == 3 and units[0] in LENGTH_UNITS and len(set(units)) == 1


def _draw(ax, curves, res, dt: float):
    """Draw flat-output paths and return the axes drawn on: a planar flat output as a path in the plane (the
    paper's figures), with the legend below the axes so that it covers neither the paths nor the start; a flat
    output that starts with a position in space (:func:`_spatial`, e.g. a 3D quadrotor's ``(p, ψ)``) as a 3D path
    on new axes in the same place, the remaining components left to the error plot; a scalar flat output against
    time, one colour per curve; otherwise each component against time, one colour per component and one line
    style per curve.  Units on the axes."""
    if _spatial(res):
        fig, spec = ax.figure, ax.get_subplotspec()
        ax.remove()
        ax = fig.add_subplot(spec, projection="3d")
        for label, y, style in curves:
            ax.plot(y[:, 0], y[:, 1], y[:, 2], label=label, **style)
        yr = curves[0][1]
        ax.plot([yr[0, 0]], [yr[0, 1]], [yr[0, 2]], "ko", ms=4, label="start")
        ax.set_xlabel(_label(res, 0))
        ax.set_ylabel(_label(res, 1))
        ax.set_zlabel(_label(res, 2))
        # equal scales on the three axes, a flat axis (a horizontal circle's z) opened to a tenth of the widest
        lo, hi = yr[:, :3].min(axis=0), yr[:, :3].max(axis=0)
        half = np.maximum((hi - lo) / 2, 0.05 * max(float((hi - lo).max()), 1e-9))
        mid = (hi + lo) / 2
        ax.set_xlim(mid[0] - 1.1 * half[0], mid[0] + 1.1 * half[0])
        ax.set_ylim(mid[1] - 1.1 * half[1], mid[1] + 1.1 * half[1])
        ax.set_zlim(mid[2] - 1.1 * half[2], mid[2] + 1.1 * half[2])
        ax.set_box_aspect(tuple(half))
        from matplotlib.ticker import MaxNLocator

        for axis, h in zip((ax.xaxis, ax.yaxis, ax.zaxis), half):  # a flat axis keeps a few readable ticks
            axis.set_major_locator(MaxNLocator(max(2, min(6, int(round(6 * h / half.max()))))))
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=1, frameon=False)
        return ax
    planar = curves[0][1].shape[1] == 2
    if planar:
        for label, y, style in curves:
            ax.plot(y[:, 0], y[:, 1], label=label, **style)
        yr = curves[0][1]
        ax.plot(yr[0, 0], yr[0, 1], "ko", ms=4, label="start")
        ax.set_xlabel(_label(res, 0))
        ax.set_ylabel(_label(res, 1))
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=1, frameon=False)
        return ax
    n = curves[0][1].shape[1]
    ax.set_xlabel("t (s)")
    if n == 1:
        for label, y, style in curves:
            ax.plot(dt * np.arange(y.shape[0]), y[:, 0], label=label, **style)
        ax.set_ylabel(_label(res, 0))
        ax.legend(fontsize=7, loc="best")
        return ax
    for _name, y, style in curves:
        style = {k: v for k, v in style.items() if k != "color"}
        t = dt * np.arange(y.shape[0])
        for c in range(n):
            ax.plot(t, y[:, c], color=JOINT_COLOURS[c % len(JOINT_COLOURS)], **style)
    from matplotlib.lines import Line2D

    styles = [Line2D([], [], color="0.3", **{k: v for k, v in st.items() if k != "color"}, label=lab)
              for lab, _, st in curves]
    joints = [Line2D([], [], color=JOINT_COLOURS[c % len(JOINT_COLOURS)], lw=2, label=_label(res, c))
              for c in range(n)]
    first = ax.legend(handles=styles, fontsize=7, loc="upper left")
    ax.add_artist(first)
    ax.legend(handles=joints, fontsize=7, loc="lower right", ncol=2 if n > 4 else 1)
    units = {u for u in res.flat_output_units if u}
    ax.set_ylabel(f"flat output ({', '.join(sorted(units))})" if units else "flat output")
    return ax


def open_loop_figure(res: OpenLoopResults, paths: dict, path: Path) -> None:
    """Reference, nominal and learned open-loop paths per reference, like the paper's Figure 2; the learned path
    drawn is one seed's (the seed with the median error), labelled with that seed and its own error."""
    refs = [r.reference for r in res.rows if r.model == "nominal"]
    fig, axes = plt.subplots(1, len(refs), figsize=(5.2 * len(refs), 5.9), squeeze=False)
    err = {(r.reference, r.model): r for r in res.rows}
    dt = res.config.open_loop.dt
    for ax, ref in zip(axes[0], refs):
        seed = int(paths[(ref, "learned-seed")][0])
        lr = err[(ref, "learned")]
        own = lr.errors[res.seeds.index(seed)]
        u = _unit(res.flat_output_units)
        curves = [
            ("reference", paths[(ref, "reference")], dict(color="k", ls="--", lw=1.5)),
            (f"nominal (e = {_sig(err[(ref, 'nominal')].error_mean)}{u})", paths[(ref, "nominal")],
             dict(color="tab:red", lw=1.4, ls=":")),
            (f"learned, seed {seed} (e = {_sig(own)}{u}; median of {len(lr.errors)} seeds "
             f"{_sig(float(np.median(lr.errors)))}{u})", paths[(ref, "learned")], dict(color="tab:blue", lw=1.4)),
        ]
        ax = _draw(ax, curves, res, dt)
        ax.set_title(f"{ref}")
        ax.grid(alpha=0.3)
    fig.suptitle(f"Open-loop rollouts on the true {res.system} ({res.config.name})", fontsize=11)
    _save(fig, path, res.command)


def _us(x: float) -> str:
    return f"{x * 1e6:.3g} µs" if x < 1e-3 else f"{x * 1e3:.3g} ms"


def closed_loop_markdown(res) -> str:
    """Table 2 of the paper beside flatres' closed-loop figures, with timing and the configuration."""
    cfg, cl = res.config, res.config.closed_loop
    paper_figures = cfg.paper_figures if not res.protocol_differences else []
    figs = {(pf.reference, pf.model): pf for pf in paper_figures if pf.source == "paper, Table 2"}
    lines = [
        f"# Closed-loop tracking error, {res.system}, configuration `{cfg.name}`",
        "",
        f"Command: `{res.command}`" if res.command else "",
        "",
        f"Error e = mean_k ‖y(kτ) − y_ref(kτ)‖ at {1 / cl.dt:g} Hz (zero-order hold) on the true plant; "
        f"flat controllers over seeds 0…{res.seeds[-1]}, NMPC over seeds "
        f"{'0…' + str(res.nmpc_seeds[-1]) if res.nmpc_seeds else 'none'} (the model of seed s, noise seed s).",
        "",
        "| reference | controller | model | flatres error | paper, Table 2 | time per update: median (p95) | "
        "saturations | solver failures | non-finite events |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    true_ids = {id(r) for r in res.true_model_rows}
    for row in res.rows + res.true_model_rows:
        if getattr(row, "diverged", 0) or not np.isfinite(row.error_mean):  # counted, never printed as nan
            ours = _horizon_cell(np.asarray(row.errors, float))  # "… (k of n diverged)" names n
        else:
            ours = _fmt(row.error_mean) + (f" ± {_fmt(row.error_std)} (n={row.n_seeds})" if row.n_seeds > 1 else "")
        pf = figs.get((row.reference, row.controller)) if id(row) not in true_ids else None
        model = "true" if id(row) in true_ids else ("nominal" if row.controller == "flat-nominal" else "learned")
        if row.controller in getattr(res, "baseline_controllers", []):
            model = "its own"  # the plugin's controller (RotorPy's SE3Control): no flatres model
        paper = (_fmt(pf.mean) + (f" ± {_fmt(pf.std)}" if pf.std is not None else "")) if pf else ""
        t = row.time_per_update_s
        fails = "" if row.solver_failures is None else str(row.solver_failures)
        lines.append(f"| {row.reference} | {row.controller} | {model} | {ours} | {paper} | {_us(t.median)} "
                     f"({_us(t.p95)}) | {row.saturations} | {fails} | {row.nonfinite_events} |")
    lines += _by_output(res, true_ids)
    lines += _by_unit(res, true_ids)
    lines += _noise_floor(res, true_ids)
    flat = [r for r in res.rows if r.controller == "flat-learned"]
    gone = [r for r in res.rows + res.true_model_rows if getattr(r, "diverged", 0)]
    if gone:
        which = "; ".join(f"{r.reference}/{r.controller}{' (true model)' if id(r) in true_ids else ''}: "
                          f"{r.diverged} of {r.n_seeds} seeds, at t = "
                          f"{', '.join(f'{t:.2f}' for t in r.diverged_at_s)} s" for r in gone)
        lines += ["", "**Diverged** (the plant state became non-finite; the seed's error is null in the JSON): "
                  f"{which}."]
    if getattr(res, "true_rows_absent", ""):
        lines += ["", res.true_rows_absent[0].upper() + res.true_rows_absent[1:] + "."]
    if getattr(res, "plant", "casadi") != "casadi":
        lines += ["", f"True plant: {res.plant} (an external plant, stepped by its own integrator)."]
    lines += _ood_lines([r for r in res.rows if r.controller == "flat-learned"])
    lines += [""]
    built = [r for r in res.rows + res.true_model_rows if r.build_time_s is not None]
    if built:
        lines.append("NMPC solver build (construction, C compilation included): " + "; ".join(
            f"{r.controller} {r.build_time_s:.1f} s"
            + (f" ({r.build.get('hessian', '')} Hessian; {r.build.get('jit_reason', '')})" if r.build else "")
            for r in built if r.reference == built[0].reference) + ".")
    acc = getattr(res, "acceptance", [])
    if acc:
        ratios = np.array([a.ratio for a in acc])
        lines.append(f"Model acceptance (held-out one-step error, learned / nominal): median {np.median(ratios):.3g} "
                     f"(max {ratios.max():.3g}) over {len(acc)} models.")
        lines += [f"**Warning: {a.message}.**" for a in acc if not a.accepted]
    if flat:
        tf = np.median([r.time_per_update_s.median for r in flat])
        parts = []
        for name in ("nmpc-paper", "nmpc", "nmpc-fast", "flat-mpc"):
            rs = [r for r in res.rows if r.controller == name]
            if rs:
                tn = np.median([r.time_per_update_s.median for r in rs])
                parts.append(f"{name} {_us(tn)} (ratio to flatness {tn / tf:.0f})")
        if parts:
            lines.append(f"Median time per update: learned flatness controller {_us(tf)}; " + "; ".join(parts) + ".")
    lines += _against_nmpc(res)
    timing = [pf for pf in paper_figures if pf.model.startswith("time:")]
    if timing:
        lines.append("For comparison: " + "; ".join(
            f"{pf.model[5:]} {_us(pf.mean)}" + (f" ± {_us(pf.std)}" if pf.std else "") + f" ({pf.source})"
            for pf in timing) + ".")
    lines += _not_comparable(res)[1:]
    lines += [
        f"Flat controller backend: {flat[0].backend if flat else ''}. Rows of model `true` use the true residual in "
        "the controller's model. `nmpc-paper` is the paper's NMPC (its settings below), `nmpc` the strong one: the "
        "input cost relative to the flat feed-forward, a flat warm start, a horizon and weights derived in time "
        "units.",
        "",
        "## Configuration",
        "",
        (f"* flat controller: the paper's design, flat state from the {cl.flat_state}; "
         + (f"gains k = {_plain(cl.gains)}" if cl.gains else f"continuous poles {_plain(cl.continuous_poles)}"
            if cl.continuous_poles else f"discrete controller poles {_plain(cl.controller_poles)}")
         + (f", observer poles {_plain(cl.observer_poles)}" if cl.flat_state == "observer" else "")
         + "; `flat-lqg`: the sampled-data LQG design"
         if cl.design == "paper" else
         "* flat controller: the sampled-data LQG design (LQR gains and a Kalman filter from the noise model, the "
         "feed-forward and the flat map at the middle of the hold interval; bandwidth "
         + (f"{cl.bandwidth:g} rad/s" if cl.bandwidth else "chosen per model, in the JSON rows' `build`") + ")")
        + (f"; computation delay {cl.delay:g} s" if cl.delay else ""),
        f"* noise std: measurement {_plain(cl.meas_noise_std) if cl.meas_noise_std else 'none'}, input "
        f"{_plain(cl.input_noise_std) if cl.input_noise_std else 'none'}",
        f"* nmpc-paper: {cl.nmpc.horizon} steps of {_plain(cl.nmpc.dt)} s ({cl.nmpc.substeps} RK4 steps each), "
        f"weights {_plain(cl.nmpc.track)} on x_1… , R = {_plain(cl.nmpc.R)} on the raw input, terminal "
        f"{_plain(cl.nmpc.terminal)}, IPOPT tol {_plain(cl.nmpc.tol)}, mu_init {_plain(cl.nmpc.mu_init)}",
        *([f"* nmpc: {cl.nmpc_strong.horizon} steps of {cl.nmpc_strong.dt:g} s ({cl.nmpc_strong.substeps} RK4 steps "
           f"each), state weights {_plain([round(w, 4) for w in cl.nmpc_strong.state_weights or []])}, input "
           f"weights {_plain([float(f'{w:.3g}') for w in cl.nmpc_strong.input_weights or []])} relative to "
           f"u_ref = Ψ̂(jet_ref), terminal {cl.nmpc_strong.terminal:.3g}, warm start {cl.nmpc_strong.warm_start}"]
          if cl.nmpc_strong is not None else []),
        "",
        "Figure: `closed_loop.png`, made by the command above.",
        "",
    ]
    return "\n".join(lines)


def _by_output(res, true_ids) -> list[str]:
    """Where each row's error is: ``mean_k |y_j − y_ref,j|`` per flat output ``j`` (for a flat output of mixed units,
    such as a 3D quadrotor's ``(p, ψ)`` in m and rad, the part of ``e`` that each component carries)."""
    rows = [r for r in res.rows + res.true_model_rows if getattr(r, "error_by_output", None)]
    if not rows or len(res.flat_output) < 2:
        return []
    names = [f"{n} ({u})" if u else n for n, u in zip(res.flat_output, res.flat_output_units)]
    lines = ["", "Where the error is: mean_k |y_j(kτ) − y_ref,j(kτ)| per flat output (mean over the seeds).", "",
             "| reference | controller | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for r in rows:
        who = r.controller + (" (true model)" if id(r) in true_ids else "")
        lines.append(f"| {r.reference} | {who} | " + " | ".join(_fmt(v) for v in r.error_by_output) + " |")
    return lines


def _by_unit(res, true_ids) -> list[str]:
    """For flat outputs of mixed units: each row's error over the outputs of each unit (a 3D quadrotor's position
    error in m beside its heading error in rad), and per reference the ratios of flat-nominal and of every other
    row to flat-learned in each unit (above 1: flat-learned is the more accurate)."""
    rows = [r for r in res.rows + res.true_model_rows if getattr(r, "error_by_unit", None)]
    if not rows:
        return []
    units = list(rows[0].error_by_unit)
    groups = {u: [n for n, v in zip(res.flat_output, res.flat_output_units) if v == u] for u in units}
    head = [f"‖({', '.join(groups[u])})‖ ({u})" for u in units]
    lines = ["", "Error by unit: mean_k ‖y_U(kτ) − y_ref,U(kτ)‖ over the flat outputs of each unit U (mean over the "
             "seeds).", "", "| reference | controller | " + " | ".join(head) + " |", "|---|---|" + "---|" * len(units)]
    for r in rows:
        who = r.controller + (" (true model)" if id(r) in true_ids else "")
        lines.append(f"| {r.reference} | {who} | " + " | ".join(_fmt(r.error_by_unit[u]) for u in units) + " |")
    parts = []
    for ref in dict.fromkeys(r.reference for r in res.rows):
        here = {r.controller: r for r in res.rows if r.reference == ref and getattr(r, "error_by_unit", None)}
        learned = here.get("flat-learned")
        if learned is None:
            continue
        for name, r in here.items():
            if name == "flat-learned":
                continue
            parts.append(f"{ref}: {name} / flat-learned = " + ", ".join(
                f"{r.error_by_unit[u] / learned.error_by_unit[u]:.3g} ({u})" for u in units
                if learned.error_by_unit[u] > 0))
    if parts:
        lines += ["", "Against flat-learned, by unit (error ratio): " + "; ".join(parts) + "."]
    return lines


#: a row whose error is within this factor of its design's predicted noise-driven spread is "at the noise floor"
NOISE_FLOOR_FACTOR = 1.5


def _noise_floor(res, true_ids) -> list[str]:
    """Each LQG flatness row's error against the spread its design predicts from the noise model alone
    (``σ_y = √tr Σ_yy`` of the closed loop's stationary covariance, :func:`flatres.control.design.lqg_design`'s
    ``predicted_output_std``): a row within :data:`NOISE_FLOOR_FACTOR` of it is at the noise floor, where a better
    model cannot lower the error (less noise or another design can); a row far above it is limited by the model."""
    rows = [r for r in res.rows + res.true_model_rows
            if (r.build or {}).get("predicted_output_std") and np.isfinite(r.error_mean)]
    if not rows:
        return []
    parts, floor = [], []
    for r in rows:
        sigma = float(r.build["predicted_output_std"])
        who = r.controller + (" (true model)" if id(r) in true_ids else "")
        ratio = r.error_mean / sigma
        parts.append(f"{r.reference}/{who} {ratio:.3g}")
        if ratio <= NOISE_FLOOR_FACTOR:
            floor.append(f"{r.reference}/{who}")
    lines = ["", "Noise floor (error / the LQG design's predicted noise-driven spread σ_y, from the noise model "
             "alone; σ_y of the first seed): " + "; ".join(parts) + "."]
    if floor:
        lines.append(f"At the noise floor (within {NOISE_FLOOR_FACTOR:g}× of σ_y), where a better model cannot "
                     "lower the error, only less noise or another design: " + ", ".join(floor) + ".")
    return lines


def _against_nmpc(res) -> list[str]:
    """Lines comparing the best flatness controller (the LQG design's row) and ``flat-mpc`` with the best NMPC on the
    same model, in the same run: the ratios of their mean errors (the issue's "as accurate as" is a ratio)."""
    design = res.config.closed_loop.design if res.config.closed_loop else "lqg"
    out = []
    for label, rows, flat_name in (("learned", res.rows, "flat-lqg" if design == "paper" else "flat-learned"),
                                   ("true", res.true_model_rows, "flat-lqg" if design == "paper" else "flat-true")):
        parts = []
        for ref in dict.fromkeys(r.reference for r in rows):
            here = {r.controller: r for r in rows if r.reference == ref and np.isfinite(r.error_mean)}
            nm = [r for c, r in here.items() if c.startswith("nmpc")]
            if not nm:
                continue
            best = min(nm, key=lambda r: r.error_mean)
            for c in (flat_name, "flat-mpc"):
                if c in here:
                    parts.append(f"{ref}: {c} / {best.controller} = {here[c].error_mean / best.error_mean:.3g}")
        if parts:
            out.append(f"Against the best NMPC, {label} model (error ratio): " + "; ".join(parts) + ".")
    return out


def closed_loop_figure(res, paths: dict, path: Path) -> None:
    """Tracked paths of seed 0 per reference (like the paper's Figure 3), the tracking error over time of each
    controller (log scale), and the compute time per update."""
    refs = sorted({r.reference for r in res.rows}, key=[r.reference for r in res.rows].index)
    n = len(refs)
    fig, axes = plt.subplots(2, n + 1, figsize=(5.0 * (n + 1), 8.4), squeeze=False,
                             gridspec_kw={"height_ratios": [1.4, 1.0]})
    colors = {"flat-nominal": "tab:red", "flat-learned": "tab:blue", "nmpc": "tab:green", "flat-true": "tab:purple",
              "nmpc-paper": "tab:olive", "nmpc-agnostic": "tab:brown", "flat-lqg": "tab:cyan", "flat-mpc": "tab:pink",
              "nmpc-fast": "tab:gray", "flat-adaptive": "tab:orange"}
    styles = {"flat-nominal": ":", "flat-learned": "-", "nmpc": "-.", "flat-true": "--",
              "nmpc-paper": (0, (3, 1, 1, 1))}
    err = {(r.reference, r.controller): r for r in res.rows}
    controllers = [c for c in dict.fromkeys(r.controller for r in res.rows)]
    dt = res.config.closed_loop.dt
    from ..angles import wrap

    periods = np.array([0.0] * len(res.flat_output))
    for ax, eax, ref in zip(axes[0], axes[1], refs):
        yr = paths[(ref, "reference")]
        curves = [("reference", yr, dict(color="k", ls="--", lw=1.5))]
        for c in controllers:
            if (ref, c) in paths:
                y = paths[(ref, c)]
                e = np.linalg.norm(wrap(y - yr[: y.shape[0]], periods), axis=1)
                e0 = err[(ref, c)].errors[0]
                if np.isfinite(e0):
                    label = f"{c} (e = {_sig(e0)}{_unit(res.flat_output_units)})"
                else:  # a diverged run: drawn until it leaves the reference's extent, so the others stay visible
                    span = max(float(np.ptp(yr, axis=0).max()), 1e-9)
                    far = np.flatnonzero(~(e <= span))
                    y, e = (y[: far[0]], e[: far[0]]) if far.size else (y, e)
                    label = f"{c} (diverged at t = {dt * len(paths[(ref, c)]):.2f} s)"
                curves.append((label, y, dict(color=colors.get(c, "tab:gray"), lw=1.2, ls=styles.get(c, "-"))))
                t = dt * np.arange(y.shape[0])
                eax.semilogy(t[1:], np.maximum(e[1:], 1e-12), color=colors.get(c, "tab:gray"), lw=1.0, label=c)
        ax = _draw(ax, curves, res, dt)
        ax.set_title(f"{ref} (seed 0)")
        ax.grid(alpha=0.3)
        units = {u for u in res.flat_output_units if u}
        eax.set_xlabel("t (s)")
        eax.set_ylabel(f"‖y − y_ref‖ ({', '.join(sorted(units))})" if units else "‖y − y_ref‖")
        eax.set_title(f"{ref}: tracking error over time (seed 0)")
        eax.grid(alpha=0.3, which="both")
        eax.legend(fontsize=8)
    axes[1][-1].axis("off")
    ax = axes[0][-1]
    names = controllers
    med = [np.median([r.time_per_update_s.median for r in res.rows if r.controller == c]) for c in names]
    p95 = [np.median([r.time_per_update_s.p95 for r in res.rows if r.controller == c]) for c in names]
    xs = np.arange(len(names))
    ax.bar(xs, med, color=[colors.get(c, "tab:gray") for c in names], alpha=0.8, label="median")
    ax.scatter(xs, p95, color="k", marker="_", s=400, label="95th percentile", zorder=3)
    for x, v, top in zip(xs, med, p95):
        ax.text(x, max(v, top) * 1.5, _us(v), ha="center", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylim(min(med) / 3, max(max(p95), max(med)) * 4)
    ax.set_xticks(xs, names)
    ax.set_ylabel("wall time per control update (s)")
    ax.set_title("compute time per update")
    ax.grid(alpha=0.3, which="both", axis="y")
    ax.legend(fontsize=8)
    fig.suptitle(f"Closed-loop tracking on the true {res.system} ({res.config.name})", fontsize=11)
    _save(fig, path, res.command)


# --------------------------------------------------------------------------- planning
def planning_markdown(res) -> str:
    """The planning experiment's table: final and tracking errors per model and mode, and the planning time."""
    pc = res.config.planning
    units = {u for u in res.flat_output_units if u}
    unit = f" ({', '.join(sorted(units))})" if units else ""
    lines = [
        f"# Planning with the learned model, {res.system}, configuration `{res.config.name}`",
        "",
        f"Command: `{res.command}`" if res.command else "",
        "",
        f"{len(res.pairs)} fixed start/goal pairs (seed {pc.seed}), flat-output distance {pc.distance[0]:g}–"
        f"{pc.distance[1]:g}, {pc.duration:g} s each, planned with each model within the plant's input bounds and "
        f"executed on the true plant: open loop (the planning model's feed-forward Ψ̂) and closed loop (the flatness "
        f"controller on that model). Learned: seeds 0…{res.seeds[-1]} ({len(res.seeds)} models).",
        "",
        f"| model | mode | final error{unit}: mean | median | max | mean tracking error{unit} | plans | refused |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in res.rows:
        lines.append(f"| {r.model} | {r.mode} | {_fmt(r.final_error_mean)} | {_fmt(r.final_error_median)} | "
                     f"{_fmt(r.final_error_max)} | {_fmt(r.tracking_error_mean)} | {r.n_plans} | {r.refused} |")
    lines += ["", "| model | planning time: median | p95 | plans timed |", "|---|---|---|---|"]
    for label, t in res.plan_time_s.items():
        lines.append(f"| {label} | {_us(t['median']) if t['n'] else '—'} | {_us(t['p95']) if t['n'] else '—'} | "
                     f"{int(t['n'])} |")
    ol = {r.model: r for r in res.rows if r.mode == "open-loop"}
    if "nominal" in ol and "learned" in ol and ol["learned"].final_error_mean > 0:
        lines += ["", f"Open loop, final error: nominal / learned = "
                      f"{ol['nominal'].final_error_mean / ol['learned'].final_error_mean:.1f}."]
    if res.refusals:
        lines += ["", "Refused plans:", ""] + [f"* {x}" for x in res.refusals]
    lines += ["", "Planning time is measured after the first plan of each model (which builds the solver).",
              "", "Figure: `planning.png`, made by the command above.", ""]
    return "\n".join(lines)


def planning_figure(res, paths: dict, path: Path) -> None:
    """The planned manoeuvres, the deviation from the plan over time of each model's execution on the true plant
    (first manoeuvre, log scale), and the final error per model and mode."""
    models = [m for m in ("nominal", "true", "learned") if m in paths]
    colours = {"nominal": "tab:red", "true": "tab:green", "learned": "tab:blue"}
    styles = {"open-loop": "-", "closed-loop": "--"}
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    ax = axes[0]
    ref_model = models[0]
    for i, (p, _run) in enumerate(paths[ref_model]):
        if p is None:
            continue
        t = np.linspace(0.0, p.duration, 301)
        y = p.spline().jet(t, 0)
        if y.shape[1] == 2:
            ax.plot(y[:, 0], y[:, 1], "k-", lw=1.2)
            ax.plot(y[0, 0], y[0, 1], "ko", ms=4)
            ax.plot(y[-1, 0], y[-1, 1], "k*", ms=8)
            ax.text(y[0, 0], y[0, 1], f" {i}", fontsize=8)
        else:
            for c in range(y.shape[1]):
                ax.plot(t, y[:, c], color=JOINT_COLOURS[c % 10], lw=1.0, label=_label(res, c) if i == 0 else None)
    if res.flat_output and len(res.flat_output) == 2:
        ax.set_xlabel(_label(res, 0))
        ax.set_ylabel(_label(res, 1))
        ax.set_aspect("equal", adjustable="datalim")
    else:
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=7)
    ax.set_title(f"planned manoeuvres ({ref_model} model; start ●, goal ★)", fontsize=10)
    ax.grid(alpha=0.3)
    ax = axes[1]
    for label in models:
        p, run = paths[label][0]
        if p is None or not run:
            continue
        for mode, (_f, _e, yy) in run.items():
            yy = np.asarray(yy)
            dt = res.config.open_loop.dt if mode == "open-loop" else res.config.closed_loop.dt
            t = dt * np.arange(yy.shape[0])
            e = np.linalg.norm(yy - p.spline().jet(t, 0), axis=1)
            ax.semilogy(t[1:], np.maximum(e[1:], 1e-12), color=colours[label], ls=styles[mode], lw=1.1,
                        label=f"{label}, {mode}")
    ax.set_xlabel("t (s)")
    units = {u for u in res.flat_output_units if u}
    ax.set_ylabel(f"‖y − y_plan‖ ({', '.join(sorted(units))})" if units else "‖y − y_plan‖")
    ax.set_title("deviation from the plan on the true plant (manoeuvre 0)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    ax = axes[2]
    modes = ["open-loop", "closed-loop"]
    w = 0.38
    for j, mode in enumerate(modes):
        vals = [next((r.final_error_mean for r in res.rows if r.model == m and r.mode == mode), np.nan) for m in models]
        ax.bar(np.arange(len(models)) + (j - 0.5) * w, vals, w, color=[colours[m] for m in models],
               alpha=1.0 if mode == "open-loop" else 0.5, label=mode, edgecolor="k")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(models)), models)
    ax.set_ylabel("final error, mean over plans" + (f" ({', '.join(sorted(units))})" if units else ""))
    ax.set_title("final error (solid: open loop, light: closed loop)", fontsize=10)
    ax.grid(alpha=0.3, which="both", axis="y")
    fig.suptitle(f"Plans with each model, executed on the true {res.system} ({res.config.name})", fontsize=11)
    _save(fig, path, res.command)


def plan_figure(system, flat_map, result, path: Path, command: str = "") -> None:
    """One plan: the flat output, the states and the plant inputs against their bounds over time (fine grid)."""
    from ..angles import unwrap

    T = result.duration
    t = np.linspace(0.0, T, 10 * max(50, result.segments * 20) + 1)
    jets = result.spline().jet(t, system.r)
    x, u = flat_map.state_and_input(jets)
    x = unwrap(x, system.periods(system.state_names))
    xp, up = (np.asarray(a).T for a in system.pf_to_plant().map(t.size)(x.T, u.T))
    names = system.plant_state_names
    by_unit: dict[str, list[int]] = {}          # one panel per unit of the plant state: m, m/s, rad, rad/s, …
    for c, n in enumerate(names):
        by_unit.setdefault(system.units.get(n, ""), []).append(c)
    n_panels = 2 + len(by_unit)
    cols = min(3, n_panels)
    rows = -(-n_panels // cols)
    fig, grid = plt.subplots(rows, cols, figsize=(5.4 * cols, 4.2 * rows), squeeze=False)
    panels = list(grid.flat)
    for ax in panels[n_panels:]:
        ax.axis("off")
    axes = [panels[0], None, panels[n_panels - 1]]
    ys = list(system.substate_names[0])
    ax = axes[0]
    if len(ys) == 2:
        ax.plot(jets[:, 0], jets[:, 1], "k-", lw=1.5)
        ax.plot(jets[0, 0], jets[0, 1], "ko", ms=5, label="start")
        ax.plot(jets[-1, 0], jets[-1, 1], "k*", ms=9, label="goal")
        ax.set_xlabel(f"{ys[0]} ({system.units.get(ys[0], '')})")
        ax.set_ylabel(f"{ys[1]} ({system.units.get(ys[1], '')})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=8)
    else:
        for c, n in enumerate(ys):
            ax.plot(t, jets[:, c], color=JOINT_COLOURS[c % 10], label=f"{n} ({system.units.get(n, '')})")
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=7)
    ax.set_title("flat output")
    ax.grid(alpha=0.3)
    for ax, (unit, cols_) in zip(panels[1:], by_unit.items()):
        for c in cols_:
            ax.plot(t, xp[:, c], color=JOINT_COLOURS[c % 10], lw=1.1, label=names[c])
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"{', '.join(names[c] for c in cols_)}" + (f" ({unit})" if unit else ""))
        ax.set_title("plant state" + (f", {unit}" if unit else ""))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[2]
    lo, hi = system.plant_input_bounds
    for c, n in enumerate(system.plant_input_names):
        col = JOINT_COLOURS[c % 10]
        if np.isfinite(lo[c]) and np.isfinite(hi[c]) and hi[c] > lo[c]:
            mid, half = 0.5 * (hi[c] + lo[c]), 0.5 * (hi[c] - lo[c])
            ax.plot(t, (up[:, c] - mid) / half, color=col, lw=1.3,
                    label=f"{n}: [{lo[c]:g}, {hi[c]:g}] {system.units.get(n, '')}")
        else:
            ax.plot(t, up[:, c], color=col, lw=1.3, label=f"{n} ({system.units.get(n, '')}, unbounded)")
    for b in (-1.0, 1.0):
        ax.axhline(b, color="k", ls=":", lw=1.0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("input scaled to its bounds (−1 … 1)")
    ax.set_title("plant input (dotted: bounds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.suptitle(f"Plan for {system.name} with the {result.model} model: T = {T:.3g} s, cost {result.cost:.4g}, "
                 f"largest bound violation on the fine grid {result.max_relative_violation:.2g} (relative)",
                 fontsize=10)
    _save(fig, path, command)


# --------------------------------------------------------------------------- baselines
def baselines_markdown(res) -> str:
    """What the lower-triangular restriction costs and what flatness buys: one table per quantity."""
    units = {u for u in res.flat_output_units if u}
    unit = f" ({', '.join(sorted(units))})" if units else ""
    lt = res.true_lower_triangular
    lines = [
        f"# Baselines: lower-triangular against structure-agnostic, {res.system}, configuration `{res.config.name}`",
        "",
        f"Command: `{res.command}`" if res.command else "",
        "",
        "The true residual is "
        + ("lower-triangular (Definition 1)" if lt else "not lower-triangular" if lt is not None else "unknown")
        + (": the learned lower-triangular model can represent it." if lt else
           ": no lower-triangular model can represent it exactly; its flat map still exists, the true model's does not."
           if lt is not None else "."),
        f"Both learned models: the same data, network ({res.config.train.hidden}, {res.config.train.activation}) and "
        f"budget ({res.config.train.epochs} epochs); mean ± std over seeds 0…{res.seeds[-1]}"
        + (f", NMPCs over seeds 0…{res.nmpc_seeds[-1]}" if res.nmpc_seeds else ", no NMPC") + ".",
        "",
    ]

    def fmt(r, time=False):
        if r.mean is None:
            return "—"
        f = _us if time else _fmt
        return f(r.mean) + (f" ± {f(r.std)}" if r.std else "")

    by_q: dict[str, list] = {}
    for r in res.rows:
        by_q.setdefault(r.quantity, []).append(r)
    if "one-step error" in by_q:
        lines += ["## One-step model error on held-out data", "",
                  "| model | error (normalised) |", "|---|---|"]
        lines += [f"| {r.model} | {fmt(r)} |" for r in by_q["one-step error"]]
        lines += ["", by_q["one-step error"][0].note + ".", ""]
    refs = list(dict.fromkeys(r.reference for r in res.rows if r.quantity == "open-loop error"))
    if refs:
        lines += ["## Open loop: the lower-triangular model's flat feed-forward", "",
                  "| reference | on the true plant: error" + unit + " | prediction error" + unit + ": "
                  + " | ".join(r.model for r in by_q["prediction error"] if r.reference == refs[0]) + " |",
                  "|---|---|" + "---|" * len([r for r in by_q["prediction error"] if r.reference == refs[0]])]
        for ref in refs:
            ol = next(r for r in by_q["open-loop error"] if r.reference == ref)
            preds = [r for r in by_q["prediction error"] if r.reference == ref]
            lines.append(f"| {ref} | {fmt(ol)} | " + " | ".join(fmt(p) for p in preds) + " |")
        lines += ["", "Prediction error: the mean distance between a model's rollout of that feed-forward and the "
                      "true plant's, from the same start (the agnostic model cannot produce a feed-forward itself).",
                  ""]
    if "closed-loop error" in by_q:
        lines += ["## Closed loop on the true plant", "",
                  "| reference | controller | model | error" + unit + " | time per update |", "|---|---|---|---|---|"]
        times = {(r.reference, r.controller, r.model): r for r in by_q.get("time per update", [])}
        for r in by_q["closed-loop error"]:
            t = times.get((r.reference, r.controller, r.model))
            lines.append(f"| {r.reference} | {r.controller} | {r.model} | {fmt(r)} | "
                         f"{fmt(t, time=True) if t else '—'} |")
        lines.append("")
    if "plan time" in by_q:
        p = by_q["plan time"][0]
        lines += ["## Planning", "", f"A flat-space plan through the lower-triangular model: {fmt(p, time=True)} per "
                  "plan; the agnostic model has no flat map, so planning with it would mean an optimisation over its "
                  "dynamics (an NMPC-like problem over the whole manoeuvre).", ""]
    lines += _not_comparable(res)[1:]
    lines += ["", "Figure: `baselines.png`, made by the command above.", ""]
    return "\n".join(lines)


def baselines_figure(res, path: Path) -> None:
    """Closed-loop error and time per update of every controller and model, and the one-step errors."""
    rows = [r for r in res.rows if r.quantity == "closed-loop error"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    colours = {"nominal": "tab:red", "lower-triangular": "tab:blue", "agnostic": "tab:brown", "true": "tab:green"}
    ax = axes[0]
    one = [r for r in res.rows if r.quantity == "one-step error"]
    ax.bar([r.model for r in one], [r.mean or np.nan for r in one], yerr=[r.std or 0 for r in one],
           color=[colours.get(r.model, "tab:gray") for r in one])
    ax.set_yscale("log")
    ax.set_title("one-step error on held-out data (normalised)", fontsize=10)
    ax.grid(alpha=0.3, which="both", axis="y")
    refs = list(dict.fromkeys(r.reference for r in rows))
    labels = list(dict.fromkeys(f"{r.controller}\n{r.model}" for r in rows))
    x = np.arange(len(labels))
    w = 0.8 / max(1, len(refs))
    for ax, q, title in ((axes[1], "closed-loop error", "closed-loop tracking error"),
                         (axes[2], "time per update", "time per control update (s)")):
        for i, ref in enumerate(refs):
            vals = []
            for lab in labels:
                ctrl, model = lab.split("\n")
                hit = [r for r in res.rows if r.quantity == q and r.reference == ref and r.controller == ctrl
                       and r.model == model]
                vals.append(hit[0].mean if hit and hit[0].mean is not None else np.nan)
            ax.bar(x + (i - (len(refs) - 1) / 2) * w, vals, w, label=ref,
                   color=[colours.get(lab.split("\n")[1], "tab:gray") for lab in labels], alpha=1.0 - 0.35 * i,
                   edgecolor="k")
        ax.set_xticks(x, labels, fontsize=7)
        ax.set_yscale("log")
        ax.set_title(title + (" (bars per reference: " + ", ".join(refs) + ")" if len(refs) > 1 else ""), fontsize=9)
        ax.grid(alpha=0.3, which="both", axis="y")
    fig.suptitle(f"Lower-triangular vs structure-agnostic models, {res.system} ({res.config.name})", fontsize=11)
    _save(fig, path, res.command)
