"""A local Objaverse-XL mirror: what tests and the demo fetch from, through the package's real code.

```
MIRROR/
  git/<org>/<repo>.git          bare repositories with real commits (fixed dates: same hashes each build)
  http/sketchfab/               object-paths.json.gz + glbs/<dir>/<uid>.glb (a Sketchfab-style base URL)
  http/smithsonian/<path>       files behind Smithsonian-style URLs (https://3d-api.si.edu/<path>)
  annotations.parquet           rows in the objaverse annotation format naming all of it
```

`Mirror.serve()` starts a static HTTP server on 127.0.0.1 (an ephemeral port) for `http/`, with test
hooks: paths under `/hang/` are accepted and never answered, paths under `/auth/` demand a password
(401), and `delay_s` slows every answer.
`Mirror.fetch_options(server)` gives the fetch options that point at it: git reaches the bare
repositories through `url.file://MIRROR/git/.insteadOf https://github.com/`, Sketchfab objects come from
the server's `/sketchfab/`, and Smithsonian URLs are rewritten to its `/smithsonian/`.

`[fetch] mirror = FOLDER` has the recipe runner build one in the run (anymate_data/recipe.py).
`python -m anymate_data.testing.mirror FOLDER MIRROR [--serve]` builds one from a folder of assets (see
`mirror_from_folder`) and, with --serve, serves it and prints the recipe lines that use it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import gzip
import hashlib
import http.server
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from anymate_data.fetch.options import TARGET_FILE_TYPES

SMITHSONIAN_HOST = "https://3d-api.si.edu/"
HANG_PREFIX = "/hang/"
AUTH_PREFIX = "/auth/"
COMMIT_DATE = "2024-01-01T00:00:00+00:00"
LFS_POINTER = "version https://git-lfs.github.com/spec/v1\noid sha256:{sha}\nsize {size}\n"
ANNOTATION_SCHEMA = pa.schema([(name, pa.string()) for name in
                               ("fileIdentifier", "source", "license", "fileType", "sha256", "metadata")])


@dataclasses.dataclass(frozen=True)
class Symlink:
    """A symlink committed into a mirror repository."""

    target: str


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_type_of(path: str) -> str:
    return Path(path).suffix.lower().lstrip(".")


class MirrorBuilder:
    """Collects repositories and files, then `build()` writes the mirror and its annotations."""

    def __init__(self, root: Path):
        self.root = Path(root)
        if self.root.exists():
            shutil.rmtree(self.root)
        (self.root / "git").mkdir(parents=True)
        (self.root / "http").mkdir()
        self.rows: list[dict] = []
        self.commits: dict[str, list[str]] = {}
        self.sketchfab_paths: dict[str, str] = {}

    def add_row(self, fileIdentifier: str, sha256: str | None, source: str, fileType: str,
                license: str | None = "CC0-1.0") -> None:
        self.rows.append({"fileIdentifier": fileIdentifier, "source": source, "license": license,
                          "fileType": fileType, "sha256": sha256, "metadata": "{}"})

    def add_repo(self, name: str, snapshots: list[dict[str, bytes | Symlink]], license: str = "CC0-1.0",
                 lfs: tuple[str, ...] = (), annotate: bool = True) -> list[str]:
        """A bare repository `git/<name>.git` with one commit per snapshot (path -> bytes or Symlink).

        Files matching an `lfs` suffix are committed as LFS pointer files (the mirror has no LFS
        objects); annotation rows (for target file types of the last snapshot) name their real sha256.
        """
        commits = build_git_repo(self.root / "git" / f"{name}.git", snapshots, lfs)
        self.commits[name] = commits
        if annotate:
            for path, content in sorted(snapshots[-1].items()):
                if file_type_of(path) in TARGET_FILE_TYPES:
                    self.add_row(github_identifier(name, commits[-1], path), sha256_bytes(real_bytes(content)),
                                 "github", file_type_of(path), license)
        return commits

    def add_sketchfab(self, uid: str, data: bytes, license: str = "CC-BY-4.0", annotate: bool = True) -> str:
        relative = f"glbs/000-000/{uid}.glb"
        write_file(self.root / "http" / "sketchfab" / relative, data)
        self.sketchfab_paths[uid] = relative
        file_identifier = f"https://sketchfab.com/3d-models/{uid}"
        if annotate:
            self.add_row(file_identifier, sha256_bytes(data), "sketchfab", "glb", license)
        return file_identifier

    def add_smithsonian(self, relative: str, data: bytes | None, license: str = "CC0", annotate: bool = True) -> str:
        """A file behind `https://3d-api.si.edu/<relative>` (None: a URL the server answers 404)."""
        if data is not None:
            write_file(self.root / "http" / "smithsonian" / relative, data)
        file_identifier = SMITHSONIAN_HOST + relative
        if annotate:
            self.add_row(file_identifier, sha256_bytes(data or b""), "smithsonian", file_type_of(relative), license)
        return file_identifier

    def build(self) -> Mirror:
        paths = json.dumps(self.sketchfab_paths, sort_keys=True).encode()
        write_file(self.root / "http" / "sketchfab" / "object-paths.json.gz", gzip.compress(paths, mtime=0))
        table = pa.Table.from_pylist(self.rows, schema=ANNOTATION_SCHEMA)
        pq.write_table(table, self.root / "annotations.parquet")
        return Mirror(self.root, list(self.rows), dict(self.commits))


def real_bytes(content: bytes | Symlink) -> bytes:
    """What a file's annotation sha256 is of: its bytes, or for a symlink what it points to (the
    dangerous case: a client that follows it would find the sha256 it expects)."""
    if isinstance(content, Symlink):
        target = Path(content.target)
        return target.read_bytes() if target.is_absolute() and target.is_file() else content.target.encode()
    return content


def glb_bytes(name: str) -> bytes:
    """A minimal, well-formed GLB container (a JSON chunk naming `name`): stands in for an asset."""
    document = json.dumps({"asset": {"version": "2.0"}, "extras": {"name": name}}).encode()
    document += b" " * (-len(document) % 4)
    return struct.pack("<4sII", b"glTF", 2, 20 + len(document)) + struct.pack("<I4s", len(document), b"JSON") + document


def github_identifier(repo: str, commit: str, path: str) -> str:
    return f"https://github.com/{repo}/blob/{commit}/{path}"


def write_file(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def git(*args: str, cwd: Path | None = None) -> str:
    """git, isolated from the user's configuration, with fixed identities and dates."""
    env = {**os.environ, "GIT_CONFIG_GLOBAL": os.devnull, "GIT_CONFIG_NOSYSTEM": "1",
           "GIT_AUTHOR_NAME": "mirror", "GIT_AUTHOR_EMAIL": "mirror@localhost", "GIT_AUTHOR_DATE": COMMIT_DATE,
           "GIT_COMMITTER_NAME": "mirror", "GIT_COMMITTER_EMAIL": "mirror@localhost",
           "GIT_COMMITTER_DATE": COMMIT_DATE}
    done = subprocess.run(["git", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=60, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"git {' '.join(args)}: {done.stderr.strip()}")
    return done.stdout.strip()


def build_git_repo(bare: Path, snapshots: list[dict[str, bytes | Symlink]], lfs: tuple[str, ...]) -> list[str]:
    commits = []
    with tempfile.TemporaryDirectory() as work_dir:
        work = Path(work_dir)
        git("init", "-q", "-b", "main", str(work))
        for number, snapshot in enumerate(snapshots):
            for entry in work.iterdir():
                if entry.name == ".git":
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
            if lfs:
                write_file(work / ".gitattributes",
                           "".join(f"*{suffix} filter=lfs diff=lfs merge=lfs -text\n" for suffix in lfs).encode())
            for path, content in snapshot.items():
                target = work / path
                target.parent.mkdir(parents=True, exist_ok=True)
                if isinstance(content, Symlink):
                    os.symlink(content.target, target)
                elif lfs and path.endswith(lfs):
                    target.write_text(LFS_POINTER.format(sha=sha256_bytes(content), size=len(content)))
                else:
                    target.write_bytes(content)
            git("add", "-A", cwd=work)
            git("-c", "commit.gpgsign=false", "commit", "-q", "--allow-empty", "-m", f"snapshot {number}", cwd=work)
            commits.append(git("rev-parse", "HEAD", cwd=work))
        bare.parent.mkdir(parents=True, exist_ok=True)
        git("clone", "-q", "--bare", str(work), str(bare))
    # GitHub serves any reachable commit by its hash; the package fetches pinned commits that way.
    git("config", "uploadpack.allowAnySHA1InWant", "true", cwd=bare)
    return commits


@dataclasses.dataclass
class Mirror:
    root: Path
    rows: list[dict]
    commits: dict[str, list[str]]

    @property
    def git_dir(self) -> Path:
        return self.root / "git"

    @property
    def http_dir(self) -> Path:
        return self.root / "http"

    @property
    def annotations(self) -> Path:
        return self.root / "annotations.parquet"

    @contextlib.contextmanager
    def serve(self, delay_s: float = 0.0) -> Iterator[MirrorServer]:
        server = MirrorServer(self.http_dir, delay_s)
        try:
            yield server
        finally:
            server.stop()

    def fetch_options(self, server: MirrorServer) -> dict:
        """The `[fetch]` options that point fetch at this mirror (and nowhere else)."""
        return {
            "annotations": (str(self.annotations),),
            "github_url_base": self.git_dir.resolve().as_uri() + "/",
            "sketchfab_base_url": server.url + "/sketchfab/",
            "url_rewrites": {SMITHSONIAN_HOST: server.url + "/smithsonian/"},
            "cache_dir": str(self.root / "cache"),
        }


class MirrorServer:
    """A static HTTP server on 127.0.0.1 for a mirror's `http/` folder, with a log of what it served."""

    def __init__(self, directory: Path, delay_s: float = 0.0):
        self.delay_s = delay_s
        self.log: list[dict] = []  # one entry per request: path, and whether the answer was sent whole
        self.stopping = threading.Event()
        handler = functools.partial(_MirrorHandler, self, directory=str(directory))
        self.httpd = _QuietServer(("127.0.0.1", 0), handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="mirror-http", daemon=True)
        self.thread.start()

    def served(self, path_part: str) -> int:
        """How many answers naming `path_part` were sent whole."""
        return sum(1 for entry in self.log if path_part in entry["path"] and entry["complete"])

    def stop(self) -> None:
        self.stopping.set()  # lets hanging answers end
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=10)


