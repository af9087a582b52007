"""The measured state of the controller from wheel feedback and the optional pose source.

η1, η2 come from wheel speeds (encoders see η1 = mean θ̇_i and
η2 = (θ̇3 + θ̇4 − θ̇1 − θ̇2)/(4b)); encoders cannot see the lateral slip η3.
With a fresh localization sample, pose and η3 = v_lat/r are taken from it; without
one, the pose is dead-reckoned with q̇ = G(q)η (5) and η3 is integrated from the
model (6), M*η̇ = B*u − C*η − F*, with the torques last applied.
"""

from __future__ import annotations

from dataclasses import dataclass

from ssmp_ctrl.core.controller import Measurement
from ssmp_ctrl.core.friction import FRICTION_MODELS
from ssmp_ctrl.core.model import InertiaStar, eta_dot, pose_rates
from ssmp_ctrl.params import Friction, Platform


@dataclass(frozen=True)
class Localization:
    """One sample of the external pose source: world pose and body velocities (SI)."""

    x_m: float
    y_m: float
    phi_rad: float
    v_lat_mps: float


class StateEstimator:
    """Pose and η for the controller, one `update` per control cycle."""

    def __init__(self, platform: Platform, friction: Friction, initial: tuple[float, float, float]):
        self.platform = platform
        self.friction = friction
        self._friction_star = FRICTION_MODELS[friction.model]
        self.M_star = InertiaStar.of(platform)
        self.x, self.y, self.phi = initial
        self.eta3 = 0.0

    def locate(self, loc: Localization) -> None:
        """Take the pose of an accepted localization sample now (between updates: the
        next sample's plausibility is judged against it, and the next update starts
        from it)."""
        self.x, self.y, self.phi = loc.x_m, loc.y_m, loc.phi_rad

    def update(
        self,
        wheel_speeds_rad_s: tuple[float, float, float, float],
        loc: Localization | None,
        side_torques_Nm: tuple[float, float],
        dt: float,
    ) -> Measurement:
        """The measurement at this cycle; `dt` is the time since the previous update."""
        p = self.platform
        w1, w2, w3, w4 = wheel_speeds_rad_s
        eta1 = 0.25 * (w1 + w2 + w3 + w4)
        eta2 = (w3 + w4 - w1 - w2) / (4 * p.b)
        if loc is not None:
            self.x, self.y, self.phi = loc.x_m, loc.y_m, loc.phi_rad
            self.eta3 = loc.v_lat_mps / p.r
        else:
            eta = (eta1, eta2, self.eta3)
            x_dot, y_dot, phi_dot, _, _ = pose_rates(p, self.phi, eta)
            self.x += x_dot * dt
            self.y += y_dot * dt
            self.phi += phi_dot * dt
            F = self._friction_star(p, self.friction, eta)
            self.eta3 += eta_dot(p, self.M_star, eta, F, *side_torques_Nm)[2] * dt
        return Measurement(self.x, self.y, self.phi, (eta1, eta2, self.eta3))
