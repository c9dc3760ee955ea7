"""The property suite as a pytest plugin (entry point ``flatres.testing`` in the group ``pytest11``).

* ``pytest --pyargs flatres.testing`` runs every property (:data:`~flatres.testing.properties.PROPERTIES`)
  for every registered system (:func:`flatres.plugins.registry`);
* ``pytest -p flatres.testing --flatres-system NAME`` runs them for the named system only (the option is
  repeatable); without test paths on the command line only the suite is collected;
* in a project's own tests, any test function with the argument ``flatres_case`` is parametrized over
  systems × properties; its test id names the system, the property and the number of examples, for
  example ``test_property[unicycle-round_trip-50ex]``.  ``flatres_case.run()`` checks the property and
  fails with the shrunk counterexample, or skips with the reason.

Further options: ``--flatres-config NAME`` (the configuration, default each system's default),
``--flatres-examples N`` (examples of every property instead of the profile's),
``--flatres-property NAME`` (repeatable).  The example counts follow the hypothesis profile
(``--hypothesis-profile=ci`` for more); a table of every property checked is printed at the end.

Nothing here imports pytest, CasADi or torch at import time: pytest loads this plugin in every session
of an environment where flatres is installed, and it does nothing until a test asks for ``flatres_case``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

try:
    from hypothesis import settings
except ImportError:  # flatres without its dev extra: the plugin stays inactive until a test asks for the suite
    settings = None
else:
    #: the hypothesis profile ``ci``: more examples (each property runs ``CI_FACTOR`` times its default count)
    settings.register_profile("ci", max_examples=500, deadline=None)

SUITE = Path(__file__).with_name("test_suite.py")
_REPORTS: list = []
_CASES: dict = {}


@dataclass
class SuiteCase:
    """One property of the suite for one registered system, as a pytest parameter."""

    system: str
    property: str
    examples: int
    config: str | None = None
    explicit_examples: bool = field(default=False, repr=False)

    @property
    def id(self) -> str:
        """The test id: ``SYSTEM-PROPERTY-Nex``."""
        return f"{self.system}-{self.property}-{self.examples}ex"

    def run(self):
        """Check the property; fails with :class:`~flatres.testing.properties.PropertyFailure` (the shrunk
        counterexample), or skips with the reason (a system without singular sets or true residual)."""
        import pytest

        from ..plugins import get_system
        from .properties import Case, run_property

        plugin = get_system(self.system)
        key = (self.system, self.config)
        if key not in _CASES:
            _CASES[key] = Case(plugin, self.config)
        rep = run_property(self.property, plugin, _CASES[key].config, examples=self.examples,
                           raise_on_failure=False, case=_CASES[key])
        _REPORTS.append(rep)
        if rep.status == "skipped":
            pytest.skip(rep.reason)
        if rep.status == "failed":
            from .properties import PropertyFailure

            raise PropertyFailure(rep)
        return rep


def pytest_addoption(parser):
    """The options of the suite (module docstring)."""
    g = parser.getgroup("flatres", "flatres property suite (flatres.testing)")
    g.addoption("--flatres-system", action="append", default=None, metavar="NAME",
                help="run the flatres property suite for this registered system (repeatable; default: all)")
    g.addoption("--flatres-config", default=None, metavar="NAME",
                help="configuration of the systems (default: each system's default)")
    g.addoption("--flatres-examples", type=int, default=None, metavar="N",
                help="examples of every property (default: per property, from the hypothesis profile)")
    g.addoption("--flatres-property", action="append", default=None, metavar="NAME",
                help="run only this property of the suite (repeatable)")


def pytest_configure(config):
    """With ``--flatres-system`` and no test paths, collect the suite only."""
    import pytest

    _REPORTS.clear()
    n = config.getoption("flatres_examples")
    if n is not None and n < 1:
        raise pytest.UsageError(f"--flatres-examples must be at least 1, got {n}")
    if config.getoption("flatres_system") and config.args_source != pytest.Config.ArgsSource.ARGS:
        config.args[:] = [str(SUITE)]


def pytest_generate_tests(metafunc):
    """Parametrize ``flatres_case`` over systems × properties (module docstring)."""
    if "flatres_case" not in metafunc.fixturenames:
        return
    import pytest

    from ..plugins import registry
    from .properties import PROPERTIES, default_examples

    cfg = metafunc.config
    reg = registry()
    systems = cfg.getoption("flatres_system") or sorted(reg)
    unknown = [s for s in systems if s not in reg]
    if unknown:
        raise pytest.UsageError(f"--flatres-system {', '.join(unknown)}: not registered; registered systems: "
                                f"{sorted(reg)}")
    props = cfg.getoption("flatres_property") or list(PROPERTIES)
    bad = [p for p in props if p not in PROPERTIES]
    if bad:
        raise pytest.UsageError(f"--flatres-property {', '.join(bad)}: the suite has {list(PROPERTIES)}")
    n = cfg.getoption("flatres_examples")
    cases = [SuiteCase(s, p, n if n is not None else default_examples(p), cfg.getoption("flatres_config"))
             for s in systems for p in props]
    metafunc.parametrize("flatres_case", cases, ids=[c.id for c in cases])


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """A table of every property checked in this session, by system."""
    if not _REPORTS:
        return
    from .properties import format_table

    tr = terminalreporter
    tr.section("flatres property suite")
    by_system: dict[str, list] = {}
    for r in _REPORTS:
        by_system.setdefault(f"{r.system} ({r.config})", []).append(r)
    for name, reps in by_system.items():
        tr.write_line(format_table(reps, title=f"system {name}, hypothesis profile {reps[0].profile}"))
        tr.write_line("")
