"""fetch from URL-based sources (a Sketchfab-style base URL, Smithsonian-style URLs) through the
package's real downloaders, against a local HTTP server on 127.0.0.1: found, missing, too large, a
server that hangs (HTTP and git), credential prompts, and a rerun that retries only timeouts."""

import hashlib

import pytest

from anymate_data.config import Config, RunSection
from anymate_data.testing.mirror import SMITHSONIAN_HOST, MirrorBuilder, glb_bytes
from anymate_data.fetch.options import FetchSection
from anymate_data.run.layout import RunDir
from anymate_data.run.engine import read_stage_records
from anymate_data.stages.fetch import run_fetch

CONFIG = Config(run=RunSection(workers=1))
UID = "0123456789abcdef0123456789abcdef"
SLOW = "content/document/3d_package:slow/model.glb"


@pytest.fixture(scope="module")
def web_mirror(tmp_path_factory):
    builder = MirrorBuilder(tmp_path_factory.mktemp("web") / "mirror")
    builder.add_sketchfab(UID, glb_bytes("fox"))
    builder.add_row("https://sketchfab.com/3d-models/" + "f" * 32, "6" * 64, "sketchfab", "glb")  # not listed
    builder.add_smithsonian("content/document/3d_package:a/mammoth-150k.glb", glb_bytes("mammoth"))
    builder.add_smithsonian("content/document/3d_package:b/deleted.glb", None)
    builder.add_smithsonian("content/document/3d_package:c/huge.glb", glb_bytes("x" * 9000))
    builder.add_smithsonian(SLOW, glb_bytes("slow"))
    builder.add_repo("studio/characters", [{"cat.fbx": b"fbx: a cat"}])
    return builder.build()


def options(mirror, server, **overrides):
    base = mirror.fetch_options(server)
    # Longest prefix wins: one object's URL leads to an address that never answers.
    base["url_rewrites"] = {**base["url_rewrites"], SMITHSONIAN_HOST + SLOW: server.url + "/hang/model.glb"}
    values = {**base, "concurrency": 2, "http_connect_timeout_s": 2, "http_read_timeout_s": 1,
              "max_file_bytes": 4096, "git_timeout_s": 30, **overrides}
    return FetchSection(**values)


def reasons(run):
    return {r.details["fileIdentifier"].rsplit("/", 1)[-1]: (r.status, r.reason) for r in read_stage_records(run, "fetch")}


def test_url_sources_found_missing_too_large_and_hanging(web_mirror, tmp_path):
    run = RunDir(tmp_path / "run")
    with web_mirror.serve() as server:
        result = run_fetch(run, CONFIG, options(web_mirror, server), quiet=True)
        assert server.served("/hang/") == 0
    assert reasons(run) == {
        UID: ("ok", None), "f" * 32: ("failed", "missing"),
        "mammoth-150k.glb": ("ok", None), "deleted.glb": ("failed", "missing"),
        "huge.glb": ("failed", "too_large"), "model.glb": ("failed", "timeout"),
        "cat.fbx": ("ok", None),
    }
    assert result.stage.counts == {"ok": 3, "failed": 4}
    fox = next(r for r in read_stage_records(run, "fetch") if r.details["source"] == "sketchfab" and r.status == "ok")
    assert run.absolute(fox.output).read_bytes() == glb_bytes("fox")
    assert fox.asset_id == hashlib.sha256(glb_bytes("fox")).hexdigest()
    assert fox.details["fileIdentifier"] == f"https://sketchfab.com/3d-models/{UID}"


def test_a_rerun_retries_only_the_timeout(web_mirror, tmp_path):
    run = RunDir(tmp_path / "run")
    with web_mirror.serve() as server:
        run_fetch(run, CONFIG, options(web_mirror, server), quiet=True)
        first = {r.asset_id: r for r in read_stage_records(run, "fetch")}
        before = len(server.log)
        fixed = options(web_mirror, server)
        fixed = FetchSection(**{**fixed.__dict__, "url_rewrites": web_mirror.fetch_options(server)["url_rewrites"]})
        again = run_fetch(run, CONFIG, fixed, quiet=True)
        rerun_paths = [entry["path"] for entry in server.log[before:]]
    assert rerun_paths == ["/smithsonian/" + SLOW]
    assert [c["fileIdentifier"] for c in again.downloads.to_download] == [SMITHSONIAN_HOST + SLOW]
    now = {r.asset_id: r for r in read_stage_records(run, "fetch")}
    changed = {a for a in now if now[a].to_row() != first[a].to_row()}
    assert [now[a].details["fileIdentifier"] for a in changed] == [SMITHSONIAN_HOST + SLOW]
    assert now[changed.pop()].status == "ok"


def test_a_git_server_that_hangs_is_a_timeout(web_mirror, tmp_path):
    run = RunDir(tmp_path / "run")
    with web_mirror.serve() as server:
        # git's own low-speed limit is set past the wall clock: the wall clock has to stop it.
        section = options(web_mirror, server, github_url_base=server.url + "/hang/git/", git_timeout_s=1.5,
                          http_read_timeout_s=30, sources=("github",))
        result = run_fetch(run, CONFIG, section, quiet=True)
        assert server.log and all(entry["path"].startswith("/hang/git/studio/characters") for entry in server.log)
    assert reasons(run) == {"cat.fbx": ("failed", "timeout")}
    assert result.stage.reasons == {"timeout": 1}
    assert "stopped (timeout)" in read_stage_records(run, "fetch")[0].error


def test_git_never_prompts_for_a_password(web_mirror, tmp_path, monkeypatch):
    prompted = tmp_path / "prompted"
    askpass = tmp_path / "askpass.sh"
    askpass.write_text(f"#!/bin/sh\ntouch {prompted}\necho secret\n")
    askpass.chmod(0o755)
    monkeypatch.setenv("GIT_ASKPASS", str(askpass))  # a user's helper that would answer a prompt
    run = RunDir(tmp_path / "run")
    with web_mirror.serve() as server:
        section = options(web_mirror, server, github_url_base=server.url + "/auth/", sources=("github",))
        result = run_fetch(run, CONFIG, section, quiet=True)
    assert result.stage.reasons == {"repo_gone": 1}  # what a private or deleted GitHub repository gives
    assert not prompted.exists()
    error = read_stage_records(run, "fetch")[0].error
    assert "terminal prompts disabled" in error or "could not read Username" in error
