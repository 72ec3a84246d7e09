"""Vehicle parameter files (``*.toml``), shipped inside the package as ``companion._params``."""
