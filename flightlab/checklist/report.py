"""One check's result and the checklist's report: a table to read, JSON to keep, a verdict.

Example::

    report = Report([Check("cf1.battery", "3.95 V", ">= 3.80 V (warn below 3.90 V)", PASS)])
    print(report.table())
    report.passed            # True: nothing failed (warnings do not stop a flight)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

Verdict = Literal["pass", "warn", "fail", "skip"]
PASS: Verdict = "pass"
WARN: Verdict = "warn"
FAIL: Verdict = "fail"
#: Not run, because a check it needs failed first (the fix is that check's).
SKIP: Verdict = "skip"


@dataclass(frozen=True)
class Check:
    """One check: its id (``cf1.battery``, ``mission.dry_run``), what it measured, the threshold
    it was held to, the verdict and, on anything but pass, one line saying what to do."""

    id: str
    measured: str
    threshold: str
    verdict: Verdict
    fix: str = ""

    def __post_init__(self) -> None:
        if self.verdict not in (PASS, WARN, FAIL, SKIP):
            raise ValueError(f"unknown verdict {self.verdict!r}")
        if self.verdict != PASS and not self.fix:
            raise ValueError(f"check {self.id}: a {self.verdict} needs a line saying what to do")


def graded(
    id: str,
    value: float,
    measured: str,
    *,
    fail_if: bool,
    warn_if: bool,
    threshold: str,
    fix: str,
) -> Check:
    """A check with a measured value and two levels: fail, else warn, else pass."""
    if fail_if:
        return Check(id, measured, threshold, FAIL, fix)
    if warn_if:
        return Check(id, measured, threshold, WARN, fix)
    return Check(id, measured, threshold, PASS)


@dataclass(frozen=True)
class Report:
    """Every check, in the order run."""

    checks: list[Check]

    @property
    def passed(self) -> bool:
        """No check failed (warnings and skips of optional checks do not stop a flight; a skip
        always follows a failure)."""
        return not any(c.verdict in (FAIL, SKIP) for c in self.checks)

    def counts(self) -> dict[str, int]:
        """How many checks got each verdict."""
        out = dict.fromkeys((PASS, WARN, FAIL, SKIP), 0)
        for c in self.checks:
            out[c.verdict] += 1
        return out

    def table(self) -> str:
        """The report as a fixed-width table, then one line per check that did not pass."""
        rows = [("check", "measured", "threshold", "verdict")]
        rows += [(c.id, c.measured, c.threshold, c.verdict.upper()) for c in self.checks]
        widths = [max(len(r[i]) for r in rows) for i in range(4)]
        lines = ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
        lines.insert(1, "  ".join("-" * w for w in widths))
        todo = [c for c in self.checks if c.verdict in (FAIL, WARN)]
        skipped: dict[str, list[str]] = {}
        for c in self.checks:
            if c.verdict == SKIP:
                skipped.setdefault(c.fix, []).append(c.id)
        if todo or skipped:
            lines.append("")
            lines += [f"{c.verdict.upper()} {c.id}: {c.fix}" for c in todo]
            lines += [f"SKIP {', '.join(ids)}: {fix}" for fix, ids in skipped.items()]
        n = self.counts()
        verdict = "PASSED" if self.passed else "FAILED"
        lines.append("")
        lines.append(
            f"checklist {verdict}: {n[PASS]} pass, {n[WARN]} warn, {n[FAIL]} fail, "
            f"{n[SKIP]} not run"
        )
        return "\n".join(lines)

    def to_data(self) -> dict[str, Any]:
        """The report for ``checklist.json``."""
        return {
            "passed": self.passed,
            "counts": self.counts(),
            "checks": [asdict(c) for c in self.checks],
        }
