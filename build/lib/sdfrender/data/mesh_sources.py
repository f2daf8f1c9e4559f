"""Find the meshes named on the command line and give each a shape id.

A shape id is ``<class>/<id>``. For a mesh file the class is its folder's
name and the id its file name without suffix; a folder contributes every mesh
below it the same way; a ShapeNetCore v2 tree
(``<synset>/<model_id>/models/model_normalized.obj``) maps synset ids to
class names and uses the model id.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sdfrender.data.mesh_loading import MESH_SUFFIXES, MeshError
from sdfrender.data.shape_ids import id_problem

SHAPENET_MODEL_FILE = "models/model_normalized.obj"

SHAPENET_SYNSETS = {
    "02691156": "airplane", "02747177": "trash_bin", "02773838": "bag", "02801938": "basket",
    "02808440": "bathtub", "02818832": "bed", "02828884": "bench", "02843684": "birdhouse",
    "02871439": "bookshelf", "02876657": "bottle", "02880940": "bowl", "02924116": "bus",
    "02933112": "cabinet", "02942699": "camera", "02946921": "can", "02954340": "cap",
    "02958343": "car", "02992529": "cellphone", "03001627": "chair", "03046257": "clock",
    "03085013": "keyboard", "03207941": "dishwasher", "03211117": "display", "03261776": "earphone",
    "03325088": "faucet", "03337140": "file_cabinet", "03467517": "guitar", "03513137": "helmet",
    "03593526": "jar", "03624134": "knife", "03636649": "lamp", "03642806": "laptop",
    "03691459": "loudspeaker", "03710193": "mailbox", "03759954": "microphone", "03761084": "microwave",
    "03790512": "motorbike", "03797390": "mug", "03928116": "piano", "03938244": "pillow",
    "03948459": "pistol", "03991062": "flowerpot", "04004475": "printer", "04074963": "remote",
    "04090263": "rifle", "04099429": "rocket", "04225987": "skateboard", "04256520": "sofa",
    "04330267": "stove", "04379243": "table", "04401088": "telephone", "04460130": "tower",
    "04468005": "train", "04530566": "watercraft", "04554684": "washer",
}


@dataclass(frozen=True)
class ShapeSource:
    """One input mesh and the shape id it will have in the dataset."""

    shape_class: str
    shape_name: str
    path: Path

    @property
    def shape_id(self) -> str:
        return f"{self.shape_class}/{self.shape_name}"


def find_shapes(sources: list[Path | str]) -> tuple[list[ShapeSource], list[MeshError]]:
    """All meshes below the given files and folders, and one error per unusable source."""
    shapes: dict[str, ShapeSource] = {}
    errors: list[MeshError] = []
    for source in map(Path, sources):
        try:
            found = _shapes_in(source)
        except MeshError as error:
            errors.append(error)
            continue
        for shape in found:
            problem = id_problem(shape.shape_id)
            if problem:
                errors.append(MeshError(shape.path, f"cannot be named as a shape: id {shape.shape_id!r} {problem}"))
            elif shape.shape_id in shapes:
                errors.append(MeshError(shape.path, f"duplicate shape id {shape.shape_id} (also {shapes[shape.shape_id].path})"))
            else:
                shapes[shape.shape_id] = shape
    return sorted(shapes.values(), key=lambda shape: shape.shape_id), errors


def _shapes_in(source: Path) -> list[ShapeSource]:
    if not source.exists():
        raise MeshError(source, "no such file or folder")
    if source.is_file():
        return [ShapeSource(source.resolve().parent.name, source.stem, source)]
    shapenet_models = sorted(source.glob(f"*/*/{SHAPENET_MODEL_FILE}"))
    if shapenet_models:
        return [_shapenet_shape(model, model.parents[2].name) for model in shapenet_models]
    synset_models = sorted(source.glob(f"*/{SHAPENET_MODEL_FILE}"))
    if synset_models:
        return [_shapenet_shape(model, source.resolve().name) for model in synset_models]
    meshes = sorted(path for path in source.rglob("*") if path.suffix.lower() in MESH_SUFFIXES and path.is_file())
    if not meshes:
        raise MeshError(source, f"no mesh files ({', '.join(MESH_SUFFIXES)}) in this folder")
    return [ShapeSource(path.resolve().parent.name, path.stem, path) for path in meshes]


def _shapenet_shape(model_file: Path, synset: str) -> ShapeSource:
    return ShapeSource(SHAPENET_SYNSETS.get(synset, synset), model_file.parents[1].name, model_file)
