"""A broken plugin of the entry-point group ``flatres`` is reported and skipped; the other systems still work."""

import importlib
import os
import subprocess
import sys
import textwrap
import uuid
import warnings

import pytest

from flatres import plugins
from flatres.plugins import FlatresPluginWarning, _collect, plugin_manager, registry, registry_problems

GOOD = textwrap.dedent('''
    from flatres.plugins import hookimpl
    from flatres_quad2d import Quad2D


    class Renamed(Quad2D):
        name = "{system}"


    @hookimpl
    def flatres_systems():
        return [Renamed()]
''')


def _dist(root, dist_name, entries: dict[str, str], modules: dict[str, str]):
    """A fake installed distribution on ``root``: a dist-info with entry points, and its modules."""
    for mod, text in modules.items():
        (root / f"{mod}.py").write_text(text)
    info = root / f"{dist_name.replace('-', '_')}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist_name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[flatres]\n" + "".join(f"{k} = {v}\n" for k, v in entries.items()))


@pytest.fixture
def fresh_registry(monkeypatch, tmp_path):
    """Put ``tmp_path`` on sys.path for this test and rebuild the cached registry before and after it."""
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.cache_clear()
    yield tmp_path
    registry.cache_clear()


def _uid():
    return uuid.uuid4().hex[:8]


def test_a_plugin_that_fails_to_import_is_skipped_with_a_warning(fresh_registry):
    mod = f"flatres_broken_{_uid()}"
    _dist(fresh_registry, "flatres-broken", {"broken": mod},
          {mod: "import flatres_no_such_dependency_xyz\n"})
    with pytest.warns(FlatresPluginWarning) as rec:
        reg = registry()
    assert {"quad2d", "unicycle", "manipulator"} <= set(reg)
    problems = registry_problems()
    assert len(problems) == 1 and len(rec) == 1 and str(rec[0].message) == problems[0]
    line = problems[0]
    assert "\n" not in line
    assert f"entry point 'broken = {mod}'" in line and "(distribution flatres-broken 0.1)" in line
    assert "ModuleNotFoundError: No module named 'flatres_no_such_dependency_xyz'" in line
    assert "skipped" in line
    assert plugins.get_system("quad2d").name == "quad2d"
    with pytest.raises(KeyError, match="skipped plugins: .*broken"):
        plugins.get_system("broken")


def test_a_plugin_whose_hook_raises_is_skipped_and_the_rest_load(fresh_registry):
    bad, good = f"flatres_raises_{_uid()}", f"flatres_good_{_uid()}"
    _dist(fresh_registry, "flatres-mixed", {"raises": bad, "good": good}, {
        bad: textwrap.dedent('''
            from flatres.plugins import hookimpl

            @hookimpl
            def flatres_systems():
                raise RuntimeError("no licence file")
        '''),
        good: GOOD.format(system="quad2d-copy"),
    })
    with pytest.warns(FlatresPluginWarning, match=rf"'raises = {bad}'.*RuntimeError: no licence file"):
        reg = registry()
    assert "quad2d-copy" in reg and "quad2d" in reg
    assert len(registry_problems()) == 1


def test_a_plugin_returning_nonsense_is_skipped(fresh_registry):
    mod = f"flatres_nonsense_{_uid()}"
    _dist(fresh_registry, "flatres-nonsense", {"nonsense": mod}, {mod: textwrap.dedent('''
        from flatres.plugins import hookimpl

        @hookimpl
        def flatres_systems():
            return ["not a plugin"]
    ''')})
    with pytest.warns(FlatresPluginWarning, match="returned 'not a plugin', expected SystemPlugin instances"):
        assert "quad2d" in registry()


def test_evaluation_params_that_are_not_a_set_of_names_are_refused(fresh_registry):
    mod = f"flatres_evalstr_{_uid()}"
    _dist(fresh_registry, "flatres-evalstr", {"evalstr": mod}, {mod: textwrap.dedent('''
        from flatres.plugins import hookimpl
        from flatres_quad2d import Quad2D


        class Noisy(Quad2D):
            name = "evalstr"
            evaluation_params = "noise"  # one string, not a set of names


        @hookimpl
        def flatres_systems():
            return [Noisy()]
    ''')})
    with pytest.warns(FlatresPluginWarning, match="system 'evalstr' has evaluation_params = 'noise', expected a set "
                                                  "of parameter names"):
        reg = registry()
    assert "evalstr" not in reg and "quad2d" in reg


def test_a_duplicate_system_name_keeps_the_first_and_names_both(fresh_registry, monkeypatch):
    mod = f"flatres_dup_{_uid()}"
    _dist(fresh_registry, "flatres-dup", {"dup": mod}, {mod: GOOD.format(system="quad2d")})
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p != str(fresh_registry)] + [str(fresh_registry)])
    importlib.invalidate_caches()  # the fake distribution now comes after flatres on the path
    with pytest.warns(FlatresPluginWarning) as rec:
        reg = registry()
    msg = str(rec[0].message)
    assert "two plugins register the system name 'quad2d'" in msg
    assert "'quad2d = flatres_quad2d'" in msg and f"'dup = {mod}' (distribution flatres-dup 0.1)" in msg
    assert "the first is kept" in msg
    assert type(reg["quad2d"]).__module__ == "flatres_quad2d"  # the built-in one, registered first


def test_a_duplicate_registered_directly_is_an_error():
    from flatres.plugins import hookimpl

    class Extra:
        @staticmethod
        @hookimpl
        def flatres_systems():
            return [plugins.get_system("quad2d")]

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning here: an error
        with pytest.raises(ValueError, match="two plugins register the system name 'quad2d': entry point "
                                             "'quad2d = flatres_quad2d'.* and plugin Extra \\(registered directly\\)"):
            _collect(plugin_manager(extra=(Extra,)))


def test_built_in_systems_load_without_problems():
    registry.cache_clear()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", FlatresPluginWarning)
            assert {"quad2d", "unicycle", "manipulator"} <= set(registry())
        assert registry_problems() == []
    finally:
        registry.cache_clear()


def test_flatres_list_survives_a_broken_plugin(tmp_path):
    mod = f"flatres_broken_{_uid()}"
    _dist(tmp_path, "flatres-broken", {"broken": mod}, {mod: "raise ImportError('needs libfoo 2')\n"})
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tmp_path) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-m", "flatres.cli", "list"], capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert "quad2d" in out.stdout and "unicycle" in out.stdout
    assert f"entry point 'broken = {mod}' (distribution flatres-broken 0.1)" in out.stderr
    assert "ImportError: needs libfoo 2" in out.stderr
