"""The thesis controller (ch. 6): observer, hysteresis linearization, synchronisation, outer PI."""
