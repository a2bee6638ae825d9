#!/usr/bin/env bash
# Set up the project's virtual environment (only when needed) and run a job in it.
#   ./dev.sh main [vlar run options]   the main job on its small default
#   ./dev.sh test [pytest options]     the whole test suite, on 2 workers (pytest-xdist,
#                                      one module per worker)
#   ./dev.sh setup                     only create/refresh .venv
set -euo pipefail
cd "$(dirname "$0")"

pick_python() {
  for py in python3.12 python3.11 python3.10 python3; do
    if command -v "$py" >/dev/null 2>&1 &&
       "$py" -c 'import sys; sys.exit(not (3, 10) <= sys.version_info[:2] <= (3, 12))'; then
      echo "$py"; return 0
    fi
  done
  echo "dev.sh: need Python 3.10 to 3.12 on PATH" >&2; return 1
}

setup() {
  local stamp=.venv/.vlar-installed
  if [ -x .venv/bin/python ] && [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ]; then
    return 0
  fi
  if [ ! -x .venv/bin/python ]; then
    "$(pick_python)" -m venv .venv
  fi
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e ".[dev,ray]"
  touch "$stamp"
}

export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1
cmd="${1:-}"; shift || true
case "$cmd" in
  setup) setup ;;
  main) setup; exec .venv/bin/vlar run "$@" ;;
  test)
    setup
    # 2 workers unless the options choose (-n N, or -p no:xdist for one process)
    parallel=(-n 2 --dist loadfile)
    case " $* " in *" -n "*|*" -n="*|*"no:xdist"*) parallel=() ;; esac
    exec .venv/bin/python -m pytest "${parallel[@]}" --durations=15 "$@" ;;
  *) echo "usage: ./dev.sh {main|test|setup} [options]" >&2; exit 2 ;;
esac
