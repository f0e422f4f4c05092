"""``--target lava``: compile exactly as ``loihi2-sim`` does, then write the Lava network.

Flow (:func:`flow`): the shared pipeline plus ``balance-delays`` whatever ``--schedule``
says: Lava's synapses have one step of latency, so the written network always runs the
pipelined schedule, whose per-population window of ``T`` steps equals the aligned schedule
bit for bit (``docs/semantics.md``). Files: ``lava_net.py``, ``lava_net.npz``
(``docs/lava.md``). Report section ``lava``: depth, default steps, and the Lava process of
every population and group with the reason it was chosen.
"""

from __future__ import annotations

from nircompile.context import RunContext
from nircompile.errors import UserError
from nircompile.lowered import build_network
from nircompile.options import OPTIONS
from nircompile.target_contract import Needs, Target

from .codegen import write_lava


def flow(options) -> tuple[str, ...]:
    """The passes this target adds after quantize: Lava runs the pipelined schedule."""
    return ("balance-delays",)


def run(ctx: RunContext, res) -> int:
    """Write the Lava network of the driver's compiled (quantized, balanced) network ``res``."""
    steps = flow(ctx.options)
    if any(p not in res.passes_run for p in steps):
        raise UserError(f"--stop-after {ctx.options.stop_after} stops the passes before "
                        "balance-delays, which the Lava network needs; stop after "
                        "balance-delays (or drop --stop-after)")
    return generate(ctx, build_network(res.graph))


def generate(ctx: RunContext, net) -> int:
    """Write the Lava network of the lowered, balanced network ``net`` into ``ctx.out``."""
    rep = write_lava(net, ctx.out, ctx.timesteps)
    ctx.report["lava"] = rep
    if ctx.console is not None:
        kinds = ", ".join(f"{v} {k}" for k, v in sorted(rep["processes"].items()))
        ctx.console.print(f"lava: {kinds}; depth {rep['depth']}, {rep['steps']} steps per "
                          "frame -> lava_net.py, lava_net.npz")
    return 0


TARGET = Target(
    "lava", "a standalone Lava (lava-nc 0.10) network, bit-exact with loihi2-sim",
    Needs.QUANTIZED, run, flow=flow, options=(OPTIONS["schedule"],),
    outputs=("lava_net.py", "lava_net.npz"))
