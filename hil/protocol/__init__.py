"""The wire protocol (docs/protocol.md): frames, status bits, stream framing, and the rules
by which a plant accepts a COMMAND."""
