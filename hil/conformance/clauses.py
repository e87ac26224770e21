"""The clauses of docs/protocol.md ("The rules, clause by clause") the kit reports on.

One entry per clause, in the document's order: its id, short title, and the roles it binds
(a test holds the ids to the document's). The kit reports every clause for every run: a
clause that binds only the other role, or that the run cannot observe, is "n/a".
"""

from __future__ import annotations

PLANT, CONTROLLER = "plant", "controller"
BOTH = (PLANT, CONTROLLER)

# id -> (title, roles it binds)
CLAUSES: dict[str, tuple[str, tuple[str, ...]]] = {
    "P-1": ("Layout", BOTH),
    "P-2": ("Sequence numbers", BOTH),
    "P-3": ("Stamps", BOTH),
    "P-4": ("Tag", BOTH),
    "P-5": ("CRC", BOTH),
    "P-6": ("Stream framing (TCP)", BOTH),
    "P-7": ("Size", BOTH),
    "P-8": ("Magic", BOTH),
    "P-9": ("Version", BOTH),
    "P-10": ("Type", BOTH),
    "P-11": ("Type size", BOTH),
    "P-12": ("Checksum", BOTH),
    "P-13": ("Flags", BOTH),
    "P-14": ("Authentication", BOTH),
    "P-15": ("Session", (PLANT,)),
    "P-16": ("Values", BOTH),
    "P-17": ("Known echo", (PLANT,)),
    "P-18": ("Fresh echo", (PLANT,)),
    "P-19": ("Owner", (PLANT,)),
    "P-20": ("Claim", (PLANT,)),
    "P-21": ("Newer seq", (PLANT,)),
    "P-22": ("Apply", (PLANT,)),
    "P-23": ("Watchdog", (PLANT,)),
    "P-24": ("Owner lapse", (PLANT,)),
    "P-25": ("STATE", (PLANT,)),
    "P-26": ("HELLO (plant)", (PLANT,)),
    "P-27": ("TCP admission", BOTH),
    "P-28": ("HELLO (controller)", (CONTROLLER,)),
    "P-29": ("COMMAND", (CONTROLLER,)),
    "P-30": ("Bad STATEs", (CONTROLLER,)),
    "P-31": ("Stand by", (CONTROLLER,)),
    "P-32": ("Hold", (CONTROLLER,)),
}


def applies(clause: str, role: str) -> bool:
    """True if `clause` binds a target of `role`."""
    return role in CLAUSES[clause][1]
