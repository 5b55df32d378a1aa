"""A trained policy: rebuilt from its weights (:func:`load_policy`), run (:func:`model_predictor`,
:func:`policy_gains`), saved (:func:`save_weights`) and exported as a gain table (:func:`export_table`),
its rows projected onto the robust-margin constraint (:func:`project_nearest`, :func:`project_to_margin`).

The policy's weights are exported as a plain ``state_dict`` (``torch.save``). An SB3 model
zip (``model.save``) contains cloudpickle data: load only zips you made yourself.

Imports :mod:`tuners.rl_envs` and :mod:`tuners.rl_actions` (of the RL's modules); torch and SB3 inside the functions.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from .errors import RLError
from .rl_actions import MARGIN_GAINS, ActionMap, action_map_wrapper, build_action_map
from .rl_envs import DEFAULT_ENV, LAB_ENV_IDS, env_config, make_env, make_vec_env

#: the breakpoint frequencies [Hz] of an exported table (``piezo-lab train --breakpoints``)
DEFAULT_BREAKPOINTS = (10.0, 20.0, 30.0, 50.0, 70.0, 100.0, 150.0, 200.0)
#: the SB3 algorithms of :func:`tuners.rl_train.train` (a table's ``tuner`` is ``rl-<algo>``)
ALGOS = ("sac", "ppo")


#: keys of ``ActionMap.settings()`` that are not constructor arguments
_SETTINGS_ONLY = ("prior_file",)


def load_policy(weights, provenance: dict):
    """Rebuild a trained policy from its ``state_dict`` (``--weights``) and the ``provenance`` of the table
    ``piezo-lab train`` wrote with it (``tuner`` rl-sac/rl-ppo, ``env``, ``env_kwargs``, ``algo_kwargs``,
    ``action_map``, ``n_envs``): the same network in a fresh SB3 model, the weights loaded with
    ``torch.load(weights_only=True)`` (no pickle). Returns ``(predict, action_map)`` with ``predict`` =
    ``obs -> deterministic env action`` (as :meth:`tuners.rl.TrainResult.predictor`), e.g. to export the policy at
    other breakpoints (``piezo-lab rl-export``).
    """
    import pickle

    import torch
    from stable_baselines3 import PPO, SAC

    tuner = str(provenance.get("tuner", ""))
    algo = tuner.removeprefix("rl-")
    if algo not in ALGOS:
        raise RLError(f"provenance tuner = {tuner!r}: not a table of piezo-lab train (rl-sac or rl-ppo)")
    env_id = provenance.get("env") or DEFAULT_ENV
    # an id from a file is checked against the lab's registry before anything is imported: Gymnasium
    # imports the module of a "module:Env" id on its own
    if not isinstance(env_id, str) or env_id not in LAB_ENV_IDS:
        raise RLError(f"provenance env = {env_id!r}: not an env of this lab (known: {sorted(LAB_ENV_IDS)})")
    if not isinstance(provenance.get("env_kwargs") or {}, dict):
        raise RLError("provenance env_kwargs: expected an object")
    env_kwargs = dict(provenance.get("env_kwargs") or {})
    am = {k: v for k, v in (provenance.get("action_map") or {}).items() if k not in _SETTINGS_ONLY and v is not None}
    amap = build_action_map(env_id, env_kwargs, am)
    venv = make_vec_env(env_id, 1, 0, "dummy", env_kwargs)
    if amap is not None:
        venv = action_map_wrapper(venv, amap)
    kw = {k: v for k, v in (provenance.get("algo_kwargs") or {}).items() if k == "policy_kwargs"}
    cls = SAC if algo == "sac" else PPO
    try:
        model = cls("MlpPolicy", venv, device="cpu", verbose=0, **kw)
        state = torch.load(weights, map_location="cpu", weights_only=True)
        model.policy.load_state_dict(state)
    except (RuntimeError, KeyError) as e:
        raise RLError(f"{weights}: these weights do not fit the network the provenance describes ({e})") from None
    except (pickle.UnpicklingError, EOFError, ValueError, AttributeError, TypeError) as e:
        raise RLError(f"{weights}: not a plain state_dict of tensors (torch.load weights_only refuses it: "
                      f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    finally:
        venv.close()
    return model_predictor(model, amap), amap


def policy_gains(predict: Callable, freq_hz: float, env_id: str = DEFAULT_ENV, env_kwargs: dict | None = None,
                 amplitude_um: float = 1.2, noise_seed: int = 0, reference: str | None = None):
    """Gains the deterministic policy chooses for a sine of ``freq_hz`` [Hz] (or for ``reference``,
    e.g. ``"stair"``: the observation then carries the stair flag).

    ``predict(obs) -> action``. In a multi-step env the policy runs one episode and the
    gains are the per-gain median over the second half of its steps.
    """
    from piezo_env.control.gains import Gains

    env = make_env(env_id, env_kwargs)
    try:
        opts = ({"reference": reference, "noise_seed": noise_seed} if reference is not None else
                {"frequency_hz": float(freq_hz), "amplitude_um": amplitude_um, "noise_seed": noise_seed})
        obs, info = env.reset(seed=noise_seed, options=opts)
        rows = []
        while True:
            obs, _, te, tr, info = env.step(predict(obs))
            rows.append(info["gains"])
            if te or tr:
                break
    finally:
        env.close()
    half = rows[len(rows) // 2:]
    out = dict(half[-1])
    for k in ("kp", "ki", "beta_f", "k_a0", "k_a1", "beta_f1", "sync_kp", "sync_ki"):
        out[k] = float(np.median([r[k] for r in half]))
    return Gains.from_dict(out)


def model_predictor(model, action_map: ActionMap | None = None) -> Callable:
    """``obs -> deterministic env action`` of an SB3 model (mapped by ``action_map``'s residual prior, if any)."""
    if action_map is None:
        return lambda obs: model.predict(obs, deterministic=True)[0]
    return lambda obs: action_map.env_action(obs, model.predict(obs, deterministic=True)[0])[0]


def project_to_margin(row, toward, min_margin: float, params=None, iters: int = 14):
    """The point nearest ``row`` on the segment row → ``toward`` (in the margin's gains Kp, Ki, β_f,
    Dp, Di; K_A and β1 kept) whose exact margin (``compute_margins``) is ≥ ``min_margin``.

    :returns: (gains, t, margin) with t ∈ [0, 1] the fraction of the way to ``toward``
        (bisection to 2⁻¹⁴, rounded up, so the result is feasible).
    """
    from piezo_env.control.gains import Gains
    from tuners.gaintable import compute_margins

    a, b = row.as_dict(), toward.as_dict()

    def at(t):
        d = dict(a)
        for k in MARGIN_GAINS:
            d[k] = (1.0 - t) * a[k] + t * b[k]
        return Gains.from_dict(d)

    def m(t):
        return compute_margins([at(t)], params, with_hinf=False)[0][0]

    if m(1.0) < min_margin:
        raise RLError(f"cannot project: the fallback gains {toward} have margin {m(1.0):.4f} < {min_margin}")
    lo, hi = 0.0, 1.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if m(mid) >= min_margin:
            hi = mid
        else:
            lo = mid
    return at(hi), hi, m(hi)


PROJECTIONS = ("nearest", "thesis")


def project_nearest(row, min_margin: float, ranges: dict, params=None, max_rounds: int = 4, iters: int = 14,
                    ki_gamma: Sequence[float] | None = None):
    """The smallest move of ``row`` (in normalised coordinates of the margin's gains) that reaches the
    exact margin ``min_margin``: along the gradient of the margin (central differences of
    ``compute_margins``), the step found by bisection, repeated from the new point if the margin is
    curved (at most ``max_rounds``). K_A and β1 are kept; each gain stays inside ``ranges``.

    This is a safety layer's projection (the nearest feasible gains; it knows nothing of the
    tracking error), the first-order solution of min ‖x − x₀‖ s.t. m(x) ≥ min_margin, with x a
    gain's position in its box scaled to [−1, 1] (``ranges`` = {gain: (lo, hi)}; gains not in
    ``ranges`` are not moved). With ``ki_gamma=(lo, hi)`` the Ki coordinate is γ = Ki·β_f/(1 − β_f) in
    [lo, hi], as the policy of ``ActionMap(ki_gamma=...)`` sees it: the move is then the smallest in the
    agent's own action coordinates.

    :returns: (gains, distance moved in normalised units, margin), or None if no step up to the box's
        size reaches the constraint (the caller falls back to :func:`project_to_margin`).
    """
    from piezo_env.control.gains import Gains
    from tuners.gaintable import compute_margins

    names = [k for k in MARGIN_GAINS if k in ranges]
    gam = ki_gamma is not None and "ki" in names
    rng = {k: (tuple(ki_gamma) if (gam and k == "ki") else tuple(ranges[k])) for k in names}
    lo = np.array([rng[k][0] for k in names], float)
    hi = np.array([rng[k][1] for k in names], float)
    base = row.as_dict()
    coord = dict(base)
    if gam:
        coord["ki"] = base["ki"] * base["beta_f"] / (1.0 - base["beta_f"])

    def gains(x):
        d = dict(base)
        d.update({k: float(v) for k, v in zip(names, lo + (np.clip(x, -1.0, 1.0) + 1.0) * 0.5 * (hi - lo))})
        if gam:                                  # the Ki slot holds γ
            d["ki"] = d["ki"] * (1.0 - d["beta_f"]) / d["beta_f"]
        return Gains.from_dict(d)

    def m(x):
        return compute_margins([gains(x)], params, with_hinf=False)[0][0]

    x0 = 2.0 * (np.array([coord[k] for k in names], float) - lo) / (hi - lo) - 1.0
    x, h = x0.copy(), 1e-3
    for _ in range(max_rounds):
        mx = m(x)
        if mx >= min_margin:
            break
        grad = np.array([(m(x + h * e) - m(x - h * e)) / (2 * h) for e in np.eye(len(names))])
        if not np.all(np.isfinite(grad)) or np.linalg.norm(grad) == 0:
            return None
        d = grad / np.linalg.norm(grad)
        step = 0.05                       # expand until feasible, then bisect
        while m(x + step * d) < min_margin:
            step *= 2.0
            if step > 4.0:
                return None
        a, b = 0.0, step
        for _ in range(iters):
            mid = 0.5 * (a + b)
            if m(x + mid * d) >= min_margin:
                b = mid
            else:
                a = mid
        x = np.clip(x + b * d, -1.0, 1.0)
    if m(x) < min_margin:
        return None
    return gains(x), float(np.linalg.norm(x - x0)), m(x)


def export_table(predict: Callable, breakpoints_hz: Sequence[float] = DEFAULT_BREAKPOINTS, env_id: str = DEFAULT_ENV,
                 env_kwargs: dict | None = None, provenance: dict | None = None, params=None,
                 min_margin: float = 0.0, fallback: Callable[[float], object] | None = None,
                 stair_hz: float | None = None, projection: str = "nearest", ki_gamma: Sequence[float] | None = None):
    """The policy's gains at each breakpoint as a ``GainTable``.

    Rows that the small-gain test finds nominally unstable (margin 0) cannot be in a gain
    table (``tuners.gaintable``); they are left out and listed in
    ``provenance["dropped_unstable_hz"]``. If every row is unstable, :class:`RLError`.

    With ``min_margin > 0`` a row whose exact margin is below it is **projected** (before the
    stability filter) onto the constraint and listed in ``provenance["projected"]`` with its
    margin before: ``projection="nearest"`` (default) takes the smallest move in the policy's
    normalised action coordinates (:func:`project_nearest`, ``distance``), ``"thesis"`` the
    segment to ``fallback(f)`` (default: the thesis's Table 7-1 gains at f, margin 0.236;
    :func:`project_to_margin`, the fraction ``t`` moved), which is also the fallback when the
    nearest step fails. ``ki_gamma``: the policy's γ coordinate of Ki (``ActionMap``), in which the
    nearest move is measured.

    ``stair_hz`` (e.g. 1.0, below the lowest breakpoint): an extra row at that frequency holds the
    gains the policy picks for the thesis stair (stair flag in the observation), as the BO's
    ``--stair-hz`` row; ``gains_at(0)``, which ``piezo-lab compare`` uses for the stair, is then that row.
    """
    from tuners.gaintable import GainTable, compute_margins

    bps = [float(f) for f in breakpoints_hz]
    rows = [policy_gains(predict, f, env_id, env_kwargs) for f in bps]
    prov = dict(provenance or {})
    if stair_hz is not None:
        if not (0 < stair_hz < bps[0]):
            raise RLError(f"stair_hz = {stair_hz}: must be in (0, {bps[0]}) Hz, below the lowest breakpoint")
        bps = [float(stair_hz)] + bps
        rows = [policy_gains(predict, 0.0, env_id, env_kwargs, reference="stair")] + rows
        prov["stair_row"] = f"the {stair_hz:g} Hz row is the policy's gains for the thesis stair (stair flag set)"
    margins, hinf = compute_margins(rows, params)
    prov.setdefault("tuner", "rl")
    if min_margin > 0:
        if projection not in PROJECTIONS:
            raise RLError(f"projection = {projection!r}: one of {PROJECTIONS}")
        if fallback is None:
            fallback = ActionMap.prior_gaintable("thesis").gains_at
        ranges = env_config(env_id, env_kwargs).ranges if projection == "nearest" else None
        projected = {}
        for i, f in enumerate(bps):
            if margins[i] < min_margin:
                near = (project_nearest(rows[i], min_margin, ranges, params, ki_gamma=ki_gamma)
                        if ranges is not None else None)
                if near is not None:
                    g, dist, m = near
                    projected[f"{f:g}"] = {"margin_before": round(margins[i], 5), "method": "nearest",
                                           "distance": round(dist, 5), "margin_after": round(m, 5)}
                else:
                    g, t, m = project_to_margin(rows[i], fallback(f), min_margin, params)
                    projected[f"{f:g}"] = {"margin_before": round(margins[i], 5), "method": "thesis", "t": t,
                                           "margin_after": round(m, 5)}
                rows[i] = g
        if projected:
            margins, hinf = compute_margins(rows, params)
        prov["min_margin"] = min_margin
        prov["projection"] = projection
        prov["projected"] = projected
    keep = [i for i, m in enumerate(margins) if m > 0]
    prov["dropped_unstable_hz"] = [bps[i] for i in range(len(bps)) if i not in keep]
    if params is not None:
        prov.setdefault("params_digest", params.digest())
    if not keep:
        raise RLError(f"every breakpoint's gains are nominally unstable (small-gain test): {bps} Hz")
    sync_mode = rows[0].sync_mode
    return GainTable([bps[i] for i in keep], [rows[i] for i in keep], sync_mode, prov,
                     [margins[i] for i in keep], hinf=[hinf[i] for i in keep])


def save_weights(model, path) -> str:
    """``torch.save(model.policy.state_dict(), path)``: plain tensors, no pickled classes."""
    import torch
    from pathlib import Path

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.policy.state_dict(), p)
    return str(p)
