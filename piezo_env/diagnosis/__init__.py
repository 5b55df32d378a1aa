"""Sim-to-real mismatch diagnosis of open-loop recordings (issue 6, ``docs/DIAGNOSIS.md``).

``diagnose(recording, params=None)`` calibrates the nominal twin on the training part of the
recording (interleaved blocks), re-identifies its linear dynamics (``plant_dynamics``), locates the residual (whiteness, input correlation, coherence, model-error
model, bins by time/frequency/region with Holm control), fits a catalogue of candidate
physics terms, scores them by held-out NRMSE and ΔBIC, and returns the JSON dict of
format ``piezo-lab-diagnosis/1``. ``write_report`` writes the Markdown report and plots.

Importing this package is light (numpy only); the numba simulator loads on first use.
"""

from __future__ import annotations

from .errors import DiagnosisError

__all__ = ["diagnose", "DiagnosisError", "write_report", "EFFECTS", "VERDICTS", "FORMAT"]

EFFECTS = ("creep", "rate_dependent_hysteresis", "delay", "amplifier_bandwidth", "slew_limit", "resonance",
           "thermal_drift", "charge_leakage", "cross_coupling", "saturation", "sensor_nonlinearity", "quantization")
#: the verdict's words: the catalogue, the re-identified linear part, and the answers without a cause
VERDICTS = EFFECTS + ("plant_dynamics", "none", "unexplained")
FORMAT = "piezo-lab-diagnosis/1"


def diagnose(rec, params=None, **kw):
    """See :func:`piezo_env.diagnosis.core.diagnose`."""
    from .core import diagnose as _d

    return _d(rec, params, **kw)


def write_report(result, directory, **kw):
    """See :func:`piezo_env.diagnosis.report.write_report`."""
    from .report import write_report as _w

    return _w(result, directory, **kw)
