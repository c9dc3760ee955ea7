"""Tables and figures of the experiments: markdown beside the paper's figures, PNG like the paper's Figure 2."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .reproduce import OpenLoopResults, write_atomic  # noqa: E402


def _fmt(x: float) -> str:
    if x == 0:
        return "0"
    return f"{x:.4g}" if (abs(x) >= 1e-3) else f"{x:.2e}"


def open_loop_markdown(res: OpenLoopResults) -> str:
    """Table 1 of the paper beside flatres' figures, with the configuration written next to it."""
    cfg = res.config
    lines = [
        f"# Open-loop error, {res.system}, configuration `{cfg.name}`",
        "",
        f"Command: `{res.command}`" if res.command else "",
        "",
        f"Error e = mean_k ‖y(kτ) − y_ref(kτ)‖ (flat-output units), τ = {cfg.open_loop.dt} s; "
        f"learned: mean ± std over seeds {res.seeds[0]}…{res.seeds[-1]} ({len(res.seeds)} models).",
        "",
    ]
    figs = {}
    models = {r.model for r in res.rows}
    for pf in [f for f in cfg.paper_figures if f.model in models]:
        figs.setdefault((pf.reference, pf.model), []).append(pf)
    sources = sorted({pf.source for pf in cfg.paper_figures if pf.model in models})
    extra = sorted({h for r in res.rows for h in r.errors_at}, key=float)
    if res.horizon_rule:
        note = " Columns `e(T)`: the error over the first T s." if extra else ""
        lines += [f"Horizon: {res.horizon_rule}.{note}", ""]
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
            v = np.asarray(row.errors_at.get(h, []), float)
            ours += " | " + ("" if v.size == 0 else _fmt(float(v.mean())) + (f" ± {_fmt(float(v.std(ddof=1)))}"
                                                                              if v.size > 1 else ""))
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
    lines += [
        "",
        f"Input saturations during the open-loop rollouts: {sat}.",
        f"Training time per model: median {np.median(t):.1f} s (min {t.min():.1f}, max {t.max():.1f}) "
        f"for {cfg.data.n_trajectories * cfg.data.n_steps} transitions, {cfg.train.epochs} epochs.",
        "",
        "## Configuration",
        "",
        f"{cfg.description}",
        "",
        f"* parameters: {', '.join(f'{k} = {v}' for k, v in cfg.params.items())}",
        f"* data: {cfg.data.n_trajectories} trajectories of {cfg.data.duration} s at dt = {cfg.data.dt} s; "
        f"x0 in [{cfg.data.x0_low}, {cfg.data.x0_high}], u in [{cfg.data.u_low}, {cfg.data.u_high}]",
        f"* model: hidden {cfg.train.hidden}, {cfg.train.activation}; Adam lr {cfg.train.lr}, weight decay "
        f"{cfg.train.weight_decay}, batch {cfg.train.batch_size}, {cfg.train.epochs} epochs, validation "
        f"fraction {cfg.train.val_fraction}, targets `{cfg.train.targets}`",
        "",
        "Figure: `open_loop.png`, made by the command above.",
        "",
    ]
    return "\n".join(lines)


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


def open_loop_figure(res: OpenLoopResults, paths: dict, path: Path) -> None:
    """Reference, nominal and learned open-loop paths per reference, like the paper's Figure 2."""
    refs = [r.reference for r in res.rows if r.model == "nominal"]
    fig, axes = plt.subplots(1, len(refs), figsize=(5.2 * len(refs), 4.8), squeeze=False)
    err = {(r.reference, r.model): r for r in res.rows}
    dt = res.config.open_loop.dt
    for ax, ref in zip(axes[0], refs):
        seed = int(paths[(ref, "learned-seed")][0])
        curves = [
            ("reference", paths[(ref, "reference")], dict(color="k", ls="--", lw=1.5)),
            (f"nominal (e = {_fmt(err[(ref, 'nominal')].error_mean)})", paths[(ref, "nominal")],
             dict(color="tab:red", lw=1.4)),
            (f"learned, seed {seed} (median e = {_fmt(float(np.median(err[(ref, 'learned')].errors)))})",
             paths[(ref, "learned")], dict(color="tab:blue", lw=1.4)),
        ]
        planar = curves[0][1].shape[1] == 2
        for label, y, style in curves:
            if planar:  # the flat output is a point in the plane: draw the path, as the paper's Figure 2
                ax.plot(y[:, 0], y[:, 1], label=label, **style)
            else:  # otherwise each component against time
                t = dt * np.arange(y.shape[0])
                for c in range(y.shape[1]):
                    ax.plot(t, y[:, c], label=label if c == 0 else None, alpha=1.0 - 0.5 * c / y.shape[1], **style)
        ax.set_title(f"{ref}")
        if planar:
            yr = curves[0][1]
            ax.plot(yr[0, 0], yr[0, 1], "ko", ms=4)
            ax.set_xlabel(_label(res, 0))
            ax.set_ylabel(_label(res, 1))
            ax.set_aspect("equal", adjustable="datalim")
        else:
            ax.set_xlabel("t (s)")
            ax.set_ylabel(", ".join(res.flat_output))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.suptitle(f"Open-loop rollouts on the true {res.system} ({res.config.name})", fontsize=11)
    _save(fig, path, res.command)


