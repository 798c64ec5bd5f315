"""Barrier weights of the paper's BLFs and the typed event raised when a barrier is reached.

B(d) = Ω³ / (Ω − d)³ is the weight that the BLF V = ½ (Ω d / (Ω − d))² puts on the error
(Eqs. 17, 27 for B_i and B_ij, Eq. 30 for B7).  It has a pole at d = Ω: a breached barrier is a
fault, never a value to send to a motor, so every caller floors the gap Ω − d at GAP_FLOOR·Ω
(B ≤ 10⁹) and reports a :class:`BarrierBreach`.
"""
from __future__ import annotations

from dataclasses import dataclass

GAP_FLOOR = 1e-3  # smallest (Ω − d)/Ω at which B is evaluated


@dataclass(frozen=True)
class BarrierBreach:
    """A safe set of the paper left: |e| ≥ Ω (track), |e_i − e_j| ≥ Ω_ij (pair) or ‖e7‖ ≥ Ω7 (attitude)."""

    kind: str            # "track" | "pair" | "attitude"
    axis: str            # "x" | "y" | "z" | "attitude"
    vehicle: int         # vehicle id
    neighbour: int | None  # the other vehicle of a pair barrier
    distance: float      # d [m, or rad for attitude]
    omega: float         # Ω [same unit]
    t_s: float           # mission time [s]

    def __str__(self) -> str:
        who = f"vehicle {self.vehicle}" + (f"–{self.neighbour}" if self.neighbour is not None else "")
        return (f"barrier breach at t={self.t_s:.3f} s: {self.kind} {self.axis} {who}: "
                f"d={self.distance:.4g} ≥ Ω={self.omega:.4g}")
