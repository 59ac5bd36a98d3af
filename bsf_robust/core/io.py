"""File input and atomic output.

Every reader goes through :func:`read_text`, so an unreadable file (missing, a folder, not
UTF-8, no permission) is one :class:`InputError` naming the file, never a traceback. Every
writer goes through :func:`atomic_path` or :func:`atomic_outputs`: a failed run never leaves a
half-written or overwritten artefact.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path

from .errors import InputError

#: The package whose sources :func:`source_hash` covers: bsf_robust, every layer.
PACKAGE = Path(__file__).resolve().parents[1]


def source_hash(package: Path = PACKAGE) -> str:
    """SHA-256 over the package's Python sources (relative path and bytes of each file)."""
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        digest.update(str(path.relative_to(package)).encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


@cache
def current_source() -> str:
    """The source hash of the running code (computed once per process)."""
    return source_hash()


#: What reading a user's file can raise; all of it is bad input (exit code 2).
READ_ERRORS = (OSError, UnicodeDecodeError)


def read_text(path: str | Path) -> str:
    """The text of a UTF-8 file, or an :class:`InputError` that names the file and why."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("file not found", str(path)) from None
    except IsADirectoryError:
        raise InputError("is a folder, not a file", str(path)) from None
    except UnicodeDecodeError as err:
        raise InputError(f"not UTF-8 text (byte {err.start}: {err.reason})", str(path)) from None
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror or err.__class__.__name__}",
                         str(path)) from None


def read_toml(path: str | Path) -> dict:
    """Parse a TOML file; an unreadable file or bad syntax is an :class:`InputError`."""
    try:
        return tomllib.loads(read_text(path))
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"not valid TOML: {err}", str(path)) from None


def toml_number(value, what: str, file: str | None) -> float:
    """A TOML value that must be a number (TOML booleans are not), as a float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{what} must be a number, got {value!r}", file)
    return float(value)


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it into place only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_outputs(folder: str | Path) -> Iterator[Path]:
    """Stage a command's output files; move them into ``folder`` only if the block succeeds.

    Files are written into a staging folder beside ``folder``; on success each is moved in
    with an atomic rename, so a failed run leaves what was there before untouched.
    """
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        yield staging
        folder.mkdir(exist_ok=True)
        for item in sorted(staging.rglob("*")):
            if item.is_file():
                target = folder / item.relative_to(staging)
                target.parent.mkdir(parents=True, exist_ok=True)
                os.chmod(item, 0o666 & ~_umask())
                os.replace(item, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
