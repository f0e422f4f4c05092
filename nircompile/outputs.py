"""Output directory that holds exactly one run's files, or is left untouched.

The contract (README, "Command line"): the whole OUTDIR is built aside, in a hidden staging
directory next to it (``.NAME.nircompile-<random>`` in OUTDIR's parent, so the final rename stays
on one filesystem), and swapped in as a whole by :meth:`OutputDir.commit` only when the run
succeeded. Files of an earlier run never stay beside the new ones. On failure or interruption
:meth:`OutputDir.abort` removes the staging directory and any parent directories this run
created, so OUTDIR is exactly as before.

Because OUTDIR is replaced as a whole, an existing OUTDIR must be empty or an earlier
nircompile output (it holds a ``report.json`` written by nircompile); anything else is
refused before any work. A file that goes outside OUTDIR (``--html PATH``) is staged next to
its destination (``.NAME.partial-<random>``) and moved into place right after the swap.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .errors import UserError

#: a ``report.json`` larger than this is not opened to recognise an earlier output
_MAX_REPORT_BYTES = 256 << 20


def is_previous_output(path: Path) -> bool:
    """True if ``path`` is an empty directory or one written by nircompile (its
    ``report.json`` names the tool)."""
    try:
        entries = list(path.iterdir())
    except OSError:
        return False
    if not entries:
        return True
    rep = path / "report.json"
    try:
        if not rep.is_file() or rep.stat().st_size > _MAX_REPORT_BYTES:
            return False
        with open(rep) as fh:
            obj = json.load(fh)
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(obj, dict) and isinstance(obj.get("tool"), dict) and \
        obj["tool"].get("name") == "nircompile"


def check_outdir(path: str | Path) -> Path:
    """The real path of OUTDIR, after checking it can be replaced as a whole (exit 2 before any
    work otherwise)."""
    p = Path(path)
    real = Path(os.path.realpath(p))
    if real.exists() and not real.is_dir():
        raise UserError(f"output directory {p} is a file; choose another -o/--outdir")
    if real.is_dir() and not is_previous_output(real):
        raise UserError(f"output directory {p} already holds files that are not a nircompile "
                        "output; each run replaces OUTDIR as a whole, so choose a new or empty "
                        "directory (-o/--outdir)")
    if real.parent == real:
        raise UserError(f"output directory {p} is a filesystem root; choose a subdirectory")
    anc = unwritable_ancestor(real)
    if anc is not None:
        raise UserError(f"cannot write to output directory {p} ({anc} is not a writable "
                        "directory); choose another -o/--outdir")
    return real


def unwritable_ancestor(path: Path) -> Path | None:
    """The nearest existing ancestor of ``path`` when it is not a writable directory (so
    ``path`` cannot be created), else None."""
    anc = path.parent
    while not anc.exists():
        anc = anc.parent
    return None if anc.is_dir() and os.access(anc, os.W_OK | os.X_OK) else anc


class OutputDir:
    """Staged OUTDIR; see the module docstring for the contract."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.real = check_outdir(self.path)
        self.files: list[str] = []
        self._extra: dict[Path, Path] = {}     # destination outside OUTDIR -> staged file
        self._made: list[Path] = []            # parent directories this run created
        parent = self.real.parent
        missing = []
        while not parent.exists():
            missing.append(parent)
            parent = parent.parent
        self.staging = self.real.parent / f".{self.real.name}.nircompile-unset"
        try:
            for d in reversed(missing):
                d.mkdir()
                self._made.append(d)
            for _ in range(100):   # mkdtemp's loop, with the name known before it exists
                self.staging = self.real.parent / \
                    f".{self.real.name}.nircompile-{secrets.token_hex(4)}"
                try:
                    self.staging.mkdir(mode=0o700)
                    break
                except FileExistsError:
                    continue
        except OSError as exc:
            self._remove_made()
            raise UserError(f"cannot write to output directory {self.path} "
                            f"({exc.strerror or exc}); choose another -o/--outdir") from exc
        except BaseException:   # interrupted while creating: leave nothing
            self.abort()
            raise

    def file(self, name: str) -> Path:
        """Staging path for ``name`` (relative to OUTDIR); write there, commit moves it."""
        rel = Path(name)
        if rel.is_absolute() or ".." in rel.parts:
            raise ValueError(f"output name {name!r} must be relative to OUTDIR")
        p = self.staging / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if name not in self.files:
            self.files.append(name)
        return p

    def place(self, path: str | Path) -> Path:
        """Staging path for a file that :meth:`commit` puts at ``path``: inside OUTDIR it is
        staged with the rest, elsewhere next to ``path`` under a hidden name."""
        dest = Path(os.path.realpath(path))
        try:
            return self.file(str(dest.relative_to(self.real)))
        except ValueError:
            pass
        for d in reversed([p for p in dest.parents if not p.exists()]):
            d.mkdir()
            self._made.append(d)
        fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.partial-", dir=dest.parent)
        os.close(fd)
        self._extra[dest] = Path(tmp)
        return Path(tmp)

    def write_json(self, name: str, obj, indent: int | None = 1) -> Path:
        p = self.file(name)
        p.write_text(json_text(obj, indent))
        return p

    def write_npz(self, name: str, arrays: dict[str, np.ndarray]) -> Path:
        """``.npz`` readable by ``numpy.load``, byte-identical for identical arrays (fixed
        member timestamps and order, unlike ``numpy.savez``)."""
        p = self.file(name)
        write_npz(p, arrays)
        return p

    def commit(self) -> list[Path]:
        """Swap the staged directory in for OUTDIR (the earlier OUTDIR is removed), then move
        the files staged outside OUTDIR into place. Returns the paths written."""
        old = None
        # the staging directory was made private (0700); OUTDIR gets the usual mode
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(self.staging, 0o777 & ~mask)
        try:
            if self.real.exists():
                old = self.staging.with_name(self.staging.name + ".old")
                os.rename(self.real, old)
                try:
                    os.rename(self.staging, self.real)
                except BaseException:
                    os.rename(old, self.real)
                    raise
            else:
                os.rename(self.staging, self.real)
        except OSError as exc:
            raise UserError(f"cannot replace the output directory {self.path} "
                            f"({exc.strerror or exc}); choose another -o/--outdir") from exc
        finally:
            if old is not None and self.real.exists() and not self.staging.exists():
                shutil.rmtree(old, ignore_errors=True)
        done = [self.path / n for n in self.files if (self.real / n).exists()]
        for dest, tmp in self._extra.items():
            os.replace(tmp, dest)
            done.append(dest)
        self._extra.clear()
        self._made.clear()
        return done

    def abort(self) -> None:
        """Remove everything this run staged or created; OUTDIR stays as it was."""
        shutil.rmtree(self.staging, ignore_errors=True)
        for tmp in self._extra.values():
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
        self._extra.clear()
        self._remove_made()

    def _remove_made(self) -> None:
        for d in reversed(self._made):
            try:
                d.rmdir()
            except OSError:
                pass
        self._made.clear()


def json_text(obj, indent: int | None = 1) -> str:
    """The JSON text nircompile writes (sorted keys, numpy scalars and arrays as numbers)."""
    return json.dumps(obj, indent=indent, sort_keys=True, default=_json_default) + "\n"


def replace_file(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` all or nothing: a hidden sibling, then an atomic rename (for
    directories that are updated file by file, such as ``nircompile validate``'s resumable
    OUTDIR; a compile run's OUTDIR is swapped as a whole by :class:`OutputDir`)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.partial-", dir=path.parent)
    try:
        # mkstemp makes the file private (0600); the result gets the mode of a plain open()
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def current_umask() -> int:
    """The process's file mode creation mask (read from ``/proc`` where it is available;
    elsewhere set and restored at once)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Deterministic compressed ``.npz``: members in key order, timestamps fixed at 1980."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(arrays[key]), allow_pickle=False)
