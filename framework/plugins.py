"""Plugin hooks (pluggy) and the registry of systems, read from the entry-point group ``flatres``.

A plugin is any importable module (or object) with ``@hookimpl`` functions; a
package declares it under ``[project.entry-points.flatres]``.  The built-in
systems register exactly like a third-party one.
"""

from __future__ import annotations

import importlib.metadata
import warnings
from functools import lru_cache

import pluggy

from .config import ExperimentConfig, ReferenceConfig
from .errors import UsageError
from .reference import Reference, circle, lemniscate, polynomial
from .residual import LowerTriangularResidual, ResidualStructure
from .system import PureFeedbackSystem

PROJECT = "flatres"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


class SystemPlugin:
    """What a system plugin supplies; subclass and override.

    ``build`` returns the nominal pure-feedback model (Assumption 1) with its
    inverse maps (Assumption 3) and plant view; ``configs`` the named experiment
    configurations, ``default_config`` the name used when none is given; ``check_region``
    the box where Assumptions 2 and 3 should hold.

    The real system is optional: ``true_residual`` (the residual Δ of eq. ``residual-defn``) and
    ``true_plant`` (the real plant, by default ``f̄ + Δ`` through the plant view) raise
    ``NotImplementedError`` when the plugin has none.  Without them a plugin still checks
    (``flatres check``) and learns from recorded data (``flatres train SYSTEM --data FILE``); what
    simulates the real system (sampled data, the open and closed loops) needs ``true_plant`` or
    ``true_residual`` and says so (:func:`real_plant`); the ``true`` rows of the experiments need
    ``true_residual`` and are left out without it.
    """

    name: str = ""
    description: str = ""
    default_config: str = "default"
    #: a pydantic model of the configuration's ``params`` (typed, with defaults); ``None``: free-form
    params_model: type | None = None
    #: names of ``params`` that set only the evaluation (closed-loop noise, controller rates, NMPC horizon), not the
    #: nominal model ``f̄`` nor the real plant: a trained residual stays a model of the configuration when they
    #: change, so the checks of a checkpoint or a fitted residual against a configuration skip them
    evaluation_params: frozenset[str] = frozenset()

    def configs(self) -> dict[str, ExperimentConfig]:
        """The named experiment configurations of this system."""
        raise NotImplementedError

    def build(self, config: ExperimentConfig) -> PureFeedbackSystem:
        """The nominal model in pure-feedback form (Assumption 1) with its inverse maps h_k (Assumption 3)."""
        raise NotImplementedError

    def true_residual(self, config: ExperimentConfig) -> LowerTriangularResidual:
        """The residual Δ of the real system (eq. residual-defn), lower-triangular (Definition 1).

        Optional: the default raises ``NotImplementedError``, which means "no true residual" (a system
        known only from recorded data, or one whose real plant is given by :meth:`true_plant` alone).
        """
        raise NotImplementedError

    def true_plant(self, config: ExperimentConfig):
        """The real system simulated in experiments: ``ẋ_p = f_p(x_p, u_p)`` as a CasADi Function, or an
        :class:`~flatres.plant.ExternalPlant` that steps itself (a simulator flatres did not write).

        Default: the plant view of ``f̄ + Δ`` with :meth:`true_residual` (``NotImplementedError`` when
        there is none).  A plugin whose real system is simulated by another engine (Pinocchio for the
        arm) returns that Function instead, with or without a :meth:`true_residual`; one whose real system
        is a Python simulator (RotorPy for the 3D quadrotor) returns an ``ExternalPlant`` over its plant view.
        """
        return self.build(config).plant_dynamics(self.true_residual(config))

    def collect_data(self, config: ExperimentConfig, seed: int):
        """Plant data of the real system as this plugin's users record it (Section 5's data), or ``None``.

        Optional: the default ``None`` means the configuration's sampling protocol (the paper's Appendix: random
        initial states and inputs held over each step, :func:`flatres.sampling.sample_data`).  A plugin with an
        external plant may fly its own controller instead (the quadrotor's RotorPy flights) and return a
        :class:`~flatres.data.Dataset` over the plant view's states and inputs, seeded by ``seed``.
        """
        return None

    def baseline_controllers(self, config: ExperimentConfig) -> dict:
        """The plugin's own controllers to run beside flatres' in the closed loop (Section 6.2's comparison), by
        row name: ``make(system, reference, dt) ↦ (controller, step_args)`` with ``controller(x_p measured,
        step_args[k]) ↦ u_p`` (the plant view's input).  Optional: default none."""
        return {}

    def plant_check(self, config: ExperimentConfig) -> tuple[str, bool] | None:
        """A check of the real plant against the nominal model (Assumption 1's ``f̄``) that ``flatres check``
        prints after Assumptions 2 and 3: ``(report, ok)``, or ``None`` (the default: no such check).  The arm on
        MuJoCo returns its engine cross-check."""
        return None

    def check_region(self, config: ExperimentConfig) -> dict[str, tuple[float, float]]:
        """Box over the pure-feedback coordinates ``x`` and ``u`` (by name) where Assumptions 2 and 3 should hold."""
        raise NotImplementedError

    # ------------------------------------------------------------ shared defaults
    def config(self, name: str | None = None) -> ExperimentConfig:
        """The named configuration, or the default one, with its ``params`` completed by :attr:`params_model`."""
        cfgs = self.configs()
        name = name or self.default_config
        if name not in cfgs:
            raise KeyError(f"system {self.name} has no configuration {name!r}; choose one of {sorted(cfgs)}")
        return self.typed_params(cfgs[name])

    def typed_params(self, config: ExperimentConfig) -> ExperimentConfig:
        """The configuration with ``params`` validated and completed by :attr:`params_model` (unchanged without
        one); raises pydantic's ``ValidationError`` naming the parameter."""
        if self.params_model is None:
            return config
        params = self.params_model.model_validate(dict(config.params)).model_dump(mode="json")
        if params == dict(config.params):
            return config
        return type(config).model_validate({**config.model_dump(), "params": params})

    def residual_structure(self, config: ExperimentConfig) -> ResidualStructure:
        """Structure of the learned residual (Definition 1) from the configuration."""
        return ResidualStructure(r=self.build(config).r, blocks={i: tuple(d) for i, d in config.residual.items()})

    def reference(self, rc: ReferenceConfig, config: ExperimentConfig) -> Reference:
        """Turn a reference configuration into a :class:`Reference` (Section 6's ``y_ref``); built in: ``circle``,
        ``lemniscate`` (planar flat outputs) and ``polynomial`` (any ``m``; coefficients ``c{axis}_{power}``,
        duration ``rc.duration`` or ``rc.period``).  A parameter that the reference does not take is refused
        (:class:`~flatres.errors.UsageError` naming it and the parameters it takes)."""
        builders = {"circle": circle, "lemniscate": lemniscate}
        if rc.name in builders:
            import inspect

            takes = [n for n in inspect.signature(builders[rc.name]).parameters if n not in ("period", "duration")]
            unknown = sorted(set(rc.params) - set(takes))
            if unknown:
                raise UsageError(f"system {self.name}: reference {rc.name!r} takes no parameter {unknown[0]!r}; "
                                 f"{rc.name} takes {', '.join(takes)} (besides period and duration)")
            return builders[rc.name](rc.period, duration=rc.duration, **rc.params)
        if rc.name == "polynomial":
            m = self.build(config).m
            return polynomial(m, rc.duration if rc.duration is not None else rc.period, dict(rc.params))
        raise KeyError(f"system {self.name}: unknown reference {rc.name!r}; built in: circle, lemniscate, polynomial")

    def references(self, config: ExperimentConfig) -> list[Reference]:
        """The configuration's reference trajectories y_ref(t) (Section 6).

        A reference that cannot be built is refused naming its entry ``references.K``: an unknown name, a
        parameter the reference does not take (also when the plugin's own :meth:`reference` passes it on to a
        function that does not take it), or a plugin that builds a reference of another name than the one
        configured (it ignored the name)."""
        out = []
        for k, rc in enumerate(config.references):
            where = f"references.{k} ({rc.name})"
            try:
                ref = self.reference(rc, config)
            except UsageError as e:
                raise UsageError(f"{where}: {e}") from None
            except KeyError as e:
                raise UsageError(f"{where}: {e.args[0] if e.args else e}") from None
            except TypeError as e:
                if "unexpected keyword argument" not in str(e):
                    raise
                given = ", ".join(sorted(rc.params)) or "none"
                raise UsageError(f"{where}: system {self.name} cannot build it with the parameters {given} "
                                 f"({e}); give the parameters that reference {rc.name!r} takes") from None
            if isinstance(ref, Reference) and ref.name != rc.name:
                raise UsageError(f"{where}: system {self.name} built a reference named {ref.name!r} for the name "
                                 f"{rc.name!r}; its reference() ignores the configured name (a plugin should raise "
                                 "KeyError for a name it does not know)")
            out.append(ref)
        return out


