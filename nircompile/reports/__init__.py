"""Reports: static layer statistics, tables and JSON."""
