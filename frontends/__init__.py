"""Frontends: model formats to the nircompile IR."""
