"""Thin Python around the kernel: pack parameters, draw seeded noise, run, unpack.

>>> from piezo_env import Simulator, Gains, references
>>> sim = Simulator()
>>> res = sim.run(references.sine(30.0), Gains(), seed=0)
>>> round(res.metrics["error_std_nm"]["b"], 1) > 0
True
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .control.controller import NCS, controller_reset
from .control.gains import KI, KP, NG, SYNC_MODE, SYNC_OFF, GainSchedule, Gains, GainError
from .hysteresis.everett import KIND_POLY, KIND_TABLE, tabulate
from .hysteresis.preisach import MAXD, preisach_reset, preisach_step
from . import layout as L
from .loop.batch import KernelBatch
from .metrics import new_accumulators, summarize
from .params import TwinParams, fold_effects
from .plant.amplifier import bandwidth_hz, lag_coefficient, load_capacitance_uF
from .plant.effects import pack_effects
from .plant.mechanics import plant_coefficients
from .plant.sensing import daq_lsb
from .references import Reference
from .hysteresis.preisach import relax_coefficient



@dataclass
class Result:
    """One stage's run: metrics dict and (if recorded) the signals of :data:`layout.SIGNALS`."""

    metrics: dict
    signals: dict[str, np.ndarray] | None
    reference: Reference
    gains: GainSchedule
    seed: int

    @property
    def t(self) -> np.ndarray:
        return self.reference.t