def true_residual_or_none(plugin: SystemPlugin, config: ExperimentConfig) -> LowerTriangularResidual | None:
    """The plugin's true residual Δ (eq. residual-defn), or ``None`` when it gives none."""
    try:
        return plugin.true_residual(config)
    except NotImplementedError:
        return None


def true_rows_absent(plugin: SystemPlugin, config: ExperimentConfig) -> str:
    """Why the experiments have no ``true`` rows (the flat map or controllers of ``f̄ + Δ``), or ``""`` when they
    have them: the plugin gives no true residual Δ (eq. residual-defn), for example because its real plant is an
    external simulator whose physics has no closed form here."""
    if true_residual_or_none(plugin, config) is not None:
        return ""
    try:
        plant = plugin.true_plant(config)
    except NotImplementedError:
        plant = None
    from .plant import is_external

    if is_external(plant):
        return (f"no true rows: the real plant is an external simulator ({plant.description}) and system "
                f"{plugin.name} gives no analytic true residual Δ, so there is no true model to build a flat map "
                "or controller from")
    return f"no true rows: system {plugin.name} gives no true residual Δ (only its plant)"


def real_plant(plugin: SystemPlugin, config: ExperimentConfig, purpose: str):
    """The real plant ``ẋ_p = f_p(x_p, u_p)`` that ``purpose`` simulates (:meth:`SystemPlugin.true_plant`).

    A plugin that gives neither ``true_plant`` nor ``true_residual`` is refused with a
    :class:`~flatres.errors.UsageError` that names ``purpose`` and what it needs; an external plant
    (:class:`~flatres.plant.ExternalPlant`) whose state or input names are not the plant view's is refused.
    """
    try:
        plant = plugin.true_plant(config)
    except NotImplementedError:
        raise UsageError(
            f"system {plugin.name}: {purpose} simulates the real system, which needs the plugin to give "
            "`true_plant` (the real plant ẋ_p = f_p(x_p, u_p) as a CasADi Function, or a flatres.plant.ExternalPlant "
            "that steps itself) or `true_residual` (the "
            "residual Δ of the real system, from which the plant f̄ + Δ is built); it gives neither. "
            f"A model can still be learned from recorded data: flatres train {plugin.name} --data FILE"
        ) from None
    from .plant import is_external

    if is_external(plant):
        system = plugin.build(config)
        plant.check_view(system.plant_state_names, system.plant_input_names, plugin.name)
    return plant


