"""The fast path of the control loop: generated C with a cache, and calls through CasADi's buffer API.

A normal CasADi ``Function`` call from Python costs about 20 µs; the buffer API
(arguments and results bound once to numpy arrays) a few µs; generated C code,
compiled with the machine's C compiler at first use and cached on disk, about
1 µs of work (measured on a 2-core machine;
the docs' control page has the figures).  Without a compiler the interpreted Function is
used, and :attr:`CompiledFunction.backend` says so.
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


def cache_dir() -> Path:
    """``$FLATRES_CACHE``, else ``~/.cache/flatres``: where generated code and shared objects are kept."""
    return Path(os.environ.get("FLATRES_CACHE", Path.home() / ".cache" / "flatres"))


def _compiler() -> str | None:
    cc = os.environ.get("CC") or "cc"
    return shutil.which(cc) or shutil.which("gcc")


def compile_c(f: ca.Function) -> tuple[ca.Function, str]:
    """``f`` as generated C code built into a shared object (cached by the Function's serialisation).

    Returns the loaded external Function and a description of the backend; falls back to
    ``f`` itself (``"interpreted: <reason>"``) when no compiler is found or the build fails.
    """
    cc = _compiler()
    if cc is None:
        return f, "interpreted: no C compiler found (set CC)"
    key = hashlib.sha256(f.serialize().encode() + ca.__version__.encode() + cc.encode()).hexdigest()[:20]
    d = cache_dir()
    so = d / f"{f.name()}_{key}.so"
    if not so.is_file():
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=d) as tmp:
            cname = f"{f.name()}_{key}.c"
            cg = ca.CodeGenerator(cname, {"with_header": False, "casadi_real": "double"})
            try:
                cg.add(f)
                cg.generate(tmp + os.sep)
            except RuntimeError as e:  # e.g. a Callback around numeric code has no C form
                return f, f"interpreted: no C code for this Function ({str(e).splitlines()[-1][:120]})"
            tmp_so = Path(tmp) / "out.so"
            cmd = [cc, "-O2", "-fPIC", "-shared", str(Path(tmp) / cname), "-o", str(tmp_so), "-lm"]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                return f, f"interpreted: the C build failed ({proc.stderr.strip()[:200]})"
            os.replace(tmp_so, so)
    return ca.external(f.name(), str(so)), f"generated C ({so.name})"


class BufferCall:
    """Call a CasADi Function through its buffer API: inputs and outputs are numpy arrays bound once.

    ``args`` and ``res`` are the bound arrays; write into ``args[i]`` (``np.copyto``) and call
    :meth:`trigger`, then read ``res[j]``.
    """

    def __init__(self, f: ca.Function):
        self.f = f
        self.args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i in range(f.n_in()):
            if f.nnz_in(i) != f.numel_in(i):
                raise ValueError(f"input {i} of {f.name()} is sparse; the buffer API needs dense inputs")
        self._buf, self.trigger = f.buffer()
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for j, r in enumerate(self.res):
            self._buf.set_res(j, memoryview(r))

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        for a, v in zip(self.args, args):
            np.copyto(a, v)
        self.trigger()
        return self.res


def fast_function(f: ca.Function, backend: str = "c") -> tuple[BufferCall, str]:
    """``f`` for a hot loop: ``backend="c"`` generated C (falls back to interpreted), ``"buffer"`` the
    interpreted Function through the buffer API.  Returns the caller and a description of the backend."""
    if backend == "c":
        g, how = compile_c(f)
    elif backend == "buffer":
        g, how = f, "interpreted (buffer API)"
    else:
        raise ValueError(f"unknown backend {backend!r}; expected 'c' or 'buffer'")
    return BufferCall(g), how
