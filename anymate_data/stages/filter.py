"""filter: decide every measured asset: kept (with its split) or dropped with a reason and the value.

Rules, in order (the first that applies is the reason; thresholds in `[filter]`, the paper's defaults):

| reason                | rule |
|-----------------------|------|
| `non_finite`          | a NaN or infinity in vertices, weights, bones or poses |
| `degenerate_mesh`     | no triangles or zero surface area |
| `too_few_vertices`    | V <= min_vertices (128) |
| `too_many_vertices`   | V >= max_vertices (65535) |
| `too_few_bones`       | B <= min_bones (8), counted after pruning unweighted bones |
| `too_many_bones`      | B >= max_bones (64) |
| `skeleton_outside`    | outside_ratio > max_outside_ratio (0.7) |
| `unweighted_vertices` | unweighted fraction > max_unweighted_fraction (0.05) |
| `low_weight_sums`     | fraction of weighted vertices whose file weights summed below 0.9 > 0.5 |
| `zero_length_bones`   | fraction of bones of zero length > 0.5 |
| `lbs_mismatch`        | extract's record says `lbs_mismatch` (its fidelity check failed; drop_lbs_mismatch) |
| `duplicate`           | the same mesh as `duplicate_of`, or a near-duplicate skeleton of it (Chamfer < duplicate_threshold) |

Duplicates are found among the assets that pass the other rules, before the split, and the cluster's
representative is the smallest asset id; so a cluster never straddles train and test. The split is
decided by a hash of the representative's id (test when below `test_fraction`), or by a fixed test
list: a cluster with any member on the list goes to test. `small` marks training assets from the
sketchfab source (Objaverse 1.0).

Decisions need every asset at once, so they are the stage's `decide` step, which the engine runs
before it lists the work (anymate_data/run/engine.py); each asset's item carries its decision, and its
task writes the record like any other stage's. The stage writes no per-asset file (`output` is null).

Record details (`FilterStage.Details`):

| field | type | meaning |
|---|---|---|
| measured | `Measured` | measure's values (anymate_data/stages/measure.py) but the fingerprint |
| split | str | `train` or `test` (kept assets) |
| small | bool | a kept training asset of `filter.small_sources` |
| measure | str | the measured value the reason's rule read (`same_mesh` or `skeleton` for a duplicate) |
| value, threshold | float | that value and the rule's threshold (null where the rule has none) |
| duplicate_of | str | the id of the kept asset a `duplicate` duplicates |
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from anymate_data.config import Config
from anymate_data.errors import UserError
from anymate_data.run.layout import RunDir
from anymate_data.run.records import Record, details_from_dict
from anymate_data.run.tasks import WorkItem
from anymate_data.run.engine import Stage, Upstream
from anymate_data.run.provenance import provenance_by_asset
from anymate_data.stages.measure import Measured

SPLIT_SALT = "anymate-split-v1"
DUPLICATE = "duplicate"


@dataclasses.dataclass(frozen=True)
class Verdict:
    """What `decide` says of one asset besides its status and reason."""

    split: str | None = None
    small: bool = False
    measure: str | None = None
    value: float | None = None
    threshold: float | None = None
    duplicate_of: str | None = None


@dataclasses.dataclass(frozen=True)
class Decision(Verdict):
    status: str = dataclasses.field(kw_only=True)
    reason: str | None = dataclasses.field(default=None, kw_only=True)


@dataclasses.dataclass(frozen=True)
class FilterDetails(Verdict):
    measured: Measured = dataclasses.field(kw_only=True)


def count_rules(m: dict, f, lbs_mismatch: bool) -> list[tuple[str, bool, str, float | None, float | None]]:
    """(reason, applies, measured key, value, threshold) for each per-asset rule, in order: `m` is
    measure's details, `lbs_mismatch` extract's."""
    return [
        ("non_finite", not m["finite"], "finite", None, None),
        ("degenerate_mesh", m["faces"] == 0 or m["surface_area"] <= 0.0, "surface_area", m["surface_area"], 0.0),
        ("too_few_vertices", m["vertices"] <= f.min_vertices, "vertices", m["vertices"], f.min_vertices),
        ("too_many_vertices", m["vertices"] >= f.max_vertices, "vertices", m["vertices"], f.max_vertices),
        ("too_few_bones", m["bones"] <= f.min_bones, "bones", m["bones"], f.min_bones),
        ("too_many_bones", m["bones"] >= f.max_bones, "bones", m["bones"], f.max_bones),
        ("skeleton_outside", m["outside_ratio"] > f.max_outside_ratio, "outside_ratio", m["outside_ratio"],
         f.max_outside_ratio),
        ("unweighted_vertices", m["unweighted_fraction"] > f.max_unweighted_fraction, "unweighted_fraction",
         m["unweighted_fraction"], f.max_unweighted_fraction),
        ("low_weight_sums", m["low_weight_fraction"] > f.max_low_weight_fraction, "low_weight_fraction",
         m["low_weight_fraction"], f.max_low_weight_fraction),
        ("zero_length_bones", m["zero_length_fraction"] > f.max_zero_length_fraction, "zero_length_fraction",
         m["zero_length_fraction"], f.max_zero_length_fraction),
        ("lbs_mismatch", f.drop_lbs_mismatch and lbs_mismatch, "lbs_mismatch", None, None),
    ]


def first_drop(m: dict, f, lbs_mismatch: bool) -> Decision | None:
    for reason, applies, key, value, threshold in count_rules(m, f, lbs_mismatch):
        if applies:
            return Decision(status="dropped", reason=reason, measure=key, value=value, threshold=threshold)
    return None


def test_hash_fraction(asset_id: str) -> float:
    """A uniform number in [0, 1) from the asset id: the split is a pure function of the id."""
    digest = hashlib.sha256(f"{SPLIT_SALT}:{asset_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def load_test_list(path: str | None) -> set[str]:
    if not path:
        return set()
    try:
        lines = Path(path).read_text().split()
    except OSError as exc:
        raise UserError(f"filter.test_list: cannot read {path}: {exc.strerror}") from None
    return {line.strip() for line in lines if line.strip() and not line.startswith("#")}


def decide(measures: dict[str, dict], config: Config, sources: dict[str, str | None] | None = None,
           lbs_mismatch: dict[str, bool] | None = None) -> dict[str, Decision]:
    """The decision for every asset id.

    measures : {asset id: measure's details}. sources : {asset id: the source it came from} (`small`
    takes `filter.small_sources` assets). lbs_mismatch : {asset id: extract's `lbs_mismatch`}.
    """
    from anymate_data.geometry.dedupe import exact_duplicate_groups, find_near_duplicates
    from anymate_data.stages.measure import fingerprint_from_dict

    f = config.filter
    decisions: dict[str, Decision] = {}
    survivors = []
    for asset_id in sorted(measures):
        drop = first_drop(measures[asset_id], f, (lbs_mismatch or {}).get(asset_id, False))
        if drop:
            decisions[asset_id] = drop
        else:
            survivors.append(asset_id)

    # Exact duplicates (the same mesh under another file), then near-duplicate skeletons; the smallest
    # id of a group represents it.
    same_mesh = exact_duplicate_groups({a: measures[a]["mesh_hash"] for a in survivors})
    representative = {a: same_mesh.get(a, a) for a in survivors}
    distinct = [a for a in survivors if representative[a] == a]
    fingerprints = [fingerprint_from_dict(measures[a]["fingerprint"]) for a in distinct]
    near = find_near_duplicates(distinct, fingerprints, threshold=f.duplicate_threshold)
    for asset_id in survivors:
        root = representative[asset_id]
        representative[asset_id] = near.get(root, root)

    test_list = load_test_list(f.test_list)
    cluster_in_test: dict[str, bool] = {}
    for asset_id in survivors:
        rep = representative[asset_id]
        listed = asset_id in test_list
        cluster_in_test[rep] = cluster_in_test.get(rep, False) or listed
    for asset_id in survivors:
        rep = representative[asset_id]
        if rep != asset_id:
            how = "same_mesh" if measures[rep]["mesh_hash"] == measures[asset_id]["mesh_hash"] else "skeleton"
            decisions[asset_id] = Decision(status="dropped", reason=DUPLICATE, measure=how,
                                           threshold=f.duplicate_threshold, duplicate_of=rep)
            continue
        in_test = cluster_in_test[rep] if test_list else test_hash_fraction(rep) < f.test_fraction
        split = "test" if in_test else "train"
        source = (sources or {}).get(asset_id)
        decisions[asset_id] = Decision(status="ok", split=split, small=split == "train" and source in f.small_sources)
    return decisions


class FilterStage(Stage):
    name = "filter"
    Details = FilterDetails

    def output_options(self, config: Config) -> dict:
        return json.loads(json.dumps(config.to_dict()["filter"]))

    def decide(self, run: RunDir, config: Config, upstream: Upstream) -> dict[str, Decision]:
        """Every measured asset's decision, from measure's values, extract's `lbs_mismatch` and the
        sources of the assets' provenance."""
        measured = {r.asset_id: r.details for r in upstream.ok()}
        extracted = upstream.of("extract")
        sources = {a: p.source for a, p in provenance_by_asset(run).items()}
        return decide(measured, config, sources, {a: extracted[a].details["lbs_mismatch"] for a in measured})

    def work_items(self, run: RunDir, config: Config, upstream: Upstream,
                   decided: dict[str, Decision]) -> list[WorkItem]:
        items = []
        for record in upstream.ok():
            decision = dataclasses.asdict(decided[record.asset_id])
            # The rig measure read (its input) and the decision: a change of either redoes the record.
            key = json.dumps([record.input_hash, decision], sort_keys=True)
            payload = {"decision": decision, "measured": measured_of(record.details)}
            items.append(WorkItem(record.asset_id, hashlib.sha256(key.encode()).hexdigest(), payload))
        return items

    def process(self, item: WorkItem, run: RunDir, config: Config, resources) -> Record:
        decision = dict(item.payload["decision"])
        status, reason = decision.pop("status"), decision.pop("reason")
        details = details_from_dict(FilterDetails, {"measured": item.payload["measured"], **decision})
        return Record(item.asset_id, self.name, status, reason=reason, details=details)


def measured_of(measures: dict) -> dict:
    """The measured values kept in the filter record (the fingerprint stays in measure's record)."""
    return {f.name: measures[f.name] for f in dataclasses.fields(Measured)}
