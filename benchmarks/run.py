"""crowdface benchmarks (speed, not behaviour; not part of the test suite).

Run:  make bench   (or .venv/bin/python benchmarks/run.py [--quick])
Writes benchmarks/results.json and prints a table. Timings are wall-clock on this
machine; compare them only with runs on the same machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from crowdface.crowd import CrowdSpec, member_record, requested_matrix  # noqa: E402
from crowdface.faces import face_engine, member_weights, solve_members  # noqa: E402
from crowdface.pipeline import base_values_for, generate_crowd  # noqa: E402
from crowdface.populations import load_populations  # noqa: E402
from crowdface.sampling import CrowdSampler  # noqa: E402

MIX = {"3dfn-eur": 40, "ansur2-black": 30, "niosh2003-hispanic": 30}


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def bench_sampling(n: int, sampler: str) -> dict:
    pops, base = load_populations(), base_values_for(None, None)
    build, cs = timed(lambda: CrowdSampler(n, 50, MIX, 1, sampler, base, pops))
    warm, _ = timed(lambda: [cs.model(p, s) for p in MIX for s in ("female", "male")])
    seconds, draws = timed(cs.members)
    return {"task": "sampling", "sampler": sampler, "members": n, "seconds": round(seconds, 3),
            "members_per_s": round(n / seconds), "model_build_s": round(build + warm, 3)}


def bench_faces(n: int, solver: str) -> dict:
    pops, base = load_populations(), base_values_for(None, None)
    cs = CrowdSampler(n, 50, MIX, 2, "gaussian", base, pops)
    doc = {"members": [member_record(d, n, cs.mset) for d in cs.members()], "base_mesh": {"base_values_mm": base}}
    engine = face_engine()
    targets, weights = requested_matrix(doc, cs.mset), member_weights(doc, cs.mset)
    solve_s, landmarks = timed(lambda: solve_members(engine, targets, weights, solver))
    deform_s, _ = timed(lambda: [engine.deform(landmarks[i:i + 128]) for i in range(0, n, 128)])
    return {"task": "solve+deform", "solver": solver, "members": n,
            "solve_ms_per_member": round(solve_s / n * 1000, 3), "deform_ms_per_member": round(deform_s / n * 1000, 3),
            "total_ms_per_member": round((solve_s + deform_s) / n * 1000, 3)}


def bench_crowd(n: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        spec = CrowdSpec(name="bench", size=n, female_percent=50, mix=MIX, seed=3)
        seconds, _ = timed(lambda: generate_crowd(spec, Path(tmp) / "c", formats=[], contact_sheet=False))
        size = (Path(tmp) / "c" / "gallery.glb").stat().st_size
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"task": "crowd with gallery GLB", "members": n, "seconds": round(seconds, 2),
            "gallery_mb": round(size / 2**20, 1), "peak_rss_mb_so_far": round(peak)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="small sizes only")
    args = parser.parse_args()
    face_engine()  # build (or load) the cached rig outside the timings
    sizes = [10, 1000] if args.quick else [10, 1000, 10000]
    rows = []
    for sampler in ("gaussian", "thesis"):
        rows.append(bench_sampling(10000 if args.quick else 100000, sampler))
    for solver in ("joint", "thesis"):
        for n in sizes[:2]:
            rows.append(bench_faces(n, solver))
    for n in sizes:
        rows.append(bench_crowd(n))
    out = {"machine": platform.platform(), "python": platform.python_version(), "results": rows}
    (ROOT / "benchmarks" / "results.json").write_text(json.dumps(out, indent=1) + "\n")
    for r in rows:
        print(" | ".join(f"{k}={v}" for k, v in r.items()))


if __name__ == "__main__":
    main()
