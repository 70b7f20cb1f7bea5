"""Compile CasADi functions to C once and cache the shared library on disk.

The cache key is the SHA-256 of the generated C source, so a library is
rebuilt exactly when the problem's structure changes, never inside a control
loop. The cache directory is ``$FLYCRANE_CACHE`` or
``~/.cache/flycrane/codegen``.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

#: Compiler flags: -O2 is within a few percent of -O3 here and compiles faster.
CFLAGS = ("-O2", "-fPIC", "-shared")


def cache_dir() -> Path:
    root = os.environ.get("FLYCRANE_CACHE")
    base = Path(root) if root else Path.home() / ".cache" / "flycrane"
    return base / "codegen"


def compiled(fn: ca.Function, compiler: str | None = None) -> ca.Function:
    """Return ``fn`` compiled to C and loaded with ``ca.external`` (cached)."""
    cc = compiler or os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        raise RuntimeError(f"code generation needs a C compiler; {cc!r} not found")
    name = fn.name()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"{name}.c"
        gen = ca.CodeGenerator(src.name, {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        code = src.read_bytes()
        digest = hashlib.sha256(code + " ".join(CFLAGS).encode()).hexdigest()[:16]
        out_dir = cache_dir()
        out_dir.mkdir(parents=True, exist_ok=True)
        lib = out_dir / f"{name}_{digest}.so"
        if not lib.exists():
            log.info("compiling %s (%d kB of C) to %s", name, len(code) // 1024, lib)
            part = lib.with_suffix(f".{os.getpid()}.tmp")
            subprocess.run([cc, *CFLAGS, str(src), "-o", str(part)], check=True)
            part.replace(lib)  # atomic: concurrent builders never see half a file
    return ca.external(name, str(lib))
