"""Inverse Prandtl-Ishlinskii feed-forward (Qin et al., ref. [3] of the thesis; ch. 1.2, 7.6.2, Fig. 7-21).

The thesis compares its linearization with "the direct approach of deriving the inverse
Prandtl-Ishlinskii model" (ch. 7.6.2) and names its weakness: a rate-independent inverse is
"limited under low frequency signals since there will be inevitable modeling error at fast
trajectories". It gives no equation; the textbook form used here (Krasnosel'skii-Pokrovskii's
play operator, Kuhnen's analytic inverse of the PI operator) is:

Play operator of threshold r ≥ 0 on a sampled input (exact for a piecewise-monotone input:
the play's value at the end of a monotone segment depends only on the segment's end value)::

    z_k = F_r[u]_k = max(u_k − r, min(u_k + r, z_{k−1}))                               (P1)

PI operator, thresholds 0 = r_0 < r_1 < … < r_{n−1}, weights w_i (the r_0 = 0 play is u itself)::

    Γ[u]_k = Σ_i w_i F_{r_i}[u]_k                                                      (P2)

Analytic inverse, again a PI operator (Kuhnen 2003; Krejčí and Kuhnen 2001), with the partial
sums S_i = Σ_{j≤i} w_j, which must all be positive (the loading curve is increasing)::

    w'_0 = 1/w_0,    w'_i = −w_i / (S_i S_{i−1}),    r'_i = Σ_{j≤i} w_j (r_i − r_j)        (P3)
    z'_i(0) = S_i z_i(0) + Σ_{j>i} w_j z_j(0)          (initial play states)

so that Γ⁻¹[Γ[u]] = u and Γ[Γ⁻¹[y]] = y exactly (up to rounding) for any sampled input: the
composition is tested to 1e-12 on a dense random input (``tests/test_baselines_compared.py``).

Identification (Qin et al. fit the PI to the actuator's voltage-displacement loop): on the twin,
the Fig. 5-1 zigzag that identifies the Preisach model (``references.zigzag``: 0 → 0.25 i → 0 V,
i = 1…10, at 10 V/s, the same recording ``piezo_env.foreign.identification_set`` makes) drives
both actuators with the same command, as the master command does, and the centre laser y0 is
fitted by linear least squares in the weights::

    y0_{k+L} ≈ Σ_i w_i F_{r_i}[u]_k,     r_i = i·max(u)/n,  i = 0…n−1                   (P4)

with n = 10 thresholds equally spaced over the command range (the common choice), plays
starting at 0 (the rest state), and the integer lag L ∈ {0…5} of the smallest residual (the
loop's read-compute-write delay and the amplifier lag; L = 1 on the twin). The fit is the
actuator's static map from DAQ volts to µm: gain, charge divider and loss together, as Qin
et al. identify it, and nothing of the twin's own model is used. The feed-forward is
``u_ff = Γ⁻¹[r]`` (no lead, as ``inverse_preisach``).

Qin et al.'s own "direct inverse" identifies the inverse PI operator directly, fitting
u_k ≈ Γ'[y]_{k+L}; ``identify_pi(..., direct=True)`` does that instead of (P3).

What the PI class can and cannot represent: a PI operator is a Preisach operator whose density
depends only on α − β. The default twin's Everett function, (α − β)(q00 + q10 α + q01 β) with
q10 = −q01, is of that class (a reversible part and a uniform density); its asymmetric
variants (foreign stages, q10 ≠ −q01) are not, and a classical PI cannot fit them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba as nb
import numpy as np

__all__ = ["PIModel", "play", "pi_operator", "pi_operator_py", "play_py", "inverse_weights", "rest_states",
           "identify_pi", "pi_feedforward", "N_PLAYS", "MAX_LAG"]

N_PLAYS = 10
"""Thresholds of the identified PI operator (r_0 = 0 included)."""
MAX_LAG = 5
"""Largest command → laser lag tried by the identification [ticks]."""


@nb.njit(cache=True)
def play(u, r, z0):
    """Play operator (P1) of threshold ``r`` on the sampled input ``u``, initial state ``z0``."""
    out = np.empty(u.shape[0])
    z = z0
    for k in range(u.shape[0]):
        z = max(u[k] - r, min(u[k] + r, z))
        out[k] = z
    return out


@nb.njit(cache=True)
def pi_operator(u, r, w, z0):
    """PI operator (P2): float[n_t] output for thresholds ``r``, weights ``w``, initial states ``z0``."""
    n = r.shape[0]
    z = z0.copy()
    out = np.empty(u.shape[0])
    for k in range(u.shape[0]):
        y = 0.0
        for i in range(n):
            zi = max(u[k] - r[i], min(u[k] + r[i], z[i]))
            z[i] = zi
            y += w[i] * zi
        out[k] = y
    return out


def play_py(u, r: float, z0: float = 0.0) -> list[float]:
    """Plain-Python (P1), the reference of :func:`play`."""
    out, z = [], float(z0)
    for x in u:
        z = max(float(x) - r, min(float(x) + r, z))
        out.append(z)
    return out


def pi_operator_py(u, r, w, z0=None) -> list[float]:
    """Plain-Python (P2), the reference of :func:`pi_operator`."""
    z = [0.0] * len(r) if z0 is None else [float(v) for v in z0]
    out = []
    for x in u:
        y = 0.0
        for i, (ri, wi) in enumerate(zip(r, w)):
            z[i] = max(float(x) - ri, min(float(x) + ri, z[i]))
            y += wi * z[i]
        out.append(y)
    return out


def inverse_weights(r, w, z0=None):
    """(P3): thresholds, weights and initial states of the inverse PI operator.

    :raises ValueError: thresholds not starting at 0 and increasing, or a partial sum of the
        weights ≤ 0 (the loading curve is not increasing: no inverse).
    """
    r = np.asarray(r, dtype=float)
    w = np.asarray(w, dtype=float)
    n = r.size
    if n < 1 or w.shape != (n,) or r[0] != 0.0 or np.any(np.diff(r) <= 0):
        raise ValueError("PI inverse: need thresholds 0 = r_0 < r_1 < … and one weight per threshold")
    s = np.cumsum(w)
    if np.any(s <= 0):
        i = int(np.argmax(s <= 0))
        raise ValueError(f"PI inverse: partial sum S_{i} = {s[i]:.4g} ≤ 0, the loading curve is not increasing")
    z0 = np.zeros(n) if z0 is None else np.asarray(z0, dtype=float)
    wi = np.empty(n)
    wi[0] = 1.0 / w[0]
    wi[1:] = -w[1:] / (s[1:] * s[:-1])
    ri = np.array([np.sum(w[: i + 1] * (r[i] - r[: i + 1])) for i in range(n)])
    zi = np.array([s[i] * z0[i] + np.sum(w[i + 1:] * z0[i + 1:]) for i in range(n)])
    return ri, wi, zi



def rest_states(r, u_lo: float) -> np.ndarray:
    """Play states at rest (input 0 V) after a rise from ``u_lo``: ``max(−r, u_lo + r)``.

    The PI analogue of the Preisach model's rest state (negative saturation at ``u_lo``, then
    the input 0 V: ``Simulator.initial_state``, ``fit_preisach``'s replay): a play of threshold
    r < −u_lo/2 is then at the lower edge of its band (it moves with the next rise), a wider
    one still where the rise from ``u_lo`` left it.
    """
    r = np.asarray(r, dtype=float)
    return np.maximum(-r, u_lo + r)


@dataclass
class PIModel:
    """An identified PI operator Γ (P2), its rest state and its inverse (P3).

    ``forward(u) = Γ[u] − Γ_rest`` [µm] (0 at rest), ``inverse_command(y) = Γ⁻¹[y + Γ_rest]`` [V].

    :ivar r, w: thresholds [V] and weights [µm/V].
    :ivar z0: play states at rest [V] (:func:`rest_states`).
    :ivar lag: command → laser lag of the fit [ticks].
    :ivar rms_nm, max_nm: residual of the fit on the zigzag [nm].
    """

    r: np.ndarray
    w: np.ndarray
    z0: np.ndarray
    lag: int
    rms_nm: float
    max_nm: float
    inverse: tuple = field(repr=False, default=())

    def __post_init__(self):
        if not self.inverse:
            self.inverse = inverse_weights(self.r, self.w, self.z0)

    @property
    def rest_output(self) -> float:
        """Γ at rest, Σ w_i z0_i [µm] (subtracted so that the model reads 0 at rest)."""
        return float(np.dot(self.w, self.z0))

    def forward(self, u) -> np.ndarray:
        """Γ[u] − Γ_rest [µm] for the command ``u`` [V] from rest."""
        return pi_operator(np.ascontiguousarray(u, dtype=float), self.r, self.w, self.z0) - self.rest_output

    def inverse_command(self, y_um) -> np.ndarray:
        """Γ⁻¹[y + Γ_rest] [V]: the command that gives the displacement ``y_um`` under the model."""
        ri, wi, zi = self.inverse
        return pi_operator(np.ascontiguousarray(y_um, dtype=float) + self.rest_output, ri, wi, zi)

    def as_dict(self) -> dict:
        return {"thresholds_v": self.r.tolist(), "weights_um_per_v": self.w.tolist(), "rest_states_v": self.z0.tolist(),
                "lag_ticks": self.lag, "fit_rms_nm": self.rms_nm, "fit_max_nm": self.max_nm}


def identify_pi(sim=None, *, seed: int = 0, n: int = N_PLAYS, recording=None, u_lo: float | None = None,
                max_lag: int = MAX_LAG) -> PIModel:
    """Fit (P4) on the twin's identification zigzag (or on ``recording = (u [V], y0 [µm])``).

    :param sim: the twin (default ``Simulator()``); the zigzag drives both actuators.
    :param u_lo: lower edge of the relay plane [V] for the rest state (default the twin's
        ``hysteresis.u_lo``, −2 V).
    :raises ValueError: bad recording, or a fit whose loading curve is not increasing (no inverse).
    """
    from piezo_env import Simulator, references

    sim = sim if sim is not None else Simulator()
    if recording is None:
        zz = references.zigzag()
        res = sim.open_loop(zz.values, zz.values, seed=seed, name="zigzag")
        u, y = zz.values, res.signals["y0_meas"]
    else:
        u, y = (np.asarray(a, dtype=float) for a in recording)
    if u.shape != y.shape or u.ndim != 1 or u.size < 4 * n or not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError(f"identify_pi: u and y0 must be finite 1-D arrays of one length >= {4 * n}")
    span = float(np.max(u))
    if not span > 0:
        raise ValueError("identify_pi: the command never rises above 0 V")
    u_lo = sim.u_lo if u_lo is None else float(u_lo)
    r = span * np.arange(n) / n
    z0 = rest_states(r, u_lo)
    X = _plays_from(np.ascontiguousarray(u), r, z0)
    X = X - z0[None, :]  # relative to rest: the model reads 0 at rest
    best = None
    for lag in range(max_lag + 1):
        Xl, yl = X[: u.size - lag], y[lag:]
        w, *_ = np.linalg.lstsq(Xl, yl, rcond=None)
        res = yl - Xl @ w
        rms = float(np.sqrt(np.mean(res**2)))
        if best is None or rms < best[0]:
            best = (rms, lag, w, float(np.max(np.abs(res))))
    rms, lag, w, mx = best
    return PIModel(r, w, z0, lag, 1e3 * rms, 1e3 * mx)


@nb.njit(cache=True)
def _plays_from(u, r, z0):
    """Every play's output from the states ``z0``, float[n_t, n] (the regressors of (P4))."""
    n = r.shape[0]
    out = np.empty((u.shape[0], n))
    z = z0.copy()
    for k in range(u.shape[0]):
        for i in range(n):
            z[i] = max(u[k] - r[i], min(u[k] + r[i], z[i]))
            out[k, i] = z[i]
    return out


def pi_feedforward(model: PIModel, r_um) -> np.ndarray:
    """Feed-forward command u_ff = Γ⁻¹[r] [V] for the reference ``r_um`` [µm]."""
    r = np.asarray(r_um, dtype=float)
    if r.ndim != 1 or not np.all(np.isfinite(r)):
        raise ValueError("r_um must be a 1-D array of finite positions [µm]")
    return model.inverse_command(r)
