"""The progress convention, -v/-q and the exit codes of the CLI (piezo_env/progress.py, logs.py, cli/app.py)."""

from __future__ import annotations

import io
import logging
import os
import re
import subprocess
import sys
import threading
import tty
from pathlib import Path

import pytest

from piezo_env import progress
from piezo_env.cli import main
from piezo_env.cli.app import EXIT_1, EXIT_CODES, build_parser, exit_code_tables
from piezo_env.logs import configure
from piezo_env.progress import Progress

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True)
def _info_logging():
    """The CLI's default: the piezo_env loggers at INFO on stderr (main() sets it on every call)."""
    configure(logging.INFO)
    yield
    configure(logging.INFO)


class Terminal:
    """A pseudo-terminal: ``stream`` is its writing end (a file object that is a TTY, raw: no
    newline translation); :meth:`text` closes it and returns all that was written to it. A
    thread drains the other end meanwhile, so that a writer never blocks on a full buffer."""

    def __init__(self):
        self._master, slave = os.openpty()
        tty.setraw(slave)
        self.stream = os.fdopen(slave, "w", closefd=True)
        self._chunks = []
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()

    def _drain(self):
        while True:
            try:
                b = os.read(self._master, 65536)
            except OSError:          # EIO: the writing end is closed and all was read
                return
            if not b:
                return
            self._chunks.append(b)

    def text(self) -> str:
        self.stream.close()
        self._reader.join(10)
        os.close(self._master)
        return b"".join(self._chunks).decode()


# ------------------------------------------------------------------ the reporter
def test_nothing_per_update_off_a_terminal_and_one_summary(capsys):
    buf = io.StringIO()                   # a file: no terminal
    with Progress(1000, "job", unit="item", stream=buf) as bar:
        for _ in range(1000):
            bar.update()
    assert not bar.live and buf.getvalue() == ""
    err = capsys.readouterr().err        # the summary goes through logging to stderr, once
    assert "\r" not in err and len(err.splitlines()) == 1
    assert re.fullmatch(r"job: 1000/1000 items in \d+\.\d s\n", err), err


def test_a_job_that_fails_leaves_no_line_of_its_own(capsys):
    """The command's one error line stays the only line: no summary when the block raises."""
    with pytest.raises(ValueError):
        with Progress(10, "job", stream=io.StringIO()) as bar:
            bar.update(3)
            raise ValueError("bad input")
    assert capsys.readouterr().err == ""


def test_an_interrupted_job_says_how_far_it_got(capsys):
    with pytest.raises(KeyboardInterrupt):
        with Progress(10, "job", stream=io.StringIO()) as bar:
            bar.update(3)
            raise KeyboardInterrupt
    assert capsys.readouterr().err.startswith("job: 3/10 steps in ")


def test_a_live_bar_on_a_terminal(monkeypatch, capsys):
    monkeypatch.setattr(progress, "REDRAW_S", 0.0)      # draw every update (the default throttles to 10/s)
    term = Terminal()
    with Progress(40, "job", unit="item", stream=term.stream) as bar:
        assert bar.live
        for i in range(40):
            bar.update(note=f"item {i}")
    text = term.text()
    draws = text.split("\r")
    assert len(draws) > 40, text                        # redrawn in place, once per update
    assert "job  50% |##########          | 20/40 items" in text and "item 19" in text
    assert draws[-1].startswith("job 100% |####################| 40/40 items") and text.endswith("\n")
    assert text.count("\n") == 1                        # one line on the terminal in the end
    assert capsys.readouterr().err == ""               # the bar is the summary: nothing logged besides


def test_a_log_line_steps_around_the_live_bar(monkeypatch):
    """A status line logged while the bar is drawn blanks the bar, prints, and redraws it."""
    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term.stream)    # the CLI's handler writes to sys.stderr of the moment
    with Progress(4, "job", stream=term.stream) as bar:
        bar.update(2)
        logging.getLogger("piezo_env.cli").info("a status line")
        bar.update(2)
    monkeypatch.undo()
    text = term.text()
    before, after = text.split("a status line")
    assert "job  50%" in before and re.search(r"\r *\r$", before), text   # the bar blanked before the line
    assert after.startswith("\n\rjob  50%"), text                         # and drawn again below it


