"""C code generation for the model's CasADi functions, compiled once and cached on disk.

Compiled by the system C compiler, the roll-out runs several times faster than
in CasADi's virtual machine (`benchmarks/bench_model.py` measures it) and gives
bit-identical results. The shared library is named by the
hash of its C source, so a changed model compiles afresh and an unchanged one
is loaded from the cache (a few seconds the first time, nothing after).

    SHIELDOPT_COMPILE=0        evaluate in CasADi's virtual machine instead
    SHIELDOPT_CACHE=DIR        where the libraries go (default ~/.cache/shieldopt)
    CC=...                     the compiler (default cc)

Without a working compiler the functions stay in the virtual machine, with a
warning: predictions are the same, only slower.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

# -fno-semantic-interposition: CasADi's helpers (casadi_fmax, casadi_sq, casadi_fabs, ...) are
# exported functions, and in a shared library without this flag every one of their thousands of
# calls per step goes through the PLT, never inlined. With it they inline: the same arithmetic,
# bit-identical results, the bounded-driver roll-out 2-3x faster (docs/shield.md).
CFLAGS = ("-O2", "-fPIC", "-shared", "-fno-semantic-interposition")


def enabled() -> bool:
    return os.environ.get("SHIELDOPT_COMPILE", "1") != "0"


def cache_dir() -> Path:
    return Path(os.environ.get("SHIELDOPT_CACHE", Path.home() / ".cache" / "shieldopt"))


def compile_functions(fns: list[ca.Function]) -> list[ca.Function]:
    """The same functions, compiled into one cached shared library; the originals if that fails."""
    if not enabled():
        return fns
    try:
        return _load(fns)
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        warnings.warn(f"shieldopt: C compilation of the model failed ({exc}); using CasADi's virtual machine",
                      RuntimeWarning, stacklevel=2)
        return fns


def _load(fns: list[ca.Function]) -> list[ca.Function]:
    compiler = shlex.split(os.environ.get("CC", "cc"))
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("model.c", {"with_header": False})
        for fn in fns:
            gen.add(fn)
        source = Path(gen.generate(tmp + os.sep))
        code = source.read_bytes()
        key = hashlib.sha256(code + " ".join(compiler + list(CFLAGS)).encode()).hexdigest()[:20]
        library = cache_dir() / f"model-{key}.so"
        if not library.exists():
            library.parent.mkdir(parents=True, exist_ok=True)
            # Compile beside the target and rename: concurrent processes never load a half-written file.
            partial = library.with_name(f"{library.name}.{os.getpid()}.tmp")
            try:
                subprocess.run(compiler + list(CFLAGS) + [str(source), "-o", str(partial)], check=True,
                               capture_output=True, timeout=300)
                os.replace(partial, library)
            finally:
                partial.unlink(missing_ok=True)
    return [ca.external(fn.name(), str(library)) for fn in fns]
