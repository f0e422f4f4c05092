"""The journal of one ``nircompile validate`` run, its output directory and its lock.

``OUTDIR/frames.jsonl`` is a checked record of one run. Its first line (the header, written
all at once by a rename) names what the results depend on: the model file (SHA-256 of its
bytes), the data (path, frame names and the SHA-256 of every frame's stored bytes, dtype and
shape), the calibration file, the profile (SHA-256 of its content, not only its name), the
options that change a result and the timesteps. Every later line is one finished frame: its
index, name, frame hash and the header's digest (``journal``), appended with one
``write`` and an ``fsync``.

A resume checks the header against the run's own and refuses a difference, naming it
(``--restart`` starts over). A last line without its newline or that does not parse was cut
by a crash: it is dropped (the file truncated to the line before) and that frame is
simulated again; a damaged line before it, or a record whose index, name, frame hash or
digest does not belong to this header, is refused, so no record is lost or reported twice.

OUTDIR must be new, empty or an earlier validate output (only the names in
:data:`OWN_NAMES`, hidden temporary files of ours, and a readable journal header whenever
results are present); no entry may be a symbolic link. :class:`Lock` allows one run per
OUTDIR: ``OUTDIR/validate.lock`` holds the owner's pid under an exclusive ``flock``, which
the kernel releases when the owner dies however it dies, so a stale lock is taken over.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
from pathlib import Path

from .errors import UserError

JOURNAL = "frames.jsonl"
LOCK = "validate.lock"
OUTPUTS = "outputs"
RESULTS = ("validation.json", "validation.csv")
OWN_NAMES = (JOURNAL, LOCK, OUTPUTS, *RESULTS)
FORMAT = "nircompile-validate-journal"
VERSION = 1
#: a journal header larger than this is not a journal of ours
MAX_HEADER_BYTES = 64 << 20


def _ours_hidden(name: str) -> bool:
    """A temporary file of an interrupted write of ours (``.NAME.partial-*``)."""
    return any(name.startswith(f".{n}.partial-") for n in OWN_NAMES)


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def escaped(text) -> str:
    """``text`` for a one-line message: control characters (newlines, ANSI escapes) shown as
    Python escapes, at most 120 characters."""
    s = str(text)
    if any(ord(c) < 32 or 127 <= ord(c) < 160 for c in s):
        s = repr(s)[1:-1]
    return s if len(s) <= 120 else s[:117] + "..."


# ------------------------------------------------------------------------------ OUTDIR
def check_outdir(path: str | Path, restart: bool = False) -> Path:
    """OUTDIR as given, after checking (before any work) that it is new, empty or an earlier
    validate output whose entries are ours and none a symbolic link (with ``restart`` its
    journal header is not read: it is replaced)."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise UserError(f"output directory {escaped(p)} cannot be used "
                        f"({exc.strerror or exc}); choose another -o/--outdir") from None
    if st is None:
        if os.path.islink(p):
            raise UserError(f"output directory {escaped(p)} is a dangling symbolic link; "
                            "choose another -o/--outdir")
        anc = p.absolute().parent
        while not anc.exists():
            anc = anc.parent
        if not (anc.is_dir() and os.access(anc, os.W_OK | os.X_OK)):
            raise UserError(f"cannot write to output directory {escaped(p)} ({escaped(anc)} "
                            "is not a writable directory); choose another -o/--outdir")
        return p
    if not stat.S_ISDIR(st.st_mode):
        raise UserError(f"output directory {escaped(p)} is not a directory; choose another "
                        "-o/--outdir")
    if not os.access(p, os.W_OK | os.X_OK):
        raise UserError(f"cannot write to output directory {escaped(p)}; choose another "
                        "-o/--outdir")
    entries = sorted(os.listdir(p))
    foreign = [n for n in entries if n not in OWN_NAMES and not _ours_hidden(n)]
    if foreign:
        raise UserError(f"output directory {escaped(p)} holds files that are not a validate "
                        f"output ({escaped(foreign[0])}{' ...' if len(foreign) > 1 else ''}); "
                        "choose a new or empty directory (-o/--outdir)")
    for n in entries:
        mode = os.lstat(p / n).st_mode
        want = stat.S_ISDIR if n == OUTPUTS else stat.S_ISREG
        if stat.S_ISLNK(mode) or not want(mode):
            what = ("a symbolic link" if stat.S_ISLNK(mode) else
                    "not a directory" if n == OUTPUTS else "not a regular file")
            raise UserError(f"{escaped(p / n)} is {what}; validate writes only its own files "
                            "in OUTDIR. Remove it or choose another -o/--outdir")
    if OUTPUTS in entries:
        for n in os.listdir(p / OUTPUTS):
            if not stat.S_ISREG(os.lstat(p / OUTPUTS / n).st_mode):
                raise UserError(f"{escaped(p / OUTPUTS / n)} is not a regular file; remove "
                                "it or choose another -o/--outdir")
    results = [n for n in entries if n in (OUTPUTS, *RESULTS)]
    if results and JOURNAL not in entries:
        raise UserError(f"output directory {escaped(p)} holds {results[0]} but no {JOURNAL}; "
                        "it is not a validate output, choose a new or empty directory")
    if JOURNAL in entries and not restart:
        read_header(p / JOURNAL)
    return p


