"""``--target lava``: the compiled network as a program for Intel's Lava (lava-nc 0.10).

``write_lava(net, out, timesteps)`` (:mod:`.codegen`) writes ``lava_net.py`` (the template
``lava_net.py.in``, standalone: numpy + lava-nc) and ``lava_net.npz`` for a lowered network
balanced for the pipelined schedule; :mod:`.target` is the CLI/API entry point."""

from .codegen import lava_spec, pipelined_latency, write_lava

__all__ = ["lava_spec", "pipelined_latency", "write_lava"]
