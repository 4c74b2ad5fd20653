"""A dynamic benchmark's class composed from a row of its family's table.

A benchmark of the gate or obstacle family is its family class (the task: hazards, predicates,
backup), the agent's robust mixin (`dmps_jax.envs.robust.dynamic.AGENT_ROBUST`, chosen by the
row's `dmps_jax.envs.dynamics.Kinematics`) and the row's constants as class attributes; no
benchmark writes a class body of its own (`dmps_jax.envs.gates.GATE_BENCHMARKS`).
"""
from __future__ import annotations

import dataclasses

from dmps_jax.envs.robust.dynamic import AGENT_ROBUST


def benchmark_class(family: type, module: str, reference_class: str, doc: str, **constants):
    """The frozen dataclass ``reference_class`` (the reference code's class name, also its name
    here, in ``module``) of bases ``(AGENT_ROBUST[kinematics.name], family)`` with ``constants``
    (``name``, ``kinematics``, ``obs_dim``, ``backup_horizon`` and the family's own) as class
    attributes and ``doc`` as its docstring."""
    agent = AGENT_ROBUST[constants["kinematics"].name]
    namespace = dict(constants, reference_class=reference_class, __doc__=doc,
                     __module__=module, __qualname__=reference_class)
    return dataclasses.dataclass(frozen=True)(type(reference_class, (agent, family), namespace))