def test_quiet_silences_progress(capsys):
    configure(logging.WARNING)
    term = Terminal()
    with Progress(10, "job", stream=term.stream) as bar:
        bar.update(10)
    assert not bar.live
    assert term.text() == "" and capsys.readouterr().err == ""


def test_the_diagnosis_steps_never_go_back_and_end_complete():
    """diagnose plans 3 rounds of the catalogue and G's re-identifications; when the rounds end early
    the total shrinks to what is left, and the bar ends at done == total."""
    from piezo_env.diagnosis.core import EFFECTS, _Steps

    seen = []
    steps = _Steps(lambda done, total, what: seen.append((done, total)), 1 + 3 * len(EFFECTS) + 5 + 1)
    steps("calibrated")
    for _ in range(7):                   # round 1: 7 of the 12 candidates searched, the rest skipped
        steps("candidate")
    steps.reach(1 + len(EFFECTS), "round 1")
    steps.plan(2 + 1 + 1)                # one effect found: G, its re-test, the final G; the gain
    steps("G")
    steps.reach(1 + len(EFFECTS) + 3, "G re-identified")
    steps.plan(1)
    steps("gain")
    done = [d for d, _ in seen]
    assert done == sorted(done) and all(d <= t for d, t in seen)
    assert seen[-1] == (1 + len(EFFECTS) + 4, 1 + len(EFFECTS) + 4)
    assert [t for _, t in seen][:9] == [1 + 3 * len(EFFECTS) + 6] * 9     # the plan until round 1 ended


# ------------------------------------------------------------------ -v / -q on real commands
def test_identify_reports_its_steps(tmp_path, capsys):
    for ref, name in (("ramp", "ramp"), ("zigzag", "zz")):
        assert main(["-q", "simulate", "--reference", ref, "--drive-axis", "0", "--out", str(tmp_path / f"{name}.csv")]) == 0
    assert main(["-v", "identify", "--ramp", str(tmp_path / "ramp.csv"), "--zigzag", str(tmp_path / "zz.csv"),
                 "--gamma", "twin", "--out", str(tmp_path / "id.toml")]) == 0
    out, err = capsys.readouterr()
    assert "T_em (eq. 4.12)" in out and "written to" not in out
    assert "debug: identify: 1/2 T_em (ramp)" in err and "debug: identify: 2/2 Preisach (zigzag)" in err
    assert re.search(r"piezo_env\.progress: identify: 2/2 steps in ", err), err
    assert f"parameter set written to {tmp_path / 'id.toml'}" in err


EVALUATE = ["evaluate", "--baseline", "plain_pi", "--seeds", "0", "--duration", "0.2"]


def test_default_quiet_and_verbose_on_a_command_with_progress(tmp_path, capsys):
    """evaluate: the table on stdout in all three; stderr: the progress summary and status lines
    (default), nothing (-q, before or after the subcommand), debug lines too (-v)."""
    js = tmp_path / "e.json"
    assert main(EVALUATE + ["--json", str(js)]) == 0
    out, err = capsys.readouterr()
    assert "plain_pi" in out and "std B" in out and "written to" not in out
    assert "evaluate: 4/4 episodes in " in err and f"JSON written to {js}" in err
    assert "debug:" not in err

    assert main(["-q"] + EVALUATE + ["--json", str(js), "--overwrite"]) == 0
    out_q, err_q = capsys.readouterr()
    assert err_q == "" and out_q.splitlines()[:3] == out.splitlines()[:3]
    assert main(EVALUATE + ["-q"]) == 0
    out_q2, err_q2 = capsys.readouterr()
    assert err_q2 == "" and "std B" in out_q2

    assert main(["-v"] + EVALUATE) == 0
    out_v, err_v = capsys.readouterr()
    assert "std B" in out_v
    assert re.search(r"piezo_env\.progress: debug: evaluate: started, 4 episodes to do", err_v), err_v
    assert re.search(r"debug: evaluate: \d/4 plain_pi sine30: std B", err_v), err_v


