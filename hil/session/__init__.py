"""A session: its configuration layers (TOML, environment, flags), keys, the paper's
scenarios, and the time limits derived from its delay model."""
