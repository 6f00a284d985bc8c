"""What `reloc-import` refuses and what it skips: `IngestError` for input it cannot use (the
message names the file or topic and the fix), `Dropped` for the messages and points it leaves out,
counted by reason for the summary."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field


class IngestError(ValueError):
    """Input that `reloc-import` cannot use; the message names the file or topic and what to do."""


@dataclass
class Dropped:
    """Messages (and LiDAR points) left out, as `counts[stream][reason]`.

    A stream's corrupt messages are skipped and counted; past `max_corrupt` of them the import
    stops, since a recording that broken more likely has the wrong topic or layout."""

    max_corrupt: int = 10
    counts: dict[str, dict[str, int]] = field(default_factory=lambda: defaultdict(dict))

    def add(self, stream: str, reason: str, n: int = 1) -> None:
        if n:
            self.counts[stream][reason] = self.counts[stream].get(reason, 0) + int(n)

    def corrupt(self, stream: str, detail: str) -> None:
        """Count one corrupt message of `stream`; raise once there are more than `max_corrupt`."""
        self.add(stream, "corrupt")
        n = self.counts[stream]["corrupt"]
        if n > self.max_corrupt:
            raise IngestError(
                f"{stream}: {n} corrupt messages, more than --max-corrupt {self.max_corrupt} (the last: {detail}); "
                "check that the topic carries what its type says, or raise --max-corrupt to skip them"
            )

    def merged(self, other: Dropped) -> Dropped:
        """The counts of both."""
        out = Dropped.from_json(self.to_json(), self.max_corrupt)
        for stream, reasons in other.counts.items():
            for reason, n in reasons.items():
                out.add(stream, reason, n)
        return out

    def to_json(self) -> dict[str, dict[str, int]]:
        return {s: dict(sorted(r.items())) for s, r in sorted(self.counts.items()) if r}

    @classmethod
    def from_json(cls, data: dict[str, dict[str, int]], max_corrupt: int) -> Dropped:
        dropped = cls(max_corrupt)
        for stream, reasons in data.items():
            dropped.counts[stream] = dict(reasons)
        return dropped
