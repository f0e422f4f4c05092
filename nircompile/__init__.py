"""nircompile: compile trained snnTorch spiking networks to Loihi-2-style fixed point.

Python API: :func:`compile` (see :mod:`nircompile.api`); options: :class:`CompileOptions`.
"""

__version__ = "0.1.0"

from .api import CompileOutput, compile  # noqa: E402
from .options import CompileOptions  # noqa: E402

__all__ = ["compile", "CompileOutput", "CompileOptions", "__version__"]
