"""Headless OpenGL for MuJoCo clips, chosen automatically.

MuJoCo's Python bindings pick their GL backend from ``MUJOCO_GL`` when ``mujoco`` is first
imported, and PyOpenGL fixes its platform (``PYOPENGL_PLATFORM``, which ``mujoco.egl`` and
``mujoco.osmesa`` set) when it is first imported, so the choice has to be made before either
is imported in the rendering process. It also cannot be tried in-process: a backend that
fails half-way (no EGL device, no libOSMesa) leaves PyOpenGL bound to it. So each candidate is
probed in a short subprocess that makes a context and a MuJoCo render context in it.

Order: a ``MUJOCO_GL`` the user set wins (it is probed only to turn a failure into a clear
error); otherwise EGL (GPU drivers, or Mesa's software EGL) and then OSMesa (pure software).
The result, success or failure, is cached for the process: probing costs about a second.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

# Tried in this order when the user did not set MUJOCO_GL.
AUTO_BACKENDS = ("egl", "osmesa")
# The Debian/Ubuntu packages that provide each backend, for the error message.
SYSTEM_PACKAGES = {
    "egl": "libegl1 with libegl-mesa0 or a GPU driver",
    "osmesa": "libosmesa6",
}
PROBE_TIMEOUT_S = 60.0

# Runs in the probe subprocess: the same steps a renderer takes (a GL context, made current,
# and a MuJoCo render context in it), then prints the GL renderer string on the last line.
_PROBE_SCRIPT = """
import ctypes.util, os, sys
# A missing library otherwise surfaces as an obscure PyOpenGL AttributeError.
lib = {"egl": "EGL", "osmesa": "OSMesa"}.get(os.environ["MUJOCO_GL"])
if lib and not ctypes.util.find_library(lib):
    sys.exit(f"lib{lib} is not installed (no shared library found for {lib})")
import mujoco
ctx = mujoco.GLContext(16, 16)
ctx.make_current()
model = mujoco.MjModel.from_xml_string("<mujoco/>")
con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
from OpenGL import GL
renderer = GL.glGetString(GL.GL_RENDERER)
con.free()
ctx.free()
print((renderer or b"?").decode(errors="replace"))
"""

ProbeFn = Callable[[str, Mapping[str, str]], "ProbeResult"]


class GLUnavailable(RuntimeError):
    """No headless GL backend works here; the message says what to install."""


@dataclass(frozen=True)
class ProbeResult:
    backend: str
    ok: bool
    detail: str  # the GL renderer string when ok, else the probe's error text


@dataclass(frozen=True)
class GLChoice:
    """The backend a process renders with, and how it was chosen."""

    backend: str  # the MUJOCO_GL value: "egl", "osmesa", ...
    source: str  # "MUJOCO_GL" (the user's setting) or "probe" (chosen here)
    renderer: str  # GL_RENDERER, e.g. "llvmpipe (LLVM 15.0.6, 256 bits)" for software
    failures: Mapping[str, str] = field(default_factory=dict)  # backends tried first, and why

    @property
    def software(self) -> bool:
        """Whether frames are drawn on the CPU (so rendering is the slow part of a clip)."""
        name = self.renderer.lower()
        return self.backend == "osmesa" or any(s in name for s in ("llvmpipe", "softpipe"))

    def describe(self) -> str:
        how = "set by MUJOCO_GL" if self.source == "MUJOCO_GL" else "chosen automatically"
        return f"{self.backend} ({how}; {self.renderer})"


def _error_text(stderr: str, stdout: str, returncode: int) -> str:
    """The gist of a failed probe: its exception line, not a whole traceback."""
    lines = [ln.strip() for ln in (stderr or stdout).splitlines() if ln.strip()]
    if not lines:
        return f"exit status {returncode}, no output"
    return lines[-1][:500]  # a traceback ends with its exception line


def probe(backend: str, environ: Mapping[str, str] | None = None,
          timeout: float = PROBE_TIMEOUT_S) -> ProbeResult:
    """Whether MuJoCo can render with ``backend``, tried in a subprocess with ``environ``
    (default: this process's environment) and ``MUJOCO_GL=backend``."""
    env = dict(os.environ if environ is None else environ)
    env["MUJOCO_GL"] = backend
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE_SCRIPT], env=env, timeout=timeout,
                              capture_output=True, text=True, check=False)
    except subprocess.TimeoutExpired:
        return ProbeResult(backend, False, f"the probe did not finish within {timeout:.0f} s")
    except OSError as e:
        return ProbeResult(backend, False, f"cannot start the probe: {e}")
    if done.returncode != 0:
        return ProbeResult(backend, False,
                           _error_text(done.stderr, done.stdout, done.returncode))
    lines = done.stdout.strip().splitlines()
    return ProbeResult(backend, True, lines[-1] if lines else "?")


