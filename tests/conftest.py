"""Fixtures shared by several test modules.

``check_core_tick``: a compared baseline's compiled controller tick (``baselines.ccc.koren_core``,
``baselines.fuzzy.fuzzy_core``) against its plain-Python reference, tick by tick, with the
controller's two Preisach models at rest on both sides (:func:`controller_at_rest`, also used
alone). It uses the requesting module's ``sim`` fixture.
"""

from __future__ import annotations

import numpy as np
import pytest

from piezo_env.control.controller import NCS, controller_reset
from piezo_env.loop.reference import TurningPointPreisach, poly_everett


def _random_walk(rng, n, step):
    return np.cumsum(rng.normal(0.0, step, n))


def controller_at_rest(sim):
    """The thesis controller's state after ``controller_reset`` at 0 V, and the plain-Python twins
    of its two Preisach models at rest: (coeffs, stk, pre, meta, cs, [model0.step, model1.step])."""
    coeffs = sim.controller_coeffs
    stk, pre, meta = np.zeros((2, 128)), np.zeros((2, 128)), np.zeros((2, 2), np.int64)
    cs = np.zeros(NCS)
    controller_reset(cs, stk, pre, meta, 0, coeffs, np.zeros((1, 1)), sim.u_lo, sim.u_hi, 1.0)
    models = []
    for i in range(2):
        op = TurningPointPreisach(poly_everett(coeffs[i]), sim.u_lo, sim.u_hi)
        op.step(0.0)
        models.append(op.step)
    return coeffs, stk, pre, meta, cs, models


@pytest.fixture
def check_core_tick(sim):
    """A function ``check(core, step_py, gains, initial_state, state_names, y1_step)``:

    runs ``core(y0, y1, r, u_ff0, u_ff1, tuple(gains.vector()), st, stk, pre, meta, 0, coeffs, table,
    u_lo, u_hi, 1)`` and ``step_py(y0, y1, r, u_ff0, u_ff1, gains, state, models)`` on 3000 ticks of a
    sine reference, y0 = r + a random walk (step 0.01 µm), y1 = y0 + a random walk (step ``y1_step``),
    a random [n, 2] feed-forward (``default_rng(4)``), from the state ``initial_state(cs)`` (cs: the
    controller state after ``controller_reset``); asserts every tick's outputs and the final states
    equal to 1e-12. Returns (cs, the plain-Python final state dict).
    """
    def check(core, step_py, gains, initial_state, state_names, y1_step):
        rng = np.random.default_rng(4)
        gv = tuple(gains.vector())
        coeffs, stk, pre, meta, cs, models = controller_at_rest(sim)
        st = tuple(initial_state(cs))
        ref_state = dict(zip(state_names, st))
        r = 1.2 + 1.2 * np.sin(np.arange(3000) * 0.02)
        y0 = r + _random_walk(rng, r.size, 0.01)
        y1 = y0 + _random_walk(rng, r.size, y1_step)
        ff = rng.normal(0.0, 0.05, (r.size, 2))
        for k in range(r.size):
            o, st = core(y0[k], y1[k], r[k], ff[k, 0], ff[k, 1], gv, st, stk, pre, meta, 0, coeffs,
                         np.zeros((1, 1)), sim.u_lo, sim.u_hi, 1.0)
            o_py = step_py(y0[k], y1[k], r[k], ff[k, 0], ff[k, 1], gains, ref_state, models)
            assert np.allclose(o, o_py, rtol=1e-12, atol=1e-12), k
        assert np.allclose(st, [ref_state[n] for n in state_names], rtol=1e-12, atol=1e-12)
        return cs, ref_state

    return check
