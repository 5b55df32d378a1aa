# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # piezo-lab in one hour
#
# This notebook walks through the lab from the model to a diagnosis, one step per section:
#
# 1. the **digital twin** of the dual-piezo stage, tracking a 30 Hz sine with the thesis's gains;
# 2. the **thesis baseline**: its controller at its four references, beside its published tables;
# 3. **one Bayesian tune** of the gains (Optuna, CMA-ES, on a SQLite file);
# 4. the tuned **gain table exported to C**, as an embedded controller would include it;
# 5. the **Gymnasium env** whose actions are the gains, with a few hundred steps of PPO
#    (Stable-Baselines3);
# 6. **one diagnosis**: a recording with a hidden effect, and the diagnosis naming it.
#
# It is a jupytext script: run it as plain Python (`python docs/tutorial.py`, figures go to PNG
# files) or open it as a notebook (`jupytext --to notebook docs/tutorial.py`, then
# `jupyter lab docs/tutorial.ipynb`). The default settings take a few minutes on two cores;
# `PIEZO_TUTORIAL_SHORT=1` selects the short settings that CI runs (about a minute).
# The first simulation compiles the numba kernel (a minute or two in a fresh checkout; later
# runs load it from the cache).
#
# **Units** throughout, as in the whole lab: positions in µm, errors in nm, voltages in V (DAQ side:
# the amplifier's input, unless said otherwise), time in s, frequencies in Hz; the loop runs at
# 5 kHz, so one tick is 200 µs.

# %%
import os
import sys
import tempfile
import time
from pathlib import Path

import matplotlib

if "ipykernel" not in sys.modules:      # plain Python: no screen, the figures go to files
    matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

SHORT = os.environ.get("PIEZO_TUTORIAL_SHORT") == "1"
OUT = Path(os.environ.get("PIEZO_TUTORIAL_OUT") or tempfile.mkdtemp(prefix="piezo-tutorial-"))
OUT.mkdir(parents=True, exist_ok=True)
T_START = time.perf_counter()


def show(fig, name: str) -> None:
    """Inline in a notebook; a PNG in OUT when run as a script."""
    if "ipykernel" in sys.modules:
        plt.show()
    else:
        path = OUT / f"{name}.png"
        fig.savefig(path, dpi=100)
        print(f"figure: {path}")
    plt.close(fig)


print(f"settings: {'short (CI)' if SHORT else 'default'}; files in {OUT}")

# %% [markdown]
# ## 1. The twin
#
# The stage is a flexure moved by **two piezo actuators** (axis 0 and axis 1), each a pair of
# stacks behind an amplifier (×10, −20…120 V). Two laser interferometers read the position:
# **path A** (`y0`, at the centre, the one the outer loop feeds back) and **path B** (`y1`, at the
# edge). Piezo stacks are *hysteretic*: the displacement depends on the voltage's history,
# which the twin models with a rate-dependent **Preisach** operator; the mechanics is a
# cross-coupled 2×2 transfer function G identified in the thesis (chapter 5).
#
# The thesis's controller, every 200 µs:
#
# * an outer **PI** (Kp [V/µm], Ki [V/µm per tick]) on `r − F(z)·y0`, with the feedback filter
#   F(z) = (1 − β_f)/(1 − β_f z⁻¹);
# * a **hysteresis linearisation** per actuator: the controller's own Preisach model predicts the
#   hysteretic part of the next step, scaled by **K_A** and smoothed by F1(β1), and adds it to the
#   command;
# * a cross-coupled **sync PI** (Dp [V/µm], Di [V/µm per tick]) on `y0 − y1` that keeps the two
#   actuators together.
#
# `Gains()` holds these eight numbers; its defaults are the thesis's 30 Hz row of Table 7-1.
# `Simulator().run(reference, gains, seed)` runs one episode in the numba kernel and returns the
# metrics and (with `record=True`, the default) every signal at every tick.

# %%
from piezo_env import Gains, Simulator, references

