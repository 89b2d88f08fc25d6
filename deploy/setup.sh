#!/usr/bin/env bash
# Idempotent set-up: system packages (when root and missing), a virtual environment in
# .venv, and zenvio installed into it in editable mode with the dev extras.
# Safe to run again: every step is skipped when already done.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${ZENVIO_VENV:-$root/.venv}"
py="${PYTHON:-python3.11}"
command -v "$py" >/dev/null 2>&1 || py=python3

need_apt=()
[ -f /usr/include/suitesparse/cholmod.h ] || need_apt+=(libsuitesparse-dev)
command -v cc >/dev/null 2>&1 || need_apt+=(build-essential)
"$py" -c "import venv, ensurepip" >/dev/null 2>&1 || need_apt+=(python3-venv)
# Python.h: scikit-sparse and protocol/_summary_fast.pyx are compiled against it.
"$py" -c "import os, sysconfig; raise SystemExit(not os.path.exists(os.path.join(sysconfig.get_paths()['include'], 'Python.h')))" \
  || need_apt+=("$(basename "$(command -v "$py")")-dev")
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "[setup] apt-get install ${need_apt[*]}" >&2
    DEBIAN_FRONTEND=noninteractive apt-get update -qq >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >&2
  else
    echo "[setup] missing system packages: ${need_apt[*]} (install them, or run as root)" >&2
    exit 1
  fi
fi

if [ ! -x "$venv/bin/python" ]; then
  echo "[setup] creating $venv" >&2
  "$py" -m venv "$venv"
fi
stamp="$venv/.zenvio-installed"
# Re-install when the dependencies or the compiled module change.
want="$(cat "$root/pyproject.toml" "$root/setup.py" "$root"/protocol/*.pyx | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing zenvio and its dependencies into $venv (first run takes a few minutes)" >&2
  log="$venv/setup-install.log"
  # Default (lenient) editable mode: its import finder maps zenvio.<pkg> to the folders (setup.py).
  # pip's and setuptools' chatter goes to a log, shown only when the install fails.
  if ! { "$venv/bin/python" -m pip install -q --upgrade pip && "$venv/bin/python" -m pip install -q -e "$root[dev]"; } \
      > "$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo "[setup] installing zenvio failed; the whole log is $log" >&2
    exit 1
  fi
  echo "$want" > "$stamp"
fi
