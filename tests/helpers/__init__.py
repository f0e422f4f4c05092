"""Test-only helpers (import as ``helpers.X``); not part of the library."""
