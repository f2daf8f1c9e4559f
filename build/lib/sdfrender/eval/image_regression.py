"""Visual regression: compare depth and normal renders with stored references, and show what changed.

A *render set* is a list of views (:class:`DepthNormals`), stored as a
folder of float32 EXRs, a depth (``Z``) and a normal (``RGB``) image per
view, plus ``render_set.json`` (what made it, any derived metrics, and the
images' file names). A set is replaced without a moment in which the folder
holds no complete one: the new images are written under names of their own,
then ``render_set.json`` is renamed over the old one (the switch), then the
old images are removed. (A ``render_set.json`` without ``files`` names its
images ``<view>_depth.exr`` and ``<view>_normal.exr``.)
Renders here are deterministic up to float summation order (threads), so
the comparison is strict but not bitwise, per view:

- ``silhouette_xor``: fraction of all pixels hit in exactly one image;
- ``depth_p99`` / ``depth_max``: 99th percentile / maximum of |depth
  difference| over pixels hit in both (unit-sphere units);
- ``normal_p99_deg``: 99th percentile of the angle between normals over
  pixels hit in both (degrees);
- derived metrics (e.g. image metrics against GT): absolute difference.

Each is checked against a :class:`Tolerance`. On a change,
:func:`write_diff_page` writes the reference, the result and amplified
difference images (PNG) and an ``index.html`` that explains them.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, field
from html import escape
from pathlib import Path

import numpy as np

from sdfrender.render.depth_normals import DepthNormals
from sdfrender.render.image_files import depth_preview, error_maps, normal_preview, read_exr, write_exr, write_png
from sdfrender.render.image_metrics import normal_angles_deg
from sdfrender.utils.atomic_io import write_json

SET_FILE = "render_set.json"
AMPLIFY = 10.0  # difference images span 0 .. AMPLIFY x tolerance


class RenderSetError(ValueError):
    """A stored render set that cannot be read, with the folder and the reason."""


@dataclass(frozen=True)
class Tolerance:
    """The largest change per view that still counts as the same render."""

    silhouette_xor: float = 0.0005
    depth_p99: float = 2e-4
    depth_max: float = 5e-3
    normal_p99_deg: float = 0.5
    derived: float = 1e-3


@dataclass
class RenderSet:
    views: list[DepthNormals]
    about: dict = field(default_factory=dict)      # what rendered it (rig, evaluator, shape, ...)
    derived: list[dict[str, float]] = field(default_factory=list)  # per view, e.g. image metrics vs GT


@dataclass
class ViewChange:
    view: int
    measures: dict[str, float]
    exceeded: list[str]


@dataclass
class Comparison:
    name: str
    tolerance: Tolerance
    views: list[ViewChange]
    problems: list[str]  # set-level: a different view count or image size, a missing reference

    @property
    def passed(self) -> bool:
        return not self.problems and not any(view.exceeded for view in self.views)

    def summary(self) -> str:
        if self.passed:
            return f"{self.name}: same as the reference"
        lines = [f"{self.name}: CHANGED", *(f"  {problem}" for problem in self.problems)]
        for view in self.views:
            for measure in view.exceeded:
                limit = getattr(self.tolerance, measure if measure in asdict(self.tolerance) else "derived")
                lines.append(f"  view {view.view}: {measure} = {view.measures[measure]:.4g} > {limit:g}")
        return "\n".join(lines)


def save_render_set(folder: Path, render_set: RenderSet) -> None:
    """Store ``render_set`` in ``folder``, replacing the set there without a moment of none (module docstring)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tag = f"{os.getpid()}-{os.urandom(4).hex()}"
    files = []
    for index, view in enumerate(render_set.views):
        names = [f"{index:03d}_depth.{tag}.exr", f"{index:03d}_normal.{tag}.exr"]
        write_exr(folder / names[0], {"Z": view.depth})
        write_exr(folder / names[1], {"RGB": view.normals})
        files.append(names)
    write_json(folder / SET_FILE, {"views": len(render_set.views), "about": render_set.about,
                                   "derived": render_set.derived, "files": files})
    kept = {name for names in files for name in names}
    for stale in folder.glob("*.exr"):  # the previous set's images, and those of an interrupted save
        if stale.name not in kept:
            stale.unlink()


def load_render_set(folder: Path) -> RenderSet:
    """The render set stored in ``folder``; a :class:`RenderSetError` for a missing or unreadable one."""
    folder = Path(folder)
    try:
        record = json.loads((folder / SET_FILE).read_text())
        count = record["views"]
        files = record.get("files") or [[f"{index:03d}_depth.exr", f"{index:03d}_normal.exr"] for index in range(count)]
        if not isinstance(count, int) or len(files) != count or not all(
                isinstance(names, list) and len(names) == 2 and all(isinstance(n, str) and "/" not in n for n in names)
                for names in files):
            raise ValueError("its render_set.json lists no valid images")
        absent = [name for names in files for name in names if not (folder / name).is_file()]
        if absent:
            raise FileNotFoundError(2, "missing", str(folder / absent[0]))
        views = [DepthNormals(read_exr(folder / depth)["Z"], read_exr(folder / normal)["RGB"]) for depth, normal in files]
        return RenderSet(views, record["about"], record["derived"])
    except FileNotFoundError as error:
        raise RenderSetError(f"{folder}: incomplete render set ({Path(error.filename or SET_FILE).name} is missing)") from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RuntimeError) as error:  # RuntimeError: OpenEXR
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise RenderSetError(f"{folder}: unreadable render set ({reason})") from None


