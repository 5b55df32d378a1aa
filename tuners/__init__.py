"""Tuners for the controller's gains: gain tables, Bayesian optimisation (Optuna), comparison.

Kept light at import (the CLI's ``piezo_env.cli.tune`` and ``.train`` import it): the submodules are loaded on first use.

* :mod:`tuners.gaintable` — :class:`GainTable` (``piezo-lab-gaintable/1`` JSON, CSV, C header,
  monotone log-frequency interpolation, K_A(f) fit).
* :mod:`tuners.bo` — per-frequency Optuna studies with a robust-stability constraint.
* :mod:`tuners.schedule` — the schedule tuned as the controller runs it: rows refined block by block
  on the interpolated gains, the margin held at every 1 Hz from 10 to 200 Hz.
* :mod:`tuners.compare` — gain tables side by side on the twin.
"""

__all__ = ["GainTable", "GainTableError", "fit_ka"]


def __getattr__(name):
    if name in __all__:
        from . import gaintable

        return getattr(gaintable, name)
    raise AttributeError(f"module 'tuners' has no attribute {name!r}")
