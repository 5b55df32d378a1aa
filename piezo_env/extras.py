"""Optional parts of the lab and the extra that installs each (``pip install 'piezo-lab[EXTRA]'``).

The core install (``pip install piezo-lab``) holds the twin, the envs, the CLI, the recordings
(CSV, NPZ, MAT) and the identification. A command that needs a module of an extra that is not
installed says which extra to install, in one line (the CLI's exit code 2), instead of a traceback:
:func:`missing_extra_message` turns the ``ModuleNotFoundError`` into that line.
"""

from __future__ import annotations

from .errors import PiezoLabError

#: top-level module -> the extra of pyproject.toml that installs it
EXTRA_OF_MODULE = {
    "optuna": "tune", "tqdm": "tune", "cmaes": "tune", "psycopg": "tune",
    "torch": "rl", "stable_baselines3": "rl", "tensorboard": "rl",
    "pyarrow": "io", "h5py": "io",
    "nidaqmx": "hardware",
    "pytest": "test",
}


class MissingExtraError(PiezoLabError, ImportError):
    """A module of an optional extra is not installed; the message names the extra."""


def _missing_module(err: BaseException) -> str | None:
    """The top-level name of the missing module behind ``err`` (also when it was re-raised as
    another ImportError ``from None``: the original stays in ``__context__``)."""
    seen = 0
    while err is not None and seen < 10:
        if isinstance(err, ModuleNotFoundError) and err.name:
            return err.name.split(".")[0]
        err = err.__cause__ or err.__context__
        seen += 1
    return None


def missing_extra_message(err: BaseException) -> str | None:
    """One line naming the extra that installs the module ``err`` misses, or None if that module
    belongs to no extra (a genuine bug, to be raised as it is)."""
    mod = _missing_module(err)
    extra = EXTRA_OF_MODULE.get(mod or "")
    if extra is None:
        return None
    return f"this needs the [{extra}] extra ({mod} is not installed): pip install 'piezo-lab[{extra}]' (or '[all]')"


def require(module: str) -> None:
    """Import ``module`` or raise :class:`MissingExtraError` naming its extra."""
    import importlib

    try:
        importlib.import_module(module)
    except ModuleNotFoundError as e:
        msg = missing_extra_message(e)
        if msg is None:
            raise
        raise MissingExtraError(msg) from None
