"""The compared baselines' whole-episode loop: one compiled loop for ``baselines/ccc.py``,
``baselines/fuzzy.py``, ``baselines/dob.py`` and ``baselines/liu.py``, and the ``run_batch`` the
four share.

The kernel (``piezo_env/loop/kernel.py``) has one tracking loop on y0 and the thesis's sync PI;
Koren's cross-coupled controller (two tracking loops), the fuzzy sync unit, Yi's disturbance
observer and Liu's hybrid observer need another controller in the loop. :func:`_run_stage` is the
kernel's loop, with the very plant calls of ``plant/tick.py`` and the kernel's metric
accumulators, and a controller chosen by ``law``:

* ``LAW_THESIS`` (0): the thesis's ``controller_core`` with ``g_thesis`` (reproduces
  ``Simulator.run`` bit for bit, tested in the baselines' tests);
* ``LAW_KOREN`` (1): :func:`baselines.ccc.koren_core` with the first ``NKG`` entries of ``g_law``;
* ``LAW_FUZZY`` (2): :func:`baselines.fuzzy.fuzzy_core` with the first ``NFG`` entries of ``g_law``;
* ``LAW_DOB`` (3): :func:`baselines.dob.dob_core` with the first ``NDG`` entries of ``g_law`` and
  P0⁻¹ (``inv_b``, ``inv_a``; 1-element dummies for the other laws); both actuators get its c;
* ``LAW_LIU`` (4): :func:`baselines.liu.liu_core` with the first ``NHG`` entries of ``g_law`` and
  this clock's V_e readings (``plant_sense``'s ai0, ai1 through ``daq_convert``).

``g_law`` has ``NLG = max(NKG, NFG, NDG, NHG)`` entries (a shorter vector zero-padded by
:func:`law_gains`) and the law's state ``ks`` ``NLS = max(NKS, NFS, NST, NHS)`` entries (a shorter
initial state zero-padded by :func:`run_stage`); one loop, so one compile. Koren's, the fuzzy and
Liu's law's states are carried in the loop as one tuple of their ``NTS`` = 9 floats (numba needs
one type for it, so all must keep that length) and stored back into ``ks`` at the end; the DOB's
``dob_core`` updates ``ks`` in place (its first ``NST`` entries) instead.

:func:`run_batch` holds what every law's run shares: the checks of the references, the
feed-forward, the law per stage (the law's gains type, or a thesis ``Gains``), the noise and the
metric mask. :func:`run_koren`, :func:`run_fuzzy`, :func:`run_dob` and :func:`run_liu` call it with
their law, gains type and initial law state, with the arguments of ``Simulator.run_batch``.

Imports: this module imports the four law modules (their gains, cores and rest states); they do
not import it, nor one another's loop.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from piezo_env import layout as L
from piezo_env.control.controller import CS_F1_0, CS_F1_1, CS_INTEG, CS_PREV0, CS_PREV1, CS_SYNC, CS_YF, controller_core
from piezo_env.control.gains import GainError, Gains
from piezo_env.control.observer import observe_u_remain
from piezo_env.metrics import metrics_add, metrics_load, metrics_store, metrics_tick, summarize
from piezo_env.plant.sensing import daq_convert
from piezo_env.plant.tick import PlantState, load_state, plant_advance, plant_constants, plant_position, plant_sense, store_state

from . import ccc, dob, fuzzy, liu
from .ccc import NKG, NKS, koren_core
from .dob import NDG, NST, dob_core
from .fuzzy import NFG, NFS, fuzzy_core
from .liu import NHG, NHS, liu_core

__all__ = ["LAW_THESIS", "LAW_KOREN", "LAW_FUZZY", "LAW_DOB", "LAW_LIU", "NLG", "NLS", "law_gains", "run_stage",
           "run_batch", "run_koren", "run_fuzzy", "run_dob", "run_liu"]

LAW_THESIS, LAW_KOREN, LAW_FUZZY, LAW_DOB, LAW_LIU = 0, 1, 2, 3, 4
#: length of the law gain vector g_law and of the law state ks
NLG = max(NKG, NFG, NDG, NHG)
NLS = max(NKS, NFS, NST, NHS)
#: length of the tuple that carries Koren's, the fuzzy and Liu's law's state in the loop
NTS = 9
# the tuple laws' states are carried in one 9-float tuple in the loop (numba needs one type for it)
assert NKS == NFS == NHS == NTS, "the loop's law-state tuple is 9 floats; widen it with the states"
#: the P0⁻¹ arguments of the laws other than LAW_DOB (unread)
NO_INVERSE = np.zeros(1)


def law_gains(vector=None) -> np.ndarray:
    """A law's gain vector zero-padded to ``NLG`` entries (zeros for ``None``, the thesis law)."""
    g = np.zeros(NLG)
    if vector is not None:
        v = np.asarray(vector, dtype=float)
        if v.ndim != 1 or v.size > NLG:
            raise ValueError(f"a law gain vector has at most {NLG} entries, got shape {v.shape}")
        g[:v.size] = v
    return g


