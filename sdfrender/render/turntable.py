"""``sdfrender render``: turntables of a neural SDF beside Mitsuba renders of its ground-truth mesh.

For every frame of the rig, in ``OUT/frames/<frame>/``:
``neural_depth.exr``, ``neural_normal.exr``, ``gt_depth.exr``, ``gt_normal.exr``
(float32; :mod:`sdfrender.render.image_files`), PNG previews ``*_depth.png``,
``*_normal.png``, ``*_shaded.png``, and, when both exist, ``depth_error.png``
(|depth difference|, full scale 0.02) and ``normal_error.png`` (angle, full
scale 30 degrees; magenta: a hit in one image only). ``OUT/turntable.gif``
shows GT, neural and the normal error side by side (at most ``GIF_PANEL_SIZE``
pixels high; the frames' own images keep the rig's resolution); ``OUT/render.json``
records the rig, the evaluator, per-frame timings, SDF evaluations and image
metrics (:mod:`sdfrender.render.image_metrics`); frames are traced ``FRAMES_PER_TRACE``
at a time, a 24-frame turntable at 256^2 in one wavefront (fewer from 512^2, where a wavefront's rays
run out; one at a time from 2048^2, in tiles of rows beyond: :func:`frame_groups`), so a frame's neural
seconds and evaluations are its group's share.

A render resumes: ``render.json`` is rewritten after every frame,
with the fingerprint of what was rendered (:func:`render_fingerprint`: rig,
evaluator, label, network weights and shape code, GT mesh, and the source of
the code that renders: the ``sdfrender`` and ``model`` packages).
A later run with the same fingerprint keeps the frames it lists and renders
only the rest (and writes nothing where none is missing); with another
fingerprint it renders every frame again.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdfrender.render.depth_normals import DepthNormals
from sdfrender.render.image_metrics import shape_metrics, view_metrics
from sdfrender.render.rigs import Rig
from sdfrender.utils.atomic_io import write_json
from sdfrender.utils.shards import WHOLE, Shard, remove_shard_folders, shard_folders

GIF_PANEL_SIZE = 512  # turntable.gif is a preview: a 24-frame GIF of 2048^2 panels took 23 s and 3.7 GB to write
DEPTH_ERROR_SCALE = 0.02
NORMAL_ERROR_SCALE_DEG = 30.0


class RenderError(ValueError):
    """Nothing or something impossible to render, with a one-line message."""


DEFAULT_EVALUATOR = "auto"  # torch-bf16 where the CPU has AMX, else torch: the faster in bench/render.py
# frames traced in one wavefront (ShapeRenderer.views), fewer where they would be more than the tracer's
# wavefront_rays (TraceSettings): the last rays of every frame share the network's calls, and the more points a call
# holds, the more compact its runs and the fewer units each multiplies (sdfrender_model.grouped_inference).
# The images do not depend on it; bench/HISTORY.md has what tracing a turntable whole saves
FRAMES_PER_TRACE = 24


def frame_groups(frames: list[int], pixels: int, frames_per_trace: int = FRAMES_PER_TRACE,
                 wavefront_rays: int | None = None) -> list[list[int]]:
    """``frames`` of ``pixels`` rays each in the groups traced together: ``frames_per_trace`` at a time,
    fewer where they would be more than the tracer's ``wavefront_rays`` (default: the tracer's), and at
    least one. The tracer would tile a larger group anyway; but a group's frames are written only once all
    of it is traced, so large frames go one at a time and an interrupted render keeps more of them."""
    from sdfrender.render.sphere_tracer import TraceSettings

    wavefront_rays = wavefront_rays or TraceSettings().wavefront_rays
    size = max(1, min(frames_per_trace, wavefront_rays // pixels))
    return [frames[first:first + size] for first in range(0, len(frames), size)]


@dataclass
class ViewRender:
    neural: DepthNormals | None
    gt: DepthNormals | None
    directions: np.ndarray  # (H, W, 3) ray directions
    seconds_neural: float
    seconds_gt: float
    evaluations: int


class ShapeRenderer:
    """Renders one shape's neural field and/or GT mesh through the cameras of a rig."""

    def __init__(self, rig: Rig, field=None, gt_mesh: Path | None = None, evaluator="torch",
                 smooth_gt: bool = False, portable: bool = False, trace_settings=None):
        """``evaluator``: a name of :data:`~sdfrender.render.evaluators.EVALUATORS` for ``field``, or an
        evaluator object (e.g. :class:`~sdfrender.render.evaluators.AnalyticSphere`) in place of a field;
        ``portable``: the same images on every CPU (:func:`~sdfrender.render.evaluators.make_evaluator`);
        ``trace_settings``: the tracer's :class:`~sdfrender.render.sphere_tracer.TraceSettings` (default:
        its defaults), made finer where the rig's pixels need it."""
        import mitsuba as mi

        from sdfrender.render.evaluators import make_evaluator, prepare_for_tracing
        from sdfrender.render.mesh_render import mesh_scene
        from sdfrender.render.sphere_tracer import TraceSettings

        if field is None and gt_mesh is None and isinstance(evaluator, str):
            raise RenderError("nothing to render: give a field, a mesh or both")
        if mi.variant() is None:  # chosen by the command (sdfrender.render.backend.use_backend), never here
            raise RenderError("no Mitsuba variant is set: call sdfrender.render.backend.use_backend first")
        self.rig = rig
        self.trace_settings = (trace_settings or TraceSettings()).for_pixels(rig.pixel_footprint())
        if isinstance(evaluator, str):
            self.evaluator = make_evaluator(evaluator, field, portable) if field is not None else None
        else:  # an evaluator object, e.g. an analytic SDF
            self.evaluator = evaluator
        self.gt_shape = mesh_scene(gt_mesh, smooth_normals=smooth_gt) if gt_mesh is not None else None
        self.grid = None
        self.grid_seconds = 0.0
        if self.evaluator is not None:
            start = time.perf_counter()
            self.grid = prepare_for_tracing(self.evaluator)
            self.grid_seconds = time.perf_counter() - start
            if self.grid.occupied_fraction == 0:
                warnings.warn("the SDF has no surface inside the unit sphere: neural images will be empty", stacklevel=2)

    def view(self, frame: int) -> ViewRender:
        return self.views([frame])[0]

    def views(self, frames: list[int]) -> list[ViewRender]:
        """The given frames, their neural images traced together in one wavefront: the last few rays
        of every frame then share the network's calls (small calls run far below its large-batch
        speed). Each view's neural seconds and evaluations are the group's, shared equally."""
        from sdfrender.render.mesh_render import render_mesh
        from sdfrender.render.sphere_tracer import trace_views

        cameras = [self.rig.camera(frame) for frame in frames]
        size = self.rig.resolution
        neural, evaluations, start = [None] * len(frames), 0, time.perf_counter()
        if self.evaluator is not None:
            neural, evaluations = trace_views([camera.rays for camera in cameras], self.evaluator, (size, size),
                                              self.trace_settings, empty_space=self.grid)
        neural_seconds = time.perf_counter() - start
        views = []
        for camera, image in zip(cameras, neural):
            gt_start = time.perf_counter()
            gt = render_mesh(self.gt_shape, camera) if self.gt_shape is not None else None
            views.append(ViewRender(image, gt, camera.directions(), neural_seconds / len(frames),
                                    time.perf_counter() - gt_start, evaluations // len(frames)))
        return views


def write_view(folder: Path, view: ViewRender, rig: Rig) -> dict[str, float]:
    """Write one frame's EXRs and previews in place of any in ``folder``; return its image metrics
    (empty without both images)."""
    from sdfrender.render.image_files import depth_preview, error_maps, normal_preview, shaded_preview, write_exr, write_png

    _remove_images(folder)  # an earlier render's, e.g. of a GT left out now
    near, far = rig.depth_range()
    for name, image in (("neural", view.neural), ("gt", view.gt)):
        if image is None:
            continue
        write_exr(folder / f"{name}_depth.exr", {"Z": image.depth})
        write_exr(folder / f"{name}_normal.exr", {"RGB": image.normals})
        write_png(folder / f"{name}_depth.png", depth_preview(image.depth, near, far))
        write_png(folder / f"{name}_normal.png", normal_preview(image.normals, image.hit))
        write_png(folder / f"{name}_shaded.png", shaded_preview(image.normals, image.hit, view.directions))
    if view.neural is None or view.gt is None:
        return {}
    depth_error, normal_error = error_maps(view.gt, view.neural, DEPTH_ERROR_SCALE, NORMAL_ERROR_SCALE_DEG)
    write_png(folder / "depth_error.png", depth_error)
    write_png(folder / "normal_error.png", normal_error)
    return view_metrics(view.neural, view.gt)


def frame_folder(out: Path, frame: int) -> Path:
    """Where a render into ``out`` writes frame ``frame``'s images."""
    return out / "frames" / f"{frame:03d}"


def turntable_frame(folder: Path, panel_size: int = GIF_PANEL_SIZE) -> np.ndarray:
    """GT | neural | normal error, side by side, from a frame's PNGs, each averaged over blocks of the least
    whole number of pixels squared that makes it at most ``panel_size`` pixels high."""
    import imageio.v3 as iio

    names = [name for name in ("gt_shaded", "neural_shaded", "normal_error") if (folder / f"{name}.png").is_file()]
    panels = [iio.imread(folder / f"{name}.png")[..., :3] for name in names]
    factor = -(-panels[0].shape[0] // panel_size)
    if factor > 1:
        panels = [_block_mean(panel, factor) for panel in panels]
    return np.concatenate(panels, axis=1)


def _block_mean(image: np.ndarray, factor: int) -> np.ndarray:
    """(H, W, C) uint8 -> the means of its factor x factor blocks (a remainder of rows or columns dropped)."""
    height, width = image.shape[0] // factor, image.shape[1] // factor
    blocks = image[:height * factor, :width * factor].reshape(height, factor, width, factor, -1)
    return np.round(blocks.mean(axis=(1, 3))).astype(np.uint8)


def render_fingerprint(rig: Rig, field, gt_mesh, evaluator: str, label: str, smooth_gt: bool) -> str:
    """A digest of everything a render's images depend on: the rig, evaluator, label and GT shading, the
    field's tensors (network weights and the shape's code), the GT mesh (file bytes or arrays) and the
    rendering code (:func:`source_digest`). Frames of an earlier run with the same fingerprint are kept."""
    digest = hashlib.sha256(json.dumps([rig.to_dict(), evaluator if field is not None else None, label, smooth_gt,
                                        source_digest()]).encode())
    if field is not None:
        for name, tensor in sorted(field.export().items()):
            digest.update(name.encode())
            digest.update(np.ascontiguousarray(tensor).tobytes())
    if isinstance(gt_mesh, (str, Path)):
        digest.update(Path(gt_mesh).read_bytes())
    elif gt_mesh is not None:
        for array in gt_mesh:
            digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def source_digest(packages: tuple[Path, ...] | None = None) -> str:
    """A digest of the Python source in ``packages`` (folders; by default the ``sdfrender`` and ``sdfrender_model``
    packages, the code an image depends on): a change to the tracer or the network that leaves sdfrender's
    version as it was still renders every frame again."""
    import sdfrender_model

    digest = hashlib.sha256()
    for package in packages or (Path(__file__).parents[1], Path(sdfrender_model.__file__).parent):
        for path in sorted(package.rglob("*.py")):
            digest.update(path.relative_to(package.parent).as_posix().encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def earlier_render(out: Path, fingerprint: str, records: Path | None = None) -> tuple[dict | None, dict[int, dict]]:
    """The ``render.json`` of an earlier render into ``out`` (or the records of one of its shards, ``records``)
    with this fingerprint (None where there is none), and those of its frame records whose files are all on
    disk, by frame (a record that lists no files, as some an older sdfrender wrote, is rendered again)."""
    path = records or out / "render.json"
    try:
        earlier = json.loads(path.read_text()) if path.is_file() else None
    except ValueError:  # not JSON: rendered again
        earlier = None
    if not isinstance(earlier, dict) or earlier.get("fingerprint") != fingerprint:
        return None, {}
    kept = {record["frame"]: record for record in earlier.get("frames", [])
            if "files" in record and all((frame_folder(out, record["frame"]) / name).is_file() for name in record["files"])}
    return earlier, kept


def render_turntable(rig: Rig, out: Path, field=None, gt_mesh: Path | None = None, evaluator: str = "torch",
                     label: str = "", smooth_gt: bool = False, progress: bool = True, gt_source: str | None = None,
                     frames_per_trace: int = FRAMES_PER_TRACE, trace_settings=None,
                     gif_panel_size: int = GIF_PANEL_SIZE, shard: Shard = WHOLE) -> dict:
    """Render every frame of ``rig`` into ``out``, keeping the frames an interrupted run (or the shards of
    one) with the same :func:`render_fingerprint` finished; return (and write) ``render.json``. ``gt_mesh``:
    a mesh file, or (vertices, faces) arrays, whose source ``gt_source`` names (for ``render.json``); frames
    are traced ``frames_per_trace`` at a time (:func:`frame_groups`) with ``trace_settings``
    (:class:`ShapeRenderer`); the GIF's panels are at most ``gif_panel_size`` pixels high. A ``shard``
    (:mod:`sdfrender.utils.shards`) renders its frames alone and records them in its shard folder; the
    render of the whole rig after it renders only what the shards left, and removes their folders."""
    from tqdm import tqdm

    from sdfrender.render.image_files import write_gif

    fingerprint = render_fingerprint(rig, field, gt_mesh, evaluator, label, smooth_gt)
    earlier, records = earlier_render(out, fingerprint)
    for folder in shard_folders(out):
        records.update(earlier_render(out, fingerprint, folder / "render.json")[1])
    missing = [frame for frame in shard.take(list(range(rig.frames))) if frame not in records]
    if earlier and earlier["complete"] and not missing and (out / "turntable.gif").is_file():
        return earlier  # finished: nothing is written again
    report = {
        "shape": label, "rig": rig.to_dict(), "evaluator": evaluator if field is not None else None,
        "gt_mesh": gt_source or (str(gt_mesh) if isinstance(gt_mesh, (str, Path)) else None),
        "fingerprint": fingerprint, "empty_space_grid": earlier and earlier["empty_space_grid"], "complete": False,
    }
    bar = tqdm(total=rig.frames, initial=rig.frames - len(missing), desc=f"render {label}".strip(), unit="frame",
               disable=not progress, file=sys.stderr)
    if missing:
        renderer = ShapeRenderer(rig, field, gt_mesh, evaluator, smooth_gt, trace_settings=trace_settings)
        report["empty_space_grid"] = {
            "seconds": round(renderer.grid_seconds, 3), "sdf_evaluations": renderer.grid.evaluations,
            "occupied_fraction": renderer.grid.occupied_fraction, "value_error": renderer.grid.value_error,
        } if renderer.grid else None
    wavefront_rays = renderer.trace_settings.wavefront_rays if missing else None
    for group in frame_groups(missing, rig.resolution**2, frames_per_trace, wavefront_rays):
        together = f"frames {group[0]}-{group[-1]} together" if len(group) > 1 else f"frame {group[0]}"
        bar.set_postfix_str(f"rendering {together}")
        views = renderer.views(group)
        bar.set_postfix_str("")
        for frame, view in zip(group, views):
            folder = frame_folder(out, frame)
            records[frame] = _frame_record(rig, frame, view, folder, write_view(folder, view, rig))
            if shard.whole:
                _write_report(out, report, records)
            else:
                _write_report(shard.folder(out), report, _shard_records(records, shard, rig))
            bar.update()
    bar.close()
    if not shard.whole:
        return {**report, "frames": list(_shard_records(records, shard, rig).values())}
    _remove_frames_from(out, rig.frames)
    write_gif(out / "turntable.gif", [turntable_frame(frame_folder(out, frame), gif_panel_size) for frame in range(rig.frames)])
    if field is not None and not any(record["neural_pixels_hit"] for record in records.values()):
        warnings.warn(f"{label or 'the SDF'}: no frame hit the neural surface; its images are empty", stacklevel=2)
    report["complete"] = True
    report = _write_report(out, report, records)
    remove_shard_folders(out)
    return report


def _shard_records(records: dict[int, dict], shard: Shard, rig: Rig) -> dict[int, dict]:
    """The records of ``shard``'s frames of ``rig`` among ``records``."""
    return {frame: records[frame] for frame in shard.take(list(range(rig.frames))) if frame in records}


def _frame_record(rig: Rig, frame: int, view: ViewRender, folder: Path, metrics: dict[str, float]) -> dict:
    """A frame's entry in ``render.json``: camera, timings, evaluations, pixels hit, the files written
    in its ``folder``, image metrics."""
    return {"frame": frame, "camera_origin": list(rig.origin(frame)),
            "seconds_neural": round(view.seconds_neural, 4), "seconds_gt": round(view.seconds_gt, 4),
            "sdf_evaluations": view.evaluations,
            "neural_pixels_hit": int(view.neural.hit.sum()) if view.neural is not None else None,
            "gt_pixels_hit": int(view.gt.hit.sum()) if view.gt is not None else None,
            "files": sorted(path.name for path in folder.iterdir()), **metrics}


def _remove_frames_from(out: Path, count: int) -> None:
    """Remove the images of frames ``count`` and up, left by an earlier render of more frames into ``out``."""
    for folder in (out / "frames").iterdir():
        if folder.name.isdigit() and int(folder.name) >= count:
            _remove_images(folder)
            if not any(folder.iterdir()):
                folder.rmdir()


def _remove_images(folder: Path) -> None:
    """Remove the EXRs and PNGs a render wrote into a frame's ``folder``."""
    for image in [*folder.glob("*.exr"), *folder.glob("*.png")]:
        image.unlink()


def _write_report(out: Path, report: dict, records: dict[int, dict]) -> dict:
    """``report`` with the frames rendered so far, in order, and their image metrics, written to
    ``render.json``."""
    frames = [records[frame] for frame in sorted(records)]
    scored = [record for record in frames if "silhouette_iou" in record]
    report = {**report, "image_metrics": shape_metrics(scored) if scored else None, "frames": frames}
    write_json(out / "render.json", report)
    return report
