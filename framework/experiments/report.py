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
    for pf in cfg.paper_figures:
        figs.setdefault((pf.reference, pf.model), []).append(pf)
    sources = sorted({pf.source for pf in cfg.paper_figures})
    head = "| reference | model | flatres | " + " | ".join(sources) + " |"
    lines += [head, "|" + "---|" * (3 + len(sources))]
    for row in res.rows:
        ours = _fmt(row.error_mean)
        if row.n_seeds > 1:
            ours += f" ± {_fmt(row.error_std)} (n={row.n_seeds})"
        cells = []
        for src in sources:
            hit = [pf for pf in figs.get((row.reference, row.model), []) if pf.source == src]
            if hit:
                pf = hit[0]
                cells.append(_fmt(pf.mean) + (f" ± {_fmt(pf.std)}" if pf.std is not None else ""))
            else:
                cells.append("")
        lines.append(f"| {row.reference} | {row.model} | {ours} | " + " | ".join(cells) + " |")
    sat = sum(r.saturations for r in res.rows)
    t = np.array(res.train_time_s)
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
    if res.command:
        fig.text(0.01, 0.01, f"made by: {res.command}", fontsize=7, color="0.4")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130)
    plt.close(fig)
    write_atomic(Path(path), buf.getvalue())
