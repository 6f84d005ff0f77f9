"""Small utilities every layer may use: plain configs, the run device, the live heap, the typed config schemas, the
pixel-flow prior's motion."""
