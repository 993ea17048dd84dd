"""Headless OpenGL backend selection and a renderer that fails with one clear error.

MuJoCo reads ``MUJOCO_GL`` when it is first imported, so :func:`choose_gl_backend`
runs on ``import dexsac`` before anything imports mujoco. The user's choice always
wins; otherwise EGL (which Mesa's llvmpipe serves with no GPU), then OSMesa.
"""

from __future__ import annotations

import ctypes.util
import os

INSTALL_HINT = (
    "install an OpenGL backend for headless rendering: EGL "
    "(Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri) or OSMesa "
    "(apt-get install libosmesa6), or set MUJOCO_GL to a backend that works here"
)


class RenderingUnavailableError(RuntimeError):
    """No OpenGL backend could render off-screen."""


def _has_library(name: str) -> bool:
    return ctypes.util.find_library(name) is not None


def choose_gl_backend() -> str | None:
    """Set MUJOCO_GL (and PYOPENGL_PLATFORM) unless the user already chose.

    Returns the backend in force, or None when no headless library was found
    (state-only use still works; rendering then raises a clear error).
    """
    user_choice = os.environ.get("MUJOCO_GL")
    if user_choice:
        return user_choice
    for backend, library in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if _has_library(library):
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
    # Without any headless library MuJoCo would default to GLFW and need a display;
    # disable GL so that `import mujoco` works and rendering fails with our message.
    os.environ["MUJOCO_GL"] = "disable"
    return None


def import_mujoco():
    """Import mujoco, turning a broken GL backend into one clear error."""
    try:
        import mujoco
    except (AttributeError, ImportError, OSError, RuntimeError) as exc:  # PyOpenGL: AttributeError
        backend = os.environ.get("MUJOCO_GL", "")
        if isinstance(exc, ModuleNotFoundError) and exc.name == "mujoco":
            raise
        raise RenderingUnavailableError(
            f"MuJoCo could not load the OpenGL backend MUJOCO_GL={backend!r} ({exc}); {INSTALL_HINT}"
        ) from None
    return mujoco


def load_torch_compiler_first() -> None:
    """Import torch's compiler stack before the first OpenGL context exists.

    torch builds its first optimiser by importing torch._dynamo, which loads triton and
    its LLVM. Loaded after Mesa's libLLVM (EGL/llvmpipe), it segfaults the process;
    loaded before, both work (FACTS.md: import order matters). Every renderer comes
    through here, so this is the one place that must get the order right.
    """
    try:
        import torch._dynamo  # noqa: F401
    except ImportError:  # no torch, or a build without the compiler: nothing to clash with
        pass


def make_renderer(model, height: int, width: int):
    """A mujoco.Renderer, or RenderingUnavailableError naming what to install."""
    load_torch_compiler_first()
    mujoco = import_mujoco()
    backend = os.environ.get("MUJOCO_GL", "")
    if backend.lower() in ("disable", "disabled", "off", "false", "0"):
        raise RenderingUnavailableError(f"no headless OpenGL library was found; {INSTALL_HINT}")
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except ValueError:
        raise  # image larger than the model's offscreen buffer: the message says so
    except Exception as exc:  # noqa: BLE001 - GL context failures come in many types
        raise RenderingUnavailableError(
            f"could not create an off-screen OpenGL context with MUJOCO_GL={backend!r} ({exc}); "
            f"{INSTALL_HINT}"
        ) from None
