"""The `[fetch]` section of a recipe: where candidates come from, where downloads go, and their limits.

Every option has a default that fetches from the real Objaverse-XL hosts. Three options point fetch at
a mirror instead (docs/FETCH.md): `github_url_base` (git's `url.<base>.insteadOf https://github.com/`),
`sketchfab_base_url` (where `glbs/...` and `object-paths.json.gz` live) and `url_rewrites` (URL
prefixes of URL-based sources such as the Smithsonian's, rewritten before the request).
"""

from __future__ import annotations

import dataclasses

SUPPORTED_SOURCES = ("github", "sketchfab", "smithsonian")
TARGET_FILE_TYPES = ("fbx", "dae", "gltf", "glb")
# Failure reasons that a rerun downloads again; every other outcome is final (docs/FETCH.md).
RETRYABLE_REASONS = ("timeout", "download_error", "lfs_failed")
#: The most an asset's main file and its sidecars may weigh together, fetched or ingested.
MAX_FILE_BYTES = 1 << 30


@dataclasses.dataclass(frozen=True)
class FetchSection:
    # Local annotation parquet files (objaverse format). Empty: the package's own per-source files,
    # downloaded once into `cache_dir`.
    annotations: tuple[str, ...] = ()
    sources: tuple[str, ...] = SUPPORTED_SOURCES
    file_types: tuple[str, ...] = TARGET_FILE_TYPES
    # A text file with one sha256 or fileIdentifier per line (e.g. a published list of rigged assets).
    id_list: str | None = None
    limit: int | None = None
    # Candidate order (and so what --limit keeps): "file_identifier" keeps a repo's objects together
    # (few clones); "sha256" spreads a limited selection over many repos.
    order: str = "file_identifier"
    annotations_base_url: str = "https://huggingface.co/datasets/allenai/objaverse-xl/resolve/main/"
    cache_dir: str = "~/.cache/anymate-data/objaverse"
    github_url_base: str | None = None
    sketchfab_base_url: str = "https://huggingface.co/datasets/allenai/objaverse/resolve/main/"
    url_rewrites: dict[str, str] = dataclasses.field(default_factory=dict)
    # Repositories / objects downloaded at the same time (processes of the package's pool).
    concurrency: int = 4
    git_timeout_s: float = 900.0
    http_connect_timeout_s: float = 15.0
    # A server that sends nothing for this long is given up on; a transfer longer than the total is too.
    http_read_timeout_s: float = 60.0
    http_total_timeout_s: float = 900.0
    max_file_bytes: int = MAX_FILE_BYTES
    max_repo_bytes: int = 8 << 30
    # Where clones and downloads are unpacked before their verified files are copied into the run.
    # None: RUN/stages/fetch/.tmp (same filesystem as the run's sources).
    temp_dir: str | None = None
    retry_reasons: tuple[str, ...] = RETRYABLE_REASONS
    # A folder of asset files to build a local mirror from and fetch through (the demo): the recipe
    # runner and the CLI build it (anymate_data/testing/mirror.py). None: the hosts named above.
    mirror: str | None = None
