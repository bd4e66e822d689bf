"""Records, tasks and resume on disk: the run directory's contract."""

import dataclasses
import json
import os
import stat

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from anymate_data.config import Config
from anymate_data.errors import UserError
from anymate_data.run.atomic import atomic_path, atomic_write_text, replace_text
from anymate_data.run.layout import RunDir
from anymate_data.run.records import (PLAIN_ENCODING_MAX_ROWS, Record, details_type, read_records, record_schema,
                                      write_records)
from anymate_data.run.tasks import Task, TaskStore, WorkItem, bucket_of, make_tasks
from anymate_data.run.engine import Stage, downstream_of, execute_task, prepare_stage, read_stage_records


@dataclasses.dataclass(frozen=True)
class Inner:
    bones: int
    ratio: float | None


@dataclasses.dataclass(frozen=True)
class Outer:
    counts: Inner | None = None
    warnings: list[str] = dataclasses.field(default_factory=list)
    flagged: bool = False
    points: list[list[float]] = dataclasses.field(default_factory=list)


def test_a_details_dataclass_is_an_arrow_struct_field_by_field():
    assert details_type(Outer) == pa.struct([
        ("counts", pa.struct([("bones", pa.int64()), ("ratio", pa.float64())])),
        ("warnings", pa.list_(pa.string())), ("flagged", pa.bool_()), ("points", pa.list_(pa.list_(pa.float64()))),
    ])
    assert record_schema(Outer).field("details").type == details_type(Outer)


def test_records_round_trip_with_the_documented_schema(tmp_path):
    records = [
        Record("b" * 64, "extract", "failed", reason="timeout", error="120 s", input_hash="x", seconds=1.5),
        Record("a" * 64, "extract", "ok", input_hash="y", output_hash="z",
               details=Outer(counts=Inner(bones=3, ratio=None), warnings=["w"], points=[[1.0, 2.0, 3.0]])),
        Record("c" * 64, "extract", "ok", details={"flagged": True}),  # a dict of the fields is completed
    ]
    path = tmp_path / "records.parquet"
    written = write_records(path, records, Outer)
    assert pq.read_schema(path).equals(record_schema(Outer))
    back = read_records(path)
    assert written == back  # what the writer hands back is what any reader gets
    assert [r.asset_id for r in back] == ["a" * 64, "b" * 64, "c" * 64]  # sorted by id
    assert back[0].details == {"counts": {"bones": 3, "ratio": None}, "warnings": ["w"], "flagged": False,
                               "points": [[1.0, 2.0, 3.0]]}
    assert back[1].details is None and back[1].reason == "timeout" and back[1].seconds == 1.5
    assert back[2].details == {"counts": None, "warnings": [], "flagged": True, "points": []}
    # A query reads a value by its column, as any Parquet reader does.
    table = pq.read_table(path)
    assert pc.struct_field(table["details"], ["counts", "bones"]).to_pylist() == [3, None, None]


@pytest.mark.parametrize("rows", [1, PLAIN_ENCODING_MAX_ROWS, PLAIN_ENCODING_MAX_ROWS + 1, 200])
def test_small_records_files_are_written_plain_and_larger_ones_compressed_both_read_back_whole(tmp_path, rows):
    records = [Record(f"{i:04d}", "extract", "ok", seconds=i / 3, timings={"import_s": i / 7},
                      details=Outer(counts=Inner(bones=i, ratio=i / 2), warnings=["same"] * (i % 3)))
               for i in range(rows)]
    path = tmp_path / "records.parquet"
    written = write_records(path, records, Outer)
    assert read_records(path) == written == sorted(records, key=lambda r: r.asset_id)
    meta = pq.ParquetFile(path).metadata
    codecs = {meta.row_group(g).column(c).compression for g in range(meta.num_row_groups)
              for c in range(meta.num_columns)}
    assert codecs == ({"UNCOMPRESSED"} if rows <= PLAIN_ENCODING_MAX_ROWS else {"ZSTD"})


def test_details_that_are_not_the_stage_s_fields_are_refused(tmp_path):
    with pytest.raises(TypeError, match="no field colour"):
        write_records(tmp_path / "r.parquet", [Record("a", "extract", "ok", details={"colour": "red"})], Outer)
    with pytest.raises(pa.ArrowInvalid):
        write_records(tmp_path / "r.parquet", [Record("a", "extract", "ok", details={"flagged": "yes"})], Outer)


