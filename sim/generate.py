"""Entry point: `MUJOCO_GL=egl sim/.venv/bin/python sim/generate.py OUT [options]`
(see `--help`); works from any directory."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from hdvpd_sim.generate import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
