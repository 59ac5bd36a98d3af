"""C code generation of CasADi functions, compiled once and cached on disk by content hash.

Hot functions (the batched day step, the calibration likelihood gradient) run several times
faster as C than in CasADi's virtual machine. The generated source is hashed, so a function is
compiled once per machine and reloaded in later runs and in sampler worker processes, which
receive only the path of the shared object.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import casadi as ca


def cache_dir() -> Path:
    """``$BSF_ROBUST_CACHE``, else ``$XDG_CACHE_HOME/bsf-robust``, else ``~/.cache/bsf-robust``."""
    root = os.environ.get("BSF_ROBUST_CACHE")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "bsf-robust"


def compiler() -> str | None:
    return shutil.which("gcc") or shutil.which("cc")


def compiled_path(fn: ca.Function, flags: tuple[str, ...] = ("-O2",),
                  with_jacobian: bool = False) -> Path | None:
    """Path of ``fn`` compiled to a shared object (cached by source hash), None without a
    working compiler (with a warning). ``with_jacobian`` adds ``jac_<name>``, which
    ``casadi.external`` then uses for every first derivative of the loaded function."""
    cc = compiler()
    if cc is None:
        warnings.warn("no C compiler found: using CasADi's virtual machine", stacklevel=2)
        return None
    gen = ca.CodeGenerator(f"{fn.name()}.c")
    gen.add(fn)
    if with_jacobian:
        gen.add(fn.jacobian())
    source = gen.dump()
    key = hashlib.sha256((source + " ".join(flags)).encode()).hexdigest()[:20]
    target = cache_dir() / f"{fn.name()}_{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    # One process compiles, the others wait for it: worker processes meeting the same new
    # function at once (a study's units, the test suite's workers) each spent the 20 s of
    # gcc an OCP's scenario function takes, on a machine with no core to spare.
    with open(target.with_suffix(".lock"), "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fcntl.flock(lock, fcntl.LOCK_EX)  # another process is compiling it
            if target.exists():
                return target
            # Its compile failed: so would ours (the same source and flags), one after
            # another.
            warnings.warn(f"compiling {fn.name()} failed in another process, using "
                          "CasADi's virtual machine", stacklevel=2)
            return None
        except OSError:
            pass  # a filesystem without locks: compile unlocked, as before
        if target.exists():
            return target
        with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
            src = Path(tmp) / f"{fn.name()}.c"
            src.write_text(source)
            out = Path(tmp) / "lib.so"
            result = subprocess.run([cc, *flags, "-shared", "-fPIC", str(src), "-o", str(out),
                                     "-lm"], capture_output=True, text=True, check=False)
            if result.returncode != 0:
                warnings.warn(f"compiling {fn.name()} failed, using CasADi's virtual machine: "
                              f"{result.stderr.strip()[:200]}", stacklevel=2)
                return None
            os.replace(out, target)  # atomic: parallel processes never see a partial file
    return target


def compiled(fn: ca.Function, flags: tuple[str, ...] = ("-O2",),
             with_jacobian: bool = False) -> ca.Function:
    """``fn`` as compiled C (loaded with ``casadi.external``); ``fn`` itself if no compiler."""
    path = compiled_path(fn, flags, with_jacobian)
    return fn if path is None else ca.external(fn.name(), str(path))


@dataclass(frozen=True)
class PortableFunction:
    """A CasADi function that pickles cheaply: a compiled shared object, else serialised.

    Sampler worker processes receive this and :meth:`load` it, without rebuilding or
    recompiling anything.
    """

    name: str
    path: str | None
    serialized: str | None

    @classmethod
    def of(cls, fn: ca.Function, flags: tuple[str, ...] = ("-O1",)) -> PortableFunction:
        path = compiled_path(fn, flags)
        if path is None:
            return cls(fn.name(), None, fn.serialize())
        return cls(fn.name(), str(path), None)

    def load(self) -> ca.Function:
        if self.path is not None:
            return ca.external(self.name, self.path)
        return ca.Function.deserialize(self.serialized)
