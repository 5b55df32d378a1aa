"""Loopback emulator: the twin in a separate process, behind a local socket, paced at 5 kHz.

The server (``python -m piezo_env.hardware.emulator``, started by :class:`EmulatorBackend`)
plays the DAQ board and the stage: a 5 kHz clock on ``perf_counter_ns`` (sleep/spin, see
:mod:`.pacing`); at each edge j it applies the latest command received (held if none came
for edge j), advances the twin one tick (:class:`~piezo_env.hardware.sim_backend.SimPlant`;
with the config key ``"stage"``, a foreign stage's :class:`~piezo_env.foreign.plant.ForeignPlant`)
and sends the sample with its edge number and a late flag. The client sends one command per
sample and blocks on the next sample, as ``wait_for_next_sample_clock`` does on NI hardware;
so the real-time path (a process boundary, a socket, scheduling) is exercised for real.

Two clock modes:

* ``"hold"`` (default, the hardware's behaviour): the clock never waits; a command that
  arrives after its edge is late and the output holds its previous value for that period;
  samples the client did not read in time are *missed* (the client reads the newest).
* ``"wait"``: the plant waits for each command before its edge (the schedule is re-based
  after a late command, which is counted): the twin's trajectory is then exactly the
  kernel's for the same commands and noise, whatever the timing (tests compare to 1e-9).

Server-side watchdog: with no command for ``watchdog_periods`` periods the server ramps its
own outputs to 0 V over 20 ms (a stalled client must not leave the stage driven), and it
exits when the client's socket closes (also when the client was killed).

Wire format (little endian, fixed size): client → server ``<qqdd`` (type, edge, u0 [V],
u1 [V]); server → client ``<qqddddqq`` (type, edge, y0 [µm], y1 [µm], V_e0 [V], V_e1 [V],
late flag, late count).
"""

from __future__ import annotations

import json
import os
import select
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .backend import (SAMPLE_RATE_HZ, Backend, BackendTimeoutError, ChannelConfig, ConfigurationError,
                      HardwareError)

__all__ = ["EmulatorBackend", "serve", "CLOCK_MODES"]

CMD = struct.Struct("<qqdd")
MEAS = struct.Struct("<qqddddqq")
T_CMD, T_RESET, T_CLOSE, T_SAFE = 1, 2, 3, 4
T_HELLO, T_MEAS, T_ERROR = 10, 11, 12
CLOCK_MODES = ("hold", "wait")


# ---------------------------------------------------------------------------------------------
# server


