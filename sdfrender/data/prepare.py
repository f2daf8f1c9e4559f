"""``sdfrender prepare``: turn meshes into a DeepSDF-compatible dataset.

Per shape: normalize to the unit sphere, orient the faces, sample signed
distances and surface points, write the normalized mesh. Shapes run in
parallel worker processes, which end with the main process however it ends;
every file is written atomically and the manifest ``prepare.json`` is
rewritten after each shape, so an interrupted run resumes where it stopped
and a failed mesh never leaves partial output. One process writes a dataset
at a time (:mod:`sdfrender.utils.folder_lock`); a run with nothing to do writes
nothing, so a finished dataset on read-only storage can be run again.
"""

from __future__ import annotations

import json
import os
import sys
import time
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from sdfrender.data.dataset_layout import DatasetLayout
from sdfrender.data.deepsdf_data import DeepSDFShape, dataset_keys
from sdfrender.data.mesh_loading import MeshError, TriangleMesh, load_mesh
from sdfrender.data.mesh_sources import ShapeSource, find_shapes
from sdfrender.data.normalization import Normalization
from sdfrender.data.sdf_samples import SamplingConfig, sample_sdf, sample_surface
from sdfrender.data.signed_distance import orient_faces
from sdfrender.data.splits import keep_shapes, random_split, read_split, split_document, split_shape_ids
from sdfrender.utils.atomic_io import stale_temporaries, write_json, write_npz, write_ply
from sdfrender.utils.config_cli import option
from sdfrender.utils.folder_lock import exclusive_folder
from sdfrender.utils.llvm_backend import require_llvm_backend
from sdfrender.utils.option_types import integer, number

MANIFEST_VERSION = 1


class PrepareError(RuntimeError):
    """A problem with the whole run (not one mesh), with a one-line message."""


@dataclass(frozen=True)
class PrepareConfig:
    sources: list[Path] = option(help="mesh files, folders of meshes (class = folder name) or a ShapeNetCore v2 tree", positional=True)
    out: Path = option(help="dataset folder to write (created; an existing one is resumed)")
    sampling: SamplingConfig = SamplingConfig()
    workers: int = option(os.cpu_count() or 1, "parallel worker processes", type=integer(minimum=1))
    test_fraction: float = option(0.2, "fraction of each class held out in splits/test.json, in [0, 1)",
                                  type=number(minimum=0, below=1))
    seed: int = option(0, "seed of the samples and of the train/test split", type=integer(minimum=0))
    split_file: list[Path] = option([], "DeepSDF split file(s) to use instead of a random split; only listed shapes are prepared")
    dataset_name: str = option("", "dataset key inside the split files (default: the --out folder's name)")
    deepsdf_data: Path | None = option(None, "a DeepSDF data folder (SdfSamples/, SurfaceSamples/, NormalizationParameters/) "
                                       "whose normalization, SDF samples and surface points each shape keeps instead of "
                                       "computing them; needs --split-file (docs/commands.md)", type=Path)
    overwrite: bool = option(False, "redo every shape, even finished ones, and accept changed sampling settings")


@dataclass
class PrepareSummary:
    prepared: int = 0
    skipped: int = 0
    failures: list[str] = field(default_factory=list)

    @property
    def failed(self) -> int:
        return len(self.failures)


def prepare_dataset(config: PrepareConfig, progress: bool = True) -> PrepareSummary:
    """Prepare every shape of ``config.sources`` into ``config.out``; return what happened."""
    require_llvm_backend()  # signs may need the exact winding number's Dr.Jit kernels
    layout = DatasetLayout(Path(config.out))
    if layout.root.exists() and not layout.root.is_dir():
        raise PrepareError(f"{layout.root}: --out must be a folder, and this is a file")
    shapes, source_errors = find_shapes(config.sources)
    split_documents = [read_split(path) for path in config.split_file]
    listed = [shape_id for document in split_documents for shape_id in split_shape_ids(document)] if split_documents else None
    if config.deepsdf_data is not None and (listed is None or not Path(config.deepsdf_data).is_dir()):
        raise PrepareError(f"--deepsdf-data {config.deepsdf_data}: " + ("needs --split-file (DeepSDF's folders are named by "
                           "the split files' dataset key)" if listed is None else "no such folder"))
    if listed is not None:
        missing = sorted(set(listed) - {shape.shape_id for shape in shapes})
        if missing:
            print(f"warning: {len(missing)} shapes in the split files were not found, e.g. {missing[0]}", file=sys.stderr)
        shapes = [shape for shape in shapes if shape.shape_id in set(listed)]
    summary = PrepareSummary(failures=[str(error) for error in source_errors])
    for error in source_errors:
        print(f"error: {error}", file=sys.stderr)
    if _nothing_to_do(layout, config, shapes, listed):  # writes nothing: read-only datasets re-run
        summary.skipped = len(shapes)
        print(f"{summary.skipped} shapes already prepared in {layout.root}, nothing to do")
        return summary

    with exclusive_folder(layout.root, "prepare"):
        made_by_prepare = layout.manifest.is_file()  # only a dataset's own temporaries are ever removed
        manifest = _open_manifest(layout, config)
        if made_by_prepare:
            for temporary in stale_temporaries(layout.root, DatasetLayout.SUBFOLDERS, (layout.manifest.name,)):
                temporary.unlink()
        todo = [shape for shape in shapes if config.overwrite or not _is_finished(layout, manifest, shape)]
        summary.skipped = len(shapes) - len(todo)
        if summary.skipped:
            print(f"{summary.skipped} shapes already prepared in {layout.root}, skipping them")
        keys = dataset_keys(split_documents) if config.deepsdf_data else {}  # DeepSDF's folders are named by them
        for record in _run_jobs(todo, layout, config, keys, progress):
            manifest["shapes"][record["shape_id"]] = record
            write_json(layout.manifest, manifest)
            if record["status"] == "ok":
                summary.prepared += 1
            else:
                summary.failures.append(record["error"])
        for path, document in _changed_splits(layout, manifest, config, listed).items():
            write_json(path, document)
    return summary


