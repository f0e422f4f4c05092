"""Checks a compile run makes before any work: options that apply to the target, the output
places, the data files' declared sizes.

:data:`APPLIES` is the table of which option applies to which target, derived from the target
declarations; an option set to a value other than its default for a target it does not apply
to is a usage error (exit 2), so a CI gate such as ``--parity-threshold`` can never be ignored
silently.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import UserError
from .firing_rates import load_firing_rates
from .outputs import check_outdir, unwritable_ancestor
from .resources import check_npy, check_run, memory_limit
from .targets import OUTPUT_FILES, accepting, target_options

#: option (argparse dest / API keyword) -> (default, targets it applies to, what it does),
#: derived from the target declarations (:mod:`nircompile.targets`)
APPLIES: dict[str, tuple[object, frozenset, str]] = {
    o.name: (o.default, accepting(o), o.what) for o in target_options()}
#: options that only apply to PyTorch model files (not ``.nir``)
TORCH_ONLY = {"arch": None, "arch_kwargs": None, "trust_pickle": False}


def flag(option: str) -> str:
    return "--" + option.replace("_", "-")


def check_applicable(target: str, values: dict, model: str | Path | None = None) -> None:
    """Refuse an option set (not its default) for a ``target`` (or model kind) it does not
    apply to. ``values``: option -> value (e.g. ``vars(args)``)."""
    for option, (default, targets, what) in APPLIES.items():
        v = values.get(option, default)
        if v != default and v is not None and target not in targets:
            raise UserError(f"{flag(option)} {what}, which --target {target} does not use; it "
                            f"applies to --target {' / '.join(sorted(targets))}, so drop it or "
                            "change the target")
    if model is not None and Path(model).suffix.lower() == ".nir":
        for option, default in TORCH_ONLY.items():
            if values.get(option, default) not in (default, None):
                raise UserError(f"{flag(option)} applies to PyTorch model files; {model} is a "
                                "NIR graph, so drop it")


def _inside(path: str | Path, root: Path) -> bool:
    return Path(os.path.realpath(path)).is_relative_to(root)


def check_html(html: str | Path, outdir_real: Path) -> None:
    """``--html PATH`` must be a writable file place that no output of the run collides with."""
    real = Path(os.path.realpath(html))
    if real.is_dir():
        raise UserError(f"cannot write the HTML report {html}: it is a directory; give a file "
                        "path such as report.html")
    if real.is_relative_to(outdir_real):
        rel = real.relative_to(outdir_real)
        if not rel.parts or rel.parts[0] in OUTPUT_FILES:
            raise UserError(f"cannot write the HTML report {html}: it collides with the run's "
                            f"output {outdir_real.name}/{rel.parts[0] if rel.parts else ''}; "
                            "choose another --html path")
        return
    if real.exists() and (not real.is_file() or not os.access(real, os.W_OK)):
        raise UserError(f"cannot write the HTML report {html}: it is not a writable file; "
                        "choose another --html path")
    anc = unwritable_ancestor(real)
    if anc is not None:
        raise UserError(f"cannot write the HTML report {html} ({anc} is not a writable "
                        "directory); choose another --html path")


def preflight(args, model=None) -> None:
    """Everything checkable before loading the model: option applicability, OUTDIR and
    ``--html`` places, inputs that OUTDIR's replacement would delete, ``.npy`` headers.
    ``args``: an argparse Namespace or :class:`~nircompile.options.CompileOptions`;
    ``model``: the model file path when ``args`` has none."""
    values = dict(vars(args))
    if model is not None:
        values.setdefault("model", model)
    check_applicable(args.target, values, values.get("model"))
    limit = memory_limit(getattr(args, "max_memory", None))
    if getattr(args, "outdir", None) is not None:
        _check_places(args, values, check_outdir(args.outdir))
    for option, what in (("input", "input"), ("calib", "calibration")):
        if isinstance(values.get(option), (str, os.PathLike)):
            check_npy(values[option], what, limit)
    if isinstance(values.get("firing_rates"), (str, os.PathLike)):
        load_firing_rates(values["firing_rates"])   # the one reader validates it


def _check_places(args, values: dict, out: Path) -> None:
    html = getattr(args, "html", None)
    if html:
        check_html(html, out)
    for option in ("model", "input", "calib", "firing_rates", "profile", "dump_ir"):
        v = values.get(option)
        if not isinstance(v, (str, os.PathLike)) or option == "profile" and not Path(v).exists():
            continue
        name = "the model file" if option == "model" else flag(option)
        if _inside(v, out):
            raise UserError(f"{name} {v} lies inside the output directory {args.outdir}, "
                            "which the run replaces as a whole; move it out or choose "
                            "another -o/--outdir")
        if html and os.path.realpath(v) == os.path.realpath(html):
            raise UserError(f"--html {html} is {name}; the report would overwrite it, so "
                            "choose another --html path")


def check_run_memory(args, graph, x, timesteps: int) -> None:
    """The run's memory estimate (:func:`nircompile.resources.check_run`) for the frames
    ``x`` (None: the one default frame) against the limit, before the frames exist."""
    (inp,) = [graph.node(n) for n in graph.input_names()]
    batch = len(x) if x is not None and x.ndim == len(inp.shape) + 1 else 1
    check_run(graph, batch, timesteps, memory_limit(getattr(args, "max_memory", None)))