class Simulator:
    """The twin of the dual-actuator stage with the thesis controller.

    :param params: twin parameters (defaults: the calibrated twin); diagnosis findings in
        ``effects.*`` are folded into the kernel's keys (:func:`fold_effects`).
    :param charge_feedback: ``None`` (the thesis: the controller reads the laser) or
        ``(K0, C0, K1, C1)``: the controller reads ``K_i·V_e,i + C_i`` [µm] from the charge
        capacitor instead (charge feedback, Chen et al.; ``baselines.charge_feedback``). The
        metrics still score the laser, the true position.
    :param controller_coeffs: Everett coefficients float[2, 10] of the controller's Preisach
        model per axis. Default: the hysteretic part of the twin's own rate-independent
        loss, i.e. its coefficients with the reversible term q00 set to 0. The compensator
        targets the variation ΔS⁺ of the Preisach area (ch. 6.1.2), which only the
        off-diagonal relays (α > β) have; the reversible, diagonal part is a linear gain that
        belongs to ψ (docs/MODEL.md, "Compensator model").
    """

    def __init__(self, params: TwinParams | None = None, controller_coeffs: np.ndarray | None = None,
                 charge_feedback=None):
        self.params = fold_effects(params) if params is not None else TwinParams()
        if charge_feedback is not None:
            cf = np.asarray(charge_feedback, dtype=float)
            if cf.shape != (4,) or not np.all(np.isfinite(cf)) or cf[0] == 0.0 or cf[2] == 0.0:
                raise ValueError("charge_feedback must be four finite numbers (K0 [µm/V], C0 [µm], K1 [µm/V], C1 [µm]) "
                                 f"with K0, K1 != 0, got {charge_feedback!r}")
            charge_feedback = tuple(float(x) for x in cf)
        self.charge_feedback = charge_feedback
        p = self.params
        self.ts = p.ts
        self.B, self.A = plant_coefficients(p)
        q = np.asarray(p["hysteresis.coeffs"], dtype=float)
        # both actuators share one Everett function; the kernel scales actuator 1's output by
        # hysteresis.scale_1 (a Preisach output is linear in its Everett function)
        self.plant_coeffs = np.stack([q, q])
        if controller_coeffs is None:
            controller_coeffs = np.stack([q, q * p["hysteresis.scale_1"]])
            controller_coeffs[:, 0] = 0.0
        self.controller_coeffs = np.asarray(controller_coeffs, dtype=float).reshape(2, 10)
        if not np.all(np.isfinite(self.controller_coeffs)):
            raise ValueError("controller_coeffs contain NaN or inf")
        self.u_lo, self.u_hi = p["hysteresis.u_lo"], p["hysteresis.u_hi"]
        if p["hysteresis.kind"] == "table":
            self.hkind = KIND_TABLE
            n = p["hysteresis.table_n"]
            self.htable, self.h = tabulate(KIND_POLY, q, self.u_lo, self.u_hi, n)
        else:
            self.hkind = KIND_POLY
            self.htable = np.zeros((1, 1))
            self.h = 1.0
        self.P = self._stage_vector()

    # -- packing --------------------------------------------------------
    def _stage_vector(self) -> np.ndarray:
        p = self.params
        P = np.zeros(L.NP)
        P[L.P_AMP_GAIN] = p["amplifier.gain"]
        P[L.P_VMIN], P[L.P_VMAX] = p["amplifier.v_min"], p["amplifier.v_max"]
        c_load = load_capacitance_uF(p["charge.c_p_uF"], p["charge.n_parallel"], p["charge.c_e_uF"])
        self.amp_bandwidth_hz = bandwidth_hz(p["amplifier.r_out_ohm"], c_load, p["amplifier.bw_max_hz"])
        P[L.P_ABW] = lag_coefficient(self.amp_bandwidth_hz, self.ts)
        P[L.P_SLEW_STEP] = p["amplifier.slew_v_per_ms"] * 1e3 * self.ts
        P[L.P_CP2] = p["charge.c_p_uF"] * p["charge.n_parallel"]
        P[L.P_CE] = p["charge.c_e_uF"]
        P[L.P_TEM2] = p["charge.t_em"] * p["charge.n_parallel"]
        P[L.P_RELAX_A] = relax_coefficient(p["hysteresis.relax_tau_ms"] * 1e-3, self.ts)
        P[L.P_HSCALE1] = p["hysteresis.scale_1"]
        P[L.P_HKIND] = self.hkind
        P[L.P_HU_LO], P[L.P_HU_HI], P[L.P_HH] = self.u_lo, self.u_hi, self.h
        P[L.P_DAQ_LSB] = daq_lsb(p["sensing.daq_bits"], p["sensing.daq_range_v"])
        P[L.P_DAQ_RANGE] = p["sensing.daq_range_v"]
        P[L.P_LASER_RES] = p["sensing.laser_resolution_nm"] * 1e-3
        P[L.P_TRAVEL] = p["mechanics.travel_um"]
        d = p["timing.extra_delay_samples"]
        if d > L.DMAX:
            raise ValueError(f"timing.extra_delay_samples = {d}: at most {L.DMAX}")
        P[L.P_DELAY] = d
        P[L.P_OBS_CP], P[L.P_OBS_CE], P[L.P_OBS_TEM] = p["charge.c_p_uF"], p["charge.c_e_uF"], p["charge.t_em"]
        P[L.P_CKIND] = KIND_POLY
        P[L.P_CU_LO], P[L.P_CU_HI], P[L.P_CH] = self.u_lo, self.u_hi, 1.0
        pack_effects(p, self.ts, P[L.P_CP2], P[L.P_CE], P)
        if self.charge_feedback is not None:
            P[L.P_FB_CHARGE] = 1.0
            P[L.P_FB_K0], P[L.P_FB_C0], P[L.P_FB_K1], P[L.P_FB_C1] = self.charge_feedback
        return P

    def initial_state(self, n: int):
        """Fresh (fs, cs, stk, pre, meta, m) for n stages at rest."""
        fs = np.zeros((n, L.NFS))
        cs = np.zeros((n, NCS))
        stk = np.zeros((n, 4, MAXD))
        pre = np.zeros((n, 4, MAXD))
        meta = np.zeros((n, 4, 2), dtype=np.int64)
        for s in range(n):
            for i in range(2):
                preisach_reset(stk[s, i], pre[s, i], meta[s, i], self.u_lo)
                fs[s, L.FS_H0 + i] = preisach_step(stk[s, i], pre[s, i], meta[s, i], 0.0, self.hkind,
                                                   self.plant_coeffs[i], self.htable, self.u_lo, self.u_hi, self.h)
            controller_reset(cs[s], stk[s, 2:4], pre[s, 2:4], meta[s, 2:4], KIND_POLY, self.controller_coeffs,
                             np.zeros((1, 1)), self.u_lo, self.u_hi, 1.0)
        return fs, cs, stk, pre, meta, new_accumulators(n)

    def noise(self, n_ticks: int, seed) -> np.ndarray:
        """Seeded noise float64[n_ticks, 4]: laser A, B [µm], V_e0, V_e1 [V]."""
        rng = np.random.default_rng(seed)
        out = np.empty((n_ticks, L.NNOISE))
        out[:, :2] = rng.normal(0.0, self.params["sensing.laser_noise_nm"] * 1e-3, (n_ticks, 2))
        out[:, 2:] = rng.normal(0.0, self.params["sensing.ai_noise_v"], (n_ticks, 2))
        return out

    # -- running --------------------------------------------------------
    def run(self, reference: Reference, gains: Gains | GainSchedule, seed: int = 0, record: bool = True,
            u_ff=None) -> Result:
        """Run one episode of the closed loop (or open loop for a voltage reference).

        :param u_ff: optional feed-forward command [V] per tick, added to each axis's command
            before its compensator: float[n_t] (both actuators) or float[n_t, 2] (per actuator),
            e.g. an inverse-hysteresis feed-forward (``baselines.inverse``).
        """
        return self.run_batch([reference], [gains], [seed], record=record,
                              u_ff=None if u_ff is None else [u_ff])[0]

    def open_loop(self, u0, u1, seed: int = 0, *, name: str = "open_loop") -> Result:
        """The twin driven open loop with DAQ commands ``u0``, ``u1`` [V] per tick (one per actuator).

        No outer PI and no sync; the compensation off (``Gains(compensation=False)``): the
        thesis's identification runs (ch. 4.3, 5.2: one actuator at a time, the other at 0 V).
        The signals are those of :meth:`run` (``layout.SIGNALS``; ``u0``, ``u1`` the commands
        before the DAQ).
        """
        u0 = np.asarray(u0, dtype=float)
        u1 = np.asarray(u1, dtype=float)
        if u0.ndim != 1 or u0.shape != u1.shape or u0.size < 2:
            raise ValueError(f"u0 and u1 must be 1-D arrays of one length >= 2 [V], got shapes {u0.shape} and {u1.shape}")
        if not (np.all(np.isfinite(u0)) and np.all(np.isfinite(u1))):
            raise ValueError("u0/u1 contain NaN or inf")
        from .references import from_array

        ref = from_array(np.zeros(u0.size), kind="voltage", name=name, fs=1.0 / self.ts)
        return self.run(ref, Gains(compensation=False), seed=seed, u_ff=np.column_stack([u0, u1]))

    def open_loop_axis(self, reference: Reference | np.ndarray, axis: int, seed: int = 0) -> Result:
        """Open loop with ``reference`` [V] on actuator ``axis`` (0 or 1) and 0 V on the other."""
        if axis not in (0, 1):
            raise ValueError(f"axis = {axis!r}: must be 0 or 1")
        u = np.asarray(reference.values if isinstance(reference, Reference) else reference, dtype=float)
        z = np.zeros_like(u)
        name = reference.name if isinstance(reference, Reference) else "open_loop"
        return self.open_loop(u, z, seed, name=name) if axis == 0 else self.open_loop(z, u, seed, name=name)

    def run_batch(self, references: Sequence[Reference], gains: Sequence[Gains | GainSchedule],
                  seeds: Sequence[int], record: bool = False, u_ff=None) -> list[Result]:
        """Run independent stages in one kernel call (all references must have the same length)."""
        n = len(references)
        if not (len(gains) == len(seeds) == n) or n == 0:
            raise ValueError(f"need as many gains ({len(gains)}) and seeds ({len(seeds)}) as references ({n}), n > 0")
        nt = references[0].n
        if any(ref.n != nt for ref in references):
            raise ValueError("all references of a batch must have the same number of samples")
        for ref in references:
            if abs(ref.sample_rate_hz - 1.0 / self.ts) > 1e-9:
                raise ValueError(f"reference {ref.name} is sampled at {ref.sample_rate_hz} Hz, the twin at {1 / self.ts} Hz")
        scheds = [g if isinstance(g, GainSchedule) else GainSchedule.constant(g) for g in gains]
        starts = scheds[0].arrays(nt)[0]
        seg_gains = np.empty((n, starts.size, NG))
        for s, sc in enumerate(scheds):
            st, gv = sc.arrays(nt)
            if not np.array_equal(st, starts):
                raise GainError("all stages of a batch must share the schedule's start ticks")
            seg_gains[s] = gv
        kb = KernelBatch(self, n, nt, record=record)
        for s, ref in enumerate(references):
            kb.mask[s] = ref.mask
            if ref.kind == "voltage":
                kb.uff[s] = ref.values[:, None]
                for j in range(seg_gains.shape[1]):  # open loop: the reference is the command,
                    seg_gains[s, j, KP] = 0.0        # no outer PI and no sync (the compensator stays as set)
                    seg_gains[s, j, KI] = 0.0
                    seg_gains[s, j, SYNC_MODE] = SYNC_OFF
            else:
                kb.r[s] = ref.values
            if u_ff is not None and u_ff[s] is not None:
                ff = np.asarray(u_ff[s], dtype=float)
                if ff.shape == (nt,):
                    ff = ff[:, None]
                elif ff.shape != (nt, 2):
                    raise ValueError(f"u_ff[{s}] must be {nt} voltages [V] (both actuators) or [{nt}, 2] (per "
                                     f"actuator), got shape {ff.shape}")
                if not np.all(np.isfinite(ff)):
                    raise ValueError(f"u_ff[{s}] contains NaN or inf")
                kb.uff[s] += ff
            kb.set_noise(s, seeds[s])
        kb.set_schedule(starts, seg_gains)
        kb.advance(0, nt)
        results = []
        for s in range(n):
            sig = kb.signals(s) if record else None
            results.append(Result(summarize(kb.m[s]), sig, references[s], scheds[s], int(seeds[s])))
        return results
