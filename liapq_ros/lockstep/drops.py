"""What a node drops, and why: one place to count, and to tell who sent it."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Drops:
    """
    Counters of dropped messages.

    ``malformed``: a message that cannot be decoded (wrong size, NaN, out of range);
    ``out_of_protocol``: one that decodes but is not the next message of the protocol;
    ``foreign``: one of a process that is not part of the run (another run's coordinator,
    world or learner, or a process of this run the coordinator did not take), whose name
    is kept in ``intruders``.
    """

    malformed: int = 0
    out_of_protocol: int = 0
    foreign: int = 0
    intruders: dict[str, int] = field(default_factory=dict)

    def drop_malformed(self, why: str = "") -> None:
        """Count a message that does not decode."""
        self.malformed += 1

    def drop_out_of_protocol(self, why: str = "") -> None:
        """Count a message that is not the next one of the protocol."""
        self.out_of_protocol += 1

    def drop_foreign(self, who: str) -> bool:
        """Count a message of ``who``, not part of the run; True for the first one of ``who``."""
        self.foreign += 1
        first = who not in self.intruders
        self.intruders[who] = self.intruders.get(who, 0) + 1
        return first

    def counters(self) -> dict:
        """Return the counters as the status topics and exit logs name them."""
        return {"dropped_malformed": self.malformed, "dropped_out_of_protocol": self.out_of_protocol,
                "dropped_foreign": self.foreign}
