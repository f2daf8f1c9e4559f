"""Mesh files that are broken in each way the loader must name."""

from __future__ import annotations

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
