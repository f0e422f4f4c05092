"""nircompile: compile trained snnTorch spiking networks to Loihi-2-style fixed point.

Python API: :func:`compile` (see :mod:`nircompile.api`); options: :class:`CompileOptions`;
deployment-aware fine-tuning: :func:`deployable` (see :mod:`nircompile.finetune`).
"""

__version__ = "0.1.0"

from .api import CompileOutput, compile  # noqa: E402
from .finetune import Deployable, deployable  # noqa: E402
from .options import CompileOptions  # noqa: E402

__all__ = ["compile", "CompileOutput", "CompileOptions", "deployable", "Deployable",
           "__version__"]
