"""The 5 kHz loop: whole-episode numba kernel, plain-Python reference, per-tick stepper."""