class _QuietServer(http.server.ThreadingHTTPServer):
    def handle_error(self, request, client_address):
        pass  # a client killed mid-answer (the resume test does that) is expected, not news


class _MirrorHandler(http.server.SimpleHTTPRequestHandler):
    def __init__(self, mirror_server: MirrorServer, *args, **kwargs):
        self.mirror_server = mirror_server
        super().__init__(*args, **kwargs)

    def do_GET(self):
        entry = {"path": self.path, "complete": False}
        self.mirror_server.log.append(entry)
        if self.path.startswith(HANG_PREFIX):
            self.mirror_server.stopping.wait(timeout=120)
            return
        if self.path.startswith(AUTH_PREFIX):  # what GitHub answers for a private or deleted repo
            self.send_response(401)
            self.send_header("WWW-Authenticate", 'Basic realm="mirror"')
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        if self.mirror_server.delay_s:
            time.sleep(self.mirror_server.delay_s)
        super().do_GET()
        entry["complete"] = True

    def log_message(self, format, *args):  # the log above is kept instead of stderr lines
        pass


def mirror_from_folder(folder: Path, root: Path) -> Mirror:
    """A mirror whose GitHub repositories hold the asset files of `folder`.

    With a `sources.json` in `folder` (a list of {file, repo, path_in_repo, license}, files relative
    to `folder/files/`), each asset goes to its repository at its path there, with the other files of
    its folder beside it (a glTF's sidecars). Without one, every file under `folder` goes into one
    repository `mirror/assets` at its relative path.
    """
    folder = Path(folder)
    builder = MirrorBuilder(root)
    manifest = folder / "sources.json"
    repos: dict[str, dict[str, bytes]] = {}
    licenses: dict[str, str] = {}
    if manifest.is_file():
        files = folder / "files" if (folder / "files").is_dir() else folder
        for entry in json.loads(manifest.read_text()):
            main = files / entry["file"]
            in_repo = entry["path_in_repo"].split(" (")[0]
            snapshot = repos.setdefault(entry["repo"], {})
            snapshot[in_repo] = main.read_bytes()
            if main.parent != files:
                for sidecar in sorted(p for p in main.parent.iterdir() if p.is_file() and p != main):
                    snapshot[str(Path(in_repo).parent / sidecar.name)] = sidecar.read_bytes()
            licenses.setdefault(entry["repo"], entry.get("license", "unknown"))
    else:
        repos["mirror/assets"] = {str(p.relative_to(folder)): p.read_bytes()
                                  for p in sorted(folder.rglob("*")) if p.is_file() and not p.is_symlink()}
    for name, snapshot in sorted(repos.items()):
        builder.add_repo(name, [snapshot], license=licenses.get(name, "unknown"))
    return builder.build()


def toml_value(value) -> str:
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {json.dumps(v)}" for k, v in value.items()) + " }"
    return json.dumps(list(value) if isinstance(value, tuple) else value)


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print("usage: python -m anymate_data.testing.mirror FOLDER MIRROR [--serve]", file=sys.stderr)
        return 2
    mirror = mirror_from_folder(Path(argv[0]), Path(argv[1]))
    print(f"mirror of {len(mirror.rows)} objects in {mirror.root}")
    if "--serve" in argv:
        with mirror.serve() as server:
            print("[fetch]")
            for key, value in mirror.fetch_options(server).items():
                print(f"{key} = {toml_value(value)}")
            print("serving on", server.url, "- Ctrl-C to stop", flush=True)
            with contextlib.suppress(KeyboardInterrupt):
                threading.Event().wait()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
