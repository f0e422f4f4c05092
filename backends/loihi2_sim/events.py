"""Event counts: synaptic events (the synapses driven by each spike, from per-pixel spike
counts and each group's fan-out) and the per-population spike, saturation and wrap counts
of a run."""

from __future__ import annotations

from nircompile.geometry import axis_fanout_conv, axis_fanout_convt
from nircompile.ir import Conv2d, ConvTranspose2d, Linear
from nircompile.lowered import Group


def fanout(g: Group):
    """``(rows, cols, per_channel)``: a spike at input pixel ``(h, w)`` drives
    ``rows[h] * cols[w] * per_channel`` synapses (borders and stride included); for a 1-D
    source ``rows`` is None and every input drives ``per_channel`` synapses."""
    node = g.node
    if isinstance(node, Linear):
        return None, None, int(node.weight_mant.shape[0])
    (_, h, w), (co, ho, wo) = g.in_shape, g.out_shape
    if isinstance(node, Conv2d):
        kh, kw = node.weight_mant.shape[2:]
        r = axis_fanout_conv(h, ho, kh, node.stride[0], node.padding[0], node.dilation[0])
        c = axis_fanout_conv(w, wo, kw, node.stride[1], node.padding[1], node.dilation[1])
        return r, c, co // node.groups
    if isinstance(node, ConvTranspose2d):
        kh, kw = node.weight_mant.shape[2:]
        r = axis_fanout_convt(h, ho, kh, node.stride[0], node.padding[0], node.dilation[0])
        c = axis_fanout_convt(w, wo, kw, node.stride[1], node.padding[1], node.dilation[1])
        return r, c, node.weight_mant.shape[1]
    kh, kw = node.kernel_size
    r = axis_fanout_conv(h, ho, kh, node.stride[0], node.padding[0], 1)
    c = axis_fanout_conv(w, wo, kw, node.stride[1], node.padding[1], 1)
    return r, c, 1


class EventCounts:
    """:class:`.fast.FastSimulator`'s event and spike counting (``counts["groups"]``,
    ``counts["pops"]`` of a run)."""

    def _count_events(self, counts, gname, t0, t1, pixsum, const_events) -> None:
        """Add group ``gname``'s synaptic events and active steps of steps ``[t0, t1)``."""
        g, c = self.net.groups[gname], counts["groups"][gname]
        ev = [const_events[gname]] * (t1 - t0) if g.graded else \
            self.kernels[gname].events_steps(pixsum[g.src][t0:t1])
        c["events"] += sum(ev)
        c["steps_active"] += sum(int(e > 0) for e in ev)

    def _count(self, counts, n, sp, sat, wr, neurons):
        c = counts["pops"][n]
        c["spikes"] += sp
        c["saturations"] += sat
        c["wraps"] += wr
        c["neuron_steps"] += neurons

    @staticmethod
    def _pix_sum(pix, pix_shape):
        """Per-step spike counts per pixel summed over the batch: ``[Tc, H, W]`` or
        ``[Tc, 1]``."""
        pix = pix.view((pix.shape[0],) + tuple(pix_shape))
        if pix.dim() > 2:
            return pix.sum(1).cpu()
        return pix.sum(1).reshape(-1, 1).cpu()

    def _events_task(self, ctx, n: str) -> None:
        """Count the synaptic events of population ``n``'s groups over all steps."""
        for gname in self.net.pops[n].groups:
            self._count_events(ctx.counts, gname, 0, ctx.steps, ctx.pixsum, ctx.const_events)
