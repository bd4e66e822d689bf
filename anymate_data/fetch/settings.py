"""What the downloader subclasses need to know inside the package's pool processes.

The objaverse downloaders are classes of classmethods that `download_objects` runs in a
`multiprocessing.Pool` of its own: there is no instance to hold settings and no initializer to pass
them to. So the settings travel as one JSON environment variable, which pool processes inherit
whether they fork or spawn, and so do the git commands the package starts (credential prompts off,
`insteadOf` to a mirror). `downloader_environment` sets them for one download phase and restores the
environment afterwards.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import tempfile
from collections.abc import Iterator

SETTINGS_ENV = "ANYMATE_FETCH_WORKER"
GITHUB = "https://github.com/"


@dataclasses.dataclass(frozen=True)
class WorkerSettings:
    run_root: str
    cache_dir: str
    temp_dir: str
    sketchfab_base_url: str
    url_rewrites: dict[str, str]
    git_timeout_s: float
    http_connect_timeout_s: float
    http_read_timeout_s: float
    http_total_timeout_s: float
    max_file_bytes: int
    max_repo_bytes: int


def worker_settings() -> WorkerSettings:
    try:
        return WorkerSettings(**json.loads(os.environ[SETTINGS_ENV]))
    except KeyError:
        raise RuntimeError("the fetch downloaders run only inside anymate_data.fetch.download") from None


def rewrite_url(url: str, rewrites: dict[str, str]) -> str:
    """Apply the longest matching prefix rewrite (how a URL-based source is pointed at a mirror)."""
    for prefix in sorted(rewrites, key=len, reverse=True):
        if url.startswith(prefix):
            return rewrites[prefix] + url[len(prefix):]
    return url


def git_environment(github_url_base: str | None, low_speed_time_s: float) -> dict[str, str]:
    """Variables that make every git command the package runs non-interactive and, optionally, point
    https://github.com/ at a mirror (git's `url.<base>.insteadOf`, as command-line-level config)."""
    config = [
        ("credential.helper", ""),  # an empty value clears helpers that might prompt or use a keyring
        ("core.askPass", ""),
        ("protocol.ext.allow", "never"),
        # A transfer slower than 1 KB/s for this long is aborted by git itself.
        ("http.lowSpeedLimit", "1000"),
        ("http.lowSpeedTime", str(max(1, int(low_speed_time_s)))),
    ]
    if github_url_base:
        base = github_url_base if github_url_base.endswith("/") else github_url_base + "/"
        config.append((f"url.{base}.insteadOf", GITHUB))
        if base.startswith(("file://", "/")):
            config.append(("protocol.file.allow", "always"))
    env = {
        "GIT_TERMINAL_PROMPT": "0",
        "GIT_ASKPASS": "",
        "SSH_ASKPASS": "",
        "GCM_INTERACTIVE": "never",
        "GIT_SSH_COMMAND": "ssh -o BatchMode=yes",
        # LFS objects come from `git lfs pull`, which has its own timeout and whose failure is not fatal.
        "GIT_LFS_SKIP_SMUDGE": "1",
        "GIT_CONFIG_COUNT": str(len(config)),
    }
    for i, (key, value) in enumerate(config):
        env[f"GIT_CONFIG_KEY_{i}"] = key
        env[f"GIT_CONFIG_VALUE_{i}"] = value
    return env


@contextlib.contextmanager
def downloader_environment(settings: WorkerSettings, git_env: dict[str, str]) -> Iterator[None]:
    variables = {**git_env, SETTINGS_ENV: json.dumps(dataclasses.asdict(settings)), "TMPDIR": settings.temp_dir}
    saved = {name: os.environ.get(name) for name in variables}
    saved_tempdir = tempfile.tempdir
    os.environ.update(variables)
    # tempfile caches its folder: forked pool processes inherit the cached value, not TMPDIR.
    tempfile.tempdir = settings.temp_dir
    try:
        yield
    finally:
        tempfile.tempdir = saved_tempdir
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
