# Sourced by run_main.sh and run_tests.sh: create or reuse the project's virtual
# environment in .venv and install the package with its pinned dependencies.
# Reinstalls only when setup.py, setup.cfg or constraints.txt changed since the last install.
set -euo pipefail

repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv_dir=${HRP_VENV:-"$repo_root/.venv"}

find_python() {
  for candidate in python3.11 python3; do
    if command -v "$candidate" >/dev/null 2>&1 \
        && "$candidate" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
      command -v "$candidate"
      return 0
    fi
  done
  echo 'error: Python 3.11 is required (the ros-jazzy-* wheels are built for it)' >&2
  return 1
}

if [ ! -x "$venv_dir/bin/python" ]; then
  python_bin=$(find_python)
  echo "creating virtual environment in $venv_dir" >&2
  "$python_bin" -m venv "$venv_dir"
fi

stamp_file="$venv_dir/.hrp-install-stamp"
stamp=$(cat "$repo_root/setup.py" "$repo_root/setup.cfg" "$repo_root/constraints.txt" \
  "${BASH_SOURCE[0]}" \
  | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp_file" ] || [ "$(cat "$stamp_file")" != "$stamp" ]; then
  echo 'installing human_reach_prediction and its pinned dependencies (first run takes a few minutes)' >&2
  log_file="$venv_dir/pip-install.log"
  if ! "$venv_dir/bin/python" -m pip install --disable-pip-version-check \
      -c "$repo_root/constraints.txt" -e "$repo_root[test,eval]" >"$log_file" 2>&1; then
    grep -v '^WARNING: Location' "$log_file" | tail -40 >&2
    echo "error: pip install failed; full log in $log_file" >&2
    exit 1
  fi
  echo "$stamp" > "$stamp_file"
fi

export PATH="$venv_dir/bin:$PATH"
# One BLAS thread: small dense solves are faster single-threaded on 2 cores.
export OPENBLAS_NUM_THREADS=${OPENBLAS_NUM_THREADS:-1}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
