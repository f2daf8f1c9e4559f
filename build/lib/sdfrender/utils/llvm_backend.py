"""Whether Dr.Jit's LLVM backend is safe to use here, checked without launching a kernel.

Dr.Jit's LLVM backend is the part that fails in practice (DESIGN.md §5): with
libLLVM older than 17 its kernels abort the whole process
(``LLVM ERROR: Cannot select: fmaximum``), and a wrong ``DRJIT_LIBLLVM_PATH``
disables the backend silently. Commands that use Dr.Jit call
:func:`require_llvm_backend` first.
"""

from __future__ import annotations

import os

MIN_LLVM_MAJOR = 17
INSTALL_HINT = "install libLLVM 17 or newer (Debian/Ubuntu: 'apt-get install libllvm19')"


class EnvironmentProblem(RuntimeError):
    """The machine cannot run a part of sdfrender; the message says what to do."""


def llvm_backend_problem() -> str | None:
    """Why Dr.Jit's LLVM backend cannot be used here, or None when it can."""
    import drjit as dr

    custom_path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if not dr.has_backend(dr.JitBackend.LLVM):
        if custom_path:
            return f"Dr.Jit could not load LLVM from DRJIT_LIBLLVM_PATH={custom_path}; fix or unset it, or {INSTALL_HINT}"
        return f"Dr.Jit found no usable libLLVM; {INSTALL_HINT}"
    major = dr.detail.llvm_version()[0]
    if major < MIN_LLVM_MAJOR:
        where = f" (from DRJIT_LIBLLVM_PATH={custom_path})" if custom_path else ""
        return f"Dr.Jit loaded libLLVM {major}{where}, which aborts on fmaximum; {INSTALL_HINT}"
    return None


def require_llvm_backend() -> None:
    """Raise :class:`EnvironmentProblem` unless Dr.Jit's LLVM backend is safe to use."""
    problem = llvm_backend_problem()
    if problem:
        raise EnvironmentProblem(problem)
