#!/usr/bin/env bash
# One-command install of the MuJoCo data generator: GL libraries for headless EGL
# rendering (Mesa software GL) and a venv at sim/.venv with pinned Python packages.
# Usage: bash sim/install.sh        (idempotent; re-running only checks)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
start=$(date +%s)

gl_pkgs="libegl1 libgl1-mesa-dri libegl-mesa0"
missing=""
for p in $gl_pkgs; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing="$missing $p"
done
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  else
    echo "install.sh: need$missing (run as root with apt-get, or install them yourself)" >&2
    exit 1
  fi
fi

py="${PYTHON:-python3}"
if [ ! -x "$here/.venv/bin/python" ]; then
  "$py" -m venv "$here/.venv"
fi
"$here/.venv/bin/pip" install -q --disable-pip-version-check -r "$here/requirements.txt"

# Smoke check: headless rendering through EGL.
MUJOCO_GL=egl "$here/.venv/bin/python" - <<'PY'
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos="0 0 1"/><geom type="box" size=".1 .1 .1"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 32, 32)
r.update_scene(d)
img = r.render()
assert img.shape == (32, 32, 3)
print(f"install.sh: mujoco {mujoco.__version__} renders headless with MUJOCO_GL=egl")
PY
echo "install.sh: done in $(( $(date +%s) - start )) s"
