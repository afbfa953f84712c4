"""Named experiments: lists of config overrides of the library's presets (no copies of configs)."""
