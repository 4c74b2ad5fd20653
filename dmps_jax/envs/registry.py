"""`make(name) -> (env, params)`: the 13 benchmarks by their paper names.

Canonical ids (the CLI, metrics and results files use these): ``obstacle``, ``obstacle2``,
``mount-car``, ``road``, ``road2d`` and ``<task>-point`` / ``<task>-car`` for the dynamic tasks
``dynamic-obstacles``, ``single-gate``, ``double-gates``, ``double-gates+``. Names match
case-insensitively; ``_`` and ``-`` are interchangeable, ``plus`` may stand for ``+``, and the
reference code's class names (``ThickDoubleGatePoint``, ``ObstaclesCar``, ...) are aliases.
"""
from __future__ import annotations

import importlib

from dmps_jax.envs.base import EnvParams, SafeEnv

#: the paper's order: static tasks, then the dynamic tasks with point and car dynamics
BENCHMARKS = (
    "obstacle", "obstacle2", "mount-car", "road", "road2d",
    "dynamic-obstacles-point", "dynamic-obstacles-car",
    "single-gate-point", "single-gate-car",
    "double-gates-point", "double-gates-car",
    "double-gates+-point", "double-gates+-car",
)
STATIC_BENCHMARKS = BENCHMARKS[:5]
DYNAMIC_BENCHMARKS = BENCHMARKS[5:]

_MODULES = ("dmps_jax.envs.static", "dmps_jax.envs.gates", "dmps_jax.envs.obstacles")
_CLASSES: dict[str, type[SafeEnv]] = {}
_ALIASES: dict[str, str] = {}


def _normalise(name: str) -> str:
    return name.strip().lower().replace("_", "-").replace("plus", "+")


def _load() -> None:
    if _CLASSES:
        return
    for module_name in _MODULES:
        module = importlib.import_module(module_name)
        for obj in vars(module).values():
            if (isinstance(obj, type) and issubclass(obj, SafeEnv)
                    and "name" in vars(obj) and "reference_class" in vars(obj)):
                _CLASSES[obj.name] = obj
    missing = set(BENCHMARKS) - set(_CLASSES)
    if missing:
        raise RuntimeError(f"benchmark classes missing from {_MODULES}: {sorted(missing)}")
    for canonical, cls in _CLASSES.items():
        _ALIASES[_normalise(canonical)] = canonical
        _ALIASES[_normalise(cls.reference_class)] = canonical


def canonical_name(name: str) -> str:
    """The canonical id of ``name`` (a canonical id or an alias); ``ValueError`` if unknown."""
    if not isinstance(name, str):
        raise TypeError(f"env name must be a str, got {type(name).__name__}")
    _load()
    key = _normalise(name)
    if key not in _ALIASES:
        aliases = ", ".join(sorted(cls.reference_class for cls in _CLASSES.values()))
        raise ValueError(
            f"unknown benchmark {name!r}. Valid names: {', '.join(BENCHMARKS)} "
            f"(aliases: {aliases})")
    return _ALIASES[key]


def env_class(name: str) -> type[SafeEnv]:
    """The env class registered under ``name`` (canonical id or alias)."""
    return _CLASSES[canonical_name(name)]


def make(name: str) -> tuple[SafeEnv, EnvParams]:
    """``(env, default_params)`` for a benchmark name or alias (see the module docstring)."""
    env = env_class(name)()
    return env, env.default_params()
