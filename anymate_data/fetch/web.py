"""URL-based sources through the package's `SketchfabDownloader` and `SmithsonianDownloader`.

The package's `download_objects` of each is kept (its object lists, its pool, its found / modified /
missing calls); the one method that downloads an object is replaced, because the package's reads the
whole response with no timeout and no size limit (urllib / requests without `timeout=`), names its
temporary file after a path taken from the server, lets a 404 raise out of the pool (Sketchfab), and
has its hosts written into the code. Here the download streams with connect / read / total timeouts and
a size cap, from a base URL (Sketchfab) or through prefix rewrites (Smithsonian URLs), both options.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import tempfile

from objaverse.utils import get_file_hash, get_uid_from_str
from objaverse.xl.sketchfab import SketchfabDownloader
from objaverse.xl.smithsonian import SmithsonianDownloader

from anymate_data.fetch.limits import MISSING, DownloadFailed, die_with_parent, download_to_file
from anymate_data.fetch.outcomes import report_failure
from anymate_data.fetch.settings import WorkerSettings, rewrite_url, worker_settings
from anymate_data.run.atomic import atomic_path

OBJECT_PATHS_FILE = "object-paths.json.gz"


def download(url: str, destination: str, settings: WorkerSettings) -> None:
    download_to_file(url, destination, settings.http_connect_timeout_s, settings.http_read_timeout_s,
                     settings.http_total_timeout_s, settings.max_file_bytes)


def hand_over(temp_path: str, file_identifier: str, expected_sha256: str, handle_found_object,
              handle_modified_object) -> None:
    """The package's own verification step: found when the sha256 matches, modified otherwise."""
    sha256 = get_file_hash(temp_path)
    if sha256 == expected_sha256:
        if handle_found_object is not None:
            handle_found_object(local_path=temp_path, file_identifier=file_identifier, sha256=sha256, metadata={})
    elif handle_modified_object is not None:
        handle_modified_object(local_path=temp_path, file_identifier=file_identifier, new_sha256=sha256,
                               old_sha256=expected_sha256, metadata={})


class SafeSketchfabDownloader(SketchfabDownloader):
    @classmethod
    def _get_object_paths(cls, download_dir: str) -> dict[str, str]:
        """uid -> `glbs/<dir>/<uid>.glb`, from the configured base URL, cached per base URL."""
        settings = worker_settings()
        base = settings.sketchfab_base_url
        cache = os.path.join(os.path.expanduser(settings.cache_dir), "sketchfab",
                             hashlib.sha256(base.encode()).hexdigest()[:16], OBJECT_PATHS_FILE)
        if not os.path.isfile(cache):
            with atomic_path(cache) as tmp:
                download_to_file(base + OBJECT_PATHS_FILE, str(tmp), settings.http_connect_timeout_s,
                                 settings.http_read_timeout_s, None, None)
        with gzip.open(cache, "rb") as handle:
            return json.loads(handle.read())

    @classmethod
    def _download_object(cls, file_identifier, hf_object_path, download_dir, expected_sha256,
                         handle_found_object=None, handle_modified_object=None):
        die_with_parent()
        settings = worker_settings()
        try:
            with tempfile.TemporaryDirectory() as temp_dir:
                temp_path = os.path.join(temp_dir, f"{cls.file_identifier_to_uid(file_identifier)}.glb")
                download(settings.sketchfab_base_url + hf_object_path, temp_path, settings)
                hand_over(temp_path, file_identifier, expected_sha256, handle_found_object, handle_modified_object)
        except DownloadFailed as failure:
            report_failure(expected_sha256, file_identifier, failure.reason, failure.message)
        except Exception as error:  # one object never ends the others' downloads
            report_failure(expected_sha256, file_identifier, "download_error", f"{type(error).__name__}: {error}")
        return file_identifier, None


class SafeSmithsonianDownloader(SmithsonianDownloader):
    @classmethod
    def _download_smithsonian_object(cls, file_identifier, download_dir, expected_sha256, handle_found_object,
                                     handle_modified_object, handle_missing_object):
        die_with_parent()
        settings = worker_settings()
        try:
            with tempfile.TemporaryDirectory() as temp_dir:
                temp_path = os.path.join(temp_dir, f"{get_uid_from_str(file_identifier)}.glb")
                download(rewrite_url(file_identifier, settings.url_rewrites), temp_path, settings)
                hand_over(temp_path, file_identifier, expected_sha256, handle_found_object, handle_modified_object)
        except DownloadFailed as failure:
            if failure.reason == MISSING and handle_missing_object is not None:
                handle_missing_object(file_identifier=file_identifier, sha256=expected_sha256, metadata={})
            else:
                report_failure(expected_sha256, file_identifier, failure.reason, failure.message)
        except Exception as error:
            report_failure(expected_sha256, file_identifier, "download_error", f"{type(error).__name__}: {error}")
        return file_identifier, None
