"""The fast path of the control loop: generated C with a cache, and calls through CasADi's buffer API.

A normal CasADi ``Function`` call from Python costs about 20 µs; the buffer API
(arguments and results bound once to numpy arrays) a few µs; generated C code,
compiled with the machine's C compiler at first use and cached on disk, about
1 µs of work (measured on a 2-core machine;
the docs' control page has the figures).  Without a compiler the interpreted Function is
used, and :attr:`CompiledFunction.backend` says so.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..ccode import BuildError, cache_dir, shared_library

__all__ = ["BufferCall", "cache_dir", "compile_c", "fast_function"]


def compile_c(f: ca.Function) -> tuple[ca.Function, str]:
    """``f`` as generated C code built into a shared object (cached by the Function's serialisation,
    :func:`flatres.ccode.shared_library`).

    Returns the loaded external Function and a description of the backend; falls back to
    ``f`` itself (``"interpreted: <reason>"``) when no compiler is found or the build fails.
    """
    try:
        so, _ = shared_library([f], 2)
    except BuildError as e:
        return f, f"interpreted: {e}"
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
