"""The saturation-aware variant of the position laws (``controller.variant: compensated``).

Same backstepping structure as Theorems 1–2 (Eqs. 16, 17, 27), with four changes, each aimed at
one cause of the breaches measured in issue 9 (tilt clipping, a rate-limited attitude chain,
bang-bang roll, a 2 Hz limit cycle):

1. **Log-type barriers** (Tee, Ge & Tay, Automatica 45(4), 2009) instead of the paper's cubic
   weight.  Per barrier with bound Ω and distance d:

       V_b = ½ Ω² ln(Ω² / (Ω² − d²)),   ∂V_b/∂e = B e,   B = Ω² / (Ω² − d²)

   V_b → ∞ as d → Ω exactly as the paper's ½(Ω d/(Ω − d))², and both are ≈ ½ d² near 0, but the
   local gain ∂(B e)/∂e = Ω²(Ω² + d²)/(Ω² − d²)² is 3.3 at d = 0.6 Ω (cubic: 86) and 12.7 at
   d = 0.8 Ω (cubic: 1625).  The cubic weight's gain is what outran the attitude loop.
2. **Pair weight** c > 0 on the inter-agent barriers: V₁ = Σ_i V_b(e_i; Ω) + c Σ_i Σ_j∈N_i
   V_b(e_i − e_j; Ω_ij), so A_i = ∂V₁/∂e_i = B_i e_i + 2c Σ_j B_ij (e_i − e_j).  Any c > 0 keeps
   V₁ a barrier for every pair (the proof of Th. 2 goes through with c in front of the pair
   terms); c < 1 lowers the differential modes' gain (×(1 + 2c·deg) instead of ×(1 + 2·deg)).
3. **Disturbance observer** on the velocity stage (anti-windup by construction): with the
   *realised* acceleration a_r (from the measured attitude and the last thrust sent),

       v̇ = a_r + d,   ζ̇ = a_r + d̂,   d̂ = ℓ (v − ζ)   ⇒   d̃̇ = ḋ − ℓ d̃   (d̃ = d − d̂)

   d̂ enters the law as −d̂.  The observer integrates measured quantities only, never the
   tracking error, so saturation cannot wind it up; a constant d (steady wind through drag) is
   removed with no steady error.  |d̂| is clamped to ``max_disturbance``.
4. **Command-filtered compensation** (Farrell, Polycarpou, Sharma & Dong, IEEE TAC 54(6), 2009;
   Dong et al., IEEE TSMC-B 42(2), 2012).  The virtual input the vehicle realised, a_r, differs
   from the commanded one w_c (tilt / thrust saturation, attitude-loop lag and rate limits).
   The compensation state

       ξ̇ = −k₂ ξ + (a_r − w_c)

   defines the compensated velocity error z̄ = z − ξ, in which the closed loop is exact:
   ż̄ = −A − k₂ z̄ + d̃ whatever the actuator did.  ξ enters the analysis and the online budget
   below, not the command: the last stage's deficit cannot feed its own virtual input (w_c would
   cancel out), and a barrier on compensated errors e − ξ₁ would need the neighbours' ξ_j, which
   the neighbour message does not carry.  The horizontal command is saturated by
   direction-preserving scaling (no per-angle clipping, which bent the direction and banged the
   roll), and the thrust within [u_min, u_max].

With α = v_d − σ(A) (σ = k₁A, or the saturated V̄ tanh(k₁A/V̄)), z = v − α,
w_c = α̇ − A − k₂ z − d̂ and V = V₁ + ½ Σ z̄² (ė = z̄ + ξ − σ, ż̄ = −A − k₂ z̄ + d̃):

    V̇ = −Σ A σ(A) − k₂ Σ z̄² + Σ A ξ + Σ z̄ d̃                                  (*)
      ≤ Σ max(0, A (ξ − σ(A))) + Σ d̃² / (4 k₂)

so V(t) ≤ V(0) + b(t) + ∫ Σ d̃²/(4k₂), with b(t) = ∫₀ᵗ Σ max(0, A(ξ − σ)) ds computable online
(``ControlOutput.budget``, per vehicle: the fleet's b is the sum).  Every barrier holds while
V(0) + b(t) + (observer term) < V_b at the nearest pole, i.e. as long as what the vehicle failed
to realise (ξ) has not paid for more than the initial distance to the barriers.  Without
saturation or lag (ξ ≡ 0) and constant d (d̃ → 0) this is Theorems 1–2's V̇ ≤ 0.

Units: e [m], ė, v, α, ξ [m/s], A [m], d̂, a_r, w [m/s²]; ENU world.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

from .barrier import GAP_FLOOR

COMPENSATED = "compensated"


class LogAxis(NamedTuple):
    """Position-stage quantities of one axis under the log-type barriers."""

    accel: float    # α̇ − A − k₂ z [m/s²] (before −d̂)
    alpha: float    # α = v_d − k₁ A [m/s]
    A: float        # ∂V₁/∂e_i [m]
    B: float        # tracking barrier weight Ω²/(Ω² − e²) [-]
    margin: float   # smallest (Ω − d)/Ω of this axis [-]
    breached: bool
    V: float        # this vehicle's share of V₁ on this axis: V_b(e_i) + c Σ_j V_b(e_i − e_j) [m²]


def log_axis_law(e: float, e_dot: float, v_d: float, a_d: float,
                 nb_e: Sequence[float], nb_e_dot: Sequence[float],
                 k_pos: float, k_vel: float, omega_track: float, omega_pair: float,
                 pair_weight: float, shaping_speed: float = 0.0) -> LogAxis:
    """α = v_d − k₁A, w = α̇ − A − k₂ z with A = B_i e_i + 2c Σ_j B_ij (e_i − e_j), B = Ω²/(Ω² − d²).

    α̇ analytic (E6): d/dt(B e) = ė Ω²(Ω² + e²)/(Ω² − e²)² for each tracking and pair term.
    The gap Ω − |d| is floored at GAP_FLOOR·Ω as in the cubic law (a breach is flagged, never a
    pole evaluated).
    """
    om2 = omega_track * omega_track
    d = e if e >= 0.0 else -e
    margin = (omega_track - d) / omega_track
    breached = margin <= GAP_FLOOR
    if breached:
        d = omega_track * (1.0 - GAP_FLOOR)
    d2 = d * d
    den = om2 - d2
    b_track = om2 / den
    A = b_track * e
    A_dot = e_dot * b_track * (om2 + d2) / den
    op2 = omega_pair * omega_pair
    two_c = 2.0 * pair_weight
    inv_floor = 1.0 - GAP_FLOOR
    b_prod = 1.0                                # Π_j B_ij: one log for all the pair terms of V
    for e_j, e_dot_j in zip(nb_e, nb_e_dot):
        delta = e - e_j
        dd = delta if delta >= 0.0 else -delta
        if dd >= omega_pair * inv_floor:
            breached = True
            if (omega_pair - dd) / omega_pair < margin:
                margin = (omega_pair - dd) / omega_pair
            dd = omega_pair * inv_floor
            delta = dd if delta >= 0.0 else -dd
        elif omega_pair - dd < margin * omega_pair:
            margin = (omega_pair - dd) / omega_pair
        dd2 = dd * dd
        den = op2 - dd2
        b_pair = op2 / den
        b_prod *= b_pair
        A += two_c * b_pair * delta
        A_dot += two_c * (e_dot - e_dot_j) * b_pair * (op2 + dd2) / den
    V = 0.5 * (om2 * math.log(b_track) + pair_weight * op2 * math.log(b_prod))
    if shaping_speed > 0.0:
        # Saturated shaping: σ(A) = V̄ tanh(k₁A/V̄), |σ| < V̄, σ' = k₁ sech²(k₁A/V̄); A σ(A) ≥ 0 keeps
        # V̇₁'s sign (nested saturation, Teel 1992): the correction speed never exceeds V̄.
        th = math.tanh(k_pos * A / shaping_speed)
        shaping = shaping_speed * th
        shaping_dot = k_pos * (1.0 - th * th) * A_dot
    else:
        shaping = k_pos * A
        shaping_dot = k_pos * A_dot
    alpha = v_d - shaping
    alpha_dot = a_d - shaping_dot
    z = e_dot + shaping                         # z = v − α with v = v_d + ė
    return LogAxis(alpha_dot - A - k_vel * z, alpha, A, b_track, margin, breached, V)


def realised_acceleration(thrust_n: float, euler, mass_kg: float, gravity: float) -> tuple:
    """Acceleration (x, y, z) [m/s²; ENU] that thrust u1 [N] along body +z gives at attitude η (Eq. 4).

    ẍ = u1/m (cφ sθ cψ + sφ sψ),  ÿ = u1/m (cφ sθ sψ − sφ cψ),  z̈ = u1/m cφ cθ − g.
    """
    roll, pitch, yaw = euler[0], euler[1], euler[2]
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    f = thrust_n / mass_kg
    return (f * (cr * sp * cy + sr * sy), f * (cr * sp * sy - sr * cy), f * cr * cp - gravity)


def tilt_scale(u_v3: float, u_v5: float, yaw: float, s_max: float) -> float:
    """Largest λ ∈ (0, 1] with λ·(u_v3, u_v5) inside the tilt limit of Eq. 29 (direction kept).

    With b = u_v3 sψ − u_v5 cψ (= sin φ_d) and a = u_v3 cψ + u_v5 sψ (= cos φ_d sin θ_d):
    |sin φ_d| ≤ s needs λ|b| ≤ s, and |sin θ_d| = |a|/√(1 − b²) ≤ s needs λ²(a² + s²b²) ≤ s².
    """
    s_yaw, c_yaw = math.sin(yaw), math.cos(yaw)
    b = u_v3 * s_yaw - u_v5 * c_yaw
    a = u_v3 * c_yaw + u_v5 * s_yaw
    lam = 1.0
    q = a * a + s_max * s_max * b * b
    if q > s_max * s_max:
        lam = s_max / math.sqrt(q)
    if lam * abs(b) > s_max:
        lam = s_max / abs(b)
    return lam
