"""flatres.testing: the property-based suite that every system plugin gets.

Hypothesis strategies (:mod:`flatres.testing.strategies`) draw points of a plugin's ``check_region``,
lower-triangular residual structures (Definition 1), neural residuals and smooth references; the
properties (:mod:`flatres.testing.properties`) check on them what the paper states about the plugin's
model and what flatres builds from it: consistency of the inverse maps (Assumption 3), the flat map
and the forward map (Theorems 2 and 3), the round trip, the residual's structure, the CasADi twin of a
network, the composer with external Functions, the regularity checker on declared singular sets
(Assumption 2) and the closed loop (Section 6.2).

Run it as ``flatres check SYSTEM --properties``, as ``pytest --pyargs flatres.testing`` or
``pytest -p flatres.testing --flatres-system NAME`` (:mod:`flatres.testing.plugin`), or from Python::

    from flatres.plugins import get_system
    from flatres.testing import run_suite
    print(run_suite(get_system("unicycle"), seed=0).table())

This module is also the pytest plugin (entry point ``flatres.testing``); the heavy imports happen on
first use of the names below.
"""

from __future__ import annotations

from .plugin import (  # noqa: F401 - the pytest hooks of the plugin
    pytest_addoption,
    pytest_configure,
    pytest_generate_tests,
    pytest_terminal_summary,
)

_LAZY = {
    "PROPERTIES": "properties", "EXAMPLES": "properties", "CI_FACTOR": "properties", "Case": "properties",
    "Property": "properties", "PropertyFailure": "properties", "PropertyReport": "properties",
    "SuiteReport": "properties", "Violation": "properties", "default_examples": "properties",
    "format_table": "properties", "run_property": "properties", "run_suite": "properties",
    "round_trip_error": "properties", "closed_loop_errors": "properties",
    "region_points": "strategies", "singular_points": "strategies", "structures": "strategies",
    "neural_residuals": "strategies", "references": "strategies", "FlatMapFailsInRegion": "strategies",
    "RejectionLog": "strategies",
    "with_callbacks": "external", "ExternalFunction": "external",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    """The names of :data:`__all__`, imported from their submodule on first use."""
    if name in _LAZY:
        import importlib

        mod = importlib.import_module(f".{_LAZY[name]}", __name__)
        return getattr(mod, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
