"""Preisach hysteresis of the piezo stage (thesis ch. 3 and 5).

* :mod:`.everett` — Everett (triangle) functions ``P(α, β)``: the constrained 4th-order
  polynomial of eq. 3.6/5.1 in factored form, and tabulated; conversions to the thesis
  coefficients ``C_ij``.
* :mod:`.preisach` — turning-point (memory-stack) Preisach operator (eq. 3.3/3.5),
  numba, O(1) amortised per sample, plus the input-relaxation helper for the
  rate-dependent extension.
* :mod:`.relay_grid` — slow relay-grid Preisach model, the independent test reference.

All numba functions take plain arrays/scalars so they can be called from other
``@njit`` kernels (see docs/ARCHITECTURE.md, "Hysteresis kernel interface").

Note: the re-exported function ``everett`` shadows the submodule of the same name as a
package attribute, so write ``from piezo_env.hysteresis.everett import ...`` (which
works) rather than ``import piezo_env.hysteresis.everett as m`` (which yields the
function).
"""

from .everett import (
    KIND_POLY,
    KIND_TABLE,
    N_POLY,
    POLY_EXPONENTS,
    THESIS_EXPONENTS,
    everett,
    everett_poly,
    everett_py,
    everett_table,
    factored_to_thesis,
    no_coeffs,
    no_table,
    project_constraint,
    tabulate,
    thesis_eval,
    thesis_to_factored,
    validate_table,
)
from .preisach import (
    MAXD,
    PreisachPy,
    preisach_output,
    preisach_reset,
    preisach_run,
    preisach_run_py,
    preisach_state,
    preisach_step,
    relax_coefficient,
    relax_step,
)
from .relay_grid import relay_grid_run, relay_grid_weights

__all__ = [
    "KIND_POLY",
    "KIND_TABLE",
    "N_POLY",
    "POLY_EXPONENTS",
    "THESIS_EXPONENTS",
    "everett",
    "everett_poly",
    "everett_table",
    "everett_py",
    "thesis_to_factored",
    "factored_to_thesis",
    "project_constraint",
    "thesis_eval",
    "tabulate",
    "validate_table",
    "no_table",
    "no_coeffs",
    "MAXD",
    "preisach_state",
    "preisach_reset",
    "preisach_step",
    "preisach_output",
    "preisach_run",
    "preisach_run_py",
    "PreisachPy",
    "relax_step",
    "relax_coefficient",
    "relay_grid_run",
    "relay_grid_weights",
]