def _open_nofollow(path: Path, flags: int, mode: int = 0o666) -> int:
    try:
        return os.open(path, flags | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), mode)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise UserError(f"{escaped(path)} is a symbolic link; validate writes only its own "
                            "files in OUTDIR. Remove it or choose another -o/--outdir") from None
        raise


# ------------------------------------------------------------------------------ lock
class Lock:
    """``OUTDIR/validate.lock``: an exclusive ``flock`` held while the run lasts, the file
    holding the owner's pid (for the refusal message). Released on :meth:`release` or by
    the kernel when the process dies."""

    def __init__(self, outdir: Path):
        import fcntl
        self.path = outdir / LOCK
        for _ in range(20):
            fd = _open_nofollow(self.path, os.O_RDWR | os.O_CREAT)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                try:
                    owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                finally:
                    os.close(fd)
                raise UserError(f"output directory {escaped(outdir)} is in use by another "
                                f"validate run (pid {escaped(owner)}); wait for it to finish "
                                "or choose another -o/--outdir") from None
            # the file may have been unlinked by its previous owner between open and flock
            try:
                same = os.fstat(fd).st_ino == os.lstat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        else:
            raise UserError(f"output directory {escaped(outdir)} is in use (its lock keeps "
                            "changing); choose another -o/--outdir")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            self.path.unlink()
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None


# ------------------------------------------------------------------------------ journal
def header_digest(header: dict) -> str:
    return hashlib.sha256(json.dumps(header, sort_keys=True).encode()).hexdigest()[:16]


def read_header(path: Path) -> dict:
    """The journal's header (exit 2 naming the problem when it is not one of ours)."""
    fd = _open_nofollow(path, os.O_RDONLY)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise UserError(f"{escaped(path)} is not a regular file; remove it or choose "
                            "another -o/--outdir")
        with os.fdopen(os.dup(fd), "rb") as fh:
            line = fh.readline(MAX_HEADER_BYTES + 1)
    finally:
        os.close(fd)
    bad = UserError(f"{escaped(path)} does not start with a validate journal header (the "
                    "file is damaged or not ours); pass --restart to start over, or choose "
                    "another -o/--outdir")
    if not line.endswith(b"\n"):
        raise bad
    try:
        head = json.loads(line)
    except (ValueError, RecursionError):
        raise bad from None
    if not isinstance(head, dict) or head.get("format") != FORMAT or \
            head.get("version") != VERSION:
        raise bad
    return head


def difference(old: dict, new: dict) -> str | None:
    """The first difference between two headers that matters to the results, in words."""
    def get(h, *keys):
        for k in keys:
            h = h.get(k) if isinstance(h, dict) else None
        return h

    checks = [(("model", "sha256"), "the model file's content"),
              (("calib", "sha256"), "the --calib file's content"),
              (("profile", "sha256"), "the profile's content"),
              (("timesteps",), "the timesteps"),
              (("save_outputs",), "--save-outputs")]
    for keys, what in checks:
        if get(old, *keys) != get(new, *keys):
            return f"{what} differs"
    for k in sorted(set(get(old, "options") or {}) | set(get(new, "options") or {})):
        a, b = get(old, "options", k), get(new, "options", k)
        if a != b:
            return (f"option --{k.replace('_', '-')} differs ({escaped(json.dumps(a))} "
                    f"before, {escaped(json.dumps(b))} now)")
    on, nn = get(old, "data", "names") or [], get(new, "data", "names") or []
    if len(on) != len(nn):
        return f"the data holds {len(nn)} frames, the journal's {len(on)}"
    if on != nn:
        i = next(i for i, (a, b) in enumerate(zip(on, nn)) if a != b)
        return f"frame {i} is named {escaped(nn[i])}, the journal's {escaped(on[i])}"
    oh, nh = get(old, "data", "sha256") or [], get(new, "data", "sha256") or []
    if oh != nh:
        i = next((i for i, (a, b) in enumerate(zip(oh, nh)) if a != b), 0)
        return f"the content of frame {i} ({escaped(nn[i] if i < len(nn) else '?')}) differs"
    if header_digest(old) != header_digest(new):
        return "the journal header differs"
    return None


