"""Index layout of the foreign plant's flat arrays (numba reads floats and arrays only).

``par`` float64[NPAR]: the stage's constants (global block, two actuator blocks of NA
entries at ACT + i·NA, four mechanical paths of 15 entries at MECH + j·15);
``st`` float64[NST]: the plant state; ``noise`` float64[n, NNOISE]: standard normal
draws per tick. Filled by :func:`piezo_env.foreign.plant.pack`.
"""

from __future__ import annotations

# ---- global constants ----
(GP_AO_LSB, GP_AO_CMIN, GP_AO_CMAX, GP_AO_DNL, GP_AO_DNL_PHI,
 GP_AI_LSB, GP_AI_CMIN, GP_AI_CMAX, GP_AI_NOISE,
 GP_DELAY, GP_SAME_ROW,
 GP_KAPPA01, GP_KAPPA10,
 GP_MODE_ON, GP_MODE_A11, GP_MODE_A12, GP_MODE_A21, GP_MODE_A22, GP_MODE_C1, GP_MODE_C2,
 GP_MODE_IN0, GP_MODE_IN1, GP_MODE_OUT0, GP_MODE_OUT1,
 GP_DRIFT_SIGMA, GP_DRIFT_COMMON, GP_LASER_RHO, GP_TRAVEL,
 GP_CREEP_GAMMA, GP_CREEP_2B, GP_CREEP_DECAY,
 GP_CYC_A1, GP_CYC_A2, GP_CYC_K1, GP_CYC_K2,
 GP_HKIND, GP_HM) = range(37)
ACT = 40
# ---- per actuator (offset ACT + i·NA) ----
(A_GAIN, A_F11, A_F12, A_F21, A_F22, A_FB1, A_FB2, A_FC1, A_FC2,
 A_XPOLE, A_SLEW, A_VMIN, A_VMAX, A_VSAT, A_SATW,
 A_SLIN, A_SK, A_SCALE, A_HREST, A_RATE,
 A_NCP, A_NTEM, A_CE, A_LEAK,
 A_LASER_RES, A_LASER_SIG, A_CYC_PHI1, A_CYC_PHI2, A_CYC_OFF) = range(29)
NA = 30
MECH = ACT + 2 * NA
PATH = 15  # per path: A (3x3, row major), B (3), C (3)
NPAR = MECH + 4 * PATH
# path order (eq. 5.14): y0 <- u0, y0 <- u1, y1 <- u0, y1 <- u1
PATHS = ("g00", "g10", "g01", "g11")
PATH_IN = (0, 1, 0, 1)
PATH_OUT = (0, 0, 1, 1)

# ---- state ----
S_TICK, S_FIFO_POS = 0, 1
S_FIFO = 2  # 2 * DMAX entries (u0, u1 pairs)
SACT = 12
(SA_X1, SA_X2, SA_XP, SA_VAMP, SA_UH, SA_VE, SA_UP, SA_Q, SA_CREEP, SA_DRIFT, SA_NOISE, SA_YG) = range(12)
NSA = 12
S_MECH = SACT + 2 * NSA  # 4 paths x 3 states
S_MODE = S_MECH + 12     # 2
NST = S_MODE + 2

# ---- noise columns ----
N_LASER0, N_LASER1, N_AI0, N_AI1, N_DRIFT0, N_DRIFT1 = range(6)
NNOISE = 6

# ---- outputs of plant_read (float64[NRO]) ----
R_Y0M, R_Y1M, R_VE0, R_VE1, R_Y0T, R_Y1T, R_AI_CLIP = range(7)
NRO = 7
# ---- outputs of plant_write (float64[NWO]) ----
(W_AO_CLIP, W_AMP_HIT, W_U0Q, W_U1Q, W_VAMP0, W_VAMP1, W_UH0, W_UH1, W_UP0, W_UP1, W_VE0, W_VE1,
 W_Q0, W_Q1, W_YC0, W_YC1) = range(16)
NWO = 16