sim = Simulator()                       # the calibrated default twin
g_thesis = Gains()                      # Table 7-1, 30 Hz row: K_A0 13.6, K_A1 13.5, β1 0.963
ref = references.sine(30.0, duration_s=0.3 if SHORT else 0.5)   # 1.2 + 1.2 sin(2π·30 t) µm
t0 = time.perf_counter()
res = sim.run(ref, g_thesis, seed=0)
print(f"{ref.n} ticks ({ref.n / 5000:.2f} s of stage time) in {time.perf_counter() - t0:.2f} s "
      "(numba compiles on the first call)")
print("gains:", g_thesis)
err = res.metrics["error_std_nm"]
print(f"tracking error std: path A {err['a']:.2f} nm, path B {err['b']:.2f} nm "
      f"(the first {ref.meta['warmup_s']} s are not scored)")

# %% [markdown]
# The reference `r` and the two measured positions overlap at this scale (a 2.4 µm swing tracked
# to a few nm), so the lower panel shows the error in nm. The start (before the dotted line) is
# the warm-up that the metrics leave out.

# %%
s = res.signals
fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
ax1.plot(res.t, s["r"], "k", lw=2, label="reference r")
ax1.plot(res.t, s["y0_meas"], lw=1, label="y0 (path A, centre)")
ax1.plot(res.t, s["y1_meas"], lw=1, ls="--", label="y1 (path B, edge)")
ax1.set_ylabel("position [µm]")
ax1.legend(loc="upper right", fontsize=8)
ax1.set_title("the twin with the thesis gains, 30 Hz sine")
ax2.plot(res.t, 1e3 * (s["r"] - s["y0_meas"]), lw=0.8, label="r − y0 (A)")
ax2.plot(res.t, 1e3 * (s["r"] - s["y1_meas"]), lw=0.8, label="r − y1 (B)")
ax2.axvline(ref.meta["warmup_s"], color="k", ls=":")
ax2.set_ylim(-60, 60)
ax2.set_xlabel("t [s]")
ax2.set_ylabel("error [nm]")
ax2.legend(loc="upper right", fontsize=8)
fig.tight_layout()
show(fig, "1_twin_sine30")

# %% [markdown]
# ## 2. The thesis baseline
#
# `baselines.reproduce` runs the thesis's three configurations (`none`: no compensation, no sync;
# `lin`: linearisation only; `lin_sync`: linearisation and sync, the final one) at its four
# references (a stair of 0.4 µm steps, 30, 60 and 100 Hz sines), with the gains of Table 7-1,
# averaged over noise seeds. The thesis's tables do not name the laser path; the lab compares
# them with the edge path B (docs/MODEL.md says why). The command line does the same with
# `piezo-lab evaluate --baseline thesis`; `--baseline all` adds the other methods of the thesis's
# comparison (docs/BASELINES.md).

# %%
from baselines.reproduce import reproduce

rep = reproduce(seeds=(0,) if SHORT else (0, 1, 2), duration_s=0.5 if SHORT else 1.0)
print(f"{'config':9s} {'reference':9s} {'std A [nm]':>10s} {'std B [nm]':>10s} {'thesis [nm]':>11s} {'B / thesis':>10s}")
for r in rep["results"]:
    th = r.get("thesis_std_nm")
    print(f"{r['config']:9s} {r['reference']:9s} {r['error_std_nm']['a']:10.2f} {r['error_std_nm']['b']:10.2f} "
          f"{th if th else '-':>11} {format(r['ratio_b'], '10.2f') if 'ratio_b' in r else '-':>10}")

# %% [markdown]
# The final configuration lands within ±50 % of the thesis at every reference. What the twin does
# *not* reproduce is how much worse the thesis got without sync (2.7-7× on the sines; here about
# 1.3-1.5×): docs/MODEL.md traces that to a slow drift between the two paths that the twin does
# not model. The bars below show the same numbers (path B, log scale).

