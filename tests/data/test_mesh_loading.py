"""Bad mesh input gets one line that names the file and the reason."""

from __future__ import annotations

import pytest

from sdfrender.data.mesh_loading import MeshError, load_mesh
from tests.bad_meshes import BAD_MESHES, write_bad_meshes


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
