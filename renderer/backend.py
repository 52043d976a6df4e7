"""Off-screen OpenGL contexts behind one small interface: EGL (default) or OSMesa (fallback).

Why moderngl for both: measured on this kind of machine (docs/RENDERING.md), moderngl on EGL is ~8x
faster than pyrender and needs no patches. glcontext (moderngl's context library) has no OSMesa
backend, but moderngl accepts any object that can resolve GL function pointers, so the OSMesa path
is a ~40-line ctypes binding of libOSMesa (`OSMesaCreateContextAttribs`, `OSMesaGetProcAddress`)
instead of a second rendering engine: both platforms then run exactly the same drawing code.

One context per process and platform (`get_backend` caches it): creating a context costs tens of
milliseconds and Mesa leaks a little per context, so renders reuse it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
from dataclasses import dataclass, field
from typing import Any, Literal

from renderer.errors import GLUnavailableError

Platform = Literal["auto", "egl", "osmesa"]
PLATFORMS: tuple[str, ...] = ("auto", "egl", "osmesa")

# Debian packages that provide each platform (named in error messages).
EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"
OSMESA_PACKAGES = "libosmesa6"

_GL_VERSION = 330
_lock = threading.Lock()
_cache: dict[str, "GLBackend"] = {}
_current: "GLBackend | None" = None


@dataclass
class GLBackend:
    """A live moderngl context plus what it runs on.

    `platform` is "egl" or "osmesa"; `renderer` is GL_RENDERER (e.g. "llvmpipe ..." on CPU machines,
    the GPU's name where EGL finds one); `max_samples` bounds MSAA.
    """

    platform: str
    ctx: Any  # moderngl.Context
    renderer: str
    version: str
    max_samples: int
    max_size: int
    _keepalive: list[Any] = field(default_factory=list, repr=False)

    def make_current(self) -> None:
        """Make this context current on the calling thread.

        With both platforms alive in one process, switching must first unbind the other one: the
        EGL dispatcher (glvnd) skips eglMakeCurrent for a context it believes is still current, while
        OSMesa has meanwhile pointed Mesa's dispatch at its own context.
        """
        global _current
        if _current is not None and _current is not self and _current.platform != self.platform:
            _current._unbind()
        self.ctx.__enter__()
        _current = self

    def _unbind(self) -> None:
        if self.platform == "egl":
            egl = ctypes.CDLL(os.environ.get("FLOWREEL_EGL_LIBRARY") or ctypes.util.find_library("EGL") or "libEGL.so.1")
            egl.eglGetCurrentDisplay.restype = ctypes.c_void_p
            egl.eglMakeCurrent.argtypes = [ctypes.c_void_p] * 4
            dpy = egl.eglGetCurrentDisplay()
            if dpy:
                egl.eglMakeCurrent(dpy, None, None, None)
        else:
            for obj in self._keepalive:
                if isinstance(obj, _OSMesaLoader):
                    obj.unbind()

    def describe(self) -> dict[str, Any]:
        return {"platform": self.platform, "renderer": self.renderer, "version": self.version,
                "max_samples": self.max_samples, "max_size": self.max_size}


class _OSMesaLoader:
    """moderngl context loader over libOSMesa: resolves GL entry points with OSMesaGetProcAddress.

    moderngl calls `load_opengl_function(name)` for every entry point and `__enter__` to make the
    context current. We render into framebuffer objects only, so the OSMesa buffer is 1x1.
    """

    # Constants from GL/osmesa.h.
    _FORMAT, _RGBA, _DEPTH_BITS, _STENCIL_BITS = 0x22, 0x1908, 0x30, 0x31
    _PROFILE, _CORE_PROFILE, _MAJOR, _MINOR = 0x33, 0x34, 0x36, 0x37
    _UNSIGNED_BYTE = 0x1401

    def __init__(self, libname: str) -> None:
        lib = ctypes.CDLL(libname)
        lib.OSMesaCreateContextAttribs.restype = ctypes.c_void_p
        lib.OSMesaCreateContextAttribs.argtypes = [ctypes.POINTER(ctypes.c_int), ctypes.c_void_p]
        lib.OSMesaMakeCurrent.restype = ctypes.c_int
        lib.OSMesaMakeCurrent.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int,
                                          ctypes.c_int, ctypes.c_int]
        lib.OSMesaGetProcAddress.restype = ctypes.c_void_p
        lib.OSMesaGetProcAddress.argtypes = [ctypes.c_char_p]
        lib.OSMesaDestroyContext.argtypes = [ctypes.c_void_p]
        attrs = (ctypes.c_int * 13)(self._FORMAT, self._RGBA, self._DEPTH_BITS, 24,
                                    self._STENCIL_BITS, 8, self._PROFILE, self._CORE_PROFILE,
                                    self._MAJOR, 3, self._MINOR, 3, 0)
        handle = lib.OSMesaCreateContextAttribs(attrs, None)
        if not handle:
            raise GLUnavailableError("OSMesaCreateContextAttribs failed to create a GL 3.3 core context")
        self._lib, self._handle = lib, handle
        self._buf = (ctypes.c_ubyte * 4)()
        self.__enter__()

    def load_opengl_function(self, name: str) -> int:
        return self._lib.OSMesaGetProcAddress(name.encode("ascii")) or 0

    def __enter__(self) -> None:
        if not self._lib.OSMesaMakeCurrent(self._handle, self._buf, self._UNSIGNED_BYTE, 1, 1):
            raise GLUnavailableError("OSMesaMakeCurrent failed")

    def __exit__(self, *exc: object) -> None:
        pass

    def unbind(self) -> None:
        self._lib.OSMesaMakeCurrent(None, None, self._UNSIGNED_BYTE, 0, 0)

    def release(self) -> None:
        if self._handle:
            self._lib.OSMesaDestroyContext(self._handle)
            self._handle = None


def _wrap(platform: str, ctx: Any, keep: list[Any]) -> GLBackend:
    info = ctx.info
    size = min(int(info.get("GL_MAX_TEXTURE_SIZE", 4096)), int(info.get("GL_MAX_RENDERBUFFER_SIZE", 4096)))
    return GLBackend(platform=platform, ctx=ctx, renderer=str(info.get("GL_RENDERER", "?")),
                     version=str(info.get("GL_VERSION", "?")), max_samples=int(ctx.max_samples),
                     max_size=size, _keepalive=keep)


def _create_egl() -> GLBackend:
    import moderngl

    lib = os.environ.get("FLOWREEL_EGL_LIBRARY") or ctypes.util.find_library("EGL")
    if lib is None:
        raise GLUnavailableError(f"libEGL not found: install the Debian packages {EGL_PACKAGES}")
    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=_GL_VERSION, libegl=lib)
    except Exception as exc:  # glcontext raises plain Exception with EGL's message
        raise GLUnavailableError(f"EGL context creation failed ({exc}); on Debian install "
                                 f"{EGL_PACKAGES} (Mesa's EGL and llvmpipe driver)") from exc
    return _wrap("egl", ctx, [])


def _create_osmesa() -> GLBackend:
    import moderngl

    libname = os.environ.get("FLOWREEL_OSMESA_LIBRARY") or ctypes.util.find_library("OSMesa")
    if libname is None:
        for candidate in ("libOSMesa.so.8", "libOSMesa.so.6"):
            try:
                ctypes.CDLL(candidate)
                libname = candidate
                break
            except OSError:
                continue
    if libname is None:
        raise GLUnavailableError(f"libOSMesa not found: install the Debian package {OSMESA_PACKAGES}")
    try:
        ctypes.CDLL(libname)
    except OSError as exc:
        raise GLUnavailableError(f"cannot load {libname} ({exc}): install the Debian package {OSMESA_PACKAGES}") from exc
    try:
        loader = _OSMesaLoader(libname)
        ctx = moderngl.create_context(standalone=True, require=_GL_VERSION, context=loader)
    except GLUnavailableError:
        raise
    except Exception as exc:
        raise GLUnavailableError(f"OSMesa context creation failed ({exc}); on Debian install "
                                 f"{OSMESA_PACKAGES}") from exc
    return _wrap("osmesa", ctx, [loader])


#: Mesa llvmpipe rasterises in the calling thread (LP_NUM_THREADS=0) unless $LP_NUM_THREADS is set:
#: videos encode in ffmpeg on the other core meanwhile (pipelined writer); on the shared 2-core
#: machine this was faster than llvmpipe's own 2 rasteriser threads in an interleaved test and in
#: most benchmark runs, with ~0.6 ms less CPU per 512² frame (no thread hand-offs; docs/RENDERING.md,
#: Speed). Set only while a context is created (llvmpipe reads it then), so child processes do not
#: inherit it; GPU drivers ignore it.
LLVMPIPE_THREADS = "0"


def get_backend(platform: str = "auto") -> GLBackend:
    """Return the process-wide context for `platform` ("auto" = EGL, else OSMesa), creating it once.

    `$FLOWREEL_GL_PLATFORM` overrides "auto"; `$FLOWREEL_EGL_LIBRARY` / `$FLOWREEL_OSMESA_LIBRARY`
    name the libraries to load (default: the system's). Raises GLUnavailableError naming the Debian
    packages to install when no platform works.
    """
    if platform not in PLATFORMS:
        raise GLUnavailableError(f"unknown GL platform {platform!r}; expected one of {', '.join(PLATFORMS)}")
    if platform == "auto":
        platform = os.environ.get("FLOWREEL_GL_PLATFORM", "auto") or "auto"
    with _lock:
        wanted = ("egl", "osmesa") if platform == "auto" else (platform,)
        for name in wanted:
            if name in _cache:
                _cache[name].make_current()
                return _cache[name]
        errors: list[str] = []
        for name in wanted:
            # only while the context is created (llvmpipe reads it then); not passed on to children
            own = "LP_NUM_THREADS" not in os.environ
            if own:
                os.environ["LP_NUM_THREADS"] = LLVMPIPE_THREADS
            try:
                backend = _create_egl() if name == "egl" else _create_osmesa()
            except GLUnavailableError as exc:
                errors.append(f"{name}: {exc}")
                continue
            finally:
                if own:
                    os.environ.pop("LP_NUM_THREADS", None)
            _cache[name] = backend
            backend.make_current()
            return backend
    if platform == "auto":
        raise GLUnavailableError("no off-screen OpenGL available. " + " | ".join(errors)
                                 + f". Install EGL ({EGL_PACKAGES}) or OSMesa ({OSMESA_PACKAGES}).")
    raise GLUnavailableError(errors[0])


def available_platforms() -> list[str]:
    """Platforms that can create a context here (creates and caches them)."""
    found = []
    for name in ("egl", "osmesa"):
        try:
            get_backend(name)
            found.append(name)
        except GLUnavailableError:
            pass
    return found


# -- which backend draws: GL or the numpy/OpenCV rasteriser -------------------------------------------
#: GL_RENDERER substrings of software rasterisers: there `auto` draws with the raster backend.
SOFTWARE_GL = ("llvmpipe", "softpipe", "swrast", "osmesa", "swiftshader", "software")


@dataclass
class RasterBackend:
    """Stands in for a GLBackend when the raster backend draws (no GL context): the same
    `platform` / `renderer` / `describe()` fields that run records and reports read."""

    platform: str = "raster"
    renderer: str = "numpy + OpenCV"
    version: str = ""
    max_samples: int = 0
    max_size: int = 8192
    kind: str = "raster"

    def make_current(self) -> None:
        return None

    def describe(self) -> dict[str, Any]:
        import cv2
        import numpy

        return {"platform": "raster", "renderer": self.renderer, "version": f"opencv {cv2.__version__}, "
                f"numpy {numpy.__version__}", "max_samples": 0, "backend": "raster"}


def is_software_gl(renderer: str, platform: str) -> bool:
    """True where GL is a CPU rasteriser (Mesa llvmpipe/softpipe, OSMesa, SwiftShader)."""
    r = renderer.lower()
    return platform == "osmesa" or any(tag in r for tag in SOFTWARE_GL)


def choose_render_backend(requested: str, styles: list[str], platform: str = "auto") -> tuple[str, str | None]:
    """("gl" | "raster", note or None) for a render asking for `requested` (auto | gl | raster) with
    characters of `styles`. Meshes (skinned bodies) are drawn by GL only: `raster` with a mesh falls
    back to GL with a note. `auto`: GL when its renderer is a GPU, raster when it is a software
    rasteriser (llvmpipe, OSMesa) and every style is one the raster backend draws; a named GL
    `platform` (egl, osmesa) keeps `auto` on GL. `auto` without
    any working GL raises GLUnavailableError (as GL renders did), naming `backend: raster` as the way
    to render without GL. `$FLOWREEL_RENDER_BACKEND` (gl | raster) overrides `auto`."""
    from renderer.settings import RASTER_STYLES

    supported = all(s in RASTER_STYLES for s in styles)
    if requested == "auto":
        requested = os.environ.get("FLOWREEL_RENDER_BACKEND", "auto") or "auto"
    if requested == "gl":
        return "gl", None
    if requested == "raster":
        if supported:
            return "raster", None
        return "gl", "style mesh is drawn by GL (the raster backend draws stick and mannequin figures)"
    if not supported or platform != "auto":   # naming a GL platform (egl, osmesa) asks for GL
        return "gl", None
    try:
        gl = get_backend(platform)
    except GLUnavailableError as exc:
        raise GLUnavailableError(f"{exc} (backend: raster / --backend raster renders without OpenGL)") from exc
    return ("raster" if is_software_gl(gl.renderer, gl.platform) else "gl"), None
