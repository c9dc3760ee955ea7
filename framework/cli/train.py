"""``flatres train``: one residual model on sampled or recorded data."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..budget import estimate_data, require_budget
from ..errors import EXIT_OK, UsageError
from .common import (
    _add_overrides,
    _count,
    _positive_float,
    _prepare_out,
    _seed,
    _system_and_config,
    add_system,
    examples,
    group,
)


def _estimate_files(paths: list[str]) -> float:
    """Bytes of reading recorded data files: Python cells of a ``.csv`` (about 16 per byte of text), the
    arrays of an ``.npz`` (their uncompressed size, twice)."""
    import zipfile

    total = 0.0
    for p in paths:
        f = Path(p)
        if not f.is_file():
            raise UsageError(f"--data {p}: no such file" if not f.exists() else f"--data {p}: not a regular file")
        if f.suffix.lower() == ".npz":
            try:
                with zipfile.ZipFile(f) as z:
                    total += 2.0 * sum(i.file_size for i in z.infolist())
            except (zipfile.BadZipFile, OSError) as e:
                raise UsageError(f"{p}: not a readable .npz file ({e})") from None
        else:
            total += 16.0 * f.stat().st_size
    return total


def _file_record(path: str, data) -> dict:
    """Where a checkpoint's training data came from: path, SHA-256, trajectories and transitions."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return {"path": str(Path(path).resolve()), "sha256": h.hexdigest(), "trajectories": data.n_trajectories,
            "transitions": data.n_transitions}


def cmd_train(args) -> int:
    """``flatres train``: fit Δ̂_Θ (Section 5, eq. loss-fn) and write a checkpoint, on plant data sampled from
    the simulated real system, or with ``--data FILE …`` on recorded files (no simulation happens)."""
    import torch

    from ..admission import admit_model
    from ..checkpoints import save_checkpoint
    from ..data import Dataset, check_distinct
    from ..experiments.executor import job_threads
    from ..files import check_output_file
    from ..sampling import sample_data
    from ..train import min_samples, require_transitions, train_residual

    plugin, cfg = _system_and_config(args.system, args.config, args)
    if args.smoothing is not None:
        from ..resolve import _apply

        cfg = _apply(cfg, {"train.smoothing.method": args.smoothing})
    system = plugin.build(cfg)
    out = Path(args.out) if args.out else Path("results") / f"{system.name}-{cfg.name}-seed{args.seed}.pt"
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder; give the checkpoint's file name")
    check_output_file(out)  # a device or a FIFO would be replaced by the checkpoint
    if args.data and args.n_trajectories is not None:
        raise UsageError("--n-trajectories sets the size of the simulated data; with --data nothing is simulated")
    if not args.gap_factor > 1:
        raise UsageError(f"--gap-factor must be above 1 (a multiple of the median step), got {args.gap_factor:g}")
    _prepare_out(str(out.parent), "--out (its folder)")
    if args.data:
        require_budget(f"reading --data {' '.join(args.data)}", _estimate_files(args.data), args,
                        "split the files")
    else:
        require_budget(f"the data of {system.name} ({cfg.data.n_trajectories} trajectories of {cfg.data.n_steps} "
                        "steps)", estimate_data(system, cfg), args, "use fewer --n-trajectories")
        require_transitions(cfg.train, cfg.data.n_trajectories * cfg.data.n_steps,
                            f"the simulated data (data.n_trajectories = {cfg.data.n_trajectories} of "
                            f"{cfg.data.n_steps} steps)")
    parts = [Dataset.load(p, system, nonfinite=args.nonfinite, gap_factor=args.gap_factor,
                          min_samples=min_samples(cfg.train), dt=cfg.data.dt) for p in args.data or []]
    if parts:
        check_distinct(parts, args.data)
        require_transitions(cfg.train, sum(d.n_transitions for d in parts), f"--data {' '.join(args.data)}")
    admit_model(plugin, cfg)
    torch.set_num_threads(job_threads(args.threads))
    config = cfg.model_dump(mode="json")
    if args.data:
        data = Dataset.concatenate(parts)
        config["data"] = {"recorded": [_file_record(p, d) for p, d in zip(args.data, parts)],
                          "nonfinite": args.nonfinite, "gap_factor": args.gap_factor}
        source = f"{data.n_trajectories} recorded trajectories from {', '.join(args.data)}"
    else:
        data = sample_data(plugin, cfg, args.seed)
        source = f"{data.n_trajectories} simulated trajectories"
    smoothing = cfg.train.smoothing.method
    print(f"{system.name} ({cfg.name}): {data.n_transitions} transitions ({source}), targets {cfg.train.targets}"
          + (f" smoothed ({smoothing})" if smoothing != "none" else "") + f", {cfg.train.epochs} epochs, "
          f"seed {args.seed}", file=sys.stderr)
    res, rep = train_residual(system, data, plugin.residual_structure(cfg), cfg.train, args.seed,
                              progress=None if not args.quiet else False)
    save_checkpoint(out, res, system=system.name, config=config, report=rep)
    print(json.dumps({"checkpoint": str(out), "wall_time_s": round(rep.wall_time_s, 2),
                      "train_loss": rep.train_loss[-1], "val_loss": rep.val_loss[-1],
                      "objective": rep.objective[-1],
                      "n_train": rep.n_train, "n_val": rep.n_val,
                      "data": list(args.data) if args.data else "simulated", "targets": rep.targets,
                      "smoothing": rep.smoothing}, indent=2))
    return EXIT_OK


