"""Contact sheets of an episode: `sim/.venv/bin/python sim/preview.py EPISODE OUT_PREFIX`
writes OUT_PREFIX_rgb.png, _depth.png and _ids.png (cameras as rows, steps as columns)."""

import os
import sys

import numpy as np
from safetensors.numpy import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from hdvpd_sim.png import contact_sheet, write_png  # noqa: E402


def main(argv):
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    t = load_file(argv[0])
    write_png(f"{argv[1]}_rgb.png", contact_sheet(t["rgb"]))
    depth = t["depth"].astype(np.float32) * (1e-3 if t["depth"].dtype == np.uint16 else 1.0)
    grey = (255 * np.clip(depth / 2.0, 0, 1)).astype(np.uint8)  # black = near, white = 2 m+
    write_png(f"{argv[1]}_depth.png", contact_sheet(np.repeat(grey[..., None], 3, -1)))
    if "object_ids" in t:
        palette = np.random.default_rng(0).integers(40, 255, (256, 3)).astype(np.uint8)
        palette[0] = 0
        write_png(f"{argv[1]}_ids.png", contact_sheet(palette[t["object_ids"]]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
