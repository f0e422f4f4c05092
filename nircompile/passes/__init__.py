"""Deployment passes: each is apply(graph) -> (graph, changed)."""
