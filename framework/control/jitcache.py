"""A compiler wrapper that caches CasADi's just-in-time objects on disk, by the content of the generated C.

CasADi's ``shell`` jit compiler writes the generated C to a file and runs ``CC FLAGS -c SOURCE -o OBJECT``, then
links the object.  With ``jit_temp_suffix = False`` the generated source of the same Function is the same text
in every process, so its object can be reused: :func:`compiler_command` returns a wrapper that hashes the
source, the flags and the real compiler, and copies the object from ``cache_dir()/jit-objects`` instead of
compiling when it has been built before (writing it there atomically otherwise, safe under concurrent
processes).  Linking, which is fast, always runs.  Each hit or miss is appended to ``JITCACHE_LOG`` when that
environment variable names a file, so that a caller can say whether it compiled.

Run as ``python -m flatres.control.jitcache REAL_CC ARGS…`` (what the wrapper script does).
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def _cache() -> Path:
    from ..ccode import cache_dir

    return cache_dir() / "jit-objects"


def compiler_command(real_cc: str) -> str:
    """A path to an executable wrapper around ``real_cc`` that caches compiled objects (module docstring)."""
    d = _cache()
    d.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha256(f"{sys.executable}\n{real_cc}".encode()).hexdigest()[:12]
    script = d / f"cc-{key}.sh"
    if not script.is_file():
        body = (f"#!/bin/sh\nexec {shlex.quote(sys.executable)} -m flatres.control.jitcache "
                f"{shlex.quote(real_cc)} \"$@\"\n")
        fd, tmp = tempfile.mkstemp(dir=d, prefix=".cc-", suffix=".sh")
        with os.fdopen(fd, "w") as fh:
            fh.write(body)
        os.chmod(tmp, 0o755)
        os.replace(tmp, script)
    return str(script)


def _log(line: str) -> None:
    path = os.environ.get("JITCACHE_LOG")
    if path:
        with open(path, "a", encoding="utf-8") as fh:
            fh.write(line + "\n")


def main(argv: list[str]) -> int:
    """Compile (or copy from the cache) as ``argv[0]`` would with the arguments ``argv[1:]``."""
    real, args = argv[0], argv[1:]
    if "-c" not in args or "-o" not in args:
        return subprocess.call([real, *args])  # linking: always run
    out = Path(args[args.index("-o") + 1])
    sources = [a for a in args if a.endswith(".c")]
    if len(sources) != 1:
        return subprocess.call([real, *args])
    src = Path(sources[0])
    flags = [a for a in args if a not in (str(out), sources[0]) and a != "-o"]
    h = hashlib.sha256()
    h.update(src.read_bytes())
    h.update(("\0".join([real, *flags])).encode())
    key = h.hexdigest()[:24]
    cached = _cache() / f"{key}.o"
    if cached.is_file():
        shutil.copyfile(cached, out)
        _log(f"hit {key} {src.name}")
        return 0
    code = subprocess.call([real, *args])
    if code == 0 and out.is_file():
        fd, tmp = tempfile.mkstemp(dir=cached.parent, prefix=".obj-", suffix=".o")
        os.close(fd)
        shutil.copyfile(out, tmp)
        os.replace(tmp, cached)
        _log(f"miss {key} {src.name}")
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
