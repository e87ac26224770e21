"""`hil conformance`: a kit that checks a foreign plant or controller target against
docs/protocol.md, clause by clause (docs/targets.md).

- `clauses`: the clause ids and what each binds; `report`: rows, verdicts, table and JSON;
- `links`: raw TCP and zenoh endpoints (the kit must send what a node never would);
- `frames`: bad-frame helpers and the judging of what the target sends (P-1 to P-5);
- `plant`: the kit as controller against a target plant;
- `controller`: the kit as plant (a simulated cylinder) against a target controller;
- `cli`: the `hil conformance` subcommand (entry point `hil.commands`).
"""
