"""Camera rigs as data (``scenes/rigs/*.json``), turned into Mitsuba sensors and pixel-centre rays.

A rig places ``frames`` pinhole cameras on a sphere of radius ``distance``
around the origin, looking at it with up axis +y: frame k sits at azimuth
``azimuth_start_deg + 360 k / frames`` (about +y, 0 = on +z) and elevation
``elevation_deg[k % len(elevation_deg)]``. Neural and ground-truth images use
the same Mitsuba sensor, so both see exactly the same rays: one ray through
each pixel centre (stratified sampler without jitter, box filter; DESIGN §5),
starting on the sensor's near plane.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from sdfrender.utils.resources import SCENES

RIGS = SCENES / "rigs"


MAX_DISTANCE = 1000.0  # the unit sphere is then a few pixels wide at any usable fov


class RigError(ValueError):
    """An invalid rig file or rig value, with a message that says which and why."""


@dataclass(frozen=True)
class Rig:
    frames: int
    elevation_deg: tuple[float, ...]
    distance: float
    fov_deg: float
    resolution: int
    azimuth_start_deg: float = 0.0
    near_clip: float = 0.01
    name: str = "custom"

    def validate(self) -> "Rig":
        """The rig itself when every value has its type and range; else a :class:`RigError` naming the key."""
        where = f"rig {self.name!r}"
        for key in ("frames", "resolution"):
            if not _is_integer(getattr(self, key)):
                raise RigError(f"{where}: {key} must be an integer, got {getattr(self, key)!r}")
        for key in ("distance", "fov_deg", "azimuth_start_deg", "near_clip"):
            if not _is_number(getattr(self, key)):
                raise RigError(f"{where}: {key} must be a finite number, got {getattr(self, key)!r}")
        if not self.frames >= 1:
            raise RigError(f"{where}: frames must be a positive integer, got {self.frames!r}")
        if not 8 <= self.resolution <= 4096:
            raise RigError(f"{where}: resolution must be an integer in [8, 4096], got {self.resolution!r}")
        if not 0 < self.fov_deg < 170:
            raise RigError(f"{where}: fov_deg must lie in (0, 170), got {self.fov_deg}")
        elevation = self.elevation_deg
        if not isinstance(elevation, tuple) or not elevation or not all(_is_number(e) and -89 <= e <= 89 for e in elevation):
            raise RigError(f"{where}: elevation_deg must be a non-empty list of angles in [-89, 89], got {list(elevation) if isinstance(elevation, tuple) else elevation!r}")
        if not 0 < self.near_clip < 1:
            raise RigError(f"{where}: near_clip must lie in (0, 1), got {self.near_clip}")
        if not 1.0 + self.near_clip < self.distance <= MAX_DISTANCE:
            raise RigError(f"{where}: distance must exceed 1 + near_clip (the shape fills the unit sphere) and be at most "
                           f"{MAX_DISTANCE:g}, got {self.distance}")
        return self

    def depth_range(self) -> tuple[float, float]:
        """Near and far ray distance of the unit sphere seen from this rig: the depth previews' range."""
        return self.distance - 1.0 - self.near_clip, self.distance + 1.0

    def pixel_footprint(self) -> float:
        """The width one pixel covers at the rig's distance (the centre of the unit sphere)."""
        return 2 * self.distance * math.tan(math.radians(self.fov_deg) / 2) / self.resolution

    def with_overrides(self, frames: int | None = None, resolution: int | None = None) -> "Rig":
        changes = {key: value for key, value in (("frames", frames), ("resolution", resolution)) if value is not None}
        return replace(self, **changes).validate()

    def origin(self, frame: int) -> tuple[float, float, float]:
        azimuth = math.radians(self.azimuth_start_deg + 360.0 * frame / self.frames)
        elevation = math.radians(self.elevation_deg[frame % len(self.elevation_deg)])
        return (self.distance * math.cos(elevation) * math.sin(azimuth),
                self.distance * math.sin(elevation),
                self.distance * math.cos(elevation) * math.cos(azimuth))

    def sensor_dict(self, frame: int) -> dict:
        """The Mitsuba perspective sensor of one frame, with exact pixel-centre sampling."""
        import mitsuba as mi

        return {
            "type": "perspective",
            "fov": self.fov_deg,
            "near_clip": self.near_clip,
            "far_clip": 2 * self.distance + 10,
            "to_world": mi.ScalarTransform4f().look_at(origin=self.origin(frame), target=[0, 0, 0], up=[0, 1, 0]),
            "sampler": {"type": "stratified", "sample_count": 1, "jitter": False},
            "film": {"type": "hdrfilm", "width": self.resolution, "height": self.resolution,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        }

    def camera(self, frame: int) -> "Camera":
        """Frame ``frame``'s view: its sensor and pixel-centre rays, each made once."""
        return Camera(self, frame)

    def to_dict(self) -> dict:
        record = asdict(self)
        record["elevation_deg"] = list(self.elevation_deg)
        return record


@dataclass(frozen=True, eq=False)
class Camera:
    """One frame of a rig: the Mitsuba sensor that neural and GT images share, and its pixel-centre rays,
    each made on first use and kept."""

    rig: Rig
    frame: int

    @property
    def sensor_dict(self) -> dict:
        return self.rig.sensor_dict(self.frame)

    @functools.cached_property
    def sensor(self):
        import mitsuba as mi

        return mi.load_dict(self.sensor_dict)

    @functools.cached_property
    def rays(self):
        """(origins, directions): Dr.Jit ``Vector3f`` of the rays through every pixel centre, row-major."""
        return pixel_centre_rays(self.sensor)

    def directions(self):
        """The rays' directions as an (H, W, 3) float32 array."""
        return directions_image(self.rays[1], self.rig.resolution, self.rig.resolution)


def shipped_rigs() -> list[str]:
    return sorted(path.stem for path in RIGS.glob("*.json"))


def load_rig(name_or_path: str) -> Rig:
    """A shipped rig by name (``turntable``, ``evaluation``) or a rig JSON file."""
    path = Path(name_or_path)
    if not path.is_file():
        path = RIGS / f"{name_or_path}.json"
        if not path.is_file():
            raise RigError(f"{name_or_path}: no such rig file or shipped rig (shipped: {', '.join(shipped_rigs())})")
    try:
        document = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise RigError(f"{path}: not valid JSON ({error})") from None
    except OSError as error:
        raise RigError(f"{path}: cannot read the rig ({error.strerror or error})") from None
    if not isinstance(document, dict):
        raise RigError(f"{path}: a rig is a JSON object of keys and values, got {type(document).__name__}")
    document.pop("description", None)
    fields = set(Rig.__dataclass_fields__) - {"name"}
    unknown = sorted(set(document) - fields)
    if unknown:
        raise RigError(f"{path}: unknown rig keys {unknown} (known: {sorted(fields)})")
    missing = sorted({"frames", "elevation_deg", "distance", "fov_deg", "resolution"} - set(document))
    if missing:
        raise RigError(f"{path}: missing rig keys {missing}")
    elevation = document["elevation_deg"]
    document["elevation_deg"] = tuple(elevation) if isinstance(elevation, list) else (elevation,)
    return Rig(**document, name=path.stem).validate()


def _is_integer(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def directions_image(directions, height: int, width: int) -> np.ndarray:
    """Ray directions (a Dr.Jit ``Vector3f`` of row-major pixels) as an (H, W, 3) float32 array."""
    return np.array(directions, dtype=np.float32).T.reshape(height, width, 3)


def pixel_centre_rays(sensor):
    """(origins, directions) of the rays through every pixel centre, row-major from the top left.

    They are the rays Mitsuba itself traces with the rig's sampler, so depth
    images (ray distance from the near plane) line up pixel for pixel."""
    import drjit as dr
    import mitsuba as mi

    width, height = sensor.film().crop_size()
    index = dr.arange(mi.UInt32, width * height)
    pixel = mi.Vector2f(mi.Float(index % width) + 0.5, mi.Float(index // width) + 0.5)
    ray, _ = sensor.sample_ray(time=0.0, sample1=0.0, sample2=pixel / mi.Vector2f(width, height), sample3=mi.Point2f(0.5))
    return mi.Vector3f(ray.o), mi.Vector3f(ray.d)