def add_parser(sub, common) -> None:
    """The ``train`` subcommand's options."""
    p = sub.add_parser("train", help="train one residual model, on sampled plant data or on recorded files (--data)",
                       parents=[common],
                       description="Train one residual model: on data sampled from the plugin's plant, or on "
                                   "recorded files (--data); writes a checkpoint.",
                       epilog=examples(
                           "flatres train quad2d --seed 0 --out m.pt",
                           "flatres train quad2d --epochs 20 --n-trajectories 500 --out small.pt",
                           "flatres train quad2d --data run1.csv --data run2.csv --smoothing savgol --out rec.pt"))
    add_system(p)
    _add_overrides(p, duration=False)
    g = group(p, "data")
    g.add_argument("--data", action="append", metavar="FILE",
                   help="train on recorded plant data instead of simulating: a .csv or .npz file in long format "
                        "(columns trajectory, t, the plant's state and input names; repeatable, the files are "
                        "joined; default: none, sample the configuration's protocol)")
    g.add_argument("--nonfinite", choices=["refuse", "drop"], default="refuse",
                   help="--data rows with NaN, inf or empty cells: refuse the file, or drop the rows and split "
                        "their trajectories there (default: %(default)s)")
    g.add_argument("--gap-factor", type=_positive_float, default=5.0, metavar="K",
                   help="--data: a step longer than K times the file's median step splits its trajectory "
                        "(default: %(default)s)")
    g = group(p, "training")
    g.add_argument("--smoothing", choices=["none", "savgol", "spline"], default=None,
                   help="smooth before differentiating the residual targets, for noisy recorded data: Savitzky-Golay "
                        "or a smoothing spline; an alias of --set train.smoothing.method=… (default: the "
                        "configuration's)")
    g.add_argument("--seed", type=_seed, default=0, metavar="N",
                   help="seed of the training, and of the sampled data without --data (default: %(default)s)")
    group(p, "execution").add_argument(
        "--threads", type=_count(1), default=None, metavar="N",
        help="torch threads of the training (default: 1, the fastest on a shared machine; see benchmarks/threads.py)")
    g = group(p, "output")
    g.add_argument("--out", default=None, metavar="FILE",
                   help="checkpoint path (default: results/SYSTEM-CONFIG-seedS.pt)")
    g.add_argument("--quiet", action="store_true", help="no progress bar or progress lines")
    p.set_defaults(fn=cmd_train)
