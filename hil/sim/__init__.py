"""The offline closed loop: the engine (`hil sim`), its compiled kernel, tracking metrics and
the simulated session recorded as the nodes record it."""
