"""The registry of targets: one line per target, each the declaration its backend makes
(:class:`nircompile.target_contract.Target`). Adding a target is a backend folder that
declares ``TARGET`` and one line here; the CLI's ``--target`` choices and options, the API's
keywords, ``validate``, preflight's applicability table and the option table of ``--help``
are derived from these declarations.

This module is the driver's only way to a backend (``.importlinter``: the driver, the
validate engine and the CLI import no backend but through it).
"""

from __future__ import annotations

from nircompile.backends.float_target import TARGET as FLOAT
from nircompile.backends.lava.target import TARGET as LAVA
from nircompile.backends.loihi2_map.target import TARGET as LOIHI2
from nircompile.backends.loihi2_sim.bundle import write_bundle
from nircompile.backends.loihi2_sim.frames import FrameSimulator
from nircompile.backends.loihi2_sim.target import TARGET as LOIHI2_SIM
from nircompile.backends.nir_export import TARGET as NIR
from nircompile.backends.onnx_export import TARGET as ONNX

from .options import OPTIONS, Option
from .target_contract import Target

#: target name -> declaration, in the order ``--help`` lists them
TARGETS: dict[str, Target] = {t.name: t for t in (FLOAT, LOIHI2_SIM, LOIHI2, NIR, ONNX, LAVA)}
#: the integer bundle writer handed to targets that declare the ``bundle_writer`` service
BUNDLE_WRITER = write_bundle
#: the per-frame simulator of ``nircompile validate`` (the loihi2-sim target's, frame by frame)
VALIDATE_TARGET = LOIHI2_SIM
VALIDATE_SIMULATOR = FrameSimulator


#: every file name a target may write into OUTDIR (``--html`` inside OUTDIR must not collide)
OUTPUT_FILES: tuple[str, ...] = ("report.json", *sorted(
    {f for t in TARGETS.values() for f in t.outputs}))


def accepting(option: Option) -> frozenset[str]:
    """The names of the targets that accept ``option``."""
    return frozenset(t.name for t in TARGETS.values() if option in t.accepts)


def target_options() -> tuple[Option, ...]:
    """Every option some target accepts, in the order of :data:`nircompile.options.OPTIONS`."""
    used = {o.name for t in TARGETS.values() for o in t.accepts}
    return tuple(o for o in OPTIONS.values() if o.name in used)
