"""Plant data of a configuration's sampling protocol (the paper's Appendix: random initial states and inputs held
over each step, simulated on the real plant): the data that training (Section 5) and the held-out acceptance
check use."""

from __future__ import annotations

import numpy as np

from .config import ExperimentConfig, check_seed
from .integration import data_substeps
from .plugins import real_plant
from .simulate import holding_input, sample_dataset


def sample_data(plugin, config: ExperimentConfig, seed: int):
    """Plant data of the configuration's sampling protocol with ``seed``, simulated on the real plant
    (:func:`~flatres.plugins.real_plant`: the plugin's ``true_plant``, by default ``f̄ + Δ`` with its true
    residual), with the RK4 sub-steps that the plant's stiffness needs (:func:`flatres.integration.data_substeps`);
    a :class:`~flatres.simulate.Dataset` whose columns carry the plant's names and units.

    The sampling boxes are checked against the plant (:func:`flatres.resolve.check_against_system`) and the seed
    against what numpy and torch take (:func:`flatres.config.check_seed`) before anything is simulated."""
    from .resolve import check_against_system

    seed = check_seed(seed)
    check_against_system(plugin, config)
    system = plugin.build(config)
    recorded = plugin.collect_data(config, seed)
    if recorded is not None:
        return _checked_recording(plugin, system, recorded)
    d = config.data
    plant = real_plant(plugin, config, "sampling training data")
    data = sample_dataset(
        plant,
        n_trajectories=d.n_trajectories, n_steps=d.n_steps, dt=d.dt,
        x0_low=np.array(d.x0_low), x0_high=np.array(d.x0_high),
        u_low=np.array(d.u_low), u_high=np.array(d.u_high), seed=seed,
        u_clip=system.plant_input_bounds, substeps=data_substeps(plugin, config),
        u_hold=holding_input(system) if d.inputs == "hold" else None,
    )
    if d.measurement_noise > 0:  # what a sensor records: the same trajectories with white measurement noise
        rng = np.random.default_rng([seed, 7919])
        data = type(data)(data.t, data.x + d.measurement_noise * rng.standard_normal(data.x.shape), data.u,
                          dict(data.meta))
    return data.label(system.plant_state_names, system.plant_input_names, system.units)


def _checked_recording(plugin, system, data):
    """The plugin's own recording (:meth:`~flatres.plugins.SystemPlugin.collect_data`), refused unless it is a
    :class:`~flatres.data.Dataset` over the plant view's states and inputs with finite values."""
    from .data import Dataset
    from .errors import UsageError

    if not isinstance(data, Dataset):
        raise UsageError(f"system {plugin.name}: collect_data returned {type(data).__name__}, expected a "
                         "flatres.Dataset or None")
    n_x, n_u = len(system.plant_state_names), len(system.plant_input_names)
    for k, tr in enumerate(data.trajectories):
        if tr.x.shape[1] != n_x or tr.u.shape[1] != n_u:
            raise UsageError(f"system {plugin.name}: collect_data's trajectory {k} has {tr.x.shape[1]} states and "
                             f"{tr.u.shape[1]} inputs, expected the plant view's {n_x} and {n_u}")
        if not (np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.u))):
            raise UsageError(f"system {plugin.name}: collect_data's trajectory {k} has non-finite values")
    return data.label(system.plant_state_names, system.plant_input_names, system.units)
