"""Unit conversion, done once at the HAL boundary.

Joint angle (rad) <-> drive position counts: ``counts = direction * angle * gear *
counts_per_rev / 2 pi + zero_offset`` (``zero_offset`` is 0x6064 at joint angle 0; with
0x607E ``polarity`` bit 7 the drive inverts 0x6064, bit 6 inverts 0x606C; the torque
keeps ``direction``, the mechanical sign).  Joint torque (N*m) <-> target torque in per mille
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
    polarity: int = 0  # 0x607E as the drive shows it

    @property
    def position_sign(self) -> int:
        return -self.direction if self.polarity & 0x80 else self.direction

    @property
    def velocity_sign(self) -> int:
        return -self.direction if self.polarity & 0x40 else self.direction

    @property
    def counts_per_rad(self) -> float:
        return self.counts_per_rev * self.gear_ratio / (2.0 * math.pi)

    @property
    def nm_per_permille(self) -> float:
        """Joint-side N*m of one per mille of rated motor torque."""
        return self.motor_rated_torque_mnm * 1e-3 * self.gear_ratio * 1e-3

    def counts_to_rad(self, counts: int) -> float:
        return self.position_sign * (counts - self.zero_offset_counts) / self.counts_per_rad

    def rad_to_counts(self, angle: float) -> int:
        return int(round(self.position_sign * angle * self.counts_per_rad)) + self.zero_offset_counts

    def velocity_to_rad_s(self, counts_per_s: float) -> float:
        return self.velocity_sign * counts_per_s / self.counts_per_rad

    def nm_to_permille(self, torque_nm: float) -> int:
        v = int(round(self.direction * torque_nm / self.nm_per_permille))
        return -32768 if v < -32768 else 32767 if v > 32767 else v

    def permille_to_nm(self, permille: float) -> float:
        return self.direction * permille * self.nm_per_permille
