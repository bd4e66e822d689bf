"""filter: the inside test and near-duplicate search, per asset and at 100K fingerprints.

Per asset, on the rigs that the extract benchmark left (real and synthetic; extracted here if it did
not run):

* **inside test**: ``skeleton_outside_ratio`` (fast winding numbers, Barill et al.) on the
  tail-repaired skeleton, as `measure` runs it; the naive way is the same call with ``exact=True``
  (every point against every triangle, O(points x faces));
* **fingerprint**: ``skeleton_fingerprint`` (what dedupe needs of one asset);
* **measure_rig**: everything `measure` computes for one asset (counts, triage values, inside test,
  mesh hash, fingerprint).

On a large mesh: the inside test of a 512-point skeleton against a ~60K-vertex UV sphere (~120K
triangles), fast and exact.

At scale: ``find_near_duplicates`` on 100K synthetic fingerprints (``synthetic_fingerprints``: 1,000
random bone trees of 9-63 bones, 20 % jittered copies), timed and, in one extra untimed run, its peak
traced allocations. The naive way, all pairs inside each (bone count, topology) bucket
(``radius_factor=None``), is quadratic per bucket, so it is compared with ours at 10K fingerprints.
"""

from __future__ import annotations

import json
import sys
import time
import tracemalloc

from benchmarks.common import Sizes, bench_config, benchmark_rigs, figure, ratios, say


def _per_asset(rigs: list, function, repeats: int) -> list[float]:
    """Mean seconds per asset of `function(rig)` over all rigs, once per repeat (after one warm-up pass)."""
    for rig in rigs:
        function(rig)
    out = []
    for _ in range(repeats):
        started = time.perf_counter()
        for rig in rigs:
            function(rig)
        out.append((time.perf_counter() - started) / len(rigs))
    return out


