"""What a node drops, and why: one place to count (and, later, to tell who sent it)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Drops:
    """
    Counters of dropped messages.

    ``malformed``: a message that cannot be decoded (wrong size, NaN, out of range);
    ``out_of_protocol``: one that decodes but is not the next message of the protocol.
    """

    malformed: int = 0
    out_of_protocol: int = 0

    def drop_malformed(self, why: str = "") -> None:
        """Count a message that does not decode (``why``: for a future log of intruders)."""
        self.malformed += 1

    def drop_out_of_protocol(self, why: str = "") -> None:
        """Count a message that is not the next one of the protocol."""
        self.out_of_protocol += 1

    def counters(self) -> dict:
        """Return the counters as the status topics and exit logs name them."""
        return {"dropped_malformed": self.malformed, "dropped_out_of_protocol": self.out_of_protocol}
