"""The kit's report: one row per clause, built from checks, printed as a table and as JSON.

A row collects checks; each check passes, fails, or could not be made ("n/a", with the reason).
A row fails if any of its checks failed, passes if at least one was made and all that were
made passed, and is "n/a" if none could be made: a clause the kit cannot observe is never
reported as passing.
"""

from __future__ import annotations

import json
import shutil
import textwrap
from dataclasses import dataclass, field
from typing import Any

from hil.conformance.clauses import CLAUSES, applies

PASS, FAIL, NA = "pass", "fail", "n/a"


@dataclass
class Check:
    ok: bool | None  # None: not observable in this run
    text: str


@dataclass
class Row:
    clause: str
    title: str
    checks: list[Check] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        made = [c for c in self.checks if c.ok is not None]
        if any(c.ok is False for c in made):
            return FAIL
        return PASS if made else NA

    @property
    def evidence(self) -> str:
        # failures first: they are what a reader needs
        order = sorted(self.checks, key=lambda c: {False: 0, True: 1, None: 2}[c.ok])
        return "; ".join(("FAIL: " if c.ok is False else "") + c.text for c in order)

    def as_dict(self) -> dict[str, Any]:
        return {"clause": self.clause, "title": self.title, "verdict": self.verdict,
                "evidence": self.evidence,
                "checks": [{"ok": c.ok, "text": c.text} for c in self.checks]}


class Report:
    """Rows for every clause of `hil.conformance.clauses`, for a target of `role`."""

    def __init__(self, role: str, meta: dict[str, Any]) -> None:
        self.role = role
        self.meta = meta
        self.rows = {cid: Row(cid, title) for cid, (title, _) in CLAUSES.items()}
        for cid, row in self.rows.items():
            if not applies(cid, role):
                other = "plant" if role == "controller" else "controller"
                row.checks.append(Check(None, f"binds the {other} only"))

    def check(self, clause: str, ok: bool | None, text: str) -> None:
        self.rows[clause].checks.append(Check(None if ok is None else bool(ok), text))

    def na(self, clause: str, text: str) -> None:
        self.check(clause, None, text)

    @property
    def passed(self) -> bool:
        """No clause failed (the exit code: 0 only then)."""
        return all(r.verdict != FAIL for r in self.rows.values())

    def counts(self) -> dict[str, int]:
        out = {PASS: 0, FAIL: 0, NA: 0}
        for r in self.rows.values():
            out[r.verdict] += 1
        return out

    def as_dict(self) -> dict[str, Any]:
        return {"role": self.role, **self.meta, "passed": self.passed, "counts": self.counts(),
                "rows": [r.as_dict() for r in self.rows.values()]}

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), indent=1)

    def table(self, width: int | None = None) -> str:
        """The rows as a plain-text table, evidence wrapped to `width` columns."""
        width = width or max(80, min(140, shutil.get_terminal_size((120, 24)).columns))
        head = f"{'clause':<7}{'title':<22}{'verdict':<8}"
        indent = " " * len(head)
        lines = [f"hil conformance {self.role}: " + ", ".join(
            f"{k} {v}" for k, v in self.meta.items() if k in ("transport", "target", "key")),
            f"{head}evidence", "-" * width]
        for r in self.rows.values():
            text = textwrap.wrap(r.evidence, width - len(head)) or [""]
            lines.append(f"{r.clause:<7}{r.title[:21]:<22}{r.verdict:<8}{text[0]}")
            lines += [indent + t for t in text[1:]]
        c = self.counts()
        lines += ["-" * width, f"{c[PASS]} pass, {c[FAIL]} fail, {c[NA]} n/a: "
                  + ("CONFORMS" if self.passed else "DOES NOT CONFORM")]
        return "\n".join(lines)
