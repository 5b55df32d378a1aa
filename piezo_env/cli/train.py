"""``piezo-lab train``: reinforcement learning of the gains (registered by piezo_env/cli/app.py).

Light at import: torch and Stable-Baselines3 are imported inside the command.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from piezo_env.control.gains import GAIN_BOUNDS
from piezo_env.logs import get_logger
from .kit import CliError, breakpoints, check_outputs, positive, positive_int, seed

log = get_logger(__name__)

#: reward weights of the env (piezo_env.envs.core.EnvConfig; docs/ENV.md)
REWARD_WEIGHTS = ("max", "a", "b", "sync", "effort")
ENV_ALIASES = {"bandit": "piezo_env/PiezoStageBandit-v0", "v0": "piezo_env/PiezoStage-v0"}


def _unit_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (0.0 <= v <= 1.0):
        raise argparse.ArgumentTypeError(f"{text!r}: must be in [0, 1]")
    return v


def _gain_range(text: str):
    try:
        name, rng = text.split("=", 1)
        lo, hi = (float(x) for x in rng.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=LO:HI, e.g. sync_ki=0:0.4") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise argparse.ArgumentTypeError(f"{text!r}: need finite LO < HI")
    return name.strip(), lo, hi


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number >= 0")
    return v


def _range_pair(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LO:HI, two numbers") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise argparse.ArgumentTypeError(f"{text!r}: need finite 0 < LO <= HI")
    return lo, hi


def _reward_weight(text: str) -> tuple[str, float]:
    name, _, w = text.partition("=")
    try:
        return name.strip(), _nonneg_float(w)
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=W with W a finite number >= 0, e.g. sync=0.1 "
                                         f"({e})") from None


def _net_arch(text: str) -> list[int]:
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected layer widths such as 256,256") from None
    if not out or any(w < 1 for w in out):
        raise argparse.ArgumentTypeError(f"{text!r}: widths must be positive integers")
    return out


def _export_and_report(a, predict, env_id, env_kwargs, prov, params, model=None, history=None, wall_s=None) -> None:
    """Export the deterministic policy as a gain table (projected onto --min-margin), print it, save the
    weights (train) and evaluate it beside the thesis (``piezo-lab train`` and ``rl-export``)."""
    from tuners.rl import RLError, evaluate_gains, export_table, save_weights

    t0 = time.perf_counter()
    try:
        table = export_table(predict, a.breakpoints, env_id, env_kwargs, prov, params,
                             min_margin=a.min_margin, stair_hz=a.stair_hz, projection=a.projection,
                             ki_gamma=a.ki_gamma)
    except RLError as e:
        raise CliError(str(e)) from None
    export_s = time.perf_counter() - t0
    validation = None
    if not a.no_eval:
        from baselines.policy import thesis_gains_at

        from tuners.rl import validation_reward

        try:
            validation = (validation_reward(table.gains_at, env_id, env_kwargs),
                          validation_reward(thesis_gains_at, env_id, env_kwargs))
            table.provenance["validation_reward"] = round(validation[0], 5)
        except RLError as e:
            log.warning(f"validation skipped: {e}")
    path = table.save(a.out)
    log.info(f"gain table ({len(table)} rows) written to {path} (export {export_s:.1f} s); "
          f"margins {', '.join(f'{m:.3f}' for m in table.margins)}")
    if table.provenance.get("projected"):
        log.info(f"projected onto margin >= {a.min_margin:g} ({table.provenance['projection']}): "
              f"{table.provenance['projected']}")
    if table.provenance.get("dropped_unstable_hz"):
        log.info(f"left out (nominally unstable): {table.provenance['dropped_unstable_hz']} Hz")
    if model is not None and a.weights:
        log.info(f"policy state_dict written to {save_weights(model, a.weights)} (plain tensors; "
              "an SB3 model zip would be pickle: load only your own)")
    if not a.no_eval:
        from baselines.policy import thesis_gains_at

        if validation is not None:
            print(f"validation: mean bandit reward on the training distribution (400 episodes, seeds 1000-1399; "
                  f"higher is better): table {validation[0]:.4f}, thesis {validation[1]:.4f}")

        rl = evaluate_gains(table.gains_at, a.breakpoints, duration_s=1.0, params=params)
        th = evaluate_gains(thesis_gains_at, a.breakpoints, duration_s=1.0, params=params)
        print(f"\n{'f [Hz]':>7s} {'RL std A':>9s} {'RL std B':>9s} {'thesis A':>9s} {'thesis B':>9s}  [nm, seeds 0,1,2, 1 s]")
        for f in a.breakpoints:
            r, t = rl[f]["error_std_nm"], th[f]["error_std_nm"]
            print(f"{f:7g} {r['a']:9.2f} {r['b']:9.2f} {t['a']:9.2f} {t['b']:9.2f}{'  DIVERGED' if rl[f]['diverged'] else ''}")
        if a.json:
            from pathlib import Path

            p = Path(a.json)
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps({"rl": rl, "thesis": th, "train": {"wall_s": wall_s, "history": history,
                                                                       "provenance": prov}}, indent=2) + "\n")
            log.info(f"evaluation written to {p}")


def _checkpoint_dir(a):
    """--checkpoint-dir, or its default beside --out (``<out stem>_checkpoints``) when checkpoints or the
    best model are written; None with --resume (the resumed checkpoint's folder) or when nothing is."""
    from pathlib import Path

    if a.checkpoint_dir is not None:
        return a.checkpoint_dir
    if a.resume is not None or not (a.checkpoint_every or a.eval_every):
        return None
    out = Path(a.out)
    return str(out.with_name(out.stem + "_checkpoints"))


def cmd_train(a) -> int:
    from pathlib import Path

    ckpt_dir = _checkpoint_dir(a)
    check_outputs(a, ("--out", a.out), ("--weights", a.weights), ("--json", a.json),
                  ("--checkpoint-dir", ckpt_dir, True), ("--tensorboard", a.tensorboard, True),
                  inputs=(a.params,))
    if a.resume is not None and not Path(a.resume).exists():
        raise CliError(f"--resume {a.resume}: no such file or folder")
    if a.checkpoint_dir is not None and not (a.checkpoint_every or a.eval_every):
        raise CliError("--checkpoint-dir: give --checkpoint-every and/or --eval-every too (nothing is written there)")
    if a.eval_episodes is not None and not a.eval_every:
        raise CliError("--eval-episodes: give --eval-every too")
    if a.tensorboard is not None:
        from piezo_env.extras import require

        require("tensorboard")    # before anything is trained: one line naming the extra

    from tuners.rl import RLError, train

    from piezo_env.envs.core import GAIN_SPECS

    from tuners.rl import OUTER_RANGES, default_env_kwargs

    env_id = ENV_ALIASES[a.env]
    gains = [g.strip() for g in a.action_gains.split(",") if g.strip()]
    bad = [g for g in gains if g not in GAIN_SPECS]
    if bad or not gains or len(set(gains)) != len(gains):
        raise CliError(f"--action-gains {a.action_gains!r}: unknown, repeated or no gains {bad}; known: {list(GAIN_SPECS)}")
    env_kwargs = default_env_kwargs(gains)
    for spec in a.gain_range or []:
        name, lo, hi = spec
        if name not in gains:
            raise CliError(f"--gain-range {name}: not in --action-gains {gains}")
        env_kwargs["gain_ranges"][name] = [lo, hi]
    if a.ki_gamma is not None:
        if "ki" not in gains or "beta_f" not in gains:
            raise CliError("--ki-gamma needs ki and beta_f in --action-gains")
        if not any(spec[0] == "ki" for spec in a.gain_range or []):
            (g_lo, g_hi), (b_lo, b_hi) = a.ki_gamma, env_kwargs["gain_ranges"].get("beta_f", OUTER_RANGES["beta_f"])
            env_kwargs["gain_ranges"]["ki"] = [g_lo * (1 - b_hi) / b_hi, g_hi * (1 - b_lo) / b_lo]
    dist = {}
    if a.amplitude is not None:
        dist["amplitude_um"] = list(a.amplitude)
    if a.stair_prob is not None:
        dist["stair_prob"] = a.stair_prob
    if a.frequency_range is not None:
        dist["freq_hz"] = list(a.frequency_range)
    if dist:
        env_kwargs["reference_dist"] = dist
    if a.reward_weight:
        bad = [n for n, _ in a.reward_weight if n not in REWARD_WEIGHTS]
        if bad:
            raise CliError(f"--reward-weight {bad}: unknown; known: {', '.join(REWARD_WEIGHTS)}")
        env_kwargs["reward_weights"] = dict(a.reward_weight)
    action_map = {"prior": None if a.prior == "none" else a.prior, "residual_scale": a.residual_scale,
                  "residual_map": a.residual_map, "ki_gamma": a.ki_gamma, "squash": a.squash,
                  "min_margin": a.min_margin, "margin_penalty": a.margin_penalty, "margin_slack": a.margin_slack}
    policy_kwargs = {"net_arch": a.net_arch} if a.net_arch else {}
    if a.log_std_init is not None:
        if a.algo != "ppo":
            raise CliError("--log-std-init is a PPO option (SAC's exploration is set by --target-entropy)")
        policy_kwargs["log_std_init"] = a.log_std_init
    policy_kwargs = policy_kwargs or None
    if a.params:
        env_kwargs["params"] = a.params
    params = None
    if a.params:
        from piezo_env.params import TwinParams

        params = TwinParams.load(a.params)

    def progress(d):
        e, m = d["median_error_std_nm"], d.get("mean_fast_margin")
        log.info(f"{d['timesteps']:>8d} steps  mean episode reward {d['mean_episode_reward']:8.3f}  "
              f"median error std A/B {e['a']:7.2f}/{e['b']:7.2f} nm" + (f"  fast margin {m:.3f}" if m is not None else "")
              + f"  {d['wall_s']:7.1f} s")

    def notify(line):
        log.info(f"{line}")

    log.info(f"training {a.algo.upper()} on {env_id}: {a.timesteps} steps, seed {a.seed}, {a.n_envs} env(s)")
    algo_kwargs = {}
    for opt, key in (("learning_rate", "learning_rate"), ("batch_size", "batch_size"),
                     ("gradient_steps", "gradient_steps"), ("learning_starts", "learning_starts"), ("gamma", "gamma"),
                     ("target_entropy", "target_entropy"), ("n_steps", "n_steps"), ("n_epochs", "n_epochs")):
        v = getattr(a, opt)
        if v is not None:
            algo_kwargs[key] = v
    if a.algo == "ppo" and any(k in algo_kwargs for k in ("gradient_steps", "learning_starts", "target_entropy")):
        raise CliError("--gradient-steps, --learning-starts and --target-entropy are SAC options (off-policy); "
                       "PPO has none of them")
    if a.algo == "sac" and any(k in algo_kwargs for k in ("n_steps", "n_epochs")):
        raise CliError("--n-steps and --n-epochs are PPO options (rollout length, epochs per rollout)")
    command = "piezo-lab " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["train"] else None
    try:
        res = train(a.algo, a.timesteps, a.seed, a.n_envs, a.vec, env_id, env_kwargs, algo_kwargs=algo_kwargs,
                    progress=None if a.quiet else progress, progress_every=a.progress_every,
                    reward_scale=a.reward_scale, action_map=action_map, policy_kwargs=policy_kwargs,
                    tensorboard_log=a.tensorboard, run_name=Path(a.out).stem, checkpoint_every=a.checkpoint_every,
                    checkpoint_dir=ckpt_dir, eval_every=a.eval_every,
                    eval_episodes=a.eval_episodes if a.eval_episodes is not None else 400, resume=a.resume,
                    overwrite=a.overwrite, notify=notify, extra={"command": command})
    except RLError as e:
        raise CliError(str(e)) from None
    log.info(f"trained in {res.wall_s:.1f} s ({res.steps_per_s:.0f} steps/s, {res.vec} vec env)"
          + (f"; {res.trained_timesteps} steps in all, {res.train_wall_s:.1f} s of training since step 0"
             if res.resumed_from else ""))
    if res.tensorboard_run:
        log.info(f"TensorBoard run {res.tensorboard_run} (watch: tensorboard --logdir {a.tensorboard})")
    if res.checkpoints:
        log.info(f"checkpoints in {Path(res.checkpoints[-1][1]).parent} (newest: {res.checkpoints[-1][0]} steps)")
    if res.best is not None:
        log.info(f"best held-out mean reward {res.best['mean_reward']:.4f} at {res.best['timesteps']} steps: "
              f"best_model.zip in {ckpt_dir or Path(res.resumed_from[-1]['checkpoint']).parent} "
              "(the table is the final policy's)")
    prov = {"tuner": f"rl-{a.algo}", "seed": a.seed, "study": None, "timesteps": a.timesteps, "env": env_id,
            "n_envs": a.n_envs, "vec": res.vec, "wall_s": round(res.train_wall_s, 2), "reward_scale": a.reward_scale,
            "algo_kwargs": res.algo_kwargs, "env_kwargs": env_kwargs,
            "action_map": res.action_map.settings() if res.action_map is not None else None,
            "gradient_steps_total": int(getattr(res.model, "_n_updates", 0)),
            "command": command}
    if res.resumed_from:
        prov["resumed_from"] = res.resumed_from
    _export_and_report(a, res.predictor(), env_id, env_kwargs, prov, params, model=res.model,
                       history=res.history, wall_s=res.wall_s)
    return 0


def cmd_rl_export(a) -> int:
    """``piezo-lab rl-export``: a trained policy (state_dict + its table's provenance) as a new gain table."""
    from pathlib import Path

    from tuners.gaintable import GainTable, GainTableError

    check_outputs(a, ("--out", a.out), ("--json", a.json), inputs=(a.weights, a.like))

    from tuners.rl import RLError, load_policy

    for f in (a.weights, a.like):
        if not Path(f).is_file():
            raise CliError(f"{f}: no such file")
    try:
        like = GainTable.load(a.like)
    except (GainTableError, ValueError) as e:
        raise CliError(f"--like {a.like}: {e}") from None
    prov = dict(like.provenance)
    try:
        predict, amap = load_policy(a.weights, prov)
    except RLError as e:
        raise CliError(str(e)) from None
    env_id, env_kwargs = prov.get("env"), dict(prov.get("env_kwargs") or {})
    params = None
    if env_kwargs.get("params"):
        from piezo_env.params import TwinParams

        params = TwinParams.load(env_kwargs["params"])
    a.ki_gamma = amap.ki_gamma if amap is not None else None
    if a.min_margin is None:
        a.min_margin = float(prov.get("min_margin") or 0.0)
    for k in ("projected", "projection", "dropped_unstable_hz", "stair_row", "min_margin"):
        prov.pop(k, None)
    prov["exported_from"] = {"weights": str(a.weights), "like": str(a.like),
                             "command": "piezo-lab " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["rl-export"] else None}
    log.info(f"policy of {a.weights} ({prov.get('tuner')}, {prov.get('timesteps')} steps) loaded")
    _export_and_report(a, predict, env_id, env_kwargs, prov, params)
    return 0


def _add_export_options(t) -> None:
    """The options of the table export that ``train`` and ``rl-export`` share."""
    from tuners.rl import DEFAULT_BREAKPOINTS

    t.add_argument("--stair-hz", type=positive, default=None,
                   help="add a row at this frequency [Hz] (below the lowest breakpoint, e.g. 1) holding the policy's "
                        "gains for the thesis stair, as the BO's --stair-hz; compare runs the stair with the lowest "
                        "row (default: no stair row)")
    t.add_argument("--breakpoints", type=breakpoints, default=list(DEFAULT_BREAKPOINTS),
                   help="breakpoint frequencies of the exported table [Hz] (default "
                        + ",".join(f"{f:g}" for f in DEFAULT_BREAKPOINTS) + ")")
    t.add_argument("--projection", choices=("nearest", "thesis"), default="nearest",
                   help="how an exported row below --min-margin is moved onto it: nearest = the smallest move in the "
                        "policy's normalised action coordinates (each gain's box scaled to [-1, 1], Ki as gamma with "
                        "--ki-gamma; along the margin's gradient; default), thesis = along the segment to the "
                        "thesis's gains at that frequency (also the fallback of nearest)")
    t.add_argument("--no-eval", action="store_true", help="skip the evaluation against the thesis table")


def register(sub) -> None:
    from tuners.rl import DEFAULT_ACTION_GAINS, DEFAULT_N_ENVS

    t = sub.add_parser(
        "train", help="reinforcement learning (SB3 SAC/PPO) of the gains -> gain table + state_dict",
        description="Trains an agent on the piezo-stage env over randomised references (sines with f "
                    "log-uniform in 10-200 Hz, amplitude 0.6-1.8 µm, 10 % stairs), then runs its "
                    "deterministic policy at each breakpoint frequency (1.2 µm sine) and writes the gains "
                    "as a piezo-lab-gaintable/1 JSON (rows the small-gain test finds nominally unstable are "
                    "left out), and evaluates the table beside the thesis's (error std per laser path, "
                    "nm). See docs/ENV.md. The weights are saved as a plain torch state_dict; an SB3 model "
                    "zip is pickle, so load only your own.")
    t.add_argument("--algo", choices=("sac", "ppo"), default="sac", help="SB3 algorithm (default sac)")
    t.add_argument("--timesteps", type=positive_int, default=5000,
                   help="env steps in total (default 5000; one bandit step = one 0.5 s reference = 2500 ticks)")
    t.add_argument("--seed", type=seed, default=0, help="seed of SB3/torch and of the envs, 0 <= seed < 2**63 (default 0)")
    t.add_argument("--n-envs", type=positive_int, default=DEFAULT_N_ENVS,
                   help=f"parallel env copies (default {DEFAULT_N_ENVS}: with --vec auto the native batched env; "
                        "SAC takes --gradient-steps gradient steps per vector step of n envs)")
    t.add_argument("--learning-rate", type=positive, default=None,
                   help="Adam learning rate (default: SAC 1e-3, PPO SB3's 3e-4)")
    t.add_argument("--batch-size", type=positive_int, default=None,
                   help="minibatch size in transitions (default: SAC 256, PPO min(64, rollout))")
    t.add_argument("--gradient-steps", type=positive_int, default=None,
                   help="SAC: gradient steps per vector-env step (default 1; i.e. one per n-envs env steps)")
    t.add_argument("--learning-starts", type=positive_int, default=None,
                   help="SAC: env steps of uniform random actions before learning (default min(1000, timesteps/5))")
    t.add_argument("--target-entropy", type=float, default=None,
                   help="SAC: target entropy of the automatic entropy coefficient [nats, of the squashed Gaussian] "
                        "(default SB3's -n_act, -8 for 8 gains: a pre-tanh std of ~0.09 per action; -24, i.e. -3 per "
                        "gain, is a ~7x smaller exploration noise, std ~0.012)")
    t.add_argument("--gamma", type=_unit_float, default=None,
                   help="discount per decision (default 0 for the bandit, whose episode is one step; 0.9 for v0)")
    t.add_argument("--reward-scale", type=positive, default=1.0,
                   help="the learner sees reward x this factor (default 1; the logged rewards stay unscaled; "
                        "the reward is -log10(1 + error/nm) terms, docs/ENV.md)")
    t.add_argument("--vec", choices=("auto", "dummy", "subproc", "native"), default="auto",
                   help="vector env: dummy (SB3 DummyVecEnv, one process), subproc (SB3 SubprocVecEnv, one "
                        "process per env), native (the env's batched vector env: all envs in one kernel call); "
                        "auto = native for --n-envs > 1, else dummy (measured fastest on 2 cores, docs/ENV.md)")
    t.add_argument("--env", choices=sorted(ENV_ALIASES), default="bandit",
                   help="bandit: gains once per 0.5 s reference (default); v0: gains every 20 ms, "
                        "25 steps per episode (the table takes the median gains of an episode's second half)")
    t.add_argument("--action-gains", default=",".join(DEFAULT_ACTION_GAINS),
                   help="gains the agent sets, comma-separated (default " + ",".join(DEFAULT_ACTION_GAINS) +
                        "): " + ", ".join(f"{k} [{b[3]}] in {b[0]:g}-{b[1]:g}" for k, b in GAIN_BOUNDS.items()) +
                        " (the one gain box, the BO's too); the others stay at the thesis's values")
    t.add_argument("--gain-range", type=_gain_range, action="append", metavar="NAME=LO:HI",
                   help="change one action gain's box (repeatable), e.g. sync_ki=0:0.4 k_a0=2:100 (units as in "
                        "--action-gains: V/µm, V/µm per tick or 1)")
    t.add_argument("--prior", choices=("none", "thesis"), default="thesis",
                   help="residual action space: thesis = the env gets clip(a0(f) + s*a, -1, 1), a0(f) the action of "
                        "the thesis's Table 7-1 gains at the observed frequency f [Hz] (PCHIP in ln f, clamped "
                        "outside 30-100 Hz; the stair gets the 30 Hz row): the RL refines the hand-tuned schedule "
                        "(default; the centre of the gain box is nominally unstable, so an untrained agent starts from "
                        "the thesis's schedule); none: the policy's action is the env's")
    t.add_argument("--residual-scale", type=positive, default=1.0,
                   help="s of --prior: the policy's action a in [-1, 1] moves the env action by up to s "
                        "(in the env's normalised units, 2 = the whole box; default 1)")
    t.add_argument("--residual-map", choices=("add", "stretch"), default="add",
                   help="how --prior combines: add = clip(a0 + s*a, -1, 1) (default); stretch = piecewise linear "
                        "a = -1 -> box low end, 0 -> a0(f), +1 -> box high end (whole box, no clipping; "
                        "--residual-scale unused)")
    t.add_argument("--min-margin", type=_unit_float, default=0.0,
                   help="robust-stability constraint [1, certified relative residue 1/||T_I||inf, as the BO's "
                        "--min-margin; thesis gains 0.236, BO 0.2]: > 0 adds the margin penalty to the learner's "
                        "reward and moves exported rows below it onto it (--projection) (default 0: off)")
    t.add_argument("--margin-penalty", type=_nonneg_float, default=5.0,
                   help="reward units subtracted per unit of relative margin shortfall "
                        "max(0, 1 - m/(min_margin + slack)) (default 5; the reward is ~ -1 to -4 per episode)")
    t.add_argument("--margin-slack", type=_unit_float, default=0.01,
                   help="the penalty aims at min_margin + this [1] so that the policy lands above the constraint "
                        "(default 0.01)")
    t.add_argument("--ki-gamma", type=_range_pair, default=None, metavar="LO:HI",
                   help="the policy sets the outer integrator as gamma = Ki*beta_f/(1 - beta_f) [V/µm per tick] in "
                        "LO:HI instead of Ki (the tracking error's narrow valley lies along gamma ~ 0.85, diagonal "
                        "in Ki and beta_f; docs/RL.md). The ki range is widened to hold the image (unless "
                        "--gain-range ki= is given). Default: off (the policy sets Ki)")
    t.add_argument("--squash", action="store_true",
                   help="the learner acts in Box(-3, 3) and the env gets tanh(a) (PPO: keeps the Gaussian's mean "
                        "from drifting past the box edges, where SB3 would clip it; default off)")
    t.add_argument("--n-steps", type=positive_int, default=None,
                   help="PPO: steps per env per rollout (default min(256, timesteps/n_envs))")
    t.add_argument("--n-epochs", type=positive_int, default=None, help="PPO: epochs per rollout (default SB3's 10)")
    t.add_argument("--log-std-init", type=float, default=None,
                   help="PPO: initial log standard deviation of the Gaussian policy (default SB3's 0)")
    t.add_argument("--amplitude", type=_range_pair, default=None, metavar="LO:HI",
                   help="training sine amplitudes [µm], uniform in LO:HI (default 0.6:1.8; the tables are "
                        "evaluated at 1.2, where the BO tunes; 1.2:1.2 trains on that amplitude only)")
    t.add_argument("--frequency-range", type=_range_pair, default=None, metavar="LO:HI",
                   help="training sine frequencies [Hz], log-uniform in LO:HI (default 10:200; 30:30 trains at one "
                        "frequency, e.g. with --breakpoints 30 --stair-prob 0)")
    t.add_argument("--stair-prob", type=_unit_float, default=None,
                   help="probability of the thesis stair as an episode's reference (default 0.1)")
    t.add_argument("--reward-weight", type=_reward_weight, action="append", metavar="NAME=W",
                   help="change a reward weight (repeatable): max, a, b, sync, effort (defaults 1, 0.25, 0.25, 0.25, "
                        "0.001; docs/ENV.md). sync=0.1 weighs the sync error as the BO's objective (w_sync 0.1)")
    t.add_argument("--net-arch", type=_net_arch, default=None,
                   help="hidden layer widths of actor and critic, comma-separated (default SB3's 256,256)")
    t.add_argument("--params", help="twin parameter file (.toml/.json; default: the embedded twin)")
    t.add_argument("--out", default="out/rl_table.json", help="gain table JSON to write (default out/rl_table.json)")
    t.add_argument("--weights", help="write the policy's state_dict here (torch.save, e.g. policy.pt)")
    t.add_argument("--json", help="write the evaluation and the training history as JSON")
    t.add_argument("--overwrite", action="store_true", help="replace existing --out/--weights/--json files")
    _add_export_options(t)
    t.add_argument("--progress-every", type=positive_int, default=500,
                   help="print progress every this many steps, with the mean episode reward (last 100 episodes), the "
                        "median error std per laser path [nm] of the episodes since the last line and, with "
                        "--min-margin, the mean fast margin of the sampled gains (default 500); also the interval "
                        "of the TensorBoard points")
    t.add_argument("--quiet", action="store_true",
                   help="no progress lines (nor checkpoint and evaluation lines); the TensorBoard log is unchanged")
    o = t.add_argument_group("watching and resuming a long run (docs/RL.md)")
    o.add_argument("--tensorboard", metavar="DIR",
                   help="write TensorBoard event files into DIR/<--out stem>_<k> (SB3's rollout/, train/, time/ "
                        "values and the lab's piezo/ episode metrics every --progress-every steps; eval/ with "
                        "--eval-every); watch with: tensorboard --logdir DIR. Needs the tensorboard package "
                        "(the [rl] extra)")
    o.add_argument("--checkpoint-every", type=positive_int, default=None, metavar="N",
                   help="write a checkpoint (the SB3 model with its optimiser state, SAC's replay buffer, the "
                        "training settings and history) every N env steps (at the first rollout start at or after "
                        "each multiple of N) and at the end, into --checkpoint-dir; atomic: a killed run never "
                        "leaves a half-written checkpoint that --resume would take (default: off)")
    o.add_argument("--checkpoint-dir", metavar="DIR",
                   help="folder of the checkpoints and of best_model.zip (default: <--out without .json>_checkpoints "
                        "beside --out; with --resume: the resumed checkpoint's folder). Checkpoints of an earlier run "
                        "there are refused unless --overwrite (which removes them)")
    o.add_argument("--resume", metavar="PATH",
                   help="continue a killed or finished run from a checkpoint (ckpt_<N>_steps.zip) or a checkpoint "
                        "folder (its newest complete checkpoint), to --timesteps in all; the other training options "
                        "must be those of the run that wrote it. The zip holds pickle: resume only your own")
    o.add_argument("--eval-every", type=positive_int, default=None, metavar="N",
                   help="every N env steps (as --checkpoint-every) and at the end, run the deterministic policy on "
                        "--eval-episodes held-out references (the training distribution, seeds 1000 + i, as the "
                        "final validation) and keep the best mean reward's model as best_model.zip in "
                        "--checkpoint-dir (default: off; it does not change the training)")
    o.add_argument("--eval-episodes", type=positive_int, default=None, metavar="N",
                   help="episodes of each --eval-every evaluation (default 400, all in one batched env call)")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser(
        "rl-export", help="export a trained policy (state_dict) as a gain table at other breakpoints",
        description="Rebuilds the policy that piezo-lab train saved with --weights (the network and action map "
                    "from the provenance of the table written with it, --like), loads the weights "
                    "(torch.load weights_only: no pickle) and exports its deterministic gains at --breakpoints, "
                    "projected onto the robust-margin constraint as train does, then evaluates the table.")
    e.add_argument("weights", help="the policy's state_dict (piezo-lab train --weights)")
    e.add_argument("--like", required=True, help="the gain table piezo-lab train wrote with those weights (its provenance)")
    e.add_argument("--out", required=True, help="gain table JSON to write")
    e.add_argument("--min-margin", type=_unit_float, default=None,
                   help="robust-margin constraint [1] of the exported rows (default: the --like table's)")
    e.add_argument("--json", help="write the evaluation as JSON")
    e.add_argument("--overwrite", action="store_true", help="replace existing --out/--json files (never an input)")
    _add_export_options(e)
    e.set_defaults(func=cmd_rl_export)