def closed_loop_references(plugin: SystemPlugin, config: ExperimentConfig) -> list[Reference]:
    """The references ``y_ref`` of Section 6.2 as every closed loop flies them: the configuration's, each started
    from rest over ``closed_loop.lead_in`` s when that is set (:meth:`flatres.reference.Reference.from_rest`)."""
    refs = plugin.references(config)
    lead_in = config.closed_loop.lead_in if config.closed_loop is not None else None
    return [ref.from_rest(lead_in) for ref in refs] if lead_in else refs


def plant_cases(plugin: SystemPlugin, config: ExperimentConfig, plant, seed: int = 0, *,
                references: list[Reference] | None = None) -> list[tuple[Reference, object]]:
    """The evaluations' ``(reference, plant)`` pairs: every reference of the configuration (Section 6's ``y_ref``;
    ``references``: these instead, e.g. :func:`closed_loop_references`) on the plant under its default conditions,
    then again under each of ``config.plant_conditions`` (an external plant's wind), the reference renamed
    ``NAME+CONDITION``.  An external plant is seeded with ``seed`` (its gusts); a CasADi plant takes no
    conditions, and a configuration that gives some for one is refused."""
    from dataclasses import replace

    from .plant import is_external

    refs = plugin.references(config) if references is None else list(references)
    if not is_external(plant):
        if config.plant_conditions:
            raise UsageError(f"system {plugin.name}: plant_conditions {sorted(config.plant_conditions)} are given, "
                             "but its true plant is a CasADi model, which takes no conditions; they are for an "
                             "external plant (flatres.plant.ExternalPlant)")
        return [(ref, plant) for ref in refs]
    out = [(ref, plant.with_conditions({}, seed=seed)) for ref in refs]
    for name, cond in config.plant_conditions.items():
        for ref in refs:
            out.append((replace(ref, name=f"{ref.name}+{name}", _jets={}), plant.with_conditions(cond, seed=seed)))
    return out


