"""Unit conversion, done once at the HAL boundary.

Joint angle (rad) <-> drive position counts: ``counts = direction * angle * gear *
counts_per_rev / 2 pi + zero_offset``.  Joint torque (N*m) <-> target torque in per mille
of the motor's rated torque (0x6071/0x6077 against 0x6076, which is in mN*m on the motor
side): ``permille = direction * tau_joint / (gear * rated) * 1000``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class JointUnits:
    counts_per_rev: int
    gear_ratio: float
    motor_rated_torque_mnm: float
    direction: int = 1
    zero_offset_counts: int = 0

    @property
    def counts_per_rad(self) -> float:
        return self.counts_per_rev * self.gear_ratio / (2.0 * math.pi)

    @property
    def nm_per_permille(self) -> float:
        """Joint-side N*m of one per mille of rated motor torque."""
        return self.motor_rated_torque_mnm * 1e-3 * self.gear_ratio * 1e-3

    def counts_to_rad(self, counts: int) -> float:
        return self.direction * (counts - self.zero_offset_counts) / self.counts_per_rad

    def rad_to_counts(self, angle: float) -> int:
        return int(round(self.direction * angle * self.counts_per_rad)) + self.zero_offset_counts

    def velocity_to_rad_s(self, counts_per_s: float) -> float:
        return self.direction * counts_per_s / self.counts_per_rad

    def nm_to_permille(self, torque_nm: float) -> int:
        v = int(round(self.direction * torque_nm / self.nm_per_permille))
        return -32768 if v < -32768 else 32767 if v > 32767 else v

    def permille_to_nm(self, permille: float) -> float:
        return self.direction * permille * self.nm_per_permille