@nb.njit(cache=True)
def _run_stage(p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, g_thesis, g_law, inv_b, inv_a, law,
               mask, fs, cs, ks, stk, pre, meta, m, out, record, fx):
    """One stage, one whole episode: the loop of ``loop/kernel.run_stage`` with the controller
    ``law`` (``LAW_THESIS``: the thesis's ``controller_core`` with ``g_thesis``; ``LAW_KOREN``:
    ``koren_core``, ``LAW_FUZZY``: ``fuzzy_core``, ``LAW_DOB``: ``dob_core`` with P0⁻¹ = ``inv_b``,
    ``inv_a``, ``LAW_LIU``: ``liu_core`` with the V_e readings, each with its leading entries of
    ``g_law``, ``NLG`` long). ``ks``: the law's state, ``NLS`` long (unused by ``LAW_THESIS``).
    Constant gains; no charge feedback. Returns the tick it stopped at."""
    pc = plant_constants(p, B, A, fs)
    lsb, daq_range, trav = p[L.P_DAQ_LSB], p[L.P_DAQ_RANGE], p[L.P_TRAVEL]
    obs_cp, obs_ce, obs_tem = p[L.P_OBS_CP], p[L.P_OBS_CE], p[L.P_OBS_TEM]
    cu_lo, cu_hi, ch = p[L.P_CU_LO], p[L.P_CU_HI], p[L.P_CH]
    ckind = int(p[L.P_CKIND])
    s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1 = load_state(fs)
    cst = (cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1])
    kst = (ks[0], ks[1], ks[2], ks[3], ks[4], ks[5], ks[6], ks[7], ks[8])
    gt = (g_thesis[0], g_thesis[1], g_thesis[2], g_thesis[3], g_thesis[4], g_thesis[5], g_thesis[6], g_thesis[7],
          g_thesis[8], g_thesis[9])
    gk = (g_law[0], g_law[1], g_law[2], g_law[3], g_law[4], g_law[5], g_law[6], g_law[7], g_law[8])
    gf = (g_law[0], g_law[1], g_law[2], g_law[3], g_law[4], g_law[5], g_law[6], g_law[7], g_law[8], g_law[9], g_law[10])
    gh = (g_law[0], g_law[1], g_law[2], g_law[3], g_law[4], g_law[5], g_law[6], g_law[7], g_law[8], g_law[9], g_law[10],
          g_law[11])
    acc = metrics_load(m)
    stk0, pre0, meta0, hcoef0 = stk[0], pre[0], meta[0], hcoef[0]
    stk1, pre1, meta1, hcoef1 = stk[1], pre[1], meta[1], hcoef[1]
    cstk, cpre, cmeta = stk[2:4], pre[2:4], meta[2:4]
    n = r.shape[0]
    stop = n
    for k in range(n):
        st = PlantState(s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1)
        y0, y1 = plant_position(st)
        if not (np.isfinite(y0) and np.isfinite(y1)) or abs(y0) > L.DIVERGE_UM or abs(y1) > L.DIVERGE_UM:
            m[L.M_STATUS] = L.STATUS_DIVERGED
            m[L.M_STOP_TICK] = k
            stop = k
            break
        rk = r[k]
        yt0, yt1, y0m, y1m, ai0, ai1, clips = plant_sense(pc, p, fs, st, y0, y1, noise, k, fx)
        if law == LAW_THESIS:
            ctl, cst = controller_core(y0m, y1m, rk, uff[k, 0], uff[k, 1], gt, cst, cstk, cpre, cmeta, ckind, ccoef,
                                       ctable, cu_lo, cu_hi, ch)
        elif law == LAW_KOREN:
            ctl, kst = koren_core(y0m, y1m, rk, uff[k, 0], uff[k, 1], gk, kst, cstk, cpre, cmeta, ckind, ccoef,
                                  ctable, cu_lo, cu_hi, ch)
        elif law == LAW_FUZZY:
            ctl, kst = fuzzy_core(y0m, y1m, rk, uff[k, 0], uff[k, 1], gf, kst, cstk, cpre, cmeta, ckind, ccoef,
                                  ctable, cu_lo, cu_hi, ch)
        elif law == LAW_DOB:
            c, u_ctrl, dhat = dob_core(y0m, rk, uff[k, 0], g_law, inv_b, inv_a, ks)
            ctl = (c, c + (uff[k, 1] - uff[k, 0]), u_ctrl, -dhat, -dhat)
        else:
            ctl, kst = liu_core(y0m, y1m, rk, uff[k, 0], uff[k, 1], gh, kst, cstk, cpre, cmeta, ckind, ccoef, ctable,
                                cu_lo, cu_hi, ch, daq_convert(ai0, lsb, daq_range)[0],
                                daq_convert(ai1, lsb, daq_range)[0])
        st, u0, u1, ao_c, amp_h, u_h0, u_h1 = plant_advance(pc, p, fs, st, y0, y1, ctl[0], ctl[1], stk0, pre0, meta0,
                                                            stk1, pre1, meta1, hkind, hcoef0, hcoef1, htable, fx)
        s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1 = st
        acc = metrics_tick(acc, ao_c, amp_h, clips, abs(yt0) > trav or abs(yt1) > trav)
        if mask[k]:
            acc = metrics_add(acc, rk - y0m, rk - y1m, y0m - y1m, u0, u1)
        if record:
            ve0 = daq_convert(ai0, lsb, daq_range)[0]
            ve1 = daq_convert(ai1, lsb, daq_range)[0]
            o = out[k]
            o[L.SIG_R] = rk
            o[L.SIG_Y0] = yt0
            o[L.SIG_Y1] = yt1
            o[L.SIG_Y0_MEAS] = y0m
            o[L.SIG_Y1_MEAS] = y1m
            o[L.SIG_U_CTRL] = ctl[2]
            o[L.SIG_U0] = ctl[0]
            o[L.SIG_U1] = ctl[1]
            o[L.SIG_U_CMP0] = ctl[3]
            o[L.SIG_U_CMP1] = ctl[4]
            o[L.SIG_V_AMP0] = v_amp0
            o[L.SIG_V_AMP1] = v_amp1
            o[L.SIG_U_H0] = u_h0
            o[L.SIG_U_H1] = u_h1
            o[L.SIG_U_P0] = u_p0
            o[L.SIG_U_P1] = u_p1
            o[L.SIG_V_E0] = ve0
            o[L.SIG_V_E1] = ve1
            o[L.SIG_U_REMAIN0] = observe_u_remain(ve0, y0m, obs_ce, obs_tem, obs_cp) / L.REF_GAIN
            o[L.SIG_U_REMAIN1] = observe_u_remain(ve1, y1m, obs_ce, obs_tem, obs_cp) / L.REF_GAIN
    store_state(fs, PlantState(s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1))
    cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1] = cst
    if law != LAW_DOB:  # dob_core updated ks in place
        for j in range(NTS):
            ks[j] = kst[j]
    metrics_store(m, acc)
    return stop