def load_normalized(path: Path | str) -> tuple[TriangleMesh, Normalization]:
    """A mesh file as ``prepare`` samples it: in the unit-sphere frame, faces oriented; and its normalization."""
    mesh = load_mesh(path)
    normalization = Normalization.fit(mesh.vertices)
    return orient_faces(TriangleMesh(normalization.apply(mesh.vertices), mesh.faces)), normalization


def prepare_shape(shape: ShapeSource, root: Path, sampling: SamplingConfig, seed: int, deepsdf: DeepSDFShape | None = None) -> dict:
    """Prepare one shape; return its manifest record (never raises for bad meshes). A shape that fails
    leaves none of its files. With ``deepsdf``, its normalization, SDF samples and surface points are
    the DeepSDF data folder's (:mod:`sdfrender.data.deepsdf_data`)."""
    layout = DatasetLayout(root)
    record = {"shape_id": shape.shape_id, "source": str(shape.path)}
    start = time.perf_counter()
    normalization_file, surface_file, mesh_file, samples_file = layout.shape_files(shape.shape_id)
    try:
        if deepsdf is None:
            mesh, normalization = load_normalized(shape.path)
        else:
            normalization = deepsdf.read_normalization()
            raw = load_mesh(shape.path)
            mesh = orient_faces(TriangleMesh(normalization.apply(raw.vertices), raw.faces))
            record["deepsdf_data"] = {"samples": str(deepsdf.samples), "surface": str(deepsdf.surface),
                                      "normalization": str(deepsdf.normalization)}
        loaded = time.perf_counter()
        rng = np.random.default_rng([seed, zlib.crc32(shape.shape_id.encode())])
        if deepsdf is None:
            surface_points, surface_normals = sample_surface(mesh, sampling.surface_samples, rng)
            pos, neg = sample_sdf(mesh, sampling, rng)
        else:
            surface_points, surface_normals = deepsdf.read_surface(normalization, mesh)
            pos, neg = deepsdf.read_samples()
        if len(pos) == 0 or len(neg) == 0:
            raise MeshError(shape.path, f"no {'outside' if len(pos) == 0 else 'inside'} samples among {sampling.samples}; "
                            "raise --samples")
        sampled = time.perf_counter()
        write_npz(normalization_file, **normalization.to_npz_dict())
        write_npz(surface_file, points=surface_points.astype(np.float32), normals=surface_normals.astype(np.float32))
        write_ply(mesh_file, mesh.vertices, mesh.faces)
        write_npz(samples_file, pos=pos, neg=neg)  # last: it marks the shape finished
    except Exception as error:  # an unexpected failure of one mesh must not stop the others
        for path in layout.shape_files(shape.shape_id):
            path.unlink(missing_ok=True)
        reason = str(error) if isinstance(error, MeshError) else f"{shape.path}: {type(error).__name__}: {error}"
        return {**record, "status": "failed", "error": reason.splitlines()[0]}
    import trimesh

    return {
        **record,
        "status": "ok",
        "vertices": int(len(mesh.vertices)),
        "faces": int(len(mesh.faces)),
        "watertight": bool(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).is_watertight),
        "pos": int(len(pos)),
        "neg": int(len(neg)),
        "surface_samples": int(len(surface_points)),
        "seconds": {
            "load": round(loaded - start, 3),
            "sample": round(sampled - loaded, 3),
            "total": round(time.perf_counter() - start, 3),
        },
    }