class FlatresSpec:
    """Hook specifications of flatres."""

    @hookspec
    def flatres_systems(self) -> list[SystemPlugin]:
        """Return the system plugins this package provides."""


class FlatresPluginWarning(UserWarning):
    """A plugin of the entry-point group ``flatres`` was skipped (failed to import, to list its systems,
    or registered a system name that an earlier plugin already uses)."""


class _PluginManager(pluggy.PluginManager):
    """A pluggy manager that remembers where each plugin came from and what went wrong while loading."""

    def __init__(self, project: str):
        super().__init__(project)
        self.sources: dict[str, str] = {}  # plugin name -> "entry point 'a = b' (distribution d 1.0)"
        self.from_entry_point: set[str] = set()
        self.problems: list[str] = []

    def problem(self, message: str) -> None:
        """Record a one-line loading problem and emit it as a :class:`FlatresPluginWarning`."""
        self.problems.append(message)
        warnings.warn(message, FlatresPluginWarning, stacklevel=3)


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _entry_point_text(ep) -> str:
    dist = getattr(ep, "dist", None)
    dist_text = f"{dist.name} {dist.version}" if dist is not None else "an unknown distribution"
    return f"entry point '{ep.name} = {ep.value}' (distribution {dist_text})"


def _load_entry_points(pm: _PluginManager) -> None:
    """Import the modules of group ``flatres`` one at a time; one that fails is recorded and skipped."""
    seen: set[tuple[str, str]] = set()
    for ep in importlib.metadata.entry_points(group=PROJECT):
        if (ep.name, ep.value) in seen:  # the same distribution found twice on the path
            continue
        seen.add((ep.name, ep.value))
        where = _entry_point_text(ep)
        try:
            obj = ep.load()
        except (Exception, SystemExit) as e:  # noqa: BLE001 - a broken plugin must not break flatres
            pm.problem(f"flatres plugin {where} failed to import ({_one_line(e)}); its systems are skipped")
            continue
        if pm.is_registered(obj):
            continue
        name, k = ep.name, 1
        while pm.has_plugin(name):
            k += 1
            name = f"{ep.name}#{k}"
        try:
            pm.register(obj, name=name)
        except Exception as e:  # noqa: BLE001 - e.g. pluggy's validation of a wrong hook signature
            pm.problem(f"flatres plugin {where} cannot be registered ({_one_line(e)}); its systems are skipped")
            continue
        pm.sources[name] = where
        pm.from_entry_point.add(name)


def plugin_manager(extra: tuple = ()) -> pluggy.PluginManager:
    """A plugin manager with the ``flatres`` hooks, entry-point plugins loaded, and ``extra`` registered.

    Entry points of the group ``flatres`` are imported one at a time: one that raises is reported (a
    :class:`FlatresPluginWarning`, and a line in :func:`registry_problems` once the registry is built)
    and skipped, so the other systems still work.
    """
    pm = _PluginManager(PROJECT)
    pm.add_hookspecs(FlatresSpec)
    _load_entry_points(pm)
    for p in extra:
        name = pm.register(p)
        if name is not None:
            pm.sources[name] = f"plugin {getattr(p, '__name__', type(p).__name__)} (registered directly)"
    return pm