# %%
refs = ["stair", "sine30", "sine60", "sine100"]
fig, ax = plt.subplots(figsize=(8, 3.5))
for j, cfg_name in enumerate(["none", "lin", "lin_sync"]):
    vals = [next(r["error_std_nm"]["b"] for r in rep["results"] if r["config"] == cfg_name and r["reference"] == x)
            for x in refs]
    ax.bar(np.arange(4) + (j - 1) * 0.27, vals, 0.27, label=f"twin, {cfg_name}")
pub = [rep["thesis"]["lin_sync"][x]["std_nm"] for x in refs]
ax.scatter(np.arange(4) + 0.27, pub, marker="_", s=300, color="k", zorder=3, label="thesis, lin_sync")
ax.set_xticks(range(4), refs)
ax.set_yscale("log")
ax.set_ylabel("error std, path B [nm]")
ax.set_title("the thesis controller on the twin")
ax.legend(fontsize=8)
fig.tight_layout()
show(fig, "2_thesis_baseline")

# %% [markdown]
# ## 3. One Bayesian tune
#
# A gain table holds one set of gains per **breakpoint frequency**; the controller interpolates
# between rows for references in between. `tuners.bo.tune` runs one Optuna study per breakpoint.
# Each trial:
#
# 1. checks the **robust-stability constraint**: the small-gain test of the thesis's chapter 6.4
#    certifies a relative hysteresis residue up to 1/‖T_I‖∞; the tune requires at least 0.2 (the
#    thesis gains reach 0.236), so no tuned row can be one the theory cannot vouch for;
# 2. runs the sine at f for four noise seeds in one kernel batch (0.5 s, the first 0.1 s unscored);
# 3. scores the risk: the mean of the worst quarter of the seeds (CVaR) of
#    `max(std_A/std_A⁰, std_B/std_B⁰) + 0.1·sync/sync⁰`, where ⁰ is the thesis on the same seed:
#    a score of 0.7 means "30 % better than the thesis on both paths".
#
# Trial 0 of every study is the thesis's row, so a tuned row is never worse than the thesis on
# this objective. The settings below are those of `piezo-lab tune --preset demo` (CMA-ES, outer
# PI tuned too, ratios to the thesis) with far fewer trials: the demo runs 600 per row, the
# shipped table 1200. `batch=24` evaluates one CMA-ES generation in one kernel call. The
# studies live in a SQLite file, so a rerun resumes, and optuna-dashboard can open it
# (docs/TUNING.md).

# %%
from tuners import bo

FREQS = [30.0] if SHORT else [30.0, 60.0, 100.0]
N_TRIALS = 24 if SHORT else 480           # per breakpoint; 24 = one CMA-ES generation
db = OUT / "tune.db"
cfg = bo.TuneConfig(frequencies_hz=FREQS, n_trials=N_TRIALS, sampler="cmaes", tune_outer=True, paths="rel",
                    w_sync=0.1, seed=0, storage=f"sqlite:///{db}", batch=24)
t0 = time.perf_counter()
table, wall = bo.tune(cfg, progress_bar=False)
print(f"{len(FREQS)} studies x {N_TRIALS} trials in {time.perf_counter() - t0:.1f} s; "
      f"studies: {[cfg.study_name(f) for f in FREQS]}")
print("same as: piezo-lab tune --preset demo --frequencies", ",".join(f"{f:g}" for f in FREQS),
      f"--trials {N_TRIALS} --batch 24 --stair-hz 0 --storage sqlite:///{db} --out table.json")
for f, g, m in zip(table.breakpoints_hz, table.gains, table.margins):
    b = table.provenance["best"][f"{f:g}"]
    print(f"{f:5g} Hz: risk {b['objective']:.3f} (thesis 1.1), std A/B {b['std_a_nm']:.2f}/{b['std_b_nm']:.2f} nm, "
          f"margin {m:.3f}; Kp {g.kp:.3f} V/µm, Ki {g.ki:.3f} V/µm per tick, K_A {g.k_a0:.1f}/{g.k_a1:.1f}, "
          f"β1 {g.beta_f1:.3f}, Dp {g.sync_kp:.3f} V/µm, Di {g.sync_ki:.3f} V/µm per tick")

