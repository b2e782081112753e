"""Scene definitions (TOML plus small Python builders), imported as ``warpmuscle.scenes``."""
