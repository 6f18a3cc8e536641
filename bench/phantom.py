"""Benchmark: phantom build and write times, and the loader reading it back.

``python bench/phantom.py [--seeds 0 1 2]`` prints a table and writes ``bench/out/phantom.json``.
The baseline in the same run is pydicom's raw header-and-pixel read of the same files, so the
loader's overhead is a ratio measured on the same machine at the same moment.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pydicom

from app.pipeline.phantom import PhantomConfig, build_phantom, write_phantom
from app.pipeline.volume import load_ct


def _raw_read(folder: Path) -> float:
    t = time.perf_counter()
    for f in sorted(folder.glob("*.dcm")):
        pydicom.dcmread(f).pixel_array  # noqa: B018 - the decode is what is timed
    return time.perf_counter() - t


def main(seeds: list[int]) -> None:
    rows = []
    for seed in seeds:
        cfg = PhantomConfig(seed=seed)
        t0 = time.perf_counter()
        ph = build_phantom(cfg)
        t_build = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            out = write_phantom(ph, Path(tmp) / "p")
            t_write = time.perf_counter() - t0
            t0 = time.perf_counter()
            ct = load_ct(out / "dicom")
            t_load = time.perf_counter() - t0
            t_raw = _raw_read(out / "dicom")
            exact = bool(np.array_equal(ct.hu, ph.ct.hu))
        gens = np.bincount([b.generation for b in ph.tree.branches]).tolist()
        rows.append({"seed": seed, "shape": list(ph.ct.shape), "branches": len(ph.tree),
                     "max_generation": ph.tree.max_generation, "per_generation": gens,
                     "build_s": t_build, "write_s": t_write, "load_s": t_load,
                     "raw_pydicom_s": t_raw, "load_over_raw": t_load / t_raw,
                     "bit_exact": exact})
    print(f"{'seed':>4} {'shape':>16} {'branches':>8} {'gen':>3} {'build_s':>8} {'write_s':>8} "
          f"{'load_s':>7} {'load/raw':>8} exact")
    for r in rows:
        print(f"{r['seed']:>4} {str(tuple(r['shape'])):>16} {r['branches']:>8} "
              f"{r['max_generation']:>3} {r['build_s']:>8.1f} {r['write_s']:>8.1f} "
              f"{r['load_s']:>7.2f} {r['load_over_raw']:>8.2f} {r['bit_exact']}")
    out_dir = Path(__file__).resolve().parent / "out"
    out_dir.mkdir(exist_ok=True)
    (out_dir / "phantom.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    main(ap.parse_args().seeds)