def run_stage(sim, values, uff, noise, g_thesis, g_law, law, mask, ks, record: bool, inverse=None) -> tuple:
    """Run one stage of ``sim`` from its initial state through :func:`_run_stage`.

    :param values, uff, noise, mask: the reference [µm], feedforward [n, 2] [V], the noise, the
        metric mask, as :func:`run_batch` builds them.
    :param g_thesis: the thesis gain vector (used by law 0).
    :param g_law: the law's gains padded by :func:`law_gains` (used by laws 1-4).
    :param ks: a callable cs → the law's initial state (at most ``NLS`` floats, zero-padded) from
        the stage's initial controller state ``cs``.
    :param inverse: ``LAW_DOB``'s P0⁻¹, (b, a) (``baselines.dob.inverse_coefficients``); unread
        by the other laws.
    :returns: (metric accumulators m, recorded signals out (1 row unless ``record``), the law's
        final state, ``NLS`` floats).
    """
    if law not in (LAW_THESIS, LAW_KOREN, LAW_FUZZY, LAW_DOB, LAW_LIU):
        raise ValueError(f"law = {law!r}: expected 0 (thesis), 1 (Koren), 2 (fuzzy), 3 (DOB) or 4 (Liu)")
    g_law = np.ascontiguousarray(g_law, dtype=float)
    if g_law.shape != (NLG,):
        raise ValueError(f"g_law must have {NLG} entries (law_gains pads it), got shape {g_law.shape}")
    if law == LAW_DOB:
        if inverse is None:
            raise ValueError("the DOB law needs its P0⁻¹ (inverse = (b, a))")
        inv_b, inv_a = (np.ascontiguousarray(x, dtype=float) for x in inverse)
    else:
        inv_b, inv_a = NO_INVERSE, NO_INVERSE
    values = np.ascontiguousarray(values, dtype=float)
    nt = values.shape[0]
    fs, cs, stk, pre, meta, m = (a[0] for a in sim.initial_state(1))
    st0 = np.asarray(ks(cs), dtype=float)
    if st0.ndim != 1 or st0.size > NLS:
        raise ValueError(f"the law state has at most {NLS} entries, got shape {st0.shape}")
    st = np.zeros(NLS)
    st[:st0.size] = st0
    out = np.zeros((nt if record else 1, L.NSIG))
    fx = bool(sim.P[L.P_FX] != 0.0)
    _run_stage(sim.P, sim.B, sim.A, sim.hkind, sim.plant_coeffs, sim.htable, sim.controller_coeffs, np.zeros((1, 1)),
               values, uff, noise, g_thesis, g_law, inv_b, inv_a, law,
               np.ascontiguousarray(mask, dtype=np.uint8), fs, cs, st, stk, pre, meta, m, out, record, fx)
    return m, out, st


