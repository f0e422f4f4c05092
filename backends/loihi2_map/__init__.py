"""Mapping onto Loihi-style chips: resource model, partitioning, fan-in relays, placement,
traffic, latency/energy, ``mapping.json`` and ``--fit`` (see ``docs/mapping.md``).

API::

    profile.load(name_or_path) -> ChipProfile            # constants with sources
    network.from_graph(graph) -> Network                 # lowered or traced float graph
    mapper.map_network(net, prof, rates, system, T) -> Mapping
    artifact.write_mapping(m, path); artifact.verify(json_dict) -> [problems]
    fanin.split_graph(graph, fanin.relay_plan(net))      # graded fan-in relays
    target.run(ctx)                                      # --target loihi2
"""

from . import artifact, cost, fanin, mapper, network, partition, place, profile  # noqa: F401