def _run_jobs(todo: list[ShapeSource], layout: DatasetLayout, config: PrepareConfig, keys: dict[str, str], progress: bool):
    """Prepare ``todo`` in worker processes, yielding each shape's record; with ``--deepsdf-data``, ``keys`` gives each
    shape's dataset key."""
    from tqdm import tqdm

    workers = max(1, min(config.workers, len(todo)))
    bar = tqdm(total=len(todo), desc="prepare", unit="shape", disable=not progress or not todo, file=sys.stderr)
    failed = 0
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=_init_worker,
        initargs=(os.getpid(), max(1, (os.cpu_count() or 1) // workers)),
    ) as pool:
        futures = {pool.submit(prepare_shape, shape, layout.root, config.sampling, config.seed,
                               DeepSDFShape.of(config.deepsdf_data, keys[shape.shape_id], shape.shape_id)
                               if config.deepsdf_data else None): shape
                   for shape in todo}
        try:
            for future in as_completed(futures):
                record = future.result()
                if record["status"] != "ok":
                    failed += 1
                    bar.write(f"error: {record['error']}", file=sys.stderr)
                bar.update()
                bar.set_postfix(failed=failed)
                yield record
        except KeyboardInterrupt:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    bar.close()


def _init_worker(parent: int, threads: int) -> None:
    _die_with(parent)
    import drjit as dr

    os.environ["IGL_NUM_THREADS"] = str(threads)  # read by libigl on first use
    dr.set_thread_count(threads)  # the distance search's and the exact winding number's kernels


def _die_with(parent: int) -> None:
    """Have the kernel kill this worker when ``parent``, the process that started it, ends (Linux), so a
    killed ``prepare`` leaves no worker behind; elsewhere a thread watches for the parent to go."""
    import ctypes
    import signal
    import threading

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        set_death_signal = 1  # PR_SET_PDEATHSIG
        if libc.prctl(set_death_signal, signal.SIGKILL, 0, 0, 0) == 0:
            if os.getppid() != parent:  # it ended while this worker was starting
                os._exit(1)
            return
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _is_finished(layout: DatasetLayout, manifest: dict, shape: ShapeSource) -> bool:
    record = manifest["shapes"].get(shape.shape_id, {})
    return record.get("status") == "ok" and all(path.is_file() for path in layout.shape_files(shape.shape_id))


def _settings(config: PrepareConfig) -> dict:
    deepsdf = {"deepsdf_data": str(Path(config.deepsdf_data).resolve())} if config.deepsdf_data else {}
    return {"sampling": config.sampling.to_dict(), "seed": config.seed, **deepsdf}


def _open_manifest(layout: DatasetLayout, config: PrepareConfig) -> dict:
    fresh = {"version": MANIFEST_VERSION, "settings": _settings(config), "shapes": {}}
    if not layout.manifest.exists():
        return fresh
    try:
        manifest = json.loads(layout.manifest.read_text())
        previous = manifest["settings"]
        manifest["shapes"]
    except (OSError, ValueError, KeyError, TypeError):
        raise PrepareError(f"{layout.manifest}: unreadable manifest; delete it or use another --out") from None
    if previous != _settings(config):
        if not config.overwrite:
            raise PrepareError(
                f"{layout.root} was prepared with other settings ({previous}); use another --out or pass --overwrite"
            )
        return fresh
    return manifest


def _nothing_to_do(layout: DatasetLayout, config: PrepareConfig, shapes: list[ShapeSource], listed) -> bool:
    """Whether the dataset already holds every shape, finished, with these settings, and its splits."""
    if config.overwrite or not layout.manifest.is_file():
        return False
    try:
        manifest = _open_manifest(layout, config)
    except PrepareError:
        return False  # said again, under the lock
    return all(_is_finished(layout, manifest, shape) for shape in shapes) and \
        not _changed_splits(layout, manifest, config, listed)


def _changed_splits(layout: DatasetLayout, manifest: dict, config: PrepareConfig, listed: list[str] | None) -> dict:
    """The split files to write, by path: those whose content would change."""
    ready = sorted(shape_id for shape_id, record in manifest["shapes"].items() if record["status"] == "ok")
    if listed is not None:
        documents = {layout.split(Path(path).stem): keep_shapes(read_split(path), set(ready)) for path in config.split_file}
    else:
        dataset = config.dataset_name or layout.root.resolve().name
        train, test = random_split(ready, config.test_fraction, config.seed)
        documents = {layout.split("train"): split_document(dataset, train), layout.split("test"): split_document(dataset, test)}
    return {path: document for path, document in documents.items() if _json_or_none(path) != document}


def _json_or_none(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
