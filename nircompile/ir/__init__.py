"""nircompile's graph IR: node dataclasses, the graph container and its JSON form."""

from .graph import Graph, GraphError
from .nodes import (LIF, NODE_TYPES, SYNAPSE_TYPES, Add, AvgPool2d, BatchNorm2d, Concat, Conv2d,
                    ConvTranspose2d, Delay, Flatten, GroupNorm, Input, LIFQuant, Linear, Node,
                    Output, SumPool2d)
from .structure import (AdaptiveAvgPool2d, AddConstant, LPPool2d, MaxPool2d, MembraneOutput,
                        Readout, Relay)
from .linear_ops import IndexMap, Interpolate, LeakyReadout, Scale, Upsample
from .serialize import from_dict, from_json, to_dict, to_json

__all__ = [
    "Graph", "GraphError", "Node", "Input", "Output", "Conv2d", "ConvTranspose2d", "Linear",
    "Flatten", "SumPool2d", "AvgPool2d", "BatchNorm2d", "GroupNorm", "Concat", "Add", "LIF",
    "LIFQuant", "LPPool2d", "AdaptiveAvgPool2d", "MaxPool2d", "AddConstant", "Relay",
    "MembraneOutput", "Delay",
    "Readout", "Scale", "Upsample", "IndexMap", "Interpolate", "LeakyReadout", "NODE_TYPES", "SYNAPSE_TYPES", "to_dict", "from_dict", "to_json", "from_json",
]
