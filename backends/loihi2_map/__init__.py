"""Mapping onto Loihi-style chips: resource model, partitioning, fan-in relays, placement,
traffic, latency/energy, ``mapping.json`` and ``--fit`` (see ``docs/mapping.md``).

API::

    profile.load(name_or_path) -> ChipProfile            # constants with sources
    mapper.map_network(lowered, prof, rates, system, T) -> Mapping
        # lowered: nircompile.lowered.Network (build_network of the compiled graph)
    network.from_lowered(lowered) -> TilingView             # the mapper's tiling view
    artifact.write_mapping(m, path); artifact.verify(json_dict) -> [problems]
    fanin.split_graph(graph, fanin.relay_plan(net))      # graded fan-in relays
    target.run(ctx)                                      # --target loihi2
"""

from . import artifact, cost, fanin, mapper, network, partition, place, profile  # noqa: F401
