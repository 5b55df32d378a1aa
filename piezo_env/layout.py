"""Index layout of the flat arrays the kernel reads and writes (no Python objects inside)."""

# ---- stage parameter vector P (float64[NP]) ----
(P_AMP_GAIN, P_VMIN, P_VMAX, P_ABW, P_SLEW_STEP, P_CP2, P_CE, P_TEM2, P_RELAX_A, P_HSCALE1,
 P_HKIND, P_HU_LO, P_HU_HI, P_HH, P_DAQ_LSB, P_DAQ_RANGE, P_LASER_RES, P_TRAVEL, P_DELAY,
 P_OBS_CP, P_OBS_CE, P_OBS_TEM, P_CKIND, P_CU_LO, P_CU_HI, P_CH,
 P_FB_CHARGE, P_FB_K0, P_FB_C0, P_FB_K1, P_FB_C1) = range(31)
#: P_FB_CHARGE = 1: the controller is fed the charge estimate y_i = K_i·V_e,i + C_i [µm]
#: instead of the laser (charge feedback, Chen et al.; baselines/methods.py, ``charge_feedback``)

# ---- output-side effects (piezo_env/plant/effects.py; what `piezo-lab diagnose` finds) ----
# P_FX = 1 runs the kernel's effects variant; every coefficient 0 = that effect off.
(P_FX,
 P_CREEP_W0, P_CREEP_W1, P_CREEP_W2,       # creep chain weights (dimensionless)
 P_CREEP_A0, P_CREEP_A1, P_CREEP_A2,       # their lag coefficients 1 − exp(−Ts/τ_j)
 P_DRIFT1, P_DRIFT2,                       # drift [µm per tick], [µm per tick²]
 P_CYC_AMP, P_CYC_K, P_CYC_PHI,            # cyclic error amplitude [µm], 2π/period [rad/µm], phase [rad]
 P_MODE_G, P_MODE_A1, P_MODE_A2,           # extra mode: matched-pole biquad g z⁻¹/(1 + a1 z⁻¹ + a2 z⁻²)
 P_MODE_GA, P_MODE_GB,                     # its weights on r_k and r_(k−1) (dimensionless)
 P_LEAK_K) = range(31, 49)                 # leak of c_e: Ts/R [µF], 0 = none
NP = 49

#: the loop refers piezo-side volts to the DAQ side by the nominal amplifier gain (docs/MODEL.md)
REF_GAIN = 10.0
#: the loop multiplies by this instead of dividing by REF_GAIN (a division on the tick's
#: serial dependency chain is slower; the reference does the same, so they stay bit-equal)
INV_REF_GAIN = 1.0 / REF_GAIN
DMAX = 8  # longest extra output delay [samples]

# ---- plant state vector FS (float64[NFS]) ----
FS_MECH = 0          # 4 paths x 3 states
FS_VAMP = 12         # 2
FS_RELAX = 14        # 2: relaxed hysteresis input x (DAQ-referred V)
FS_VE = 16           # 2: V_e after the last write
FS_UP = 18           # 2
FS_H0 = 20           # 2: hysteresis output at rest, subtracted so that u_h(rest) = 0
FS_FIFO = 22         # 2 * DMAX
FS_FIFO_POS = FS_FIFO + 2 * DMAX
# effects state (used only when P_FX = 1)
FS_CREEP = FS_FIFO_POS + 1   # 2 axes x 3 lag states [µm]
FS_TICK = FS_CREEP + 6       # ticks since the start of the run (drift time)
FS_MODE = FS_TICK + 1        # 2 axes x (z1, z2, r_k, r_(k−1)) of the extra mode
FS_LEAK = FS_MODE + 8        # 2: charge leaked from c_e [µC]
NFS = FS_LEAK + 2

# ---- noise columns (float64[n_t, 4]): laser A, laser B [µm], AI V_e0, V_e1 [V] ----
N_LASER0, N_LASER1, N_AI0, N_AI1 = range(4)
NNOISE = 4

# ---- recorded signals (float64[n_t, NSIG]) ----
SIGNALS = ("r", "y0", "y1", "y0_meas", "y1_meas", "u_ctrl", "u0", "u1", "u_cmp0", "u_cmp1",
           "v_amp0", "v_amp1", "u_h0", "u_h1", "u_p0", "u_p1", "v_e0", "v_e1",
           "u_remain0", "u_remain1")
NSIG = len(SIGNALS)
SIG = {name: i for i, name in enumerate(SIGNALS)}
(SIG_R, SIG_Y0, SIG_Y1, SIG_Y0_MEAS, SIG_Y1_MEAS, SIG_U_CTRL, SIG_U0, SIG_U1, SIG_U_CMP0, SIG_U_CMP1,
 SIG_V_AMP0, SIG_V_AMP1, SIG_U_H0, SIG_U_H1, SIG_U_P0, SIG_U_P1, SIG_V_E0, SIG_V_E1,
 SIG_U_REMAIN0, SIG_U_REMAIN1) = range(NSIG)

# ---- metric accumulators (float64[NM]) ----
(M_N, M_SA, M_SA2, M_MINA, M_MAXA, M_SB, M_SB2, M_MINB, M_MAXB,
 M_SS, M_SS2, M_MINS, M_MAXS, M_U0SQ, M_U1SQ, M_AO_CLIP, M_AMP_HIT, M_AI_CLIP,
 M_TRAVEL, M_STATUS, M_STOP_TICK, M_TICKS) = range(22)
NM = 22
STATUS_OK, STATUS_DIVERGED = 0, 1
#: a stage whose true |y| exceeds this [µm] (or is not finite) has diverged: the kernel stops it
DIVERGE_UM = 1e6
