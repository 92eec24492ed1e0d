"""The controller's RTDE registers, which the built-ins and the RTDE server share."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Registers:
    """The controller's RTDE registers and when each input was last written.

    ``input_updated_s`` maps an input name to the controller time of its last update
    [s]; the watchdog reads it. Bit registers: 0-63 are the fieldbus/controller range
    (``input_bit_registers0_to_31`` / ``32_to_63``), 64-127 the external clients'.
    """

    int_in: list[int]
    double_in: list[float]
    int_out: list[int]
    double_out: list[float]
    input_updated_s: dict[str, float]
    bit_in: list[bool]
    bit_out: list[bool]

    @classmethod
    def zeros(cls) -> Registers:
        """All registers zero, nothing written yet."""
        return cls([0] * 48, [0.0] * 48, [0] * 48, [0.0] * 48, {}, [False] * 128, [False] * 128)
