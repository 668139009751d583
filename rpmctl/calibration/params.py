"""The 12 kinematic parameters, the datum that makes them identifiable, and the search
vector differential evolution works on.

Physical order (SI): y_a2, x_a3, y_a3, l_a1, l_a2, l_a3, l_b1, l_b2, l_b3, dq_a1, dq_a2, dq_a3
(x_a1, y_a1, x_a2 are fixed to pin the frame).

The invisible direction.  A uniform scale k about A1, followed by the rotation about A1
that brings x_a2 back to its fixed value (absorbed by adding that angle to every bias),
maps every closure of the mechanism onto another one: no encoder reading changes.  The
paper's objective is not invariant along it (its residuals scale with k^2), so a search
left free slides towards the smallest robot its bounds allow.  A datum removes it:

* ``mean_length`` (default): the mean of the six link lengths equals the profile's (the
  drawing's) mean; independent manufacturing errors average out over six links.
* a parameter name, optionally with a value: ``l_a1`` (held at the profile's value) or
  ``l_a1=243.48`` (a length measured by hand, in mm; angles in rad).

The search vector replaces each free (l_a_i, dq_a_i) pair by the paper's
(lac_i, las_i) = l_a_i (cos dq_a_i, sin dq_a_i).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..errors import ConfigError
from ..kinematics import Geometry

NAMES = ("y_a2", "x_a3", "y_a3", "l_a1", "l_a2", "l_a3", "l_b1", "l_b2", "l_b3", "dq_a1", "dq_a2", "dq_a3")
UNITS = {n: ("rad" if n.startswith("dq") else "mm") for n in NAMES}
LENGTHS = ("l_a1", "l_a2", "l_a3", "l_b1", "l_b2", "l_b3")
IDX = {n: i for i, n in enumerate(NAMES)}


def to_vector(g: Geometry) -> np.ndarray:
    """Physical parameter vector (SI) of a geometry."""
    return np.array([g.base[1, 1], g.base[2, 0], g.base[2, 1], *g.active, *g.passive, *g.bias], float)


def from_vector(p: np.ndarray, template: Geometry) -> Geometry:
    """A geometry from a physical vector; x_a1, y_a1, x_a2 and the working modes from ``template``."""
    base = np.array(template.base, float)
    base[1, 1], base[2, 0], base[2, 1] = p[0], p[1], p[2]
    return Geometry(base=base, active=p[3:6], passive=p[6:9], bias=p[9:12], mode=template.mode)


def keyed(p: np.ndarray, suffix=True) -> dict:
    """{"y_a2_mm": ..., "dq_a1_rad": ...} in profile units."""
    out = {}
    for n, v in zip(NAMES, p):
        if UNITS[n] == "mm":
            out[f"{n}_mm" if suffix else n] = float(v) * 1e3
        else:
            out[f"{n}_rad" if suffix else n] = float(v)
    return out


@dataclass(frozen=True)
class Datum:
    kind: str  # "mean_length" or "parameter"
    name: Optional[str]
    value: float  # SI

    def describe(self) -> str:
        if self.kind == "mean_length":
            return f"mean of the six link lengths = {self.value * 1e3:.4f} mm (the profile's)"
        unit = UNITS[self.name]
        shown = self.value * 1e3 if unit == "mm" else self.value
        return f"{self.name} = {shown:.6g} {unit}"

    def as_dict(self) -> dict:
        return {"kind": self.kind, "name": self.name, "value": self.value * 1e3 if self.kind == "mean_length" or
                UNITS.get(self.name) == "mm" else self.value, "description": self.describe()}


def parse_datum(spec: str, nominal: Geometry) -> Datum:
    p = to_vector(nominal)
    if spec in ("mean_length", "mean-length", "mean"):
        return Datum("mean_length", None, float(np.mean(p[3:9])))
    name, _, value = spec.partition("=")
    name = name.strip()
    if name not in NAMES:
        raise ConfigError(f"--datum {spec!r}: unknown parameter; allowed: mean_length or one of {', '.join(NAMES)} "
                          "(optionally =value in mm, or rad for dq_a*)")
    if name.startswith("dq"):
        raise ConfigError(f"--datum {spec!r}: a bias cannot fix the scale; use mean_length or a length or coordinate")
    if value:
        try:
            v = float(value)
        except ValueError:
            raise ConfigError(f"--datum {spec!r}: value {value!r} is not a number") from None
        v = v * 1e-3 if UNITS[name] == "mm" else v
    else:
        v = float(p[IDX[name]])
    return Datum("parameter", name, v)


def invisible_transform(p: np.ndarray, template: Geometry, k: float) -> np.ndarray:
    """Move along the invisible direction: scale by k about A1, rotate back so that x_a2 is
    fixed, add the rotation to the biases.  Returns the new physical vector."""
    A1 = template.base[0]
    A2 = np.array([template.base[1, 0], p[0]])
    A3 = np.array([p[1], p[2]])
    d2 = k * (A2 - A1)
    # rotation phi with (A1 + R d2).x == x_a2 (the smaller of the two solutions)
    target = template.base[1, 0] - A1[0]
    r = math.hypot(*d2)
    base_angle = math.atan2(d2[1], d2[0])
    c = max(-1.0, min(1.0, target / r))
    candidates = [math.acos(c) - base_angle, -math.acos(c) - base_angle]
    phi = min(candidates, key=lambda a: abs(math.remainder(a, 2 * math.pi)))
    phi = math.remainder(phi, 2 * math.pi)
    R = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    A2n = A1 + R @ d2
    A3n = A1 + R @ (k * (A3 - A1))
    out = np.array(p, float)
    out[0], out[1], out[2] = A2n[1], A3n[0], A3n[1]
    out[3:9] = k * p[3:9]
    out[9:12] = p[9:12] + phi
    return out


def satisfy_datum(p: np.ndarray, template: Geometry, datum: Datum) -> np.ndarray:
    """The point of ``p``'s invisible line that satisfies the datum (for comparisons)."""
    if datum.kind == "mean_length":
        k = datum.value / float(np.mean(p[3:9]))
        return invisible_transform(p, template, k)
    i = IDX[datum.name]
    if datum.name in LENGTHS:
        return invisible_transform(p, template, datum.value / p[i])
    # a coordinate: solve for k numerically (monotonic near 1)
    lo, hi = 0.9, 1.1
    f = lambda k: invisible_transform(p, template, k)[i] - datum.value
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if (f(lo) < 0) == (f(mid) < 0):
            lo = mid
        else:
            hi = mid
    return invisible_transform(p, template, 0.5 * (lo + hi))