def test_a_record_status_outside_ok_dropped_failed_is_refused():
    with pytest.raises(ValueError):
        Record("a", "extract", "skipped")


def test_atomic_write_leaves_nothing_when_the_writer_fails(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []


def test_a_killed_writers_temporary_is_cleaned_by_the_next_write(tmp_path):
    (tmp_path / ".tmp-out.txt.abc").write_text("left by a killed writer")
    atomic_write_text(tmp_path / "out.txt", "done")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_replace_text_writes_whole_files_with_the_umask_s_mode_into_a_new_folder(tmp_path):
    target = tmp_path / "journal" / "a.json"
    previous = os.umask(0o027)
    try:
        replace_text(target, "first")
        replace_text(target, "second")
    finally:
        os.umask(previous)
    assert target.read_text() == "second"
    assert stat.S_IMODE(target.stat().st_mode) == 0o640
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.json"]  # no temporary left


def test_journal_entries_and_attempt_counts_a_machine_crash_left_empty_or_cut_count_as_absent(tmp_path):
    run = RunDir(tmp_path / "run")
    log = tmp_path / "processed.txt"
    items = (WorkItem("cut", "1"), WorkItem("empty", "2"), WorkItem("kept", "3"))
    task = Task("extract", "b00004", items)
    store = TaskStore(run.task_dir("extract", task.name))
    store.journal(Record("kept", "extract", "ok", input_hash="3"))
    store.journal(Record("cut", "extract", "ok", input_hash="1"))
    whole = (store.journal_dir / "cut.json").read_text()
    (store.journal_dir / "cut.json").write_text(whole[: len(whole) // 2])
    (store.journal_dir / "empty.json").write_text("")
    (store.journal_dir / "empty.attempts").write_text("")  # an attempt began; its count was lost
    assert set(store.reusable_records()) == {("kept", "3")}
    execute_task(CountingStage(log), str(run.root), Config().to_dict(), task)
    assert processed(log) == ["cut", "empty"]
    records = {r.asset_id: r for r in read_stage_records(run, "extract")}
    assert {k: r.status for k, r in records.items()} == {"cut": "ok", "empty": "ok", "kept": "ok"}
    assert records["empty"].attempt == 2 and records["cut"].attempt == 1


def test_a_completion_marker_a_machine_crash_left_empty_or_cut_makes_the_task_run_again_on_its_records(tmp_path):
    run = RunDir(tmp_path / "run")
    log = tmp_path / "processed.txt"
    task = Task("extract", "b00005", (WorkItem("a", "1"), WorkItem("b", "2")))
    store = TaskStore(run.task_dir("extract", task.name))
    execute_task(CountingStage(log), str(run.root), Config().to_dict(), task)
    whole = store.done_path.read_text()
    for left in ("", whole[: len(whole) // 2]):
        store.done_path.write_text(left)
        assert not store.is_complete(task.digest)
        summary = execute_task(CountingStage(log), str(run.root), Config().to_dict(), task)
        assert summary.reused == 2 and store.is_complete(task.digest)
    assert processed(log) == ["a", "b"]  # the records file had them: nothing was done twice


def test_a_finished_task_folder_holds_its_records_and_marker_and_no_killed_writer_s_leftovers(tmp_path):
    run = RunDir(tmp_path / "run")
    task = Task("extract", "b00007", (WorkItem("a", "1"),))
    folder = run.task_dir("extract", task.name)
    folder.mkdir(parents=True)
    for leftover in (".tmp-done.json.123-456", ".tmp-records.parquet.abc"):
        (folder / leftover).write_text("left by a killed writer")
    execute_task(CountingStage(tmp_path / "log.txt"), str(run.root), Config().to_dict(), task)
    assert sorted(p.name for p in folder.iterdir()) == ["done.json", "records.parquet"]


def test_stage_records_known_in_memory_are_not_read_from_their_files(tmp_path):
    run = RunDir(tmp_path / "run")
    task = Task("extract", "b00006", (WorkItem("a", "1"),))
    summary = execute_task(CountingStage(tmp_path / "log.txt"), str(run.root), Config().to_dict(), task)
    expected = read_stage_records(run, "extract")
    TaskStore(run.task_dir("extract", task.name)).records_path.write_bytes(b"not parquet")
    assert read_stage_records(run, "extract", known={task.name: summary.records}) == expected
    with pytest.raises(pa.ArrowInvalid):
        read_stage_records(run, "extract")


def test_buckets_are_stable_when_assets_are_added():
    ids = [f"{i:064x}" for i in range(200)]
    before = {i: t.name for t in make_tasks("s", [WorkItem(i, "h") for i in ids], 16) for i in (x.asset_id for x in t.items)}
    more = ids + [f"{i:064x}" for i in range(200, 400)]
    after = {i: t.name for t in make_tasks("s", [WorkItem(i, "h") for i in more], 16) for i in (x.asset_id for x in t.items)}
    assert all(after[i] == before[i] for i in ids)
    assert len(set(after.values())) == 16
    assert bucket_of(ids[0], 16) == bucket_of(ids[0], 16)


def test_task_digest_depends_on_ids_and_input_hashes_not_order():
    a, b = WorkItem("a", "1"), WorkItem("b", "2")
    assert Task("s", "t", (a, b)).digest == Task("s", "t", (b, a)).digest
    assert Task("s", "t", (a, b)).digest != Task("s", "t", (a, WorkItem("b", "3"))).digest


class CountingStage(Stage):
    """A stage of this test: records how often each asset was processed, in a file."""

    name = "extract"
    Details = Outer

    def __init__(self, log_path, fail_on=()):
        self.log_path = str(log_path)
        self.fail_on = set(fail_on)

    def output_options(self, config):
        return {"fidelity_frames": config.extract.fidelity_frames}

    def work_items(self, run, config, upstream, decided):
        return []

    def process(self, item, run, config, resources):
        with open(self.log_path, "a") as handle:
            handle.write(item.asset_id + "\n")
        if item.asset_id in self.fail_on:
            raise ZeroDivisionError("bug")
        return Record(item.asset_id, self.name, "ok", output_hash=item.input_hash)


def processed(log_path):
    return log_path.read_text().split() if log_path.exists() else []


def test_execute_task_reuses_journal_and_previous_records(tmp_path):
    run = RunDir(tmp_path / "run")
    log = tmp_path / "processed.txt"
    stage = CountingStage(log)
    items = tuple(WorkItem(f"id{i}", f"h{i}") for i in range(4))
    task = Task("extract", "b00001", items)
    store = TaskStore(run.task_dir("extract", task.name))
    # An earlier attempt finished two assets before it died: their journal entries are reused.
    for item in items[:2]:
        store.journal(Record(item.asset_id, "extract", "ok", input_hash=item.input_hash))
    summary = execute_task(stage, str(run.root), Config().to_dict(), task)
    assert processed(log) == ["id2", "id3"]
    assert summary.reused == 2 and summary.counts == {"ok": 4}
    assert store.is_complete(task.digest) and not store.journal_dir.exists()
    assert summary.records == read_records(store.records_path)  # the stage's end need not read the file
    # One more asset in the same task: only it is processed.
    bigger = Task("extract", "b00001", items + (WorkItem("id9", "h9"),))
    assert not store.is_complete(bigger.digest)
    execute_task(stage, str(run.root), Config().to_dict(), bigger)
    assert processed(log) == ["id2", "id3", "id9"]
    assert [r.asset_id for r in read_stage_records(run, "extract")] == ["id0", "id1", "id2", "id3", "id9"]


def test_a_bug_on_one_asset_is_a_failed_record_and_is_retried_on_rerun(tmp_path):
    run = RunDir(tmp_path / "run")
    log = tmp_path / "processed.txt"
    task = Task("extract", "b00002", (WorkItem("good", "1"), WorkItem("bad", "2")))
    execute_task(CountingStage(log, fail_on={"bad"}), str(run.root), Config().to_dict(), task)
    records = {r.asset_id: r for r in read_stage_records(run, "extract")}
    assert records["good"].status == "ok"
    assert records["bad"].status == "failed" and records["bad"].reason == "internal_error:ZeroDivisionError"
    # internal errors are ours, not the asset's: the rerun of an incomplete task tries again
    store = TaskStore(run.task_dir("extract", task.name))
    assert ("bad", "2") not in store.reusable_records() and ("good", "1") in store.reusable_records()


def test_an_asset_that_keeps_killing_the_run_ends_failed(tmp_path):
    run = RunDir(tmp_path / "run")
    log = tmp_path / "processed.txt"
    task = Task("extract", "b00003", (WorkItem("killer", "1"),))
    store = TaskStore(run.task_dir("extract", task.name))
    for _ in range(Config().run.max_attempts):
        store.begin_attempt("killer")  # attempts that a SIGKILL cut short
    execute_task(CountingStage(log), str(run.root), Config().to_dict(), task)
    (record,) = read_stage_records(run, "extract")
    assert record.status == "failed" and record.reason == "crashed:run"
    assert processed(log) == []


def test_changed_output_options_are_refused_then_force_invalidates_downstream(tmp_path):
    run = RunDir(tmp_path / "run")
    stage = CountingStage(tmp_path / "log")
    prepare_stage(stage, run, Config(), force=False)
    run.stage_dir("filter").mkdir(parents=True)
    prepare_stage(stage, run, Config(), force=False)  # same options: fine
    changed = Config(extract=type(Config().extract)(fidelity_frames=7))
    with pytest.raises(UserError, match="fidelity_frames.*--force.*filter"):
        prepare_stage(stage, run, changed, force=False)
    prepare_stage(stage, run, changed, force=True)
    assert not run.stage_dir("filter").exists()
    assert json.loads(run.stage_json("extract").read_text())["options"] == {"fidelity_frames": 7}


def test_downstream_order():
    assert downstream_of("ingest") == ["extract", "measure", "filter", "shard"]
    assert downstream_of("filter") == ["shard"]


class SizedStage(CountingStage):
    """Items whose cost is given in their payload, one task per item."""

    def __init__(self, log_path, sizes):
        super().__init__(log_path)
        self.sizes = sizes

    def work_items(self, run, config, upstream, decided):
        return [WorkItem(name, name, {"size": size}) for name, size in self.sizes.items()]

    def cost(self, item):
        return item.payload["size"]


def test_the_costliest_pending_tasks_start_first_and_complete_ones_are_left_out(tmp_path):
    from anymate_data.run.engine import plan_tasks

    run = RunDir(tmp_path / "run")
    sizes = {f"a{i}": size for i, size in enumerate([5, 50, 1, 20, 50, 7])}
    stage = SizedStage(tmp_path / "log", sizes)
    config = Config(run=type(Config().run)(task_buckets=4096))  # one asset per task here
    tasks, pending = plan_tasks(stage, run, config)
    assert len(tasks) == len(sizes)
    costs = [sizes[t.items[0].asset_id] for t in pending]
    assert costs == sorted(costs, reverse=True)
    ties = [t.name for t in pending if sizes[t.items[0].asset_id] == 50]
    assert ties == sorted(ties)  # equal costs keep the tasks' own order
    done = pending[0]
    execute_task(stage, str(run.root), config.to_dict(), done)
    _, again = plan_tasks(stage, run, config)
    assert [t.name for t in again] == [t.name for t in pending[1:]]


class WaitingStage(Stage):
    """A stage whose work would wait on workers: logs when its resources open, prestart, close, and
    when it lists and processes its work."""

    name = "ingest"  # no upstream stage to require
    Details = Outer
    waits_on_workers = True

    def __init__(self, fail_listing=False):
        self.events = []
        self.fail_listing = fail_listing

    def open(self, run, config):
        self.events.append("open")
        return "resources"

    def prestart(self, resources):
        self.events.append(f"prestart {resources}")

    def close(self, resources):
        self.events.append(f"close {resources}")

    def work_items(self, run, config, upstream, decided):
        self.events.append("list")
        if self.fail_listing:
            raise UserError("cannot list")
        return [WorkItem(f"id{i}", f"h{i}") for i in range(3)]

    def process(self, item, run, config, resources):
        self.events.append(f"process with {resources}")
        return Record(item.asset_id, self.name, "ok", output_hash=item.input_hash)


def test_a_stage_that_waits_on_workers_readies_them_before_listing_its_work_and_closes_them_once(tmp_path):
    from anymate_data.run.engine import run_stage

    config = Config(run=dataclasses.replace(Config().run, task_buckets=2, workers=2))
    stage = WaitingStage()
    result = run_stage(stage, RunDir(tmp_path / "run"), config, quiet=True)
    assert result.counts == {"ok": 3}
    assert stage.events[:3] == ["open", "prestart resources", "list"]
    assert stage.events[3:] == ["process with resources"] * 3 + ["close resources"]

    failing = WaitingStage(fail_listing=True)
    with pytest.raises(UserError, match="cannot list"):
        run_stage(failing, RunDir(tmp_path / "other"), config, quiet=True)
    assert failing.events == ["open", "prestart resources", "list", "close resources"]