def test_quiet_keeps_the_results_and_the_error_line(tmp_path, capsys):
    assert main(["-q", "stability", "--weight", "0.1", "--json", str(tmp_path / "s.json")]) == 0
    out, err = capsys.readouterr()
    assert "robustly stable" in out and err == ""
    assert main(["stability", "--weight", "0.1", "--json", str(tmp_path / "s.json")]) == 2   # exists
    assert main(["-q", "stability", "--weight", "0.1", "--json", str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(ln.startswith("piezo-lab stability: error: ") for ln in err)


def test_a_warning_is_a_logged_line_that_quiet_keeps(tmp_path, capsys):
    p = tmp_path / "wide.json"
    p.write_text('{"mechanics": {"travel_um": 20.0}}')
    argv = ["run", "--params", str(p), "--duration", "0.2", "--i-know"]
    assert main(["-q"] + argv) in (0, 1)
    out, err = capsys.readouterr()
    assert err.startswith("warning: mechanics.travel_um = 20 µm > 16 µm") and "error std [nm]" in out


# ------------------------------------------------------------------ exit codes
def test_readme_holds_the_exit_code_tables_and_every_command():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert exit_code_tables() in text
    rest = re.search(r"Every other command \(([^)]*)\)", text)
    assert rest, "README: the sentence naming the commands that exit 0 is missing"
    others = set(re.findall(r"`([a-z-]+)`", rest.group(1)))
    commands = next(a for a in build_parser()._actions if a.dest == "cmd").choices
    assert set(commands) == set(EXIT_1) | others and not set(EXIT_1) & others
    assert set(EXIT_CODES) == {0, 1, 2, 130}


def test_documented_exit_codes_of_real_invocations(tmp_path, capsys):
    assert main(["stability"]) == 1                       # thesis gains: NOT certified
    assert "NOT certified" in capsys.readouterr().out
    assert main(["stability", "--weight", "0.1"]) == 0    # certified
    g = tmp_path / "g.json"
    g.write_text('{"kp": 8.0}')
    assert main(["simulate", "--gains", str(g), "--duration", "0.15"]) == 1     # UNSTABLE
    assert "UNSTABLE" in capsys.readouterr().out
    assert main(["simulate", "--reference", "square"]) == 2                      # bad input
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--duration", "-1"])                                   # bad usage
    assert e.value.code == 2


def test_interrupt_is_one_line_and_exit_130(tmp_path):
    """A real Ctrl-C (SIGINT) in a running command: one line, no traceback, exit code 130. The command
    sends the signal to itself once its third episode is done (no race with how fast the episodes run:
    a warm numba cache runs all twelve in 0.4 s)."""
    script = (
        "import os, signal, sys\n"
        # a shell without job control (CI's `cmd &`) starts its children with SIGINT ignored, and Python then
        # installs no KeyboardInterrupt handler: give the command the handler an interactive shell leaves it
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "from piezo_env import progress\n"
        "orig = progress.Progress.update\n"
        "def update(self, k=1, note=None):\n"
        "    orig(self, k, note)\n"
        "    if self.desc == 'evaluate' and self.n == 3:\n"
        "        os.kill(os.getpid(), signal.SIGINT)\n"
        "progress.Progress.update = update\n"
        "from piezo_env.cli import main\n"
        "sys.exit(main(['-v', 'evaluate', '--seeds', '0', '--duration', '1']))\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=900)
    err = p.stderr
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.rstrip().splitlines()[-1] == "piezo-lab evaluate: interrupted"
    assert re.search(r"evaluate: \d+/12 episodes in .*, interrupted", err), err