def per_asset_figures(sizes: Sizes) -> dict:
    from anymate_data.geometry.dedupe import skeleton_fingerprint
    from anymate_data.geometry.inside import skeleton_outside_ratio
    from anymate_data.geometry.tails import repair_tails
    from anymate_data.rig import read_rig
    from anymate_data.stages.measure import measure_rig

    config = bench_config()
    repeats = sizes.pick(3, 1)
    prepared = []
    for _name, run, record in benchmark_rigs(sizes):
        rig = read_rig(run.absolute(record.output))
        if not (rig.n_bones and rig.faces.size):
            continue
        repaired = repair_tails(rig.bone_heads, rig.bone_tails, rig.bone_parents, rig.bone_names, rig.vertices,
                                (rig.weight_indptr, rig.weight_bones, rig.weight_values))
        prepared.append((rig, repaired))
    say(f"  filter: {len(prepared)} rigs, {repeats} repeats")

    def inside(exact: bool):
        return lambda p: skeleton_outside_ratio(p[1].heads, p[1].tails, p[0].vertices, p[0].faces,
                                                per_bone=config.filter.bone_samples, exact=exact)

    fast, exact = [], []
    for _ in range(repeats):  # interleaved, so both see the same machine
        fast += _per_asset(prepared, inside(False), 1)
        exact += _per_asset(prepared, inside(True), 1)
    fingerprint = _per_asset(prepared, lambda p: skeleton_fingerprint(p[0].bone_heads, p[0].bone_tails,
                                                                      p[0].bone_parents), repeats)
    measure = _per_asset(prepared, lambda p: measure_rig(p[0], config), repeats)
    faces = sorted(int(p[0].faces.shape[0]) for p in prepared)
    return {
        "figures": {
            "filter_inside_seconds_per_asset": figure(fast, "s"),
            "filter_inside_exact_seconds_per_asset": figure(exact, "s"),
            "filter_inside_vs_exact_speedup": figure(ratios(exact, fast), "x"),
            "filter_fingerprint_seconds_per_asset": figure(fingerprint, "s"),
            "filter_measure_seconds_per_asset": figure(measure, "s"),
        },
        "rigs": len(prepared),
        "faces_median": faces[len(faces) // 2] if faces else 0,
        "faces_max": faces[-1] if faces else 0,
    }


def dedupe_figures(sizes: Sizes) -> dict:
    from anymate_data.config import FilterSection
    from anymate_data.geometry.dedupe import find_near_duplicates, synthetic_fingerprints

    threshold = FilterSection().duplicate_threshold

    count = sizes.pick(100_000, 20_000)
    repeats = sizes.pick(3, 1)
    say(f"  filter: dedupe at {count} fingerprints, {repeats} repeats")
    ids, fingerprints = synthetic_fingerprints(count, seed=0)
    seconds, duplicates = [], None
    for _ in range(repeats):
        started = time.perf_counter()
        duplicates = find_near_duplicates(ids, fingerprints, threshold)
        seconds.append(time.perf_counter() - started)
    tracemalloc.start()
    find_near_duplicates(ids, fingerprints, threshold)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    small = 10_000
    ids_s, fingerprints_s = ids[:small], fingerprints[:small]
    ours_s, naive_s, agree = [], [], True
    for _ in range(repeats):
        started = time.perf_counter()
        ours_map = find_near_duplicates(ids_s, fingerprints_s, threshold)
        ours_s.append(time.perf_counter() - started)
        started = time.perf_counter()
        naive_map = find_near_duplicates(ids_s, fingerprints_s, threshold, radius_factor=None)
        naive_s.append(time.perf_counter() - started)
        agree = agree and ours_map == naive_map
    return {
        "figures": {
            "filter_dedupe_seconds_at_scale": figure(seconds, "s", fingerprints=count),
            "filter_dedupe_us_per_asset_at_scale": figure([s / count * 1e6 for s in seconds], "us",
                                                          fingerprints=count),
            "filter_dedupe_peak_traced_mb_at_scale": figure([peak / 2**20], "MB", fingerprints=count),
            "filter_dedupe_vs_all_pairs_10k_speedup": figure(ratios(naive_s, ours_s), "x", fingerprints=small),
        },
        "fingerprints": count,
        "duplicates_found": len(duplicates or {}),
        "all_pairs_agree_at_10k": agree,
    }


def large_mesh_figures(sizes: Sizes) -> dict:
    """The inside test on a ~60K-vertex mesh: 64 bones x 8 points against ~120K triangles."""
    import numpy as np
    import trimesh

    from anymate_data.geometry.inside import skeleton_outside_ratio

    sphere = trimesh.creation.uv_sphere(radius=1.0, count=[174, 173])
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    rng = np.random.default_rng(0)
    heads = rng.uniform(-0.6, 0.6, (64, 3))
    tails = heads + rng.normal(0.0, 0.1, (64, 3))
    repeats = sizes.pick(3, 1)
    timings = {}
    for exact in (False, True):
        seconds = []
        for _ in range(repeats if not exact else 1):
            started = time.perf_counter()
            skeleton_outside_ratio(heads, tails, vertices, faces, per_bone=8, exact=exact)
            seconds.append(time.perf_counter() - started)
        timings[exact] = seconds
    say(f"  inside test on {len(vertices)} vertices / {len(faces)} faces: fast {min(timings[False]):.2f} s, "
        f"exact {min(timings[True]):.2f} s")
    shape = {"vertices": int(len(vertices)), "faces": int(len(faces)), "points": 512}
    return {
        "filter_inside_seconds_60k_vertices": figure(timings[False], "s", **shape),
        "filter_inside_exact_seconds_60k_vertices": figure(timings[True], "s", **shape),
    }


def run(sizes: Sizes | None = None) -> dict:
    sizes = sizes or Sizes()
    per_asset = per_asset_figures(sizes)
    dedupe = dedupe_figures(sizes)
    large = large_mesh_figures(sizes)
    return {"figures": {**per_asset.pop("figures"), **large, **dedupe.pop("figures")}, "per_asset": per_asset,
            "dedupe": dedupe}


if __name__ == "__main__":
    print(json.dumps(run(Sizes(quick="--quick" in sys.argv)), indent=2, default=str))
