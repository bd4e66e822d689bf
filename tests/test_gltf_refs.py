"""glTF URI checks (no Blender): only inline data and regular files inside the asset folder pass."""

from __future__ import annotations

import base64
import json
import os
import struct
from pathlib import Path

import pytest

from anymate_data.errors import AssetFailed
from anymate_data.gltf_refs import check_gltf_references, gltf_references, read_gltf_document

INLINE = "data:application/octet-stream;base64," + base64.b64encode(b"\x00" * 8).decode()


def write_gltf(folder: Path, buffer_uris=(), image_uris=(), name="asset.gltf", extra=None) -> Path:
    document = {
        "asset": {"version": "2.0"},
        "buffers": [{"uri": uri, "byteLength": 8} for uri in buffer_uris],
        "images": [{"uri": uri} for uri in image_uris],
        **(extra or {}),
    }
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document))
    return path


def glb_bytes(document: dict, json_length_delta: int = 0) -> bytes:
    payload = json.dumps(document).encode()
    payload += b" " * (-len(payload) % 4)
    total = 12 + 8 + len(payload)
    return (
        struct.pack("<4sII", b"glTF", 2, total)
        + struct.pack("<I4s", len(payload) + json_length_delta, b"JSON")
        + payload
    )


@pytest.fixture
def asset_dir(tmp_path: Path) -> Path:
    folder = tmp_path / "asset"
    folder.mkdir()
    (folder / "mesh.bin").write_bytes(b"\x00" * 8)
    (folder / "textures").mkdir()
    (folder / "textures" / "skin color.png").write_bytes(b"png")
    (tmp_path / "secret.txt").write_text("outside the asset folder")
    return folder


def rejected(path: Path, root: Path) -> str:
    with pytest.raises(AssetFailed) as caught:
        check_gltf_references(path, root)
    assert caught.value.reason == "external_uri_rejected"
    return caught.value.message


def test_sidecars_inside_the_folder_are_returned_relative_to_the_root(asset_dir: Path):
    path = write_gltf(asset_dir, ["mesh.bin", "./mesh.bin"], ["textures/skin%20color.png", INLINE])
    assert check_gltf_references(path, asset_dir) == ["mesh.bin", "textures/skin color.png"]


def test_inline_base64_data_is_accepted_and_names_no_sidecar(asset_dir: Path):
    path = write_gltf(asset_dir, [INLINE], ["data:image/png;base64,iVBORw0KGgo="])
    assert check_gltf_references(path, asset_dir) == []


@pytest.mark.parametrize(
    "uri",
    [
        "../secret.txt",  # plain traversal
        "..%2Fsecret.txt",  # percent-encoded slash
        "%2E%2E/secret.txt",  # percent-encoded dots
        "..\\secret.txt",  # the importer turns backslashes into slashes
        "textures/../../secret.txt",  # traversal after a real folder
        "data:,../../secret.txt",  # data: without ;base64, is opened as a path by the importer
        "file:///etc/passwd",  # a scheme
        "/etc/passwd",  # absolute
        "%2Fetc%2Fpasswd",  # absolute once decoded
        "missing.bin",  # names nothing
        "textures",  # a folder
        "mesh.bin%00.png",  # NUL
    ],
)
def test_buffer_uris_that_leave_the_folder_or_name_no_regular_file_are_rejected(asset_dir: Path, uri: str):
    rejected(write_gltf(asset_dir, [uri]), asset_dir)


def test_an_image_uri_is_checked_like_a_buffer_uri(asset_dir: Path):
    assert "outside" in rejected(write_gltf(asset_dir, ["mesh.bin"], ["../secret.txt"]), asset_dir)


def test_a_uri_in_an_extension_is_checked_too(asset_dir: Path):
    extra = {"extensions": {"KHR_audio": {"sources": [{"uri": "../secret.txt"}]}}}
    rejected(write_gltf(asset_dir, ["mesh.bin"], extra=extra), asset_dir)


def test_a_symlink_that_points_outside_is_rejected(asset_dir: Path):
    (asset_dir / "link.bin").symlink_to(asset_dir.parent / "secret.txt")
    assert "outside" in rejected(write_gltf(asset_dir, ["link.bin"]), asset_dir)


def test_a_symlinked_folder_that_points_outside_is_rejected(asset_dir: Path):
    (asset_dir / "linked").symlink_to(asset_dir.parent)
    rejected(write_gltf(asset_dir, ["linked/secret.txt"]), asset_dir)


def test_a_symlink_that_stays_inside_is_accepted(asset_dir: Path):
    (asset_dir / "alias.bin").symlink_to(asset_dir / "mesh.bin")
    assert check_gltf_references(write_gltf(asset_dir, ["alias.bin"]), asset_dir) == ["alias.bin"]


def test_a_fifo_is_rejected_without_being_opened(asset_dir: Path):
    os.mkfifo(asset_dir / "pipe.bin")  # opening it for reading would block: the check only stats it
    assert "regular file" in rejected(write_gltf(asset_dir, ["pipe.bin"]), asset_dir)


def test_a_device_is_rejected(asset_dir: Path):
    (asset_dir / "zero.bin").symlink_to("/dev/zero")
    rejected(write_gltf(asset_dir, ["zero.bin"]), asset_dir)


def test_a_gltf_in_a_subfolder_may_use_files_elsewhere_inside_the_root(asset_dir: Path):
    path = write_gltf(asset_dir, ["../mesh.bin"], name="scenes/asset.gltf")
    assert check_gltf_references(path, asset_dir) == ["mesh.bin"]


def test_glb_container_json_is_read_and_checked(asset_dir: Path):
    document = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": 8}],
        "images": [{"uri": "../secret.txt"}],
    }
    path = asset_dir / "model.glb"
    path.write_bytes(glb_bytes(document))
    assert gltf_references(path) == ["../secret.txt"]
    rejected(path, asset_dir)


def test_a_glb_named_gltf_is_still_read_as_glb(asset_dir: Path):
    # The importer looks at the magic bytes, not the extension; so does the check.
    path = asset_dir / "model.gltf"
    path.write_bytes(glb_bytes({"asset": {"version": "2.0"}, "buffers": [{"uri": "../secret.txt"}]}))
    rejected(path, asset_dir)


@pytest.mark.parametrize("delta", [10_000_000, 4])
def test_a_glb_whose_json_chunk_length_does_not_fit_is_an_import_error(asset_dir: Path, delta: int):
    path = asset_dir / "model.glb"
    path.write_bytes(glb_bytes({"asset": {"version": "2.0"}}, json_length_delta=delta))
    with pytest.raises(AssetFailed) as caught:
        read_gltf_document(path)
    assert caught.value.reason == "import_error"


@pytest.mark.parametrize("content", [b"", b"{not json", b"[1, 2]", b'{"a": NaN}', b"\xff\xfe{}"])
def test_malformed_json_is_an_import_error(asset_dir: Path, content: bytes):
    path = asset_dir / "bad.gltf"
    path.write_bytes(content)
    with pytest.raises(AssetFailed) as caught:
        check_gltf_references(path, asset_dir)
    assert caught.value.reason == "import_error"
