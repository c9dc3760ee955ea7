"""Plugin hooks (pluggy) and the registry of systems, read from the entry-point group ``flatres``.

A plugin is any importable module (or object) with ``@hookimpl`` functions; a
package declares it under ``[project.entry-points.flatres]``.  The built-in
systems register exactly like a third-party one.
"""

from __future__ import annotations

from functools import lru_cache

import pluggy

from .config import ExperimentConfig, ReferenceConfig
from .reference import Reference, circle, lemniscate, polynomial
from .residual import LowerTriangularResidual, ResidualStructure
from .system import PureFeedbackSystem

PROJECT = "flatres"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


class SystemPlugin:
    """What a system plugin supplies (DESIGN.md §4); subclass and override.

    ``build`` returns the nominal pure-feedback model (Assumption 1) with its
    inverse maps (Assumption 3) and plant view; ``true_residual`` the residual
    used to simulate the real system; ``configs`` the named experiment
    configurations, ``default_config`` the name used when none is given.
    """

    name: str = ""
    description: str = ""
    default_config: str = "default"

    def configs(self) -> dict[str, ExperimentConfig]:
        """The named experiment configurations of this system (DESIGN.md §5)."""
        raise NotImplementedError

    def build(self, config: ExperimentConfig) -> PureFeedbackSystem:
        """The nominal model in pure-feedback form (Assumption 1) with its inverse maps h_k (Assumption 3)."""
        raise NotImplementedError

    def true_residual(self, config: ExperimentConfig) -> LowerTriangularResidual:
        """The residual Δ of the real system (eq. residual-defn), lower-triangular (Definition 1)."""
        raise NotImplementedError

    def true_plant(self, config: ExperimentConfig):
        """The real system simulated in experiments: ``ẋ_p = f_p(x_p, u_p)`` as a CasADi Function.

        Default: the plant view of ``f̄ + Δ`` with :meth:`true_residual`.  A plugin whose real system
        is simulated by another engine (Pinocchio for the arm) returns that Function instead.
        """
        return self.build(config).plant_dynamics(self.true_residual(config))

    def check_region(self, config: ExperimentConfig) -> dict[str, tuple[float, float]]:
        """Box over the pure-feedback coordinates ``x`` and ``u`` (by name) where Assumptions 2 and 3 should hold."""
        raise NotImplementedError

    # ------------------------------------------------------------ shared defaults
    def config(self, name: str | None = None) -> ExperimentConfig:
        """The named configuration, or the default one."""
        cfgs = self.configs()
        name = name or self.default_config
        if name not in cfgs:
            raise KeyError(f"system {self.name} has no configuration {name!r}; choose one of {sorted(cfgs)}")
        return cfgs[name]

    def residual_structure(self, config: ExperimentConfig) -> ResidualStructure:
        """Structure of the learned residual (Definition 1) from the configuration."""
        return ResidualStructure(r=self.build(config).r, blocks={i: tuple(d) for i, d in config.residual.items()})

    def reference(self, rc: ReferenceConfig, config: ExperimentConfig) -> Reference:
        """Turn a reference configuration into a :class:`Reference` (Section 6's ``y_ref``); built in: ``circle``,
        ``lemniscate`` (planar flat outputs) and ``polynomial`` (any ``m``; coefficients ``c{axis}_{power}``,
        duration ``rc.duration`` or ``rc.period``)."""
        if rc.name == "circle":
            return circle(rc.period, duration=rc.duration, **rc.params)
        if rc.name == "lemniscate":
            return lemniscate(rc.period, duration=rc.duration, **rc.params)
        if rc.name == "polynomial":
            m = self.build(config).m
            return polynomial(m, rc.duration if rc.duration is not None else rc.period, dict(rc.params))
        raise KeyError(f"system {self.name}: unknown reference {rc.name!r}; built in: circle, lemniscate, polynomial")

    def references(self, config: ExperimentConfig) -> list[Reference]:
        """The configuration's reference trajectories y_ref(t) (Section 6)."""
        return [self.reference(rc, config) for rc in config.references]


class FlatresSpec:
    """Hook specifications of flatres."""

    @hookspec
    def flatres_systems(self) -> list[SystemPlugin]:
        """Return the system plugins this package provides."""


def plugin_manager(extra: tuple = ()) -> pluggy.PluginManager:
    """A plugin manager with the ``flatres`` hooks, entry-point plugins loaded, and ``extra`` registered."""
    pm = pluggy.PluginManager(PROJECT)
    pm.add_hookspecs(FlatresSpec)
    pm.load_setuptools_entrypoints(PROJECT)
    for p in extra:
        pm.register(p)
    return pm


def _collect(pm: pluggy.PluginManager) -> dict[str, SystemPlugin]:
    out: dict[str, SystemPlugin] = {}
    for group in pm.hook.flatres_systems():
        for sp in group:
            if not isinstance(sp, SystemPlugin):
                raise TypeError(f"a flatres_systems hook returned {sp!r}, expected SystemPlugin instances")
            if not sp.name:
                raise ValueError(f"system plugin {type(sp).__name__} has no name")
            if sp.name in out:
                raise ValueError(f"two plugins register the system name {sp.name!r}")
            out[sp.name] = sp
    return out


@lru_cache(maxsize=1)
def registry() -> dict[str, SystemPlugin]:
    """All registered systems by name (entry-point group ``flatres``)."""
    return _collect(plugin_manager())


def get_system(name: str) -> SystemPlugin:
    """The registered system plugin ``name``; a clear error lists the known ones."""
    reg = registry()
    if name not in reg:
        raise KeyError(f"no system {name!r} is registered; known systems: {sorted(reg) or 'none'} "
                       "(plugins register under the entry-point group 'flatres')")
    return reg[name]
