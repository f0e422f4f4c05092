"""Backends: targets that consume the compiled IR."""
