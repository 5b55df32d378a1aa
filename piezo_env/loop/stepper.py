"""Per-tick controller API for the real-time loop on any backend (``hardware/realtime.py``).

:class:`ControllerStepper` holds the controller state in the same arrays the kernel
uses and calls the same compiled :func:`~piezo_env.control.controller.controller_tick`,
so a hardware loop runs exactly the code the twin was tuned with. One call costs a few
microseconds, far inside the 200 µs period (Fig. 2-15).
"""

from __future__ import annotations

import math

import numpy as np

from ..control.controller import NCS, controller_reset, controller_tick
from ..control.gains import Gains
from ..hysteresis.everett import KIND_POLY
from ..hysteresis.preisach import MAXD


class ControllerStepper:
    """The thesis controller, one tick at a time.

    :param controller_coeffs: float[2, 10] Everett coefficients of the model per axis
        (e.g. ``Simulator().controller_coeffs``).
    :param u_lo, u_hi: Preisach plane of the model [V, DAQ-referred].
    :param gains: initial gains; change them at any tick with :meth:`set_gains`.
    """

    def __init__(self, controller_coeffs, u_lo: float, u_hi: float, gains: Gains | None = None):
        self.coeffs = np.ascontiguousarray(np.asarray(controller_coeffs, dtype=float).reshape(2, 10))
        self.u_lo, self.u_hi = float(u_lo), float(u_hi)
        self.cs = np.zeros(NCS)
        self.stk = np.zeros((2, MAXD))
        self.pre = np.zeros((2, MAXD))
        self.meta = np.zeros((2, 2), dtype=np.int64)
        self._table = np.zeros((1, 1))
        self._out = np.zeros(5)
        self.set_gains(gains or Gains())
        self.reset()

    @classmethod
    def from_simulator(cls, sim, gains: Gains | None = None) -> "ControllerStepper":
        return cls(sim.controller_coeffs, sim.u_lo, sim.u_hi, gains)

    def reset(self) -> None:
        controller_reset(self.cs, self.stk, self.pre, self.meta, KIND_POLY, self.coeffs, self._table,
                         self.u_lo, self.u_hi, 1.0)

    def set_gains(self, gains: Gains) -> None:
        self.g = gains.vector()

    def step(self, y0_um: float, y1_um: float, r_um: float, u_ff_v: float = 0.0,
             u_ff1_v: float | None = None) -> tuple[float, float]:
        """Measured positions and reference [µm] → DAQ commands (u0, u1) [V].

        :param u_ff_v: feed-forward of actuator 0 [V] (of both when ``u_ff1_v`` is None).
        :param u_ff1_v: feed-forward of actuator 1 [V] (a per-axis open-loop drive).
        """
        if u_ff1_v is None:
            u_ff1_v = u_ff_v
        for name, v in (("y0_um", y0_um), ("y1_um", y1_um), ("r_um", r_um), ("u_ff_v", u_ff_v), ("u_ff1_v", u_ff1_v)):
            if not math.isfinite(v):
                raise ValueError(f"{name} = {v}: a non-finite measurement must stop the loop, not reach the actuator")
        controller_tick(float(y0_um), float(y1_um), float(r_um), float(u_ff_v), float(u_ff1_v), self.g, self.cs,
                        self.stk, self.pre, self.meta, KIND_POLY, self.coeffs, self._table, self.u_lo, self.u_hi, 1.0,
                        self._out)
        return float(self._out[0]), float(self._out[1])

    @property
    def last(self) -> dict:
        """The last tick's u0, u1, u_ctrl, u_cmp0, u_cmp1 [V]."""
        return dict(zip(("u0", "u1", "u_ctrl", "u_cmp0", "u_cmp1"), map(float, self._out)))