def _us(x: float) -> str:
    return f"{x * 1e6:.3g} µs" if x < 1e-3 else f"{x * 1e3:.3g} ms"


def closed_loop_markdown(res) -> str:
    """Table 2 of the paper beside flatres' closed-loop figures, with timing and the configuration."""
    cfg, cl = res.config, res.config.closed_loop
    figs = {(pf.reference, pf.model): pf for pf in cfg.paper_figures if pf.source == "paper, Table 2"}
    lines = [
        f"# Closed-loop tracking error, {res.system}, configuration `{cfg.name}`",
        "",
        f"Command: `{res.command}`" if res.command else "",
        "",
        f"Error e = mean_k ‖y(kτ) − y_ref(kτ)‖ at {1 / cl.dt:g} Hz (zero-order hold) on the true plant; "
        f"flat controllers over seeds 0…{res.seeds[-1]}, NMPC over seeds "
        f"{'0…' + str(res.nmpc_seeds[-1]) if res.nmpc_seeds else 'none'} (the model of seed s, noise seed s).",
        "",
        "| reference | controller | flatres error | paper, Table 2 | time per update: median (p95) | "
        "saturations | solver failures | non-finite events |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in res.rows + res.true_model_rows:
        ours = _fmt(row.error_mean) + (f" ± {_fmt(row.error_std)} (n={row.n_seeds})" if row.n_seeds > 1 else "")
        pf = figs.get((row.reference, row.controller))
        paper = (_fmt(pf.mean) + (f" ± {_fmt(pf.std)}" if pf.std is not None else "")) if pf else ""
        t = row.time_per_update_s
        fails = "" if row.solver_failures is None else str(row.solver_failures)
        lines.append(f"| {row.reference} | {row.controller} | {ours} | {paper} | {_us(t.median)} ({_us(t.p95)}) | "
                     f"{row.saturations} | {fails} | {row.nonfinite_events} |")
    flat = [r for r in res.rows if r.controller == "flat-learned"]
    nmpc = [r for r in res.rows if r.controller == "nmpc"]
    lines += [""]
    built = [r for r in res.rows + res.true_model_rows if r.build_time_s is not None]
    if built:
        lines.append("NMPC solver build (construction, C compilation included): " + "; ".join(
            f"{r.controller} {r.build_time_s:.1f} s" for r in built if r.reference == built[0].reference)
            + (f" ({built[0].build.get('hessian', '')} Hessian; {built[0].build.get('jit_reason', '')})"
               if built[0].build else "") + ".")
    acc = getattr(res, "acceptance", [])
    if acc:
        ratios = np.array([a.ratio for a in acc])
        lines.append(f"Model acceptance (held-out one-step error, learned / nominal): median {np.median(ratios):.3g} "
                     f"(max {ratios.max():.3g}) over {len(acc)} models.")
        lines += [f"**Warning: {a.message}.**" for a in acc if not a.accepted]
    if flat and nmpc:
        tf = np.median([r.time_per_update_s.median for r in flat])
        tn = np.median([r.time_per_update_s.median for r in nmpc])
        lines.append(f"Median time per update: learned flatness controller {_us(tf)}, NMPC {_us(tn)}; "
                     f"ratio NMPC / flatness = {tn / tf:.0f}.")
    timing = [pf for pf in cfg.paper_figures if pf.model.startswith("time:")]
    if timing:
        lines.append("For comparison: " + "; ".join(
            f"{pf.model[5:]} {_us(pf.mean)}" + (f" ± {_us(pf.std)}" if pf.std else "") + f" ({pf.source})"
            for pf in timing) + ".")
    lines += [
        f"Flat controller backend: {flat[0].backend if flat else ''}. Rows `flat-true` and `nmpc-true` use the "
        "true residual in the controller's model.",
        "",
        "## Configuration",
        "",
        f"* flat controller: flat state from the {cl.flat_state}; "
        + (f"gains k = {cl.gains}" if cl.gains else f"continuous poles {cl.continuous_poles}" if cl.continuous_poles
           else f"discrete controller poles {cl.controller_poles}")
        + (f", observer poles {cl.observer_poles}" if cl.flat_state == "observer" else ""),
        f"* noise std: measurement {cl.meas_noise_std or 'none'}, input {cl.input_noise_std or 'none'}",
        f"* NMPC: {cl.nmpc.horizon} steps of {cl.nmpc.dt} s ({cl.nmpc.substeps} RK4 steps each), weights "
        f"{cl.nmpc.track} on x_1… , R = {cl.nmpc.R}, terminal {cl.nmpc.terminal}, IPOPT tol {cl.nmpc.tol}, "
        f"mu_init {cl.nmpc.mu_init}",
        "",
        "Figure: `closed_loop.png`, made by the command above.",
        "",
    ]
    return "\n".join(lines)


def closed_loop_figure(res, paths: dict, path: Path) -> None:
    """Tracked paths of seed 0 per reference and the compute time per update (log scale), like Figure 3."""
    refs = sorted({r.reference for r in res.rows}, key=[r.reference for r in res.rows].index)
    fig, axes = plt.subplots(1, len(refs) + 1, figsize=(5.0 * (len(refs) + 1), 4.6), squeeze=False)
    colors = {"flat-nominal": "tab:red", "flat-learned": "tab:blue", "nmpc": "tab:green"}
    err = {(r.reference, r.controller): r for r in res.rows}
    dt = res.config.closed_loop.dt
    for ax, ref in zip(axes[0], refs):
        yr = paths[(ref, "reference")]
        curves = [("reference", yr, dict(color="k", ls="--", lw=1.5))]
        for c in ("flat-nominal", "flat-learned", "nmpc"):
            if (ref, c) in paths:
                curves.append((f"{c} (e = {_fmt(err[(ref, c)].errors[0])})", paths[(ref, c)],
                               dict(color=colors[c], lw=1.2)))
        planar = yr.shape[1] == 2
        for label, y, style in curves:
            if planar:
                ax.plot(y[:, 0], y[:, 1], label=label, **style)
            else:
                t = dt * np.arange(y.shape[0])
                for c in range(y.shape[1]):
                    ax.plot(t, y[:, c], label=label if c == 0 else None, **style)
        ax.set_title(f"{ref} (seed 0)")
        if planar:
            ax.set_xlabel(_label(res, 0))
            ax.set_ylabel(_label(res, 1))
            ax.set_aspect("equal", adjustable="datalim")
        else:
            ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    ax = axes[0][-1]
    names = [c for c in ("flat-nominal", "flat-learned", "nmpc") if any(r.controller == c for r in res.rows)]
    med = [np.median([r.time_per_update_s.median for r in res.rows if r.controller == c]) for c in names]
    p95 = [np.median([r.time_per_update_s.p95 for r in res.rows if r.controller == c]) for c in names]
    xs = np.arange(len(names))
    ax.bar(xs, med, color=[colors[c] for c in names], alpha=0.8, label="median")
    ax.scatter(xs, p95, color="k", marker="_", s=400, label="95th percentile", zorder=3)
    for x, v, top in zip(xs, med, p95):
        ax.text(x, max(v, top) * 1.5, _us(v), ha="center", fontsize=8)
    ax.set_yscale("log")
    ax.set_xticks(xs, names)
    ax.set_ylabel("wall time per control update (s)")
    ax.set_title("compute time per update")
    ax.grid(alpha=0.3, which="both", axis="y")
    ax.legend(fontsize=8)
    fig.suptitle(f"Closed-loop tracking on the true {res.system} ({res.config.name})", fontsize=11)
    _save(fig, path, res.command)
