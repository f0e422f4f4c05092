"""Output directory that never holds half-written files.

Every file is written into a hidden staging folder inside OUTDIR and moved into place with
``os.replace`` only when the whole run succeeded (:meth:`OutputDir.commit`); on failure the
staging folder is removed (:meth:`OutputDir.abort`), leaving OUTDIR as it was.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .errors import UserError


class OutputDir:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._created = not self.path.exists()
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self.staging = Path(tempfile.mkdtemp(prefix=".nircompile-", dir=self.path))
        except OSError as exc:
            raise UserError(f"cannot write to output directory {self.path} "
                            f"({exc.strerror or exc}); choose another -o/--outdir") from exc
        self.files: list[str] = []

    def file(self, name: str) -> Path:
        """Staging path for ``name`` (relative to OUTDIR); write there, commit moves it."""
        p = self.staging / name
        p.parent.mkdir(parents=True, exist_ok=True)
        if name not in self.files:
            self.files.append(name)
        return p

    def write_json(self, name: str, obj, indent: int | None = 1) -> Path:
        p = self.file(name)
        p.write_text(json.dumps(obj, indent=indent, sort_keys=True, default=_json_default) + "\n")
        return p

    def write_npz(self, name: str, arrays: dict[str, np.ndarray]) -> Path:
        """``.npz`` readable by ``numpy.load``, byte-identical for identical arrays (fixed
        member timestamps and order, unlike ``numpy.savez``)."""
        p = self.file(name)
        write_npz(p, arrays)
        return p

    def commit(self) -> list[Path]:
        done = []
        for name in self.files:
            src, dst = self.staging / name, self.path / name
            if not src.exists():
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
            done.append(dst)
        shutil.rmtree(self.staging, ignore_errors=True)
        return done

    def abort(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)
        if self._created:
            try:
                self.path.rmdir()
            except OSError:
                pass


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
