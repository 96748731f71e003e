"""Why a line was skipped: the reasons the parsers give, and the counts they keep per call (one sensor each).

Every reason is a `ParseStats` field name, so a caller that reads lines one at a time can count a rejection
with `stats.count(reason)`. A rejection for a value out of range says which field and value (`Rejected`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

NOT_CSI, TRUNCATED, GARBAGE, OVERSIZED, NON_UTF8, OUT_OF_RANGE = (
    "not_csi", "truncated", "garbage", "oversized", "non_utf8", "out_of_range")


class Rejected(str):
    """A skip reason (equal to the plain reason string) that may also carry the offending field and value."""

    field: str | None
    value: object

    def __new__(cls, reason: str, field: str | None = None, value: object = None) -> Rejected:
        self = super().__new__(cls, reason)
        self.field, self.value = field, value
        return self

    def describe(self) -> str:
        if self.field is None:
            return str(self)
        from collector.csi.limits import describe_range  # limits imports nothing from here; no cycle at load

        return f"{self.field} = {self.value!s:.40} ({describe_range(self.field)})"


@dataclass
class ParseStats:
    parsed: int = 0
    not_csi: int = 0  # other text (log lines, headers)
    headers: int = 0  # of which header lines
    truncated: int = 0  # cut short (a reboot, a lost byte)
    garbage: int = 0  # malformed
    oversized: int = 0
    non_utf8: int = 0
    out_of_range: int = 0  # a header value the chip cannot produce
    out_of_range_fields: dict[str, int] = field(default_factory=dict)  # per field
    glued: int = 0  # parsed lines that had other text glued before CSI_DATA (not skipped)
    first_problem: str | None = None  # "line N: reason (field = value ...)", for error messages

    @property
    def skipped(self) -> int:
        return self.not_csi + self.truncated + self.garbage + self.oversized + self.non_utf8 + self.out_of_range

    def count(self, reason: str, line_number: int | None = None, times: int = 1) -> None:
        """Count `times` lines skipped for `reason` (a field name of this class, or a Rejected)."""
        setattr(self, str(reason), getattr(self, str(reason)) + times)
        name = getattr(reason, "field", None)
        if str(reason) == OUT_OF_RANGE and name is not None:
            self.out_of_range_fields[name] = self.out_of_range_fields.get(name, 0) + times
        if self.first_problem is None and str(reason) not in (NOT_CSI, "headers"):
            where = f"line {line_number}: " if line_number is not None else ""
            self.first_problem = where + (reason.describe() if isinstance(reason, Rejected) else str(reason))

    def add(self, other: ParseStats) -> None:
        """Add another call's counts (the first problem seen stays first)."""
        for f in fields(self):
            mine, theirs = getattr(self, f.name), getattr(other, f.name)
            if f.name == "out_of_range_fields":
                for k, v in theirs.items():
                    mine[k] = mine.get(k, 0) + v
            elif f.name == "first_problem":
                self.first_problem = mine or theirs
            else:
                setattr(self, f.name, mine + theirs)