def view_measures(reference: DepthNormals, result: DepthNormals) -> dict[str, float]:
    both = reference.hit & result.hit
    depth = np.abs(reference.depth[both] - result.depth[both])
    angles = normal_angles_deg(reference.normals[both], result.normals[both])
    return {
        "silhouette_xor": float(np.mean(reference.hit ^ result.hit)),
        "depth_p99": float(np.percentile(depth, 99)) if depth.size else 0.0,
        "depth_max": float(depth.max()) if depth.size else 0.0,
        "normal_p99_deg": float(np.percentile(angles, 99)) if angles.size else 0.0,
    }


def compare_render_sets(name: str, reference: RenderSet, result: RenderSet, tolerance: Tolerance) -> Comparison:
    if len(reference.views) != len(result.views):
        return Comparison(name, tolerance, [], [f"{len(result.views)} views, the reference has {len(reference.views)}"])
    shapes = {view.depth.shape for view in (*reference.views, *result.views)}
    if len(shapes) != 1:
        return Comparison(name, tolerance, [], [f"image sizes differ: {sorted(shapes)}"])
    limits = asdict(tolerance)
    changes = []
    for index, (old, new) in enumerate(zip(reference.views, result.views)):
        measures = view_measures(old, new)
        exceeded = [measure for measure, value in measures.items() if value > limits[measure]]
        old_derived = reference.derived[index] if index < len(reference.derived) else {}
        new_derived = result.derived[index] if index < len(result.derived) else {}
        for metric in sorted(set(old_derived) & set(new_derived)):
            measures[metric] = abs(new_derived[metric] - old_derived[metric])
            if measures[metric] > tolerance.derived:
                exceeded.append(metric)
        changes.append(ViewChange(index, measures, exceeded))
    return Comparison(name, tolerance, changes, [])


def write_diff_page(folder: Path, reference: RenderSet, result: RenderSet, comparison: Comparison,
                    near: float, far: float) -> Path:
    """Reference, result and amplified differences per view as PNGs, and ``index.html``; return the page.

    Amplification: the Turbo colour map spans 0 to ``AMPLIFY`` times the tolerance (depth_p99,
    normal_p99_deg), so changes far below what a viewer could see are coloured; magenta marks pixels
    hit in only one image."""
    folder = Path(folder)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    rows = []
    changes = {change.view: change for change in comparison.views}
    for index, (old, new) in enumerate(zip(reference.views, result.views)):
        if old.depth.shape != new.depth.shape:
            break
        depth_difference, normal_difference = error_maps(old, new, AMPLIFY * comparison.tolerance.depth_p99,
                                                         AMPLIFY * comparison.tolerance.normal_p99_deg)
        images = {
            "reference_depth": depth_preview(old.depth, near, far), "result_depth": depth_preview(new.depth, near, far),
            "depth_difference": depth_difference,
            "reference_normal": normal_preview(old.normals, old.hit), "result_normal": normal_preview(new.normals, new.hit),
            "normal_difference": normal_difference,
        }
        for image_name, image in images.items():
            write_png(folder / f"{index:03d}_{image_name}.png", image)
        change = changes.get(index)
        measures = "".join(
            f"<li{' class=bad' if change and measure in change.exceeded else ''}>{escape(measure)}: {value:.4g}</li>"
            for measure, value in (change.measures.items() if change else []))
        figures = "".join(f"<figure><img src=\"{index:03d}_{image_name}.png\" alt=\"{image_name}\">"
                          f"<figcaption>{image_name.replace('_', ' ')}</figcaption></figure>" for image_name in images)
        rows.append(f"<h2>view {index}</h2><ul>{measures}</ul><div class=row>{figures}</div>")
    tolerance = ", ".join(f"{name} {value:g}" for name, value in asdict(comparison.tolerance).items())
    page = (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>regression: {escape(comparison.name)}</title><style>body{{font-family:system-ui,sans-serif;margin:24px}}"
        ".row{display:flex;gap:6px}figure{margin:0;font-size:11px;text-align:center}"
        "img{width:192px;image-rendering:pixelated}.bad{color:#c00;font-weight:bold}</style></head><body>"
        f"<h1>{escape(comparison.name)}: {'same' if comparison.passed else 'changed'}</h1>"
        f"<pre>{escape(comparison.summary())}</pre><p>Tolerance per view: {escape(tolerance)}. Difference images: the "
        f"Turbo colour map from 0 (blue) to {AMPLIFY:g}x the tolerance (red, clipped); magenta = hit in only one image. "
        "References: " + escape(json.dumps(reference.about)) + "</p>" + "".join(rows) + "</body></html>\n")
    (folder / "index.html").write_text(page)
    return folder / "index.html"
