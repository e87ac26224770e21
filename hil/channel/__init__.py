"""The delay channel: delay models, delay processes, loss and the tc export, from spec
strings shared by `hil sim` and netem (docs/delay-models.md)."""
