"""Backend registry: a profile's ``backend.type`` picks the implementation by name.

Modules are imported lazily, so a hardware library (python-can, pymavlink) is imported only when a
profile selects the backend that needs it.
"""

from __future__ import annotations

import importlib

from .base import Backend, BackendError, Feature, JointCommand, RobotState

# name -> "module:Class", relative to this package
_REGISTRY: dict[str, str] = {
    "mujoco": ".mujoco_twin:MujocoTwin",
    "mirror_mock": ".mirror_mock:MirrorMock",
    "can": ".can_drives:CanDrives",  # python-can; imported only when a profile selects it
}


def register(name: str, target: str) -> None:
    """Register a backend as ``"package.module:Class"`` (or relative ``".module:Class"``)."""
    _REGISTRY[name] = target


def available() -> list[str]:
    return sorted(_REGISTRY)


def backend_class(name: str) -> type[Backend]:
    if name not in _REGISTRY:
        raise BackendError(f"unknown backend type '{name}' (registered: {', '.join(available())})")
    mod_name, cls_name = _REGISTRY[name].split(":")
    try:
        module = importlib.import_module(mod_name, package=__name__)
    except ImportError as e:  # a driver library this backend needs is not installed
        missing = e.name or str(e)
        raise BackendError(f"backend '{name}' needs the Python module '{missing}', which is not installed "
                           f"(hardware drivers: pip install -e '.[hw]')") from None
    return getattr(module, cls_name)


def make_backend(profile) -> Backend:
    return backend_class(profile.backend.type)(profile)


__all__ = ["Backend", "BackendError", "Feature", "JointCommand", "RobotState", "make_backend", "register", "available"]
