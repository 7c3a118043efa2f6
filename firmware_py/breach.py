"""Codes of a controller breach: why a controller went to its safe state (zero torque, latched).

A leaf module: the controllers set :attr:`~firmware_py.controllers.base.Controller.breach` to one of these,
the safety supervisor maps it to its stop reason (:data:`STOP_REASON`) without reading any text.
"""

from __future__ import annotations

#: no breach
NONE = 0
#: a barrier was reached: |z1| ≥ kb1 or |z2| ≥ kb2 (or NaN there), CONTROL.md §3
BARRIER = 1
#: a non-finite measured state reached the controller (θ NaN/Inf: G⁻¹(θ) undefined)
NON_FINITE_STATE = 2
#: the torque demand v came out non-finite
NON_FINITE_DEMAND = 3

#: breach code → the safety supervisor's stop_reason (firmware_py.safety.STOP_REASONS)
STOP_REASON: dict[int, str] = {
    BARRIER: "barrier",
    NON_FINITE_STATE: "non_finite",
    NON_FINITE_DEMAND: "non_finite",
}
