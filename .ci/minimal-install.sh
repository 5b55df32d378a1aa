#!/usr/bin/env bash
# The core install on its own: `pip install .` (no extras) into a throw-away venv, then the
# commands a user of the core install runs. Fails (non-zero exit) when any step fails.
#
#   bash .ci/minimal-install.sh          # PY=python3 by default; the pip index is pip's own config
#
# Checks: torch, stable-baselines3 and optuna are not installed and `import piezo_env` works;
# `piezo-lab --version` is the package's version; `simulate`, `evaluate` and `diagnose` run on
# short settings; `tune` and `train` (extras) exit 2 with one line naming the extra to install.
# The installed copy has no numba cache and its first compile of the kernels takes minutes of
# CPU (the full suite compiles and tests the same kernels), so the commands run with
# NUMBA_DISABLE_JIT=1: what is checked here is the packaging (dependencies, data files,
# entry point), in about a minute after the install (--no-compile: the .pyc files of scipy,
# pandas and matplotlib are written on import instead, of the few modules used).
set -euo pipefail
cd "$(dirname "$0")/.."
src=$(pwd)
PY=${PY:-python3}
work=$(mktemp -d /tmp/piezo-lab-minimal.XXXXXX)
trap 'rm -rf "$work"' EXIT
start=$SECONDS
say() { echo "minimal-install: $*" >&2; }

say "venv in $work, pip install . (no extras)"
"$PY" -m venv "$work/venv"
set +e
"$work/venv/bin/python" -m pip install -q --no-compile "$src" > "$work/pip.log" 2>&1
rc=$?
set -e
grep -v "is ignored: it is neither a file nor a directory" "$work/pip.log" >&2 || true
[ "$rc" = 0 ] || { say "FAIL: pip install . exited $rc"; exit 1; }
test -x "$work/venv/bin/piezo-lab" || { say "FAIL: the install did not create the piezo-lab command"; exit 1; }
say "installed in $((SECONDS - start)) s"

cd "$work"   # away from the checkout: the installed copy is imported
bin="$work/venv/bin"
"$bin/python" - <<'PYEOF'
import importlib.metadata as md
import importlib.util
import sys

import piezo_env
import baselines, tuners  # noqa: F401  (packaged beside piezo_env)

assert "site-packages" in piezo_env.__file__, piezo_env.__file__
heavy = [m for m in ("torch", "stable_baselines3", "optuna") if importlib.util.find_spec(m) is not None]
assert not heavy, f"the core install pulled {heavy}"
assert md.version("piezo-lab") == piezo_env.__version__, (md.version("piezo-lab"), piezo_env.__version__)
print("minimal-install: import piezo_env", piezo_env.__version__, "without torch, SB3, optuna", file=sys.stderr)
PYEOF

version=$("$bin/piezo-lab" --version)
want="piezo-lab $("$bin/python" -c 'import piezo_env; print(piezo_env.__version__)')"
[ "$version" = "$want" ] || { say "FAIL: --version printed '$version', expected '$want'"; exit 1; }

export NUMBA_DISABLE_JIT=1
"$bin/piezo-lab" simulate --reference sine45 --duration 0.2 --out rec.csv
"$bin/piezo-lab" evaluate --seeds 0 --duration 0.2 --json thesis.json
"$bin/piezo-lab" diagnose rec.csv --json diag.json
test -s thesis.json && test -s diag.json

for cmd in "tune --frequencies 30 --trials 2 --out t.json:tune" "train --timesteps 10 --out r.json:rl"; do
    args=${cmd%:*}; extra=${cmd##*:}
    set +e
    msg=$("$bin/piezo-lab" $args 2>&1 >/dev/null)
    rc=$?
    set -e
    err=$(printf '%s\n' "$msg" | grep "error:" || true)
    if [ "$rc" != 2 ] || [ "$(printf '%s\n' "$err" | wc -l)" != 1 ] || [[ "$err" != *"pip install 'piezo-lab[$extra]'"* ]] \
            || [[ "$msg" == *Traceback* ]]; then
        say "FAIL: 'piezo-lab $args' without the [$extra] extra: exit $rc, stderr:"; printf '%s\n' "$msg" >&2; exit 1
    fi
    say "piezo-lab ${args%% *} without [$extra]: exit 2, '$err'"
done
say "OK in $((SECONDS - start)) s"
