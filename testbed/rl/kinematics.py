"""Kinematic bicycle model of the ego vehicle (front steer, rear drive), as in the paper's decoder section.

Conventions (the RSU frame of ``testbed.twin.frame``: x east, y north, metres, yaw radians
counter-clockwise from +x wrapped to (-pi, pi]):

- the state's ``(x, y)`` is the midpoint of the wheelbase ``(x_m, y_m)``, which we identify
  with the object centre of the state vector ``s = [c, l, w, x, y, yaw, v, v_lon, v_lat]``;
- ``v`` is the rear-axle speed ``v_r`` (signed: negative is reversing); the control is
  ``(v_r, delta)`` with ``delta`` the front steering angle (positive = left);
- the rear axle lies at ``x_r = x_m - l/2 cos(psi)``, ``y_r = y_m - l/2 sin(psi)`` (eq. D2);
  it moves along the heading (eq. D6) and the yaw rate is ``v_r tan(delta) / l`` (eq. D8).

``KinematicBicycle.step`` integrates these equations *exactly* for a control held constant
over ``dt``: the rear axle runs on a circular arc (a straight line when the yaw rate is 0),
written in chord form ``v dt sinc(h)`` along ``psi + h`` with ``h = yaw_rate dt / 2`` so that it
is exact and well-conditioned at any yaw rate, including zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from testbed.twin.frame import wrap_angle

#: wheelbase of a mid-size passenger car, metres (the CAV of the paper is a car of this class)
L_BASE_M = 2.7
#: steering limit at the front wheels, radians (~35 deg, a passenger car's lock)
MAX_STEER_RAD = 0.61
#: a car's comfortable-to-firm longitudinal limits, m/s^2 (the model caps the speed jump per step)
MAX_ACCEL_MPS2 = 3.0
MAX_DECEL_MPS2 = 6.0

__all__ = ["BicycleState", "KinematicBicycle", "state_vector", "L_BASE_M", "MAX_STEER_RAD",
           "MAX_ACCEL_MPS2", "MAX_DECEL_MPS2"]


@dataclass
class BicycleState:
    """Pose and speed of the ego vehicle in the RSU frame.

    ``x, y``: wheelbase midpoint (= the state vector's object centre), metres.
    ``yaw``: heading, radians in (-pi, pi]. ``v``: rear-axle speed v_r, m/s, signed.
    ``yaw_rate``: rad/s of the last step (``KinematicBicycle.step`` sets it); it is what makes
    the midpoint's sideways velocity ``l/2 * yaw_rate`` known to ``state_vector``.
    """

    x: float
    y: float
    yaw: float
    v: float
    yaw_rate: float = 0.0


class KinematicBicycle:
    """Front-steer, rear-drive kinematic bicycle with steering and longitudinal limits.

    ``max_accel_mps2`` caps how fast |v| may grow per step and ``max_decel_mps2`` how fast it
    may shrink (``math.inf`` disables either); the commanded speed then holds for the whole
    step (zero-order hold), which keeps the arc integration exact.
    """

    def __init__(self, l_base_m: float = L_BASE_M, max_steer_rad: float = MAX_STEER_RAD,
                 max_accel_mps2: float = MAX_ACCEL_MPS2, max_decel_mps2: float = MAX_DECEL_MPS2) -> None:
        if not l_base_m > 0:
            raise ValueError(f"l_base_m {l_base_m!r}: must be > 0")
        if not 0 < max_steer_rad < math.pi / 2:
            raise ValueError(f"max_steer_rad {max_steer_rad!r}: must be in (0, pi/2)")
        if not (max_accel_mps2 > 0 and max_decel_mps2 > 0):
            raise ValueError("max_accel_mps2 and max_decel_mps2 must be > 0 (math.inf for no limit)")
        self.l_base_m = float(l_base_m)
        self.max_steer_rad = float(max_steer_rad)
        self.max_accel_mps2 = float(max_accel_mps2)
        self.max_decel_mps2 = float(max_decel_mps2)

    def clamp_steer(self, delta: float) -> float:
        m = self.max_steer_rad
        return m if delta > m else (-m if delta < -m else float(delta))

    def limit_speed(self, v_now: float, v_cmd: float, dt: float) -> float:
        """The speed actually reached in one step of ``dt`` from ``v_now`` towards ``v_cmd``."""
        dv = v_cmd - v_now
        speeding_up = (dv > 0) == (v_now > 0) or v_now == 0.0
        cap = (self.max_accel_mps2 if speeding_up else self.max_decel_mps2) * dt
        return v_now + max(-cap, min(cap, dv))

    def step(self, state: BicycleState, v_r: float, delta: float, dt: float) -> BicycleState:
        """The state after holding ``(v_r, delta)`` for ``dt`` seconds (exact arc of the rear axle)."""
        l = self.l_base_m
        v = self.limit_speed(state.v, float(v_r), dt)
        omega = v * math.tan(self.clamp_steer(delta)) / l
        psi = state.yaw
        c, s = math.cos(psi), math.sin(psi)
        x_r = state.x - 0.5 * l * c
        y_r = state.y - 0.5 * l * s
        h = 0.5 * omega * dt
        sinc = 1.0 - h * h / 6.0 if abs(h) < 1e-4 else math.sin(h) / h
        chord = v * dt * sinc
        x_r += chord * math.cos(psi + h)
        y_r += chord * math.sin(psi + h)
        psi_new = float(wrap_angle(psi + omega * dt))
        return BicycleState(x_r + 0.5 * l * math.cos(psi_new), y_r + 0.5 * l * math.sin(psi_new), psi_new, v, omega)

    def velocity_of(self, state: BicycleState, delta: float) -> tuple[float, float, float]:
        """``(v_x, v_y, yaw_rate)`` of the wheelbase midpoint at speed ``state.v`` and steering ``delta``.

        Eq. D3 with D6: ``x_m' = v_r cos psi - (l psi'/2) sin psi``, ``y_m' = v_r sin psi + (l psi'/2) cos psi``.
        """
        v = state.v
        omega = v * math.tan(self.clamp_steer(delta)) / self.l_base_m
        c, s = math.cos(state.yaw), math.sin(state.yaw)
        half = 0.5 * self.l_base_m * omega
        return v * c - half * s, v * s + half * c, omega

    def at_rest(self, state: BicycleState) -> BicycleState:
        """The same pose with zero speed and yaw rate (for resets)."""
        return replace(state, v=0.0, yaw_rate=0.0)


def state_vector(state: BicycleState, length: float, width: float, category_code: int,
                 l_base_m: float = L_BASE_M) -> np.ndarray:
    """The paper's ``s = [c, l, w, x, y, yaw, v, v_lon, v_lat]`` of the ego, float64 (9,).

    The velocity is the midpoint's: ``v_lon = v_r`` along the heading and ``v_lat = l/2 *
    yaw_rate`` to the left (the midpoint sweeps sideways when the car turns); ``v`` is its
    magnitude, as for every other object of a frame.
    """
    v_lon = float(state.v)
    v_lat = 0.5 * l_base_m * float(state.yaw_rate)
    return np.array([float(category_code), length, width, state.x, state.y, float(wrap_angle(state.yaw)),
                     math.hypot(v_lon, v_lat), v_lon, v_lat], dtype=float)
