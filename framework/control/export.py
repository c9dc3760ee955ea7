"""The flatness controller of Section 6 as standalone C: one ``.c`` file and one header for a robot.

:func:`export_controller` writes, for a :class:`~flatres.control.flat.FlatnessController`,

* ``PREFIX.c`` — CasADi's generated code (``casadi.CodeGenerator``) of the controller's update
  Function ``(meas, state, ref) -> (u, state_next, n_sat, nu, status)`` (the observer or forward
  map, the feedback ``ν = y_ref^(r) − Σ_i k_i (y^(i) − y_ref^(i))`` of eq. ``flat-controller-gain``,
  ``u = Ψ̂(z, ν)`` of Theorem 3 through the plant view, the clipping and the non-finite status) and
  of its initialisation Function (:func:`init_function`), followed by a small hand-written layer
  (``export_templates/controller.c.in``) that keeps the controller state in a struct and applies
  the non-finite policy of :meth:`FlatnessController.__call__`;
* ``PREFIX.h`` — the interface: ``PREFIX_t``, ``PREFIX_init(&c, ref_jet0)`` and
  ``PREFIX_update(&c, meas, ref_jet, u) -> status``;
* ``main.c`` — a harness that replays a sequence file (:func:`write_sequence`) and writes the
  inputs (:func:`read_output`), or times every update (``bench``);
* ``Makefile``, ``README.txt`` (the compile command, the interface and the file formats) and
  ``export.json`` (sizes, names and settings, read back by :meth:`ExportedController.load`).

No formula is written here: the C arithmetic is CasADi's code for the same Functions the Python
controller evaluates, so the two agree to rounding (the tests ask for 1e-12 on every input).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import struct
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import FlatresError, UsageError
from ..files import write_atomic

#: the hand-written C layer, the harness, the Makefile and the README, with ``@NAME@`` placeholders
TEMPLATES = Path(__file__).with_name("export_templates")
#: the compiler flags of the Makefile and :meth:`ExportedController.build`; ``-fno-math-errno`` only
#: stops libm from setting ``errno`` (every NaN and infinity is kept); never ``-ffast-math``
CFLAGS = ("-O2", "-fno-math-errno")
SEQUENCE_MAGIC = b"FLATRSEQ"
OUTPUT_MAGIC = b"FLATROUT"
FORMAT_VERSION = 1
_HEAD = struct.Struct("<8s4IQ")  # magic, version, two sizes, 0, count
EXPORT_FORMAT = 1


# --------------------------------------------------------------------------- the Functions
def _not_all_finite(v):
    """1 if an entry of ``v`` is NaN or infinite, else 0 (as the update's status, which the C layer reads)."""
    if v.numel() == 0:
        return 0
    return ca.if_else(ca.sum1(ca.fabs(v) < ca.inf) < v.numel(), 1, 0)


def init_function(controller) -> ca.Function:
    """``ref_jet0 ↦ (state0, u_hold, status)``: :meth:`FlatnessController.reset` as one CasADi Function.

    ``state0`` is ``ẑ = z_ref(0)`` (observer) or the dynamic-extension entries of
    ``Φ̂(jet_ref(0))`` (forward map), ``u_hold`` the feed-forward ``Ψ̂(jet_ref(0))`` of Theorem 3
    read through the plant view and clipped to the plant's limits (the input "hold" applies before
    the first update).  ``status`` is ``2`` if a reference entry is not finite plus ``4`` if the
    state or the unclipped input is not (the C layer then refuses to initialise).
    """
    own = getattr(controller, "export_init", None)  # a controller with more state (flatres.adapt) builds its own
    if own is not None:
        return own()
    s, fm = controller.system, controller.flat_map
    m, r, sym = s.m, s.r, s.symbolic
    ref = sym.sym("ref_jet0", (r + 1) * m)
    x0, u0 = fm.flat(ref)
    _, up0 = s.pf_to_plant()(x0, u0)
    lo, hi = s.plant_input_bounds
    if controller.design.kind == "lqg":  # [ẑ⁻; ν_prev; u_prev], as FlatnessController.reset
        Ab, Bb = controller.design.flow(-controller.design.ref_offset)
        z0 = ca.mtimes(ca.DM(Ab), ref[: r * m]) + ca.mtimes(ca.DM(Bb), ref[r * m:])
        st0 = ca.vertcat(z0, ref[r * m:], ca.fmin(ca.fmax(up0, ca.DM(lo)), ca.DM(hi)),
                         sym.zeros(m if controller.integral else 0))
    elif controller.source == "observer":
        st0 = ref[: r * m]
    else:
        ext = controller.ext_index
        st0 = ca.vertcat(*[x0[j] for j in ext]) if ext else sym(0, 1)
    u_hold = ca.fmin(ca.fmax(up0, ca.DM(lo)), ca.DM(hi))
    status = 2 * _not_all_finite(ref) + 4 * _not_all_finite(ca.vertcat(st0, up0))
    f = ca.Function(f"{s.name}_flat_{controller.source.replace('-', '_')}_init", [ref],
                    [st0, u_hold, status], ["ref_jet0"], ["state0", "u_hold", "status"])
    if sym is ca.MX:
        try:
            f = f.expand()
        except RuntimeError:
            pass  # external Functions cannot be expanded; keep the MX graph
    return f


def _renamed(f: ca.Function, name: str) -> ca.Function:
    """``f`` under another name (the exported C symbols carry the export's prefix); SX is inlined as it is."""
    ins = f.sx_in() if f.is_a("SXFunction") else f.mx_in()
    return ca.Function(name, ins, f.call(ins), f.name_in(), f.name_out())


def c_identifier(text: str) -> str:
    """``text`` as a C identifier: every other character becomes ``_``, and a leading digit gets ``_``."""
    out = re.sub(r"[^A-Za-z0-9_]", "_", text)
    return "_" + out if out[:1].isdigit() else out


def c_prefix(prefix: str | None, system_name: str) -> str:
    """The export's file and symbol prefix: ``prefix`` checked to be a C identifier, by default ``flatres_SYSTEM``."""
    if prefix is None:
        return c_identifier(f"flatres_{system_name}")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", prefix):
        raise UsageError(f"prefix {prefix!r} is not a C identifier (letters, digits and _, not starting with a digit)")
    return prefix


def _ascii(text: str) -> str:
    """Text safe inside a C comment and a plain-ASCII README."""
    return str(text).replace("*/", "* /").encode("ascii", "backslashreplace").decode("ascii")


def _render(name: str, values: dict[str, object]) -> str:
    text = (TEMPLATES / name).read_text()
    for k, v in values.items():
        text = text.replace(f"@{k}@", str(v))
    left = sorted(set(re.findall(r"@[A-Z_]+@", text)))
    if left:  # pragma: no cover - a template and this module out of step
        raise FlatresError(f"export template {name} has unfilled placeholders {left}")
    return text


def _generate(functions: list[ca.Function], prefix: str) -> tuple[str, str]:
    """CasADi's C code and header for ``functions``, internal symbols prefixed by ``PREFIX_cg``."""
    opts = {"with_header": True, "casadi_real": "double", "casadi_int": "long long int",
            "with_export": False, "prefix": f"{prefix}_cg"}
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{prefix}_generated.c", opts)
        try:
            for f in functions:
                cg.add(f)
            cg.generate(tmp + os.sep)
        except RuntimeError as e:  # e.g. a Callback around numeric code has no C form
            raise FlatresError(f"the controller has no C form: CasADi cannot generate code for it "
                               f"({str(e).strip().splitlines()[-1][:200]})") from None
        code = Path(tmp, f"{prefix}_generated.c").read_text()
        header = Path(tmp, f"{prefix}_generated.h").read_text()
    return code, header


def _work_sizes(header: str, names: list[str]) -> dict[str, int]:
    """The largest ``NAME_SZ_ARG/RES/IW/W`` of the generated Functions (CasADi's header declares them)."""
    out = {}
    for what in ("ARG", "RES", "IW", "W"):
        vals = []
        for n in names:
            found = re.search(rf"#define {re.escape(n)}_SZ_{what} (\d+)", header)
            if found is None:  # pragma: no cover - CasADi changed its header
                raise FlatresError(f"CasADi's generated header declares no {n}_SZ_{what}")
            vals.append(int(found.group(1)))
        out[what] = max(max(vals), 1)
    return out


# --------------------------------------------------------------------------- files
@dataclass
class HarnessOutput:
    """What ``harness run`` wrote (:func:`read_output`): init's record, then one per update.

    ``u`` ``(K, n_u)``, ``state`` ``(K, n_state)`` (after each update), ``status`` ``(K,)`` (int),
    ``clipped`` ``(K,)`` (bool); ``init_u`` is the held input, ``init_state`` the initial state,
    ``init_status`` init's status.
    """

    init_u: np.ndarray
    init_state: np.ndarray
    init_status: int
    u: np.ndarray
    state: np.ndarray
    status: np.ndarray
    clipped: np.ndarray


def write_sequence(path: str | Path, ref_jet0: np.ndarray, meas: np.ndarray, refs: np.ndarray) -> Path:
    """Write a harness sequence file (format in the export's README.txt): ``ref_jet0`` (the jet at ``t = 0``
    for init) and ``K`` records of a measurement (``meas`` ``(K, n_meas)``) and a reference jet
    (``refs`` ``(K, n_ref)``).  Non-finite entries are written as they are (the controller reports them)."""
    ref_jet0 = np.asarray(ref_jet0, float).ravel()
    meas, refs = np.atleast_2d(np.asarray(meas, float)), np.atleast_2d(np.asarray(refs, float))
    if meas.ndim != 2 or refs.ndim != 2 or meas.shape[0] != refs.shape[0]:
        raise ValueError(f"meas {meas.shape} and refs {refs.shape} must be (K, n_meas) and (K, n_ref) with one K")
    if refs.shape[1] != ref_jet0.size:
        raise ValueError(f"ref_jet0 has {ref_jet0.size} entries, the records' jets {refs.shape[1]}")
    head = _HEAD.pack(SEQUENCE_MAGIC, FORMAT_VERSION, meas.shape[1], refs.shape[1], 0, meas.shape[0])
    body = np.hstack([meas, refs]).astype("<f8").tobytes()
    return write_atomic(path, head + ref_jet0.astype("<f8").tobytes() + body)


def read_output(path: str | Path) -> HarnessOutput:
    """Read a file that ``harness run`` wrote (format in the export's README.txt)."""
    raw = Path(path).read_bytes()
    if len(raw) < _HEAD.size:
        raise UsageError(f"{path}: {len(raw)} bytes, shorter than the {_HEAD.size}-byte header of a harness output")
    magic, version, n_u, n_state, _, n = _HEAD.unpack_from(raw)
    if magic != OUTPUT_MAGIC or version != FORMAT_VERSION:
        raise UsageError(f"{path}: not a harness output of format {FORMAT_VERSION} (starts {magic!r}, version "
                         f"{version})")
    width = n_u + n_state + 2
    data = np.frombuffer(raw, "<f8", offset=_HEAD.size)
    if data.size != n * width:
        raise UsageError(f"{path}: {data.size} numbers after the header, expected {n} records of {width}")
    rec = data.reshape(n, width)
    status = rec[:, n_u + n_state].astype(int)
    return HarnessOutput(init_u=rec[0, :n_u].copy(), init_state=rec[0, n_u : n_u + n_state].copy(),
                         init_status=int(status[0]), u=rec[1:, :n_u].copy(), state=rec[1:, n_u : n_u + n_state].copy(),
                         status=status[1:], clipped=rec[1:, -1] != 0)


# --------------------------------------------------------------------------- the export
@dataclass
class ExportedController:
    """A folder written by :func:`export_controller` (or read back with :meth:`load`)."""

    out_dir: Path
    prefix: str
    system: str
    source: str
    on_nonfinite: str
    dt: float
    n_meas: int
    n_ref: int
    n_u: int
    n_state: int
    files: list[Path] = field(default_factory=list)

    @property
    def c_file(self) -> Path:
        """``PREFIX.c``: the generated code and the controller layer."""
        return self.out_dir / f"{self.prefix}.c"

    @property
    def header(self) -> Path:
        """``PREFIX.h``: the interface."""
        return self.out_dir / f"{self.prefix}.h"

    def compile_command(self, cc: str = "cc", exe: str = "harness", cflags: tuple[str, ...] = CFLAGS) -> list[str]:
        """The harness's build command, as the Makefile runs it (relative to :attr:`out_dir`)."""
        return [cc, *cflags, "-o", exe, "main.c", f"{self.prefix}.c", "-lm"]

    @classmethod
    def load(cls, out_dir: str | Path) -> "ExportedController":
        """Read ``out_dir/export.json`` back (the folder of an earlier export)."""
        out_dir = Path(out_dir)
        try:
            meta = json.loads((out_dir / "export.json").read_text())
        except (OSError, ValueError) as e:
            raise UsageError(f"{out_dir}: not a flatres export (export.json unreadable: {e})") from None
        if meta.get("format") != EXPORT_FORMAT:
            raise UsageError(f"{out_dir}/export.json: format {meta.get('format')!r}, expected {EXPORT_FORMAT}")
        keys = ("prefix", "system", "source", "on_nonfinite", "dt", "n_meas", "n_ref", "n_u", "n_state")
        return cls(out_dir, **{k: meta[k] for k in keys}, files=[out_dir / f for f in meta["files"]])

    def build(self, cc: str | None = None, cflags: tuple[str, ...] = CFLAGS) -> Path:
        """Compile the harness with the machine's C compiler (``$CC`` or ``cc``) and ``cflags`` (default the
        Makefile's :data:`CFLAGS`); returns its path.

        Raises :class:`~flatres.errors.FlatresError` with the compiler's message if there is no compiler
        or the build fails; the executable appears only when it is complete."""
        cc = cc or os.environ.get("CC") or "cc"
        if shutil.which(cc) is None:
            raise FlatresError(f"no C compiler {cc!r} found (set CC)")
        exe = self.out_dir / "harness"
        tmp = f".harness.{os.getpid()}.tmp"
        proc = subprocess.run(self.compile_command(cc, tmp, tuple(cflags)), cwd=self.out_dir, capture_output=True,
                              text=True)
        if proc.returncode != 0:
            (self.out_dir / tmp).unlink(missing_ok=True)
            raise FlatresError(f"building the harness in {self.out_dir} failed: {proc.stderr.strip()[:2000]}")
        os.replace(self.out_dir / tmp, exe)
        return exe

    def _harness(self) -> Path:
        exe = self.out_dir / "harness"
        return exe if exe.is_file() else self.build()

    def run(self, ref_jet0: np.ndarray, meas: np.ndarray, refs: np.ndarray, policy: str | None = None) -> HarnessOutput:
        """Replay ``K`` updates through the compiled harness (built on first use); ``policy`` ``"raise"`` or
        ``"hold"`` replaces the exported default."""
        exe = self._harness()
        with tempfile.TemporaryDirectory() as tmp:
            seq, out = Path(tmp) / "sequence.bin", Path(tmp) / "output.bin"
            write_sequence(seq, ref_jet0, meas, refs)
            cmd = [str(exe), "run", str(seq), str(out)] + ([policy] if policy else [])
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise FlatresError(f"harness run failed (exit {proc.returncode}): {proc.stderr.strip()}")
            return read_output(out)

    def bench(self, ref_jet0: np.ndarray, meas: np.ndarray, refs: np.ndarray, repetitions: int,
              policy: str | None = None) -> dict:
        """Time every update of ``repetitions`` passes over the sequence in C (``harness bench``); returns the
        harness's JSON (``median_ns``, ``p05_ns``, ``p95_ns``, ``min_ns``, ``median_pass_mean_ns``, …)."""
        exe = self._harness()
        with tempfile.TemporaryDirectory() as tmp:
            seq = Path(tmp) / "sequence.bin"
            write_sequence(seq, ref_jet0, meas, refs)
            cmd = [str(exe), "bench", str(seq), str(int(repetitions))] + ([policy] if policy else [])
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise FlatresError(f"harness bench failed (exit {proc.returncode}): {proc.stderr.strip()}")
            return json.loads(proc.stdout)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def checkpoint_provenance(path: str | Path, meta: dict) -> dict[str, str]:
    """What an export records of the checkpoint it came from: path, SHA-256, system, training configuration."""
    cfg = meta.get("config") or {}
    return {"checkpoint": str(path), "checkpoint sha256": _sha256(Path(path)),
            "checkpoint system": str(meta.get("system")), "checkpoint configuration": str(cfg.get("name"))}


#: files in an export folder that the export makes without listing them: the harness ``make`` builds, and the
#: temporary file :meth:`ExportedController.build` writes it through
_BUILT = re.compile(r"harness|\.harness\.\d+\.tmp")


def _earlier_export(out_dir: Path) -> dict[str, str | None] | None:
    """The files an earlier export into ``out_dir`` wrote, from its manifest ``export.json``: ``{name: SHA-256 or
    None}`` (``None`` for a manifest without hashes), or ``None`` when there is no manifest of an export."""
    try:
        meta = json.loads((out_dir / "export.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if not isinstance(meta, dict) or meta.get("format") != EXPORT_FORMAT or not isinstance(meta.get("files"), list):
        return None
    hashes = meta.get("sha256") if isinstance(meta.get("sha256"), dict) else {}
    return {str(f): hashes.get(f) for f in meta["files"] if isinstance(f, str) and "/" not in f and f != ".."}


def foreign_files(out_dir: str | Path) -> list[str]:
    """What in ``out_dir`` flatres did not write: every entry except the files the manifest ``export.json`` of an
    earlier export lists with the content it recorded, the manifest itself and the harness built from them.  A
    listed file changed since is foreign too (``main.c (changed since the export)``)."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return []
    earlier = _earlier_export(out_dir)
    out = []
    for p in sorted(out_dir.iterdir()):
        name = p.name
        if earlier is not None:
            if name == "export.json" or (_BUILT.fullmatch(name) and p.is_file()):
                continue
            if name in earlier and p.is_file() and not p.is_symlink():
                if earlier[name] is None or _sha256(p) == earlier[name]:
                    continue
                out.append(f"{name} (changed since the export)")
                continue
        out.append(name + ("/" if p.is_dir() else ""))
    return out


def check_export_folder(out_dir: str | Path, force: bool = False) -> None:
    """Refuse (:class:`~flatres.errors.UsageError`) to export into a folder that holds files flatres did not write
    (:func:`foreign_files`): an export writes ``PREFIX.c``, ``PREFIX.h``, ``main.c``, ``Makefile``, ``README.txt``
    and ``export.json`` over files of those names and removes ``harness``.  ``force`` writes anyway."""
    if force:
        return
    foreign = foreign_files(out_dir)
    if foreign:
        shown = ", ".join(foreign[:6]) + (f" and {len(foreign) - 6} more" if len(foreign) > 6 else "")
        raise UsageError(f"--out {out_dir} holds files that flatres did not write ({shown}); an export would overwrite "
                         "or delete files there: choose a new or empty folder, or give --force to write beside them")


def export_controller(controller, out_dir: str | Path, prefix: str | None = None,
                      provenance: dict[str, str] | None = None, force: bool = False) -> ExportedController:
    """Write ``controller`` (a :class:`~flatres.control.flat.FlatnessController`, Section 6) as standalone C.

    ``prefix`` names the files and every C symbol (default ``flatres_SYSTEM``); ``provenance`` (text
    pairs, e.g. :func:`checkpoint_provenance` and the configuration) goes into the header's comment,
    the README and ``export.json``.  The controller's policy ``on_nonfinite`` is the C default.  Every
    file is written atomically, ``export.json`` last: the manifest, listing every file the export wrote with
    its SHA-256.  A folder holding files flatres did not write is refused before anything is generated
    (:func:`check_export_folder`), unless ``force``; the files of an earlier export that this one does not
    write again (another prefix's ``.c`` and ``.h``) and a harness built from its sources are removed.
    Raises :class:`~flatres.errors.UsageError` for a prefix that is not a C identifier or such a folder, and
    :class:`~flatres.errors.FlatresError` if CasADi cannot generate C for the controller (a model behind a
    numeric callback).
    """
    from .. import __version__

    s = controller.system
    prefix = c_prefix(prefix, s.name)
    out_dir = Path(out_dir)
    check_export_folder(out_dir, force)
    earlier = _earlier_export(out_dir) or {}
    pu = prefix.upper()
    step = _renamed(controller.step_function, f"{prefix}_casadi_update")
    init = _renamed(init_function(controller), f"{prefix}_casadi_init")
    code, cg_header = _generate([step, init], prefix)
    sz = _work_sizes(cg_header, [step.name(), init.name()])

    r, m = s.r, s.m
    n_meas, n_state, n_ref, n_u = (step.nnz_in(0), step.nnz_in(1), step.nnz_in(2), step.nnz_out(0))
    jet = controller.flat_map.jet_names()
    if controller.design.kind == "lqg":
        source_text = ("the sampled-data LQG design: a steady-state Kalman filter on the chain, the feed-forward "
                       f"and the flat map at the middle of the hold interval; ref_jet is the reference jet at "
                       f"t_k + {controller.design.ref_offset!r} s")
        state_names = controller.state_names
        state_text = getattr(controller, "state_summary", None) or (
            "the predicted flat state and the held inputs: " + ", ".join(state_names))
        init_text = "z_hat from the reference jet at the first interval's middle, the held inputs from Psi_hat"
    elif controller.source == "observer":
        source_text = "a Luenberger observer on the chain (it measures what the plant state determines)"
        state_names = jet[: r * m]
        state_text = "the observer's estimate z_hat = (y, ..., y^(r-1)): " + ", ".join(state_names)
        init_text = "z_hat = z_ref(0)"
    else:
        source_text = "the forward map of the measured state (with the controller's own extension states)"
        state_names = [s.state_names[j] for j in controller.ext_index]
        state_text = ("the dynamic-extension states the plant does not measure: " + ", ".join(state_names)
                      if state_names else "none (the measured state is the whole state)")
        init_text = ("the extension states of Phi_hat(jet_ref(0))" if state_names
                     else "there is no controller state to set")
    provenance = {"system": s.name, **(provenance or {})}
    compile_line = " ".join(["cc", *CFLAGS, "-o", "harness", "main.c", f"{prefix}.c", "-lm"])
    values = {
        "P": prefix, "PU": pu, "SYSTEM": s.name, "VERSION": __version__, "CASADI": ca.__version__,
        "PROVENANCE": "".join(f" *   {_ascii(k)}: {_ascii(v)}\n" for k, v in provenance.items()),
        "PROVENANCE_TEXT": "".join(f"  {_ascii(k)}: {_ascii(v)}\n" for k, v in provenance.items()),
        "SOURCE_TEXT": source_text, "STATE_TEXT": _ascii(state_text), "INIT_TEXT": init_text,
        "DT": repr(float(controller.design.dt)), "R": r,
        "N_MEAS": n_meas, "N_REF": n_ref, "N_U": n_u, "N_STATE": n_state, "N_STATE_ALLOC": max(n_state, 1),
        "N_NU": max(step.nnz_out(3), 1),
        "MEAS_NAMES": _ascii(", ".join(s.plant_state_names)), "REF_NAMES": _ascii(", ".join(jet)),
        "U_NAMES": _ascii(", ".join(s.plant_input_names)),
        "POLICY": controller.on_nonfinite.upper(), "POLICY_NAME": controller.on_nonfinite,
        "SZ_ARG": sz["ARG"], "SZ_RES": sz["RES"], "SZ_IW": sz["IW"], "SZ_W": sz["W"],
        "STEP_FN": step.name(), "INIT_FN": init.name(), "CFLAGS": " ".join(CFLAGS), "COMPILE": compile_line,
    }
    banner = (f"/* {prefix}.c: the whole update of the flatness controller of {s.name} (flatres {__version__}); "
              f"interface in {prefix}.h.\n * First CasADi {ca.__version__}'s generated code and its declarations, "
              "then the controller layer. */\n")
    texts = {
        f"{prefix}.h": _render("controller.h.in", values),
        f"{prefix}.c": banner + code + "\n" + cg_header + "\n" + _render("controller.c.in", values),
        "main.c": _render("main.c.in", values),
        "Makefile": _render("Makefile.in", values),
        "README.txt": _render("README.txt.in", values),
    }
    exported = ExportedController(out_dir, prefix, s.name, controller.source, controller.on_nonfinite,
                                  float(controller.design.dt), n_meas, n_ref, n_u, n_state)
    meta = {"format": EXPORT_FORMAT, **{k: getattr(exported, k) for k in
                                        ("prefix", "system", "source", "on_nonfinite", "dt", "n_meas", "n_ref",
                                         "n_u", "n_state")},
            "names": {"meas": s.plant_state_names, "ref": jet, "u": s.plant_input_names, "state": state_names},
            "compile": compile_line, "files": sorted(texts),
            "sha256": {name: hashlib.sha256(text.encode("utf-8")).hexdigest() for name, text in sorted(texts.items())},
            "provenance": provenance, "flatres_version": __version__, "casadi_version": ca.__version__}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "harness").unlink(missing_ok=True)  # built from an earlier export's sources
    for name, text in texts.items():
        exported.files.append(write_atomic(out_dir / name, text))
    exported.files.append(write_atomic(out_dir / "export.json", json.dumps(meta, indent=2) + "\n"))
    for name, digest in earlier.items():  # the earlier export's files that this one did not write again
        old = out_dir / name
        if name not in texts and old.is_file() and not old.is_symlink() and (digest is None or _sha256(old) == digest):
            old.unlink()
    return exported