# %% [markdown]
# Each dot is a trial, in the order CMA-ES asked them; the line is the best feasible risk so far
# (an infeasible trial, below the margin 0.2, can never become the row). With the short settings'
# 24 trials the best row is at best a little better than the thesis (risk 1.1 = the thesis
# itself); the demo's 600 trials per row reach about 0.6-0.75 (docs/TUNING.md).

# %%
import optuna
from optuna.trial import TrialState

storage = bo.make_storage(cfg.storage, None)
fig, ax = plt.subplots(figsize=(8, 3.5))
for f in FREQS:
    st = optuna.load_study(study_name=cfg.study_name(f), storage=storage)
    done = [t for t in st.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]
    x = np.array([t.number for t in done])
    y = np.array([t.user_attrs.get("objective_nm", t.value) for t in done])
    feas = np.array([bo.is_feasible(t) for t in done])
    best = np.minimum.accumulate(np.where(feas, y, np.inf))
    (line,) = ax.plot(x, best, label=f"{f:g} Hz, best feasible so far")
    ax.scatter(x[feas], y[feas], s=12, color=line.get_color(), alpha=0.6)
    ax.scatter(x[~feas], y[~feas], s=12, marker="x", color=line.get_color(), alpha=0.4)
ax.axhline(1.1, color="k", ls=":", label="thesis (1 + 0.1)")
ax.set_yscale("log")
ax.set_xlabel("trial (dots: feasible, crosses: margin < 0.2; pruned trials not shown)")
ax.set_ylabel("risk (ratio to the thesis)")
ax.set_title("Bayesian tune (CMA-ES), one study per breakpoint")
ax.legend(fontsize=8)
fig.tight_layout()
show(fig, "3_tune_history")

# %% [markdown]
# ## 4. The gain table, exported to C
#
# `table` is a `tuners.gaintable.GainTable`: saved as JSON (`piezo-lab-gaintable/1`, with the
# provenance of the tune and the robust margin of every row), exportable as CSV and as a C
# header for the embedded controller. The header holds one `static const float` array per gain
# over the breakpoints, the margins, and the table's settings as `#define`s. Every load of a table
# re-checks each row's stability on the twin it is used with. The command line: `piezo-lab export
# table.json --format c-header --out gains.h`.

# %%
from tuners.gaintable import GainTable

path = table.save(OUT / "table.json")
back = GainTable.load(path)             # validated on load: units, ranges, stability of every row
header = back.to_c_header(OUT / "gains.h")
print(header)

# %% [markdown]
# Between breakpoints the controller interpolates each gain in ln f (monotone PCHIP, so nothing
# overshoots); below the lowest row and above the highest it holds the end rows. Here is K_A per
# axis against frequency, the tuned table beside the thesis's Table 7-1. Each tuned row is an
# independent optimum, so K_A can jump from one row to the next where the thesis's falls smoothly
# (about as f^−0.7): what such a schedule does *between* its rows is a question of its own
# (`piezo-lab compare` scores it there; docs/TUNING.md).

# %%
thesis_table = GainTable.from_thesis()
fq = np.geomspace(10, 200, 80)
fig, ax = plt.subplots(figsize=(7, 3.5))
for tab, name, ls in ((thesis_table, "thesis", "-"), (back, "tuned", "--")):
    ax.plot(fq, [tab.gains_at(f).k_a0 for f in fq], ls=ls, label=f"{name} K_A0")
    ax.plot(fq, [tab.gains_at(f).k_a1 for f in fq], ls=ls, label=f"{name} K_A1")
ax.set_xscale("log")
ax.set_yscale("log")
ax.set_xlabel("reference frequency [Hz]")
ax.set_ylabel("K_A [1]")
ax.set_title("scheduled gain K_A(f)")
ax.legend(fontsize=8)
fig.tight_layout()
show(fig, "4_gain_schedule")

