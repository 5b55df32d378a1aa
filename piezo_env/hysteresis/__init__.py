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

from . import everett as _everett_mod
from . import preisach as _preisach_mod
from . import relay_grid as _relay_mod
from .everett import *  # noqa: F401,F403  (each submodule's __all__ is the public API)
from .preisach import *  # noqa: F401,F403
from .relay_grid import *  # noqa: F401,F403

__all__ = [*_everett_mod.__all__, *_preisach_mod.__all__, *_relay_mod.__all__]
