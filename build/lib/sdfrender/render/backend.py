"""Choose the Mitsuba / Dr.Jit variant that renders: ``llvm_ad_rgb`` on the CPU, ``cuda_ad_rgb`` on a GPU."""

from __future__ import annotations

from sdfrender.utils.llvm_backend import require_llvm_backend


def use_backend(device: str = "auto") -> str:
    """Set the Mitsuba variant for ``device`` (cpu | cuda | auto) and return its name.

    Raises :class:`~sdfrender.utils.llvm_backend.EnvironmentProblem` (the doctor's
    message) when the CPU backend is unsafe, before any kernel can abort."""
    import drjit as dr
    import mitsuba as mi

    if device not in ("cpu", "cuda", "auto"):
        raise ValueError(f"unknown device {device!r} (cpu | cuda | auto)")
    cuda = device == "cuda" or (device == "auto" and dr.has_backend(dr.JitBackend.CUDA) and "cuda_ad_rgb" in mi.variants())
    if cuda:
        mi.set_variant("cuda_ad_rgb")
        return "cuda_ad_rgb"
    require_llvm_backend()
    mi.set_variant("llvm_ad_rgb")
    return "llvm_ad_rgb"