def _collect(pm: pluggy.PluginManager) -> dict[str, SystemPlugin]:
    """The systems of every plugin, in registration order (entry points first, then ``extra``).

    A plugin from an entry point whose ``flatres_systems()`` raises or returns something other than
    named :class:`SystemPlugin` instances is reported and skipped; a system name already taken is
    reported and the first registration kept.  For plugins registered directly (``extra``) these
    are errors.
    """
    sources = getattr(pm, "sources", {})
    from_ep = getattr(pm, "from_entry_point", set())

    def complain(plugin_name: str, message: str, exc: type[Exception] = ValueError) -> None:
        if plugin_name in from_ep and isinstance(pm, _PluginManager):
            pm.problem(message)
        else:
            raise exc(message)

    out: dict[str, SystemPlugin] = {}
    owner: dict[str, str] = {}
    for impl in pm.hook.flatres_systems.get_hookimpls():
        if impl.hookwrapper or impl.wrapper:
            continue
        pname = impl.plugin_name
        where = sources.get(pname, f"plugin {pname!r}")
        try:
            group = impl.function()
        except Exception as e:  # noqa: BLE001
            if pname in from_ep:
                complain(pname, f"flatres plugin {where}: flatres_systems() failed ({_one_line(e)}); "
                                "its systems are skipped")
                continue
            raise
        try:
            items = list(group)
        except TypeError:
            complain(pname, f"flatres plugin {where}: flatres_systems() returned {group!r}, expected a list of "
                            "SystemPlugin instances; its systems are skipped", TypeError)
            continue
        bad = [sp for sp in items if not isinstance(sp, SystemPlugin)]
        if bad:
            complain(pname, f"flatres plugin {where}: a flatres_systems hook returned {bad[0]!r}, expected "
                            "SystemPlugin instances; its systems are skipped", TypeError)
            continue
        for sp in items:
            if not sp.name:
                complain(pname, f"flatres plugin {where}: system plugin {type(sp).__name__} has no name; skipped")
                continue
            ev = sp.evaluation_params
            if isinstance(ev, str) or not all(isinstance(k, str) for k in ev):
                complain(pname, f"flatres plugin {where}: system {sp.name!r} has evaluation_params = {ev!r}, "
                                "expected a set of parameter names (strings); skipped", TypeError)
                continue
            if sp.name in out:
                both = f"two plugins register the system name {sp.name!r}: {owner[sp.name]} and {where}"
                complain(pname, both + ("; the first is kept" if pname in from_ep else ""))
                continue
            out[sp.name] = sp
            owner[sp.name] = where
    return out



def evaluation_params(system) -> frozenset[str]:
    """The ``evaluation_params`` of a system (a :class:`SystemPlugin` or a registered name): the ``params`` that set
    only the evaluation, which the checks of a trained model against a configuration leave out; empty for a name
    that is not registered."""
    if isinstance(system, SystemPlugin):
        return frozenset(system.evaluation_params)
    try:
        return frozenset(get_system(system).evaluation_params)
    except KeyError:
        return frozenset()

_PROBLEMS: list[str] = []
#: systems registered in this process with :func:`register` (not packaged)
_REGISTERED: dict[str, SystemPlugin] = {}


@lru_cache(maxsize=1)
def _entry_point_systems() -> dict[str, SystemPlugin]:
    pm = plugin_manager()
    systems = _collect(pm)
    _PROBLEMS[:] = list(pm.problems)
    return systems


def registry() -> dict[str, SystemPlugin]:
    """All registered systems by name: the entry-point group ``flatres`` and :func:`register`; a broken plugin
    is skipped with a :class:`FlatresPluginWarning` and a line in :func:`registry_problems`."""
    return {**_entry_point_systems(), **_REGISTERED}


registry.cache_clear = _entry_point_systems.cache_clear  # the entry points are read once per process


def register(system: SystemPlugin, replace: bool = False) -> SystemPlugin:
    """Register a system in this process without packaging it (a notebook, a test): it appears in
    :func:`registry` and every command run in this process (not in spawned workers: use ``jobs=1`` or
    an entry point).  A name already taken is refused unless ``replace``."""
    if not isinstance(system, SystemPlugin) or not system.name:
        raise TypeError(f"register() takes a named SystemPlugin instance, got {system!r}")
    if not replace and (system.name in _entry_point_systems() or system.name in _REGISTERED):
        raise ValueError(f"a system named {system.name!r} is already registered; pass replace=True to replace it")
    _REGISTERED[system.name] = system
    return system


def unregister(name: str) -> None:
    """Remove a system registered with :func:`register`."""
    if name not in _REGISTERED:
        raise KeyError(f"no system {name!r} was registered with register(); registered: {sorted(_REGISTERED)}")
    del _REGISTERED[name]


def registry_problems() -> list[str]:
    """One line per plugin problem met while building :func:`registry` (entry point, distribution, exception)."""
    registry()
    return list(_PROBLEMS)


def get_system(name: str) -> SystemPlugin:
    """The registered system plugin ``name``; a clear error lists the known ones (and any skipped plugins)."""
    reg = registry()
    if name not in reg:
        skipped = f"; skipped plugins: {' | '.join(_PROBLEMS)}" if _PROBLEMS else ""
        raise KeyError(f"no system {name!r} is registered; known systems: {sorted(reg) or 'none'} "
                       f"(plugins register under the entry-point group 'flatres'){skipped}")
    return reg[name]