# %% [markdown]
# ## 5. The env, with Stable-Baselines3
#
# `import piezo_env` registers Gymnasium ids whose **action is the controller's gains** (scaled to
# [−1, 1]) and whose reward is minus the log tracking error. The contextual bandit
# `piezo_env/PiezoStageBandit-v0` is the simplest: the observation describes the reference
# (frequency, amplitude), one action sets the gains for a whole 0.5 s episode, and the episode
# ends. Its reference frequency is drawn log-uniform in 10-200 Hz, so a policy learns a *schedule*:
# gains as a function of f, i.e. a gain table.
#
# Below, PPO runs a few hundred steps, just to show the loop; the gain box is narrowed around
# Table 7-1, because the full box's centre is unstable and an untrained policy acts near the
# centre. It will not learn much in this budget. The real run is `make rl` (PPO, 1.8 M episodes,
# about 25 min on two cores, with the thesis's schedule as prior and the robust-margin
# constraint; docs/RL.md), whose table is shipped as `tuners/data/rl_ppo_table.json`.

# %%
import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor

import piezo_env  # noqa: F401  (registers the ids)

box = {"gain_ranges": {"k_a0": (2.0, 40.0), "k_a1": (2.0, 40.0), "sync_ki": (0.0, 0.12)}}
env = Monitor(gym.make("piezo_env/PiezoStageBandit-v0", **box))
print("action space:", env.action_space, "= K_A0, K_A1, β1, Dp, Di scaled to [-1, 1]")
print("observation:", env.observation_space.shape)
STEPS = 256 if SHORT else 2048
torch.set_num_threads(1)                # these networks are tiny: one thread is faster (and deterministic)
model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=4, learning_rate=3e-4, seed=0, verbose=0)
t0 = time.perf_counter()
model.learn(total_timesteps=STEPS)
print(f"PPO: {STEPS} episodes of 0.5 s in {time.perf_counter() - t0:.1f} s")

# %% [markdown]
# The policy's deterministic gains at three frequencies, and the tracking they give (the env's
# `info` carries the metrics of the episode and the gains in force):

# %%
for f in (30.0, 60.0, 100.0):
    obs, info = env.reset(seed=1, options={"frequency_hz": f, "amplitude_um": 1.2, "noise_seed": 0})
    action, _ = model.predict(obs, deterministic=True)
    obs, reward, terminated, truncated, info = env.step(action)
    g, m = info["gains"], info["episode_metrics"]
    print(f"{f:5g} Hz: K_A {g['k_a0']:5.1f}/{g['k_a1']:5.1f}, β1 {g['beta_f1']:.3f}, Dp {g['sync_kp']:.3f} V/µm, "
          f"Di {g['sync_ki']:.3f} V/µm per tick -> std A/B {m['error_std_nm']['a']:.1f}/{m['error_std_nm']['b']:.1f} nm, "
          f"reward {reward:.2f}")

