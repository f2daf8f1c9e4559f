"""Bad mesh input gets one line that names the file and the reason."""

from __future__ import annotations

import pytest

from sdfrender.data.mesh_loading import MeshError, load_mesh

BAD_MESHES = {
    "empty.obj": (b"", "empty file"),
    "garbage.obj": (b"this is not a mesh\nfoo bar\n", "no triangles"),
    "corrupt.ply": (b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n\x00\x01garbage", "cannot parse mesh"),
    "nan.obj": (b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN or infinite"),
    "inf.off": (b"OFF\n3 1 0\n0 0 0\n1 0 0\ninf 1 0\n3 0 1 2\n", "NaN or infinite"),
    "flat.obj": (b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "zero total area"),
    "cloud.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n", "no triangles"),
    "points.xyz": (b"0 0 0\n", "unsupported format"),
}


def write_bad_meshes(folder):
    folder.mkdir(parents=True, exist_ok=True)
    for name, (content, _) in BAD_MESHES.items():
        (folder / name).write_bytes(content)
    return folder


@pytest.mark.parametrize("name", sorted(BAD_MESHES))
def test_bad_mesh_gets_a_one_line_error_naming_file_and_reason(tmp_path, name):
    write_bad_meshes(tmp_path)
    with pytest.raises(MeshError) as caught:
        load_mesh(tmp_path / name)
    message = str(caught.value)
    assert message.startswith(str(tmp_path / name)) and BAD_MESHES[name][1] in message and "\n" not in message


def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        load_mesh(tmp_path / "absent.obj")


def test_uv_seams_are_merged_so_closed_meshes_stay_closed(shipped_meshes):
    import trimesh

    mesh = load_mesh(shipped_meshes / "cc0" / "spot.obj")
    assert trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).is_watertight