class _Conn:
    def __init__(self, sock):
        self.sock = sock
        self.buf = bytearray()

    def send(self, *fields):
        self.sock.sendall(MEAS.pack(*fields))

    def poll(self, timeout_s: float | None):
        """Commands received within the timeout (None: block until one), as tuples; [] on timeout.
        Raises EOFError when the peer closed."""
        out = []
        if timeout_s is None or timeout_s > 0:
            r, _, _ = select.select([self.sock], [], [], timeout_s)
            if not r:
                return out
        while True:
            try:
                chunk = self.sock.recv(65536, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionResetError:
                raise EOFError from None
            if not chunk:
                if not out and len(self.buf) < CMD.size:
                    raise EOFError
                break
            self.buf += chunk
            if len(chunk) < 65536:
                break
        n = len(self.buf) // CMD.size
        for i in range(n):
            out.append(CMD.unpack_from(self.buf, i * CMD.size))
        del self.buf[:n * CMD.size]
        return out


#: the shortest default wait for a sample [s] (the default is the watchdog's time, 50 ms at 250 periods)
MIN_TIMEOUT_S = 0.05
#: how long a closing client waits for the server to exit before it kills it [s]
CLOSE_GRACE_S = 0.5


def serve(sock_path: str, config: dict) -> int:
    """Run the emulator server on a connected Unix socket until the client closes it."""
    from .pacing import wait_until

    mode = config.get("mode", "hold")
    fs = float(config.get("sample_rate_hz", SAMPLE_RATE_HZ))
    seed = int(config.get("seed", 0))
    n_ticks = config.get("n_ticks")
    wd_periods = int(config.get("watchdog_periods", 250))
    spin = int(config.get("spin_us", 0)) * 1000
    from .pacing import set_realtime_priority

    sched = set_realtime_priority(config.get("rt_priority"))
    period = int(round(1e9 / fs))
    if config.get("stage"):  # a foreign stage (piezo_env.foreign) instead of the twin: same read/write/seed
        from ..foreign import ForeignPlant, parse_stage_spec

        plant = ForeignPlant(parse_stage_spec(config["stage"]), seed)
    else:
        from ..params import TwinParams
        from ..simulator import Simulator
        from .sim_backend import SimPlant

        plant = SimPlant(Simulator(TwinParams(config.get("params") or {})), seed, n_ticks)
    plant.read()
    plant.write(0.0, 0.0)  # compile / load before the clock starts
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(sock_path)
    except OSError:  # the client is gone (killed while we loaded): leave no /tmp/piezo-emu-* folder behind
        for f in (lambda: os.unlink(sock_path), lambda: os.rmdir(os.path.dirname(sock_path))):
            try:
                f()
            except OSError:
                pass
        return 1
    conn = _Conn(s)
    conn.send(T_HELLO, 0, fs, 0.0, 0.0, 0.0, os.getpid(), 1 if sched.startswith("SCHED_FIFO") else 0)
    running = False
    j = 0
    t0 = 0
    u = (0.0, 0.0)
    fresh_tag = -1
    last_cmd_ns = 0
    late = 0
    ramp = None
    try:
        while True:
            if not running:
                msgs = conn.poll(None)
            else:
                t_next = t0 + (j + 1) * period
                if mode == "wait":
                    msgs = []
                    while fresh_tag < j:
                        got = conn.poll(max(0.0, (last_cmd_ns + wd_periods * period - time.perf_counter_ns()) * 1e-9))
                        if not got:
                            break  # watchdog: go on with the held (ramped) output
                        msgs += got
                        for m in got:
                            if m[0] == T_CMD:
                                u, fresh_tag, last_cmd_ns = (m[2], m[3]), m[1], time.perf_counter_ns()
                            elif m[0] != T_CMD:
                                fresh_tag = j  # a control message: handled below
                    now = time.perf_counter_ns()
                    if now > t_next:
                        late += 1
                        flag = 1
                        t0 = now - (j + 1) * period  # re-base: the plant waited, the clock follows
                        t_next = now
                    else:
                        flag = 0
                        wait_until(t_next, spin)
                else:
                    msgs = []
                    while True:
                        now = time.perf_counter_ns()
                        rest = t_next - now
                        if rest <= 0:
                            break
                        got = conn.poll((rest - spin) * 1e-9 if rest > spin else 0)
                        for m in got:
                            if m[0] == T_CMD:
                                u, fresh_tag, last_cmd_ns = (m[2], m[3]), m[1], time.perf_counter_ns()
                        msgs += [m for m in got if m[0] != T_CMD]
                        if msgs:
                            break
                    flag = 0 if fresh_tag >= j else 1
                    late += flag
                ctrl = [m for m in msgs if m[0] != T_CMD]
                if not ctrl:
                    if time.perf_counter_ns() - last_cmd_ns > wd_periods * period:
                        if ramp is None:
                            ramp = [u, 0]
                        n_r = max(1, int(0.02 * fs))
                        ramp[1] = min(ramp[1] + 1, n_r)
                        a = 1.0 - ramp[1] / n_r
                        u = (ramp[0][0] * a, ramp[0][1] * a)
                    else:
                        ramp = None
                    plant.write(u[0], u[1])
                    j += 1
                    y0, y1, ve0, ve1 = plant.read()
                    conn.send(T_MEAS, j, y0, y1, ve0, ve1, flag, late)
                    continue
                msgs = ctrl
            for m in msgs:
                if m[0] == T_RESET:
                    if m[1] >= 0:  # a new noise seed
                        plant.seed = int(m[1])
                    plant.reset()
                    j, late, u, fresh_tag, ramp = 0, 0, (0.0, 0.0), -1, None
                    y0, y1, ve0, ve1 = plant.read()
                    t0 = time.perf_counter_ns()
                    last_cmd_ns = t0
                    running = True
                    conn.send(T_MEAS, 0, y0, y1, ve0, ve1, 0, 0)
                elif m[0] == T_SAFE:
                    u = (0.0, 0.0)
                elif m[0] == T_CLOSE:
                    return 0
                elif m[0] == T_CMD:
                    u, fresh_tag, last_cmd_ns = (m[2], m[3]), m[1], time.perf_counter_ns()
    except (EOFError, BrokenPipeError, ConnectionResetError):
        return 0
    finally:
        s.close()


# ---------------------------------------------------------------------------------------------
# client


class EmulatorBackend(Backend):
    """The twin in a separate process at 5 kHz, as a clocked backend.

    :param params: TwinParams of the emulated stage (default: the calibrated twin).
    :param seed: noise seed; with ``n_ticks`` the noise equals ``Simulator.run``'s draws.
    :param mode: ``"hold"`` (hardware behaviour) or ``"wait"`` (deterministic plant), see the module.
    :param timeout_s: longest wait for a sample once running [s] (then :class:`BackendTimeoutError`);
        default in clock mode "hold" the watchdog's time ``watchdog_periods / sample_rate_hz`` (at least
        50 ms), so a stalled or SIGSTOPped server is found as fast as the safety watchdog would; 1 s in
        mode "wait" (the plant waits for each command).
    :param start_timeout_s: longest wait for the server to start (numba cache load) [s].
    :param watchdog_periods: the server's own watchdog [periods].
    :param rt_priority: run the server under SCHED_FIFO at this priority (opt-in, see
        :func:`~piezo_env.hardware.pacing.set_realtime_priority`).
    :param stage: a foreign stage's spec string (``"foreign:7"``, :mod:`piezo_env.foreign`): the
        server then emulates that stage instead of the twin (``params`` and ``n_ticks`` are
        not used for the plant; the controller's model still comes from ``params``).
    :param spin_us: the server spins (busy-waits) this long before each clock edge [µs] and
        sleeps in ``select`` before that; 0 (default) = never spin: the edge then comes with
        the scheduler's wake-up latency (~50 µs), but on this shared 2-core machine spinning
        measured 2-3× more late samples (the spinning process is preempted more).
    """

    name = "emulator"
    clocked = True

    def __init__(self, params=None, seed: int = 0, n_ticks: int | None = None, *, mode: str = "hold",
                 sample_rate_hz: float = SAMPLE_RATE_HZ, timeout_s: float | None = None, start_timeout_s: float = 180.0,
                 watchdog_periods: int = 250, spin_us: int = 0, rt_priority: int | None = None,
                 channels: ChannelConfig | None = None, sim=None, stage: str | None = None):
        super().__init__(sample_rate_hz, channels or ChannelConfig(("emu/u0", "emu/u1"), ("emu/ve0", "emu/ve1"),
                                                                   ("emu/y0", "emu/y1")))
        if mode not in CLOCK_MODES:
            raise ConfigurationError(f"emulator mode = {mode!r}: must be one of {CLOCK_MODES}")
        if sim is not None and params is None:
            params = sim.params
        if params is None:
            from ..params import TwinParams

            params = TwinParams()
        if abs(params["timing.sample_rate_hz"] - self.sample_rate_hz) > 1e-9:
            from .backend import SampleRateError

            raise SampleRateError(f"sample_rate_hz = {self.sample_rate_hz:g} Hz, but the twin runs at "
                                  f"{params['timing.sample_rate_hz']:g} Hz")
        if stage is not None:  # a bad spec string fails here with its message, not in the server process
            from ..foreign import ForeignStageError, parse_stage_spec

            try:
                self.stage_description = parse_stage_spec(stage).describe()
            except ForeignStageError as e:
                raise ConfigurationError(str(e)) from None
        self.stage = stage
        self.params = params
        self._sim = sim
        self.seed, self.n_ticks, self.mode = int(seed), n_ticks, mode
        self.watchdog_periods = int(watchdog_periods)
        # a stalled (e.g. SIGSTOPped) server is detected after the watchdog's time, not a longer timeout
        # (clock mode "hold", the hardware's behaviour; "wait" waits for each command by design: 1 s)
        if timeout_s is None:
            timeout_s = max(self.watchdog_periods / self.sample_rate_hz, MIN_TIMEOUT_S) if mode == "hold" else 1.0
        self.timeout_s = float(timeout_s)
        self.start_timeout_s = float(start_timeout_s)
        self.spin_us = int(spin_us)
        self.rt_priority = rt_priority
        self.server_rt = False
        self.proc = None
        self.sock = None
        self._dir = None
        self._buf = bytearray()
        self.server_late = 0

    @property
    def sim(self):
        if self._sim is None:
            from ..simulator import Simulator

            self._sim = Simulator(self.params)
        return self._sim

    def _open(self):
        self._dir = tempfile.mkdtemp(prefix="piezo-emu-")
        path = os.path.join(self._dir, "sock")
        lst = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        lst.bind(path)
        lst.listen(1)
        params = {k: list(v) if isinstance(v, tuple) else v for k, v in self.params.as_dict().items()}
        cfg = {"params": params, "seed": self.seed, "n_ticks": self.n_ticks, "mode": self.mode,
               "sample_rate_hz": self.sample_rate_hz, "watchdog_periods": self.watchdog_periods,
               "spin_us": self.spin_us, "rt_priority": self.rt_priority, "stage": self.stage}
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen([sys.executable, "-m", "piezo_env.hardware.emulator", path, json.dumps(cfg)],
                                     env=env, stdin=subprocess.DEVNULL)
        lst.settimeout(0.5)
        t_end = time.monotonic() + self.start_timeout_s
        try:
            while True:
                try:
                    self.sock, _ = lst.accept()
                    break
                except socket.timeout:
                    if self.proc.poll() is not None:
                        raise HardwareError(f"emulator process exited with code {self.proc.returncode} before "
                                            "connecting") from None
                    if time.monotonic() > t_end:
                        raise BackendTimeoutError(f"emulator did not connect within {self.start_timeout_s} s") from None
        finally:
            lst.close()
            self._remove_dir()   # connected (or failed): the socket's name is not needed any more, and a
            #                      client killed later leaves no /tmp/piezo-emu-* folder behind
        self.sock.settimeout(None)
        msg = self._recv(self.start_timeout_s)
        if msg[0] != T_HELLO:
            raise HardwareError(f"emulator: expected a hello message, got type {msg[0]}")
        self.server_rt = bool(msg[7])

    def _recv(self, timeout_s: float):
        """One server message (blocking up to timeout_s)."""
        t_end = time.perf_counter() + timeout_s
        while len(self._buf) < MEAS.size:
            rest = t_end - time.perf_counter()
            if rest <= 0:
                raise BackendTimeoutError(f"emulator: no sample within {timeout_s * 1e3:.1f} ms (stalled)")
            r, _, _ = select.select([self.sock], [], [], rest)
            if not r:
                continue
            try:
                chunk = self.sock.recv(65536)
            except OSError as e:   # ConnectionResetError when the server was killed mid-message
                raise HardwareError(f"emulator: the connection to the server was lost ({e.strerror or e})") from None
            if not chunk:
                raise HardwareError("emulator: the server closed the connection")
            self._buf += chunk
        m = MEAS.unpack_from(self._buf, 0)
        del self._buf[:MEAS.size]
        return m

    def _send(self, typ, tag=0, u0=0.0, u1=0.0):
        try:
            self.sock.sendall(CMD.pack(typ, tag, u0, u1))
        except OSError as e:
            raise HardwareError(f"emulator: send failed ({e})") from None

    def _reseed(self, seed):
        if seed < 0:
            raise ConfigurationError(f"emulator seed = {seed}: must be >= 0")
        self.seed = seed

    def _reset(self):
        self._buf.clear()
        self._send(T_RESET, self.seed)
        m = self._recv(max(self.timeout_s, 1.0))
        self.tick = 0
        self.server_late = 0
        return m[2], m[3], m[4], m[5]

    def _exchange(self, u0_v, u1_v):
        self._send(T_CMD, self.tick, u0_v, u1_v)
        m = self._recv(self.timeout_s)
        while len(self._buf) >= MEAS.size:  # newer samples already queued: the loop fell behind
            m = self._recv(self.timeout_s)
        if m[0] != T_MEAS:
            raise HardwareError(f"emulator: unexpected message type {m[0]}")
        edge = m[1]
        missed = edge - self.tick - 1
        late = m[6] != 0 or missed > 0
        self.last_late, self.last_missed = late, max(0, missed)
        self.late_count += int(late)
        self.missed_count += max(0, missed)
        self.server_late = m[7]
        self.tick = edge
        return m[2], m[3], m[4], m[5]

    def _safe_stop(self):
        self._send(T_SAFE)

    def _close(self):
        try:
            if self.sock is not None:
                try:
                    self.sock.sendall(CMD.pack(T_CLOSE, 0, 0.0, 0.0))
                except OSError:
                    pass
                self.sock.close()
        finally:
            self.sock = None
            if self.proc is not None:
                try:   # the server exits when the socket closes; a stopped or hung one is killed
                    self.proc.wait(timeout=CLOSE_GRACE_S)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
                self.proc = None
            self._remove_dir()

    def _remove_dir(self):
        if self._dir:
            try:
                os.unlink(os.path.join(self._dir, "sock"))
            except OSError:
                pass
            try:
                os.rmdir(self._dir)
            except OSError:
                pass
            self._dir = None

    def describe(self) -> dict:
        d = super().describe()
        d.update({"seed": self.seed, "mode": self.mode, "params_digest": self.params.digest(),
                  "server_pid": self.proc.pid if self.proc is not None else "", "server_sched_fifo": self.server_rt})
        if self.stage is not None:
            d.update(self.stage_description)
        return d


if __name__ == "__main__":
    sys.exit(serve(sys.argv[1], json.loads(sys.argv[2])))
