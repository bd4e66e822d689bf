"""Each stage's Details: an Arrow struct the generic mapping derives, and every field documented in
docs/RECORDS.md."""

import dataclasses
import re
from pathlib import Path

import pyarrow as pa
import pytest

from anymate_data.run.records import details_type
from anymate_data.stages.extract import ExtractStage
from anymate_data.stages.fetch import FetchStage
from anymate_data.stages.filter import FilterStage
from anymate_data.stages.ingest import IngestStage
from anymate_data.stages.measure import MeasureStage
from anymate_data.stages.shard import ShardStage
from anymate_data.stages.synth import SynthStage

STAGES = (FetchStage, IngestStage, ExtractStage, MeasureStage, FilterStage, ShardStage, SynthStage)
RECORDS_MD = Path(__file__).resolve().parents[1] / "docs" / "RECORDS.md"


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.name)
def test_every_stage_declares_frozen_details_that_map_to_a_struct(stage):
    assert dataclasses.is_dataclass(stage.Details) and stage.Details.__dataclass_params__.frozen
    assert pa.types.is_struct(details_type(stage.Details))


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.name)
def test_every_details_field_is_documented(stage):
    documented = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", RECORDS_MD.read_text()))
    missing = [f.name for f in dataclasses.fields(stage.Details) if f.name not in documented]
    assert not missing, f"docs/RECORDS.md does not list {stage.name}'s {missing}"


def test_the_duplicate_is_a_field_not_a_reason_to_parse():
    assert "duplicate_of" in details_type(FilterStage.Details).names
    assert "lbs_mismatch" in details_type(ExtractStage.Details).names
    assert "lbs_mismatch" not in details_type(MeasureStage.Details).names
