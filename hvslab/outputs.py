"""Output paths, checked before any work: the CLI's one rule for where results go.

Missing folders are made (all of them, as ``mkdir -p`` does) when the output is written. Before
any trial runs, every output is probed by really making its missing folders and writing a
temporary file there, then removing both; a path that fails is refused with one line (exit 2)
instead of losing the work at the end. A real write, not ``os.access``: that one answers for
the real uid, and says yes to root even on a read-only file system or under /proc.
"""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path

from hvslab.arguments import UsageError

RULE = "Missing folders of an output are made; every output is checked by writing there before any trial runs."
"""The rule as ``--help`` states it."""


def _cannot_write(option: str, path: Path, exc: Exception) -> UsageError:
    return UsageError(f"{option} {str(path)[:200]}: cannot write there ({getattr(exc, 'strerror', None) or exc})")


def _missing_folders(folder: Path, option: str) -> list[Path]:
    """``folder`` and its ancestors that do not exist yet, outermost first."""
    missing = []
    for f in (folder, *folder.parents):
        if f.is_dir():
            break
        if f.exists() or f.is_symlink():
            raise UsageError(f"{option} {folder}: {f} is not a folder")
        missing.append(f)
    return missing[::-1]


@contextlib.contextmanager
def _made(folder: Path, option: str):
    """Make ``folder`` (and missing parents) for a probe, removing what was made afterwards."""
    made = []
    try:
        for f in _missing_folders(folder, option):
            f.mkdir()
            made.append(f)
        yield
    except OSError as exc:
        raise _cannot_write(option, folder, exc) from None
    finally:
        for f in reversed(made):
            with contextlib.suppress(OSError):
                f.rmdir()


def _probe_write(folder: Path) -> None:
    with tempfile.NamedTemporaryFile(dir=folder, prefix=".hvslab-probe-"):
        pass


def check_file(path: Path, option: str) -> Path:
    """Refuse an output file that could not be written (one line, exit 2); return ``path``."""
    path = Path(path)
    try:
        if path.is_dir():
            raise UsageError(f"{option} {path}: is a folder; give a file name")
        if path.exists() and not path.is_file():
            raise UsageError(f"{option} {path}: exists and is not a regular file")
        with _made(path.parent, option):
            _probe_write(path.parent)
            if path.exists():
                with open(path, "ab"):  # writable, and its contents untouched
                    pass
    except (OSError, ValueError) as exc:  # a name too long, a NUL byte, ...
        raise _cannot_write(option, path, exc) from None
    return path


def check_folder(path: Path, option: str) -> Path:
    """Refuse an output folder that could not be written in (one line, exit 2); return ``path``."""
    path = Path(path)
    try:
        if path.exists() and not path.is_dir():
            raise UsageError(f"{option} {path}: exists and is not a folder")
        with _made(path, option):
            _probe_write(path)
    except (OSError, ValueError) as exc:
        raise _cannot_write(option, path, exc) from None
    return path


def make_parent(path: Path) -> Path:
    """Make the missing folders above ``path`` (the rule, at write time); return ``path``."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return path


def check_files(option: str, *paths: Path) -> None:
    """:func:`check_file` on each of several outputs given by one option (a result and its companions)."""
    for p in paths:
        check_file(p, option)
