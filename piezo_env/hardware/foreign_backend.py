"""A foreign stage (:mod:`piezo_env.foreign`) behind the backend interface (in-process, unclocked), like ``SimBackend`` for the twin.

``piezo_env.hardware.realtime.run(ForeignBackend(stage, seed), reference, gains, ...)`` runs
the thesis controller on a foreign stage exactly as it would run on hardware; with the
safety layer's slew limiter off and wide limits it equals
:func:`piezo_env.foreign.closed_loop.run_closed_loop` (tests/test_foreign.py). It lives here, beside
``SimBackend``, because the hardware room imports the stage room and not the other way round.

The samples are those a controller receives (V_e read before the write, Fig. 2-15), so
the real-time loop's recording is ``next_row`` whatever the stage's own logging
convention (docs/FOREIGN.md, "The V_e row convention").
"""

from __future__ import annotations

from ..foreign.plant import ForeignPlant
from ..foreign.stage import ForeignStage, ForeignStageError, parse_stage_spec
from .backend import SAMPLE_RATE_HZ, Backend, ChannelConfig, ConfigurationError, SampleRateError

__all__ = ["ForeignBackend"]


class ForeignBackend(Backend):
    """A foreign stage as a backend.

    :param stage: a :class:`~piezo_env.foreign.stage.ForeignStage` or a spec string
        (``"foreign:7"``, see :func:`~piezo_env.foreign.stage.parse_stage_spec`).
    :param seed: noise seed (``reset(seed)`` changes it).
    """

    name = "foreign"
    clocked = False

    def __init__(self, stage: ForeignStage | str, seed: int = 0, *, sample_rate_hz: float = SAMPLE_RATE_HZ,
                 channels: ChannelConfig | None = None):
        super().__init__(sample_rate_hz, channels or ChannelConfig(("foreign/u0", "foreign/u1"),
                                                                   ("foreign/ve0", "foreign/ve1"),
                                                                   ("foreign/y0", "foreign/y1")))
        if isinstance(stage, str):
            try:
                stage = parse_stage_spec(stage)
            except ForeignStageError as e:
                raise ConfigurationError(str(e)) from None
        if not isinstance(stage, ForeignStage):
            raise ConfigurationError(f"stage: expected a ForeignStage or a spec string, got {type(stage).__name__}")
        if abs(stage.sample_rate_hz - self.sample_rate_hz) > 1e-9:
            raise SampleRateError(f"sample_rate_hz = {self.sample_rate_hz:g} Hz, but the foreign stage runs at "
                                  f"{stage.sample_rate_hz:g} Hz")
        self.stage = stage
        self.plant = ForeignPlant(stage, seed)

    def _open(self):
        self.plant.read()  # compile / load the plant functions before any clock runs
        self.plant.write(0.0, 0.0)

    def _reset(self):
        self.plant.reset()
        return self.plant.read()

    def _exchange(self, u0_v, u1_v):
        self.plant.write(u0_v, u1_v)
        self.tick += 1
        return self.plant.read()

    def _reseed(self, seed):
        if seed < 0:
            raise ConfigurationError(f"foreign backend seed = {seed}: must be >= 0")
        self.plant.seed = int(seed)

    def _close(self):
        pass

    def describe(self) -> dict:
        """The backend's channels plus the stage's public description and spec (no hidden parameter)."""
        d = super().describe()
        d.update(self.stage.describe())
        d["seed"] = self.plant.seed
        return d
