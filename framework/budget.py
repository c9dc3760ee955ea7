"""Memory estimates of a run, checked against ``--memory-budget`` before any work starts (every command that
simulates, trains or evaluates, and ``--part curves`` for its largest setting)."""

from __future__ import annotations

from .errors import UsageError

#: default memory budget of one command, GiB (``--memory-budget``)
MEMORY_BUDGET_GB = 8.0


def gib(nbytes: float) -> str:
    """``nbytes`` in GiB, three significant digits."""
    return f"{nbytes / 2**30:.3g} GiB"


def require_budget(what: str, nbytes: float, args, how: str) -> None:
    """Refuse (:class:`~flatres.errors.UsageError`) ``what`` when its estimate ``nbytes`` is above
    ``args.memory_budget`` GiB (default :data:`MEMORY_BUDGET_GB`); ``how`` says how to make it smaller."""
    budget = getattr(args, "memory_budget", None) or MEMORY_BUDGET_GB
    if nbytes > budget * 2**30:
        raise UsageError(f"{what} needs about {gib(nbytes)} of memory, above the budget of {budget:g} GiB; "
                         f"{how}, or raise --memory-budget")


def estimate_data(system, cfg) -> float:
    """Bytes of a training run: the trajectories, the observed sub-states and targets, torch copies."""
    d = cfg.data
    nx = system.plant.n_x if system.plant else system.n
    nu = system.plant.n_u if system.plant else system.m
    per_step = (nx + nu) + 4 * (system.r + 1) * system.m
    return 8.0 * d.n_trajectories * (d.n_steps + 1) * per_step * 3


def estimate_references(system, cfg) -> float:
    """Bytes of the evaluations: jets, states and inputs at the RK4 stage times, NMPC reference windows."""
    worst = 0.0
    dt = cfg.open_loop.dt
    for rc in cfg.references:
        T = rc.duration if rc.duration is not None else rc.period
        K = T / dt
        per = (system.r + 3) * system.m + system.n + system.m
        b = 8.0 * 3 * K * per * 4
        if cfg.closed_loop is not None:
            Kc = T / cfg.closed_loop.dt
            b += 8.0 * Kc * (cfg.closed_loop.nmpc.horizon + 1) * (system.n + system.m) * 2
        worst = max(worst, b)
    return worst


def network_parameters(system, cfg) -> int:
    """Weights and biases of the learned residual ``Δ̂_Θ`` (Section 5) of ``cfg``: one network per block ``i`` of
    ``cfg.residual``, from its features (the ``m`` entries of each sub-state it reads, plus one more per angle
    entry with ``train.periodic_features``: the (cos, sin) pair) through ``train.hidden`` to ``m`` outputs; counted
    from the configuration, before any network exists."""
    m = system.m
    periodic = set(getattr(system, "periodic", {}) or {}) if cfg.train.periodic_features else set()
    names = list(system.state_names)
    total = 0
    for deps in cfg.residual.values():
        n_in = 0
        for j in deps:
            for c in range(m):
                k = (int(j) - 1) * m + c
                n_in += 2 if 0 <= k < len(names) and names[k] in periodic else 1
        dims = [n_in, *cfg.train.hidden, m]
        total += sum((a + 1) * b for a, b in zip(dims[:-1], dims[1:]))
    return total


def estimate_network(system, cfg) -> float:
    """Bytes of training the network of ``cfg.train.hidden``: its parameters four times (the weights, their
    gradients and Adam's two moments, in float64 at most) and one batch's activations (values and gradients of
    every hidden layer)."""
    params = network_parameters(system, cfg)
    activations = cfg.train.batch_size * sum(cfg.train.hidden) * len(cfg.residual) * 3
    return 8.0 * (4 * params + activations)
def estimate_residual_bytes(structure, m: int, hidden, periodic=None, copies: int = 3) -> float:
    """Bytes of a learned residual ``Δ̂_Θ`` (Section 5) of ``structure`` (Definition 1), ``m`` inputs and the MLP
    layer widths ``hidden``: for each block ``i`` the weights and biases of ``φ(z_i) → hidden → m`` and the
    normalisation ``μ_in, σ_in, μ_out, σ_out``, as ``copies`` float64 copies (building, the float64 cast and the
    state being loaded).  ``periodic`` (``{block: {input: period}}``) adds a (cos, sin) feature per periodic input.
    A non-positive width gives 0 (the network's own check refuses it)."""
    widths = [int(h) for h in hidden]
    if any(h < 1 for h in widths) or int(m) < 1:
        return 0.0
    periodic = periodic or {}
    n = 0
    for i, deps in structure.blocks.items():
        n_feat = len(deps) * int(m) + len(periodic.get(i, {}) or {})
        dims = [n_feat, *widths, int(m)]
        n += sum(a * b + b for a, b in zip(dims[:-1], dims[1:])) + 2 * n_feat + 2 * int(m)
    return 8.0 * copies * n


def estimate_seeds(system, cfg, seeds: int, *, open_loop: bool = True, closed_loop: bool = False,
                   paths: bool = True, settings: int = 1) -> float:
    """Bytes that a run over ``seeds`` seeds (and ``settings`` settings of a sweep) holds in the command's own process:
    per seed and setting the job's arguments (the configuration as JSON text), its bookkeeping and, with ``paths``,
    the results it sends back (the flat-output path of every reference as Python floats, for the open loop's learned
    model and the closed loop's controllers, and the closed loop's update times)."""
    per = float(len(cfg.model_dump_json())) + 4096.0
    parts = int(open_loop) + int(closed_loop)
    per *= max(parts, 1)
    if paths:
        row = 32.0 * system.m + 64.0  # a list of m Python floats
        for rc in cfg.references:
            T = rc.duration if rc.duration is not None else rc.period
            if open_loop:
                per += (T / cfg.open_loop.dt + 1) * row
            if closed_loop and cfg.closed_loop is not None:
                per += 5 * (T / cfg.closed_loop.dt + 1) * (row + 32.0)
    return per * float(seeds) * float(settings)
