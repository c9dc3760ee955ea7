"""Generated C for CasADi Functions: one C file per set of Functions, built with the machine's C compiler into a
shared object and cached on disk by content.

The controllers' hot path (:mod:`flatres.control.fast`), the NMPC's dynamics step and the planner's per-point
constraints (:mod:`flatres.planning`) are built here.  The cache key is the Functions' serialisation, the CasADi
version, the compiler and its ``-O`` level, so a second process with the same expressions compiles nothing.

``FLATRES_CC_OPT`` (an integer 0–3) caps the ``-O`` level of every build, the NMPC's jit included: a quicker
build of slower code.  The test suite sets it to 0: gcc -O2 on a learned quad2d model's flat-MPC update takes
about 10 times as long as -O0, and every newly trained model is a new build.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np


class BuildError(RuntimeError):
    """The C code of a Function could not be generated or compiled."""


#: generated C above this size is not compiled (:class:`BuildError`; callers fall back to CasADi's virtual machine):
#: gcc -O2 on the 84 MB update of quad3d's flat MPC with a learned model ran for more than 20 minutes in 8 GB
MAX_SOURCE_BYTES = 20_000_000


def cache_dir() -> Path:
    """``$FLATRES_CACHE``, else ``~/.cache/flatres``: where generated code and shared objects are kept."""
    return Path(os.environ.get("FLATRES_CACHE", Path.home() / ".cache" / "flatres"))


#: the environment variable that caps the ``-O`` level (module docstring)
OPT_ENV = "FLATRES_CC_OPT"


def opt_level(level: int) -> int:
    """The ``-O`` level a build asked for at ``level`` gets: ``level``, at most ``$FLATRES_CC_OPT`` when that is set.
    A value that is not an integer from 0 to 3 is refused (:class:`~flatres.errors.UsageError`, naming it)."""
    raw = os.environ.get(OPT_ENV, "").strip()
    if not raw:
        return level
    try:
        cap = int(raw)
    except ValueError:
        cap = -1
    if not 0 <= cap <= 3:
        from .errors import UsageError

        raise UsageError(f"{OPT_ENV}={raw!r}: expected an integer from 0 to 3 (the C compiler's -O level cap)")
    return min(level, cap)


def compiler() -> str | None:
    """The C compiler: ``$CC``, else ``cc``, else ``gcc`` (``None`` when none is on the path)."""
    cc = os.environ.get("CC") or "cc"
    return shutil.which(cc) or shutil.which("gcc")


def shared_library(functions: list[ca.Function], level: int = 2, folder: str = "") -> tuple[Path, bool]:
    """``functions`` generated into one C file and compiled with ``-O{level}`` into a shared object under
    ``cache_dir()/folder`` (at most ``-O$FLATRES_CC_OPT``, :func:`opt_level`), named after the first Function and a
    hash of the content.  Returns the path and
    whether it came from the cache.  Raises :class:`BuildError` (with the compiler's message) when there is no
    compiler, a Function has no C form, or the build fails; nothing half-written is left in the cache."""
    cc = compiler()
    if cc is None:
        raise BuildError("no C compiler found (set CC)")
    level = opt_level(level)
    src = "".join(f.serialize() for f in functions)
    key = hashlib.sha256((src + ca.__version__ + f"{cc} -O{level}").encode()).hexdigest()[:20]
    d = cache_dir() / folder if folder else cache_dir()
    name = functions[0].name()
    so = d / f"{name}_{key}.so"
    if so.is_file():
        return so, True
    d.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        cname = f"{name}_{key}.c"
        cg = ca.CodeGenerator(cname, {"with_header": False, "casadi_real": "double"})
        try:
            for f in functions:
                cg.add(f)
            cg.generate(tmp + os.sep)
        except RuntimeError as e:  # e.g. a Callback around numeric code has no C form
            raise BuildError(f"no C code for {name} ({str(e).splitlines()[-1][:120]})") from None
        size = (Path(tmp) / cname).stat().st_size
        if size > MAX_SOURCE_BYTES:
            raise BuildError(f"the generated C of {name} is {size / 1e6:.0f} MB, above the "
                             f"{MAX_SOURCE_BYTES / 1e6:.0f} MB that are compiled (a C compiler takes many minutes "
                             "and gigabytes of memory on it)")
        tmp_so = Path(tmp) / "out.so"
        proc = subprocess.run([cc, f"-O{level}", "-fPIC", "-shared", str(Path(tmp) / cname), "-o", str(tmp_so),
                               "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(f"the C build of {name} failed ({proc.stderr.strip()[:300]})")
        os.replace(tmp_so, so)
    return so, False


def with_jacobian(f: ca.Function, level: int, folder: str = "",
                  parameters: tuple[int, ...] = ()) -> tuple[ca.Function, bool]:
    """``f`` and its Jacobian ``jac_<name>`` in one shared object (:func:`shared_library`), loaded as an external
    Function whose derivative is that Jacobian (CasADi finds ``jac_<name>`` in the library).  Returns the Function
    and whether the library came from the cache.

    ``parameters``: indices of inputs that are never differentiated, such as an NLP's parameters (a network's
    weights ``Θ`` in the NMPC's prediction model).  Their Jacobian blocks are *structurally zero* in the library,
    so its C holds only the derivatives in the other inputs: for quad3d's learned step (a 64×64 network through
    RK4, 4.6 thousand weights) that is what makes the library small enough to build.  The loaded Function reports
    a zero derivative in those inputs; use it only where nothing differentiates them."""
    if not parameters:
        so, cached = shared_library([f, f.jacobian()], level, folder)
        return ca.external(f.name(), str(so)), cached
    n_in, n_out = f.n_in(), f.n_out()
    bad = [i for i in parameters if not 0 <= i < n_in]
    if bad:
        raise ValueError(f"with_jacobian: {f.name()} has {n_in} inputs, parameters {bad} are not among them")
    sym = ca.SX if f.is_a("SXFunction") else ca.MX
    args = [sym.sym(f.name_in(i), f.sparsity_in(i)) for i in range(n_in)]
    outs = f.call(args)
    fs = ca.Function(f.name(), args, outs, f.name_in(), f.name_out())
    jac_in = args + [sym.sym("out_" + f.name_out(o), f.sparsity_out(o)) for o in range(n_out)]
    free = [i for i in range(n_in) if i not in parameters]
    offsets = np.cumsum([0] + [args[i].numel() for i in free]).tolist()
    blocks, names = [], []
    for o in range(n_out):
        J = ca.jacobian(outs[o], ca.vertcat(*[ca.vec(args[i]) for i in free]))  # one sweep over the free inputs
        cols = ca.horzsplit(J, offsets)
        for i in range(n_in):
            names.append(f"jac_{f.name_out(o)}_{f.name_in(i)}")
            blocks.append(sym(ca.Sparsity(outs[o].numel(), args[i].numel())) if i in parameters
                          else cols[free.index(i)])
    jac = ca.Function("jac_" + f.name(), jac_in, blocks,
                      list(f.name_in()) + ["out_" + n for n in f.name_out()], names)
    so, cached = shared_library([fs, jac], level, folder)
    return ca.external(f.name(), str(so)), cached