_LABELS = {"egl": "EGL", "osmesa": "OSMesa"}


def _install_hint(backends: tuple[str, ...]) -> str:
    return ", or ".join(f"{SYSTEM_PACKAGES.get(b, b)} ({_LABELS.get(b, b)})" for b in backends)


def select_backend(environ: Mapping[str, str] | None = None,
                   probe_fn: ProbeFn | None = None) -> GLChoice:
    """The backend to render with under ``environ`` (default: ``os.environ``); changes
    nothing. Raises :class:`GLUnavailable` naming the system packages to install.

    ``probe_fn(backend, environ)`` replaces the subprocess probe (tests inject failures).
    """
    env = dict(os.environ if environ is None else environ)
    run_probe = probe_fn or (lambda b, e: probe(b, e))
    user = env.get("MUJOCO_GL", "").strip()
    if user:
        result = run_probe(user.lower(), env)
        if result.ok:
            return GLChoice(user.lower(), "MUJOCO_GL", result.detail)
        raise GLUnavailable(
            f"MUJOCO_GL={user} is set, but MuJoCo cannot render with it: {result.detail}. "
            "Unset MUJOCO_GL to let prefdist choose (EGL, then OSMesa), or install "
            f"{_install_hint(AUTO_BACKENDS)}")
    failures: dict[str, str] = {}
    for backend in AUTO_BACKENDS:
        result = run_probe(backend, env)
        if result.ok:
            if failures:
                log.info("headless GL: %s unavailable (%s); using %s", ", ".join(failures),
                         "; ".join(failures.values()), backend)
            return GLChoice(backend, "probe", result.detail, failures)
        failures[backend] = result.detail
    tried = "; ".join(f"{_LABELS.get(b, b)}: {why}" for b, why in failures.items())
    raise GLUnavailable(
        f"no headless OpenGL for MuJoCo clips ({tried}). Install {_install_hint(AUTO_BACKENDS)}"
        " (e.g. `apt-get install libegl1 libegl-mesa0` or `apt-get install libosmesa6`), or "
        "set MUJOCO_GL to a backend that works here")


_lock = threading.Lock()
_cached: GLChoice | GLUnavailable | None = None


def ensure_gl() -> GLChoice:
    """Choose the backend once per process and export it as ``MUJOCO_GL``.

    Call it before anything imports ``mujoco`` (or before the first MuJoCo env renders).
    Raises :class:`GLUnavailable` (the same error on every call, without probing again).
    """
    global _cached
    with _lock:
        if _cached is None:
            try:
                _cached = select_backend()
            except GLUnavailable as e:
                _cached = e
            else:
                os.environ["MUJOCO_GL"] = _cached.backend
                _warn_if_late(_cached)
        if isinstance(_cached, GLUnavailable):
            raise _cached
        return _cached


def _warn_if_late(choice: GLChoice) -> None:
    # Gymnasium's MuJoCo renderer (which prefdist.render uses) reads MUJOCO_GL when it makes
    # its context, so a late choice still works for it; mujoco.Renderer/mujoco.GLContext in
    # this process keep whatever mujoco picked at import, and a PyOpenGL already bound to
    # another platform cannot switch.
    platform = os.environ.get("PYOPENGL_PLATFORM", "").lower()
    if "OpenGL.platform" in sys.modules and platform and platform != choice.backend:
        log.warning("PyOpenGL was already loaded for %r before prefdist chose %r; MuJoCo "
                    "rendering in this process may fail. Call prefdist.render.gl.ensure_gl() "
                    "before importing mujoco.", platform, choice.backend)


def reset_cache() -> None:
    """Forget the cached choice (tests; a process whose system libraries changed)."""
    global _cached
    with _lock:
        _cached = None
