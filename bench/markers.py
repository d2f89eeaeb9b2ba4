"""ArUco detection on large photos: full size against a downscaled search refined at full size.

    python bench/markers.py [--scenario paper] [--size 4000x3000] [--photos 3] [--max-size 2000]

Renders the few photos of the scenario nearest the machine at the given size, then detects the
layout's markers twice per photo (`markers.detect_photo`: max_size 0, then --max-size) and prints
the time of each and the corner differences between the two (pixels, full-size photo).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--size", default="4000x3000")
    ap.add_argument("--photos", type=int, default=3)
    ap.add_argument("--max-size", type=int, default=2000)
    args = ap.parse_args(argv)
    from slopemap.drivers.sim.site.scenario import load_scenario
    from slopemap.drivers.sim.site.site import Site
    from slopemap.pipeline.markers import _detector, detect_photo
    from slopemap.pipeline.markers_layout import parse_marker_layout

    w, h = (int(v) for v in args.size.split("x"))
    site = Site(load_scenario(args.scenario, {"camera.image_size": f"[{w}, {h}]"}), workers=2)
    d = Path(tempfile.mkdtemp(prefix="bench-markers-"))
    files = site.write(d, photos=False)
    layout = parse_marker_layout(Path(files.markers).read_text())
    m = site.machine_pose.position[:2]
    shots = sorted(site.shots, key=lambda s: float(np.linalg.norm(s.centre[:2] - m)))[: args.photos]
    renderer = site.renderer()
    det = _detector(layout.dictionary)
    diffs, t_full, t_small = [], [], []
    for s in shots:
        t0 = time.perf_counter()
        img = renderer.render(s)
        path = d / f"{s.name}.png"
        cv2.imwrite(str(path), img)
        print(f"{s.name}: rendered {img.shape[1]}x{img.shape[0]} in {time.perf_counter() - t0:.1f} s", flush=True)
        t0 = time.perf_counter()
        full = detect_photo(path, layout, 0, det)[0]
        t_full.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        small = detect_photo(path, layout, args.max_size, det)[0]
        t_small.append(time.perf_counter() - t0)
        for k in sorted(set(full) | set(small)):
            if k in full and k in small:
                diffs.append(np.linalg.norm(full[k] - small[k], axis=1))
        print(f"  markers full {sorted(full)}, downscaled {sorted(small)}; "
              f"detect {t_full[-1]:.2f} s vs {t_small[-1]:.2f} s (incl. decode)", flush=True)
    dd = np.concatenate(diffs) if diffs else np.zeros(0)
    print(f"\nfull-size detection {np.mean(t_full):.2f} s/photo, downscaled to {args.max_size} + cornerSubPix "
          f"{np.mean(t_small):.2f} s/photo; corner difference median {np.median(dd):.3f} px, "
          f"max {dd.max() if len(dd) else float('nan'):.3f} px over {len(dd)} corners")
    return 0


if __name__ == "__main__":
    sys.exit(main())