def run_batch(sim, references, gains, seeds, record: bool, u_ff, *, loop: str, law: int, law_type: type,
              initial_state, inverse=None, final_state=None) -> list:
    """What :func:`run_koren`, :func:`run_fuzzy`, :func:`run_dob` and :func:`run_liu` share: the arguments of
    ``Simulator.run_batch``, each stage through :func:`run_stage`.

    A stage whose gains are a ``law_type`` runs ``law`` with ``g_law = law_gains(gains.vector())``;
    a constant thesis :class:`~piezo_env.control.gains.Gains` runs ``LAW_THESIS`` (the thesis's
    controller in this loop). The feed-forward ``u_ff[s]`` is None, n voltages (both actuators) or
    [n, 2].

    :param loop: the loop's name in the error messages (e.g. ``"the cross-coupled loop"``).
    :param initial_state: cs → the law's initial state (:func:`run_stage`'s ``ks``).
    :param inverse: gains → the law's P0⁻¹ (b, a), for ``LAW_DOB``.
    :param final_state: None, or a callable that receives each stage's final law state (``NLS`` floats).
    :returns: ``piezo_env.simulator.Result`` per stage.
    """
    from piezo_env.control.gains import GainSchedule
    from piezo_env.simulator import Result

    n = len(references)
    if not (len(gains) == len(seeds) == n) or n == 0:
        raise ValueError(f"need as many gains ({len(gains)}) and seeds ({len(seeds)}) as references ({n}), n > 0")
    if sim.charge_feedback is not None:
        raise ValueError(f"{loop} does not read the charge (charge_feedback is for the kernel)")
    results = []
    for s, (ref, g) in enumerate(zip(references, gains)):
        if ref.kind != "position":
            raise ValueError(f"reference {ref.name}: {loop} tracks a position reference (µm)")
        if abs(ref.sample_rate_hz - 1.0 / sim.ts) > 1e-9:
            raise ValueError(f"reference {ref.name} is sampled at {ref.sample_rate_hz} Hz, the twin at {1 / sim.ts} Hz")
        nt = ref.n
        uff = np.zeros((nt, 2))
        if u_ff is not None and u_ff[s] is not None:
            ff = np.asarray(u_ff[s], dtype=float)
            ff = np.column_stack([ff, ff]) if ff.shape == (nt,) else ff
            if ff.shape != (nt, 2) or not np.all(np.isfinite(ff)):
                raise ValueError(f"u_ff[{s}] must be {nt} finite voltages [V] or [{nt}, 2]")
            uff += ff
        inv = None
        if isinstance(g, law_type):
            stage_law, gt, gl = law, Gains().vector(), law_gains(g.vector())
            if inverse is not None:
                inv = inverse(g)
        elif isinstance(g, Gains):
            stage_law, gt, gl = LAW_THESIS, g.vector(), law_gains()
        else:
            raise GainError(f"gains[{s}]: expected {law_type.__name__} or Gains, got {type(g).__name__}")
        m, out, ks = run_stage(sim, ref.values, uff, sim.noise(nt, seeds[s]), gt, gl, stage_law, ref.mask,
                               initial_state, record, inv)
        if final_state is not None:
            final_state(ks)
        sig = {name: out[:, i].copy() for i, name in enumerate(L.SIGNALS)} if record else None
        results.append(Result(summarize(m), sig, ref, GainSchedule([0], [g]), int(seeds[s])))
    return results


