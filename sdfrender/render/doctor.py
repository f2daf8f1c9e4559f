"""The checks of ``sdfrender doctor``: versions, threads, the CPU's bf16 units, Dr.Jit's LLVM backend
(:mod:`sdfrender.utils.llvm_backend`) and a smoke render, each with what to do when it fails."""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass

from sdfrender.utils.llvm_backend import llvm_backend_problem


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str


def smoke_render(resolution: int = 32) -> tuple[float, float]:
    """Render a unit sphere's depth at distance 3 on ``llvm_ad_rgb``; return (centre depth, seconds)."""
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    start = time.perf_counter()
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "aov", "aovs": "dd.y:depth"},
        "sensor": {
            "type": "perspective",
            "fov": 30,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]),
            "sampler": {"type": "stratified", "sample_count": 1, "jitter": False},
            "film": {"type": "hdrfilm", "width": resolution, "height": resolution, "rfilter": {"type": "box"}},
        },
        "sphere": {"type": "sphere", "radius": 1.0},
    })
    image = mi.render(scene, spp=1).numpy()
    centre = float(image[resolution // 2, resolution // 2, 0])
    return centre, time.perf_counter() - start


def bf16_check() -> Check:
    """The CPU's bf16 units as torch sees them, and the defaults they set (informational)."""
    from sdfrender.render.evaluators import resolve_evaluator
    from sdfrender_model.field import bf16_units, default_precision

    return Check("bf16", True, f"{' and '.join(bf16_units()) or 'none native'}; reconstruct --precision auto is "
                 f"{default_precision()}, render --evaluator auto is {resolve_evaluator('auto')}")


def run_checks() -> list[Check]:
    """Versions, threads and a smoke render; the render only when LLVM is safe."""
    import drjit as dr
    import mitsuba as mi
    import torch

    checks = [
        Check("python", True, f"{platform.python_version()} ({platform.machine()})"),
        Check("torch", True, f"{torch.__version__}, {torch.get_num_threads()} threads (OMP_WAIT_POLICY "
                             f"{os.environ.get('OMP_WAIT_POLICY', 'unset')}, GOMP_SPINCOUNT {os.environ.get('GOMP_SPINCOUNT', 'unset')}), "
                             f"cuda available: {torch.cuda.is_available()}"),
        Check("drjit", True, f"{dr.__version__}, {dr.thread_count()} threads"),
        Check("mitsuba", True, f"{mi.__version__}, variants: {', '.join(mi.variants())}"),
        Check("cpu cores", True, str(os.cpu_count())),
        bf16_check(),
    ]
    problem = llvm_backend_problem()
    if problem:
        return checks + [Check("llvm backend", False, problem), Check("smoke render", False, "skipped: no safe LLVM backend")]
    version = ".".join(map(str, dr.detail.llvm_version()))
    checks.append(Check("llvm backend", True, f"libLLVM {version}"))
    if "llvm_ad_rgb" not in mi.variants():
        return checks + [Check("smoke render", False, "mitsuba has no llvm_ad_rgb variant; reinstall mitsuba from PyPI")]
    try:
        depth, seconds = smoke_render()
    except Exception as error:
        return checks + [Check("smoke render", False, f"llvm_ad_rgb render failed: {error}")]
    expected = 2.0  # camera at distance 3 from the centre of a unit sphere
    ok = abs(depth - expected) < 0.02
    checks.append(Check("smoke render", ok, f"llvm_ad_rgb sphere depth {depth:.4f} (expected ~{expected}), {seconds:.2f} s"))
    return checks