def _parse(path: Path, header: dict) -> tuple[dict[int, dict], int, bool, int]:
    """``(records by index, byte length to keep, a torn last line was dropped, size)`` of
    the journal at ``path`` written for ``header`` (read only; exit 2 on other input, a
    damaged line before the last, or a record that is not this run's)."""
    old = read_header(path)
    diff = difference(old, header)
    if diff is not None:
        raise UserError(f"{escaped(path)} records a run on other input: {diff}; pass "
                        "--restart to discard its frames, or choose another -o/--outdir")
    fd = _open_nofollow(path, os.O_RDONLY)
    with os.fdopen(fd, "rb") as fh:
        data = fh.read()
    lines = data.split(b"\n")
    tail = lines.pop()          # b"" when the file ends with a newline
    end, torn, done = len(data) - len(tail), bool(tail), {}
    names, hashes = header["data"]["names"], header["data"]["sha256"]
    digest = header_digest(header)
    for k, raw in enumerate(lines[1:], start=2):
        try:
            rec = json.loads(raw)
        except (ValueError, RecursionError):
            rec = None
        if rec is None and k == len(lines) and not tail:
            end -= len(raw) + 1     # the last line does not parse: cut by a crash, dropped
            torn = True
            break
        where = f"{escaped(path)} line {k}"
        if not isinstance(rec, dict):
            raise UserError(f"{where} is damaged; pass --restart to start over (its frames "
                            "are simulated again)")
        i = rec.get("index")
        if not (isinstance(i, int) and not isinstance(i, bool) and 0 <= i < len(names)
                and rec.get("name") == names[i] and rec.get("frame_sha256") == hashes[i]
                and rec.get("journal") == digest) or i in done:
            raise UserError(f"{where} is a record that does not belong to this data set and "
                            "run (index, name, frame hash or journal digest differs, or a "
                            "frame recorded twice); pass --restart to start over")
        done[i] = rec
    return done, end, torn, len(data)


def check_resume(path: Path, header: dict, restart: bool) -> None:
    """Refuse a resume on other input before anything is written (see :func:`_parse`)."""
    if not restart and os.path.lexists(path):
        _parse(path, header)


class Journal:
    """Open journal of a run: :attr:`done` (records by frame index) from an earlier run of
    the same header, then :meth:`append` per finished frame."""

    def __init__(self, path: Path, header: dict, restart: bool):
        self.path, self.header = path, header
        self.digest = header_digest(header)
        self.done: dict[int, dict] = {}
        self.dropped_torn = False
        if os.path.lexists(path) and not restart:
            self.done, end, self.dropped_torn, size = _parse(path, header)
            if end != size:
                fd = _open_nofollow(path, os.O_RDWR)
                try:
                    os.ftruncate(fd, end)
                    os.fsync(fd)
                finally:
                    os.close(fd)
        else:
            from .outputs import replace_file
            replace_file(self.path, json.dumps(self.header, sort_keys=True) + "\n")
        self.fd = _open_nofollow(path, os.O_WRONLY | os.O_APPEND)

    def append(self, rec: dict) -> dict:
        """Write ``rec`` (a finished frame) as one line; returns the record as written."""
        i = rec["index"]
        rec = {**rec, "frame_sha256": self.header["data"]["sha256"][i],
               "journal": self.digest}
        line = (json.dumps(rec, sort_keys=True) + "\n").encode()
        size = os.fstat(self.fd).st_size
        try:
            view = memoryview(line)
            while view:
                view = view[os.write(self.fd, view):]
            os.fsync(self.fd)
        except BaseException:
            try:        # leave no partial line behind (disk full, interruption)
                os.ftruncate(self.fd, size)
            except OSError:
                pass
            raise
        self.done[i] = rec
        return rec

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
