"""What each stage of a run did so far: the `status` command's data.

`fidelity` aggregates the LBS check of extract over the assets it checked: each asset contributes its
maximum error over the checked keyframes (a fraction of its bounding-box diagonal); p50 / p99 / max are
taken over those per-asset maxima. `poses_left_out_for_shape_keys` counts the keyframe poses extract left
out because shape keys move the mesh there (warning `shape_key_motion`); `lbs_mismatch` the assets whose
check failed (filter drops them). Each stage's `warnings` counts the assets that carry each warning.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from anymate_data.run.layout import RunDir
from anymate_data.run.engine import STAGE_ORDER, read_stage_records


def stage_counts(records) -> dict:
    statuses = Counter(r.status for r in records)
    warnings = Counter(w for r in records for w in (r.details or {}).get("warnings") or [])
    return {
        "ok": statuses.get("ok", 0),
        "dropped": statuses.get("dropped", 0),
        "failed": statuses.get("failed", 0),
        "reasons": dict(sorted(Counter(r.reason for r in records if r.reason).items())),
        "warnings": dict(sorted(warnings.items())),  # assets per warning (e.g. shape_key_motion)
    }


def fidelity_summary(extract_records) -> dict:
    ok = [r.details for r in extract_records if r.status == "ok"]
    left_out = sum(d["counts"]["poses_left_out_for_shape_keys"] for d in ok if d["counts"])
    errors = [d["fidelity"]["max"] for d in ok if d["fidelity"] and d["fidelity"]["checked"]]
    counted = {"poses_left_out_for_shape_keys": left_out, "lbs_mismatch": sum(d["lbs_mismatch"] for d in ok)}
    if not errors:
        return {"checked": 0, "lbs_error_p50": None, "lbs_error_p99": None, "lbs_error_max": None, **counted}
    values = np.asarray(errors, dtype=np.float64)
    return {
        "checked": len(errors),
        "lbs_error_p50": float(np.percentile(values, 50)),
        "lbs_error_p99": float(np.percentile(values, 99)),
        "lbs_error_max": float(values.max()),
        **counted,
    }


def split_counts(filter_records) -> dict:
    kept = [r for r in filter_records if r.status == "ok"]
    splits = Counter(r.details["split"] for r in kept)
    return {
        "train": splits.get("train", 0),
        "test": splits.get("test", 0),
        "small": sum(1 for r in kept if r.details["small"]),
    }


def run_status(run: RunDir) -> dict:
    run.require()
    records = {stage: read_stage_records(run, stage) for stage in STAGE_ORDER}
    meta = run.read_meta()
    return {
        "run": str(run.root),
        "versions": meta.get("versions", {}),
        "stages": {stage: stage_counts(recs) for stage, recs in records.items()},
        "splits": split_counts(records["filter"]),
        "fidelity": fidelity_summary(records["extract"]),
    }


def format_status(status: dict) -> str:
    lines = [f"run {status['run']}"]
    for stage, counts in status["stages"].items():
        total = counts["ok"] + counts["dropped"] + counts["failed"]
        if not total:
            lines.append(f"  {stage:8s} not run")
            continue
        lines.append(f"  {stage:8s} {total:6d} assets: {counts['ok']} ok, {counts['dropped']} dropped, "
                     f"{counts['failed']} failed")
        for reason, n in sorted(counts["reasons"].items(), key=lambda kv: (-kv[1], kv[0])):
            lines.append(f"             {n:6d}  {reason}")
        for warning, n in sorted(counts["warnings"].items(), key=lambda kv: (-kv[1], kv[0])):
            lines.append(f"             {n:6d}  warning {warning}")
    fid = status["fidelity"]
    if fid["checked"]:
        lines.append(f"  fidelity {fid['checked']} animated assets checked: LBS error p50 {fid['lbs_error_p50']:.2e}, "
                     f"p99 {fid['lbs_error_p99']:.2e}, max {fid['lbs_error_max']:.2e} (of bbox diagonal)"
                     + (f", {fid['lbs_mismatch']} above the tolerance" if fid["lbs_mismatch"] else ""))
    sp = status["splits"]
    if sp["train"] or sp["test"]:
        lines.append(f"  splits   train {sp['train']}, test {sp['test']}, small {sp['small']}")
    return "\n".join(lines)
