"""The `hil` subcommands, each a thin file over the library; `main` is the console entry
point. The only layer of hil that parses flags, with `hil.session`."""