rew = np.asarray(env.get_episode_rewards())
fig, ax = plt.subplots(figsize=(7, 3))
ax.plot(rew, ".", ms=2, alpha=0.4, label="episode")
k = max(1, len(rew) // 16)
ax.plot(np.arange(k - 1, len(rew)), np.convolve(rew, np.ones(k) / k, mode="valid"), label=f"mean of {k}")
ax.set_xlabel("episode (one 0.5 s reference)")
ax.set_ylabel("reward [−log10(1 + error/nm)]")
ax.set_title("PPO on piezo_env/PiezoStageBandit-v0 (a short run)")
ax.legend(fontsize=8)
fig.tight_layout()
show(fig, "5_ppo_rewards")

# %% [markdown]
# ## 6. One diagnosis
#
# A twin is never the stage. `piezo_env.diagnosis.diagnose` takes an open-loop recording (time,
# DAQ command u0 [V], position y0 [µm], optionally the charge voltage V_e), calibrates the nominal
# twin on a training part, looks where the residual is structured, fits a catalogue of physical
# effects the twin leaves out (creep, delay, amplifier bandwidth, drift, …), scores each on the
# **held-out** part (NRMSE and ΔBIC), and names the mismatch, or says `none`, or `unexplained`.
#
# To know the right answer, the recording here is made by the twin itself
# (`piezo_env.diagnosis.synth.make_recording`, the generator of the diagnosis's tests and proof):
# a slightly *perturbed* twin (loss slope, hysteresis width, G gains), driven by a chirp, with one
# **hidden effect**: one extra sample of loop delay (200 µs), scaled so that its contribution is
# smaller than the misfit of the uncalibrated twin. The command line is `piezo-lab diagnose
# rec.csv --report out/diag`.

# %%
from piezo_env.diagnosis import diagnose
from piezo_env.diagnosis.synth import make_recording

rec, truth = make_recording("delay", excitation_kind="chirp", duration_s=2.5, seed=1)
print(f"recording: {len(rec['t'])} samples at 5 kHz; hidden: {truth['effect']} {truth['settings']}, "
      f"its RMS contribution {1e3 * truth['contribution_rms']:.1f} nm < the nominal misfit "
      f"{1e3 * truth['nominal_misfit_rms']:.1f} nm")
t0 = time.perf_counter()
result = diagnose(rec, quick=True)
print(f"diagnosis in {time.perf_counter() - t0:.1f} s")
print("verdict:", result["verdict"])
for fnd in result["findings"]:
    print(f"  {fnd['effect']}: held-out NRMSE {fnd['nrmse_test_before']:.4f} -> {fnd['nrmse_test_after']:.4f}, "
          f"ΔBIC {fnd['delta_bic']:.0f}, parameters {fnd['parameters']}")
print("as twin parameters:", result["effects"])

# %% [markdown]
# The residual of the calibrated nominal twin against the recording, and of the twin with the named
# effect: the delay shows where the chirp is fast, and disappears once the finding is in the model.
# `result["effects"]` is a valid parameter override (`TwinParams(result["effects"])`): the
# diagnosed twin runs in the Simulator, the envs and the tuner, so the next tune can be on it.

# %%
d = result.details
model_ = d["model"]
tt = model_.t
e_nom = 1e3 * (model_.ys[0] - model_.predict(d["nominal"])[0])
e_fin = 1e3 * (model_.ys[0] - model_.predict(d["final"])[0])
lim = 1.3 * np.percentile(np.abs(e_nom[model_.te]), 99.5)
fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), gridspec_kw={"width_ratios": [3, 1]}, sharey=True)
for ax, (a, b) in zip(axes, ((tt[0], tt[-1]), (0.76, 0.80))):
    ax.fill_between(tt, -lim, lim, where=model_.te, color="0.9", step="mid", label="held out")
    ax.plot(tt, e_nom, lw=0.6, label="calibrated nominal twin")
    ax.plot(tt, e_fin, lw=0.6, label=f"with {', '.join(result['verdict'])}")
    ax.set_xlim(a, b)
    ax.set_xlabel("t [s]")
axes[0].set_ylim(-lim, lim)
axes[0].set_ylabel("residual y0 − model [nm]")
axes[0].set_title(f"hidden {truth['effect']}: verdict {result['verdict']}")
axes[1].set_title("zoom: the chirp at its fastest")
axes[0].legend(fontsize=8, loc="lower left")
fig.tight_layout()
show(fig, "6_diagnosis_residual")

# %% [markdown]
# ## Where to go next
#
# * `make demo`: the thesis reproduced, a 600-trial tune, the export and the comparison with the
#   shipped tables (about 8 minutes); `piezo-lab compare thesis out/table.json` scores a table
#   at the references and between its rows.
# * From your own stage to tuned gains: `piezo-lab calibrate`, `tune --params`, `run --table`,
#   `diagnose` (the README's second section).
# * The API reference: `make docs`, then `out/docs/index.html`.

# %%
print(f"tutorial done in {time.perf_counter() - T_START:.0f} s; files in {OUT}")
