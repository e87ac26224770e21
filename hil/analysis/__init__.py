"""What a recorded session says: loading, analysis sections, refit, resimulation, tables and
figures (`hil replay`, docs/replay.md)."""
