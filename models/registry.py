"""A small model registry: ``@register_model(name)``, ``build_model(name, **kwargs)``, ``list_models()``."""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable

__all__ = ["register_model", "build_model", "list_models", "model_kind", "registered"]

_REGISTRY: dict[str, tuple[Callable, str]] = {}
# the modules whose classes register themselves, imported on the registry's first use (they import torch)
_MODULES = ("classifiers", "hybrid", "lsq", "pointnet2", "ransac", "soft_ransac")
_loaded = False


def _load() -> None:
    global _loaded
    if not _loaded:
        _loaded = True
        for module in _MODULES:
            importlib.import_module(f"greenhouse_vision.models.{module}")


def register_model(name: str, kind: str = "model") -> Callable:
    """Decorator registering a class or factory under ``name``; ``kind`` groups them (fitter, regressor, ...)."""

    def wrap(factory: Callable) -> Callable:
        if name in _REGISTRY and _REGISTRY[name][0] is not factory:
            raise ValueError(f"model {name!r} is already registered")
        _REGISTRY[name] = (factory, kind)
        return factory

    return wrap


def list_models(kind: str | None = None) -> list[str]:
    """Registered names, sorted, optionally only those of one ``kind``."""
    _load()
    return sorted(name for name, (_, k) in _REGISTRY.items() if kind is None or k == kind)


def model_kind(name: str) -> str:
    _check(name)
    return _REGISTRY[name][1]


def registered(name: str) -> Callable:
    """The class or factory registered as ``name`` (to read its signature); unknown names raise ValueError."""
    _check(name)
    return _REGISTRY[name][0]


def build_model(name: str, **kwargs):
    """Instantiate the model registered as ``name``; unknown names raise ValueError listing the choices."""
    _check(name)
    return _REGISTRY[name][0](**kwargs)


def _check(name: str) -> None:
    _load()
    if name not in _REGISTRY:
        close = difflib.get_close_matches(str(name), list_models(), n=3, cutoff=0.6)
        hint = f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""
        raise ValueError(f"unknown model {name!r}{hint}; valid models: {list_models()}")