class SearchSpace:
    """z (the DE vector) <-> physical parameters, with the datum eliminated.

    Columns of z: y_a2, x_a3, y_a3 (unless one is the datum); per chain (lac_i, las_i),
    or dq_a_i alone when l_a_i is the datum; l_b1..3 (less the datum, or l_b3 under the
    mean-length datum, which it then satisfies by construction).
    """

    def __init__(self, nominal: Geometry, datum: Datum, length_range_m: float = 0.010, bias_range_rad: float = 0.05):
        self.nominal = nominal
        self.datum = datum
        p0 = to_vector(nominal)
        self.p0 = p0
        cols, lo, hi, kinds = [], [], [], []

        def add(name, kind, center, half):
            cols.append(name)
            kinds.append(kind)
            lo.append(center - half)
            hi.append(center + half)

        fixed = datum.name if datum.kind == "parameter" else None
        for n in ("y_a2", "x_a3", "y_a3"):
            if n != fixed:
                add(n, "direct", p0[IDX[n]], length_range_m)
        for i in range(3):
            la, dq = p0[3 + i], p0[9 + i]
            if fixed == f"l_a{i + 1}":
                add(f"dq_a{i + 1}", "direct", dq, bias_range_rad)
            else:
                add(f"lac{i + 1}", "lac", la * math.cos(dq), length_range_m + la * (1 - math.cos(bias_range_rad)))
                add(f"las{i + 1}", "las", la * math.sin(dq), la * math.sin(bias_range_rad) + length_range_m * 0.0)
        dependent = "l_b3" if datum.kind == "mean_length" else None
        for n in ("l_b1", "l_b2", "l_b3"):
            if n != fixed and n != dependent:
                add(n, "direct", p0[IDX[n]], length_range_m)
        self.columns = tuple(cols)
        self.kinds = tuple(kinds)
        self.lower = np.array(lo)
        self.upper = np.array(hi)
        self.dependent = dependent
        self.fixed = fixed
        self.bounds = list(zip(self.lower, self.upper))

    @property
    def n(self) -> int:
        return len(self.columns)

    def to_physical(self, z: np.ndarray) -> np.ndarray:
        """z (..., n) -> physical vectors (..., 12)."""
        z = np.asarray(z, float)
        p = np.broadcast_to(self.p0, z.shape[:-1] + (12,)).copy()
        col = {c: z[..., k] for k, c in enumerate(self.columns)}
        for n in ("y_a2", "x_a3", "y_a3", "l_b1", "l_b2", "l_b3"):
            if n in col:
                p[..., IDX[n]] = col[n]
        for i in range(3):
            if f"lac{i + 1}" in col:
                lac, las = col[f"lac{i + 1}"], col[f"las{i + 1}"]
                p[..., 3 + i] = np.hypot(lac, las)
                p[..., 9 + i] = np.arctan2(las, lac)
            elif f"dq_a{i + 1}" in col:
                p[..., 9 + i] = col[f"dq_a{i + 1}"]
        if self.fixed is not None:
            p[..., IDX[self.fixed]] = self.datum.value
        if self.dependent is not None:
            others = p[..., 3:8].sum(axis=-1)
            p[..., IDX[self.dependent]] = 6.0 * self.datum.value - others
        return p

    def from_physical(self, p: np.ndarray) -> np.ndarray:
        z = []
        for c in self.columns:
            if c.startswith("lac"):
                i = int(c[3]) - 1
                z.append(p[3 + i] * math.cos(p[9 + i]))
            elif c.startswith("las"):
                i = int(c[3]) - 1
                z.append(p[3 + i] * math.sin(p[9 + i]))
            else:
                z.append(p[IDX[c]])
        return np.array(z)
