#!/usr/bin/env bash
# Create (idempotently) the isolated virtualenv `.venv-pas` used to run the
# independent peer package python-anesthesia-simulator (PAS) 1.0.0.
#
# PAS 1.0.0 pins control==0.9.4, which does not import under numpy 2, so it
# lives in its own venv with numpy<2 and matching scipy/pandas/matplotlib/
# casadi. All versions below (including transitive dependencies) are pinned
# exactly; this set was verified to install from PyPI wheels on CPython 3.11
# (x86_64 manylinux) and to import/run PAS.
#
# Usage:  bash tools/pas_env.sh         (prints the venv python path last)
#         PYTHON=python3.11 bash tools/pas_env.sh
set -euo pipefail

REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${REPO_ROOT}/.venv-pas"
PY="${VENV}/bin/python"
BASE_PYTHON="${PYTHON:-python3}"

PINS=(
  "python-anesthesia-simulator==1.0.0"
  "control==0.9.4"
  "numpy==1.26.4"
  "scipy==1.13.1"
  "pandas==2.2.3"
  "matplotlib==3.9.4"
  "casadi==3.6.7"
  "contourpy==1.3.3"
  "cycler==0.12.1"
  "fonttools==4.69.1"
  "kiwisolver==1.5.1"
  "packaging==26.4"
  "pillow==13.0.0"
  "pyparsing==3.3.3"
  "python-dateutil==4.0.0"
  "pytz==2026.6"
  "tzdata==2026.6"
)

if [ ! -x "${PY}" ]; then
  echo "[pas_env] creating ${VENV}" >&2
  "${BASE_PYTHON}" -m venv "${VENV}"
fi

# Skip pip entirely when the pinned core set is already importable at the
# right versions (keeps re-runs fast and offline-safe).
if "${PY}" - >/dev/null 2>&1 <<'EOF'
import importlib.metadata as md
want = {
    "python-anesthesia-simulator": "1.0.0",
    "control": "0.9.4",
    "numpy": "1.26.4",
    "scipy": "1.13.1",
    "pandas": "2.2.3",
    "matplotlib": "3.9.4",
    "casadi": "3.6.7",
}
for name, ver in want.items():
    assert md.version(name) == ver, (name, md.version(name), ver)
import python_anesthesia_simulator  # noqa: F401  (must import cleanly)
EOF
then
  echo "[pas_env] ${VENV} already up to date" >&2
else
  echo "[pas_env] installing pinned PAS stack into ${VENV}" >&2
  "${PY}" -m pip install --disable-pip-version-check -q "${PINS[@]}"
  "${PY}" -c "import python_anesthesia_simulator, control, numpy; \
assert numpy.__version__.startswith('1.'), numpy.__version__; \
print('[pas_env] ok: control', control.__version__, 'numpy', numpy.__version__)" >&2
fi

echo "${PY}"