def run_koren(sim, references, gains, seeds, record: bool = False, u_ff=None) -> list:
    """Run stages through :func:`run_stage` with ``LAW_KOREN``, with the arguments of ``Simulator.run_batch``.

    :param gains: per stage a :class:`~baselines.ccc.KorenGains` (Koren's law) or a constant thesis
        :class:`~piezo_env.control.gains.Gains` (the thesis's controller in this loop).
    :returns: ``piezo_env.simulator.Result`` per stage (the same metrics and signals).
    """
    return run_batch(sim, references, gains, seeds, record, u_ff, loop="the cross-coupled loop",
                     law=LAW_KOREN, law_type=ccc.KorenGains, initial_state=ccc.initial_state)


def run_fuzzy(sim, references, gains, seeds, record: bool = False, u_ff=None, final_state: list | None = None) -> list:
    """Run stages through :func:`run_stage` with ``LAW_FUZZY``, with the arguments of ``Simulator.run_batch``.

    :param gains: per stage a :class:`~baselines.fuzzy.FuzzyGains` (the fuzzy law) or a constant thesis ``Gains``
        (the thesis's controller in this loop).
    :param final_state: if a list, receives each stage's final fuzzy state (:data:`baselines.fuzzy.FUZZY_STATE`).
    :returns: ``piezo_env.simulator.Result`` per stage.
    """
    keep = None if final_state is None else (lambda ks: final_state.append(dict(zip(fuzzy.FUZZY_STATE, ks.tolist()))))
    return run_batch(sim, references, gains, seeds, record, u_ff, loop="the fuzzy sync loop",
                     law=LAW_FUZZY, law_type=fuzzy.FuzzyGains, initial_state=fuzzy.initial_state,
                     final_state=keep)


def run_dob(sim, references, gains, seeds, record: bool = False, u_ff=None) -> list:
    """Run stages through :func:`run_stage` with ``LAW_DOB``, with the arguments of ``Simulator.run_batch``.

    :param gains: per stage a :class:`~baselines.dob.DobGains` (the DOB law) or a constant thesis
        :class:`~piezo_env.control.gains.Gains` (the thesis's controller in this loop).
    :returns: ``piezo_env.simulator.Result`` per stage.
    """
    inv_cache: dict = {}

    def inverse(g: dob.DobGains) -> tuple:
        if g.nominal not in inv_cache:
            inv_cache[g.nominal] = dob.inverse_coefficients(sim.params, g.nominal)
        ib, ia = inv_cache[g.nominal]
        return ib / g.nominal_scale, ia

    return run_batch(sim, references, gains, seeds, record, u_ff, loop="the DOB loop",
                     law=LAW_DOB, law_type=dob.DobGains, initial_state=dob.initial_state,
                     inverse=inverse)


def run_liu(sim, references, gains, seeds, record: bool = False, u_ff=None) -> list:
    """Run stages through :func:`run_stage` with ``LAW_LIU``, with the arguments of ``Simulator.run_batch``.

    :param gains: per stage a :class:`~baselines.liu.LiuGains` (Liu's law) or a constant thesis ``Gains``.
    :returns: ``piezo_env.simulator.Result`` per stage.
    """
    return run_batch(sim, references, gains, seeds, record, u_ff, loop="Liu's loop",
                     law=LAW_LIU, law_type=liu.LiuGains, initial_state=liu.initial_state)
