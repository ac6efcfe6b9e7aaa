"""Package data: the DBC and the config templates (read with importlib.resources)."""
