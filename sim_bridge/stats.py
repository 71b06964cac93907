"""Per-vehicle counters and the table printed on exit."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field


@dataclass
class VehicleStats:
    """Counters for one vehicle. ``rejected`` maps a reason name to a count.

    Reasons: garbage (bytes before a frame start), bad_crc, malformed, unknown_msg, unsigned,
    bad_signature, replay, other_sysid, handler_error, invalid_setpoint.
    """

    packets_in: int = 0
    packets_out: int = 0
    rejected: Counter = field(default_factory=Counter)
    setpoints_applied: int = 0
    setpoints_ignored: int = 0
    fault_dropped_in: int = 0
    fault_dropped_out: int = 0

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1


def format_table(rows: list[tuple[int, str, VehicleStats]]) -> str:
    """One line per vehicle: sysid, name, in, out, rejected (total and by reason), setpoints."""
    head = (f"{'sysid':>5} {'name':<12} {'in':>8} {'out':>8} {'rejected':>8} "
            f"{'sp_applied':>10} {'sp_ignored':>10} {'drop_in':>7} {'drop_out':>8}  reasons")
    lines = ["sim-bridge: stats", head]
    for sysid, name, s in rows:
        reasons = ",".join(f"{k}={v}" for k, v in sorted(s.rejected.items())) or "-"
        lines.append(f"{sysid:>5} {name:<12} {s.packets_in:>8} {s.packets_out:>8} "
                     f"{sum(s.rejected.values()):>8} {s.setpoints_applied:>10} "
                     f"{s.setpoints_ignored:>10} {s.fault_dropped_in:>7} "
                     f"{s.fault_dropped_out:>8}  {reasons}")
    return "\n".join(lines)
