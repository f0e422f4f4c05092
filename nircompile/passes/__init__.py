"""Deployment passes: each is apply(graph) -> (graph, changed).

See ``docs/passes.md``. Entry points: :func:`compile_graph`, :func:`compile_from_ctx`;
building blocks: :class:`PassManager`, the pass classes, :func:`dequantize`,
:func:`load_profile`, :func:`check_limits`, and the fidelity helpers.
"""

from .delays import BalanceDelays, balance_delays
from .fidelity import compare_spikes, keypoint_agreement, keypoint_peaks, summarize
from .fold import ESTIMATORS, FoldBatchNorm, FoldGroupNorm, fold_groupnorms
from .limits import CheckLimits, Profile, check_limits, load_profile
from .lower import AbsorbBias, CheckLowered, LowerAdd, LowerConcat, check_lowered
from .manager import PassError, PassManager, pass_name
from .pipelines import CompileResult, compile_from_ctx, compile_graph
from .quantize import Quantize, dequantize, quantize_input
from .structure import Canonicalize, ComposePools, InsertReadout, LowerMaxPool

__all__ = [
    "PassManager", "PassError", "pass_name", "FoldBatchNorm", "FoldGroupNorm", "ESTIMATORS",
    "fold_groupnorms", "LowerConcat", "LowerAdd", "AbsorbBias", "CheckLowered",
    "check_lowered", "Quantize", "dequantize", "quantize_input", "CheckLimits", "Profile",
    "load_profile", "check_limits", "compare_spikes", "summarize", "keypoint_agreement",
    "keypoint_peaks", "compile_graph", "compile_from_ctx", "CompileResult", "Canonicalize",
    "LowerMaxPool", "ComposePools", "InsertReadout", "BalanceDelays", "balance_delays",
]
