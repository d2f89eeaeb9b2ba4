"""A render worker process: ``python -m slopemap.drivers.sim.site._worker JOBFILE K N`` renders every
N-th photo of the pickled `RenderJob`, starting at K, and prints ``name<TAB>wall s<TAB>CPU s`` for each."""

from __future__ import annotations

import pickle
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    import cv2

    from .render import render_to_file, renderer_for

    cv2.setNumThreads(1)
    jobfile, k, n = Path(argv[0]), int(argv[1]), int(argv[2])
    job = pickle.loads(jobfile.read_bytes())
    renderer = renderer_for(job)
    for shot in job.shots[k::n]:
        wall, cpu, _ = render_to_file(renderer, job, shot)
        sys.stdout.write(f"{shot.name}\t{wall:.4f}\t{cpu:.4f}\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
