"""Hyper-parameters declared once, by the part that reads them.

A part (a learner, the shields, the planner, the trainer's schedule) declares its
hyper-parameters as a frozen dataclass *section* whose fields are made with `param`: the name
and type (the annotation), the default (the ``quick`` profile's value), a help line, the valid
range or choices, the ``paper`` profile's value where it differs, and, for a field that
stands for a learner's own argument, that argument's name (``target``)::

    @dataclasses.dataclass(frozen=True)
    class TD3Params:
        TITLE: ClassVar[str] = "learner: td3"
        batch_size: int = param(256, "minibatch size per gradient step", ge=1)

`dmps_jax.train.config.TrainConfig` inherits every section, so the flat config, its CLI
options, help, coercion, range checks and profiles are all generated from these declarations
(`fields_of`, `check_ranges`, `paper_values`). This module imports nothing from the package.
"""
from __future__ import annotations

import dataclasses
import inspect
import math
from typing import Any

_UNSET = object()


def param(default: Any, help: str, *, ge=None, gt=None, le=None, lt=None,
          choices: tuple | None = None, paper: Any = _UNSET, target: str | None = None):
    """A section field (`dataclasses.field`) with its metadata: ``help`` (one line);
    ``ge`` / ``gt`` / ``le`` / ``lt``: bounds of a number (checked by `check_ranges`; a
    ``None`` value of an optional field is not checked); ``choices``: the valid strings;
    ``paper``: the ``paper`` profile's value (default: the same as ``quick``'s, ``default``);
    ``target``: the name of the learner's own argument this field sets."""
    meta = {"help": help, "ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices,
            "target": target}
    if paper is not _UNSET:
        meta["paper"] = paper
    if isinstance(default, (list, dict, set)):
        raise TypeError("param: use an immutable default (a tuple)")
    return dataclasses.field(default=default, metadata=meta)


def fields_of(section) -> tuple[dataclasses.Field, ...]:
    """The fields a section declares itself (not those of other sections it inherits)."""
    own = inspect.get_annotations(section)
    return tuple(f for f in dataclasses.fields(section) if f.name in own)


def help_of(cls) -> dict[str, str]:
    """``{field: help}`` of every field of ``cls`` (a section or a composition of them)."""
    return {f.name: f.metadata.get("help", "") for f in dataclasses.fields(cls)}


def paper_values(cls) -> dict[str, Any]:
    """``{field: value}``: the ``paper`` profile's values where they differ from the default."""
    return {f.name: f.metadata["paper"] for f in dataclasses.fields(cls)
            if "paper" in f.metadata}


def targets(cls) -> dict[str, str]:
    """``{field: learner argument}`` for the fields declared with ``target``."""
    return {f.name: f.metadata["target"] for f in dataclasses.fields(cls)
            if f.metadata.get("target")}


def _range_text(m) -> str:
    lo = (f"[{m['ge']:g}" if m["ge"] is not None else f"({m['gt']:g}"
          if m["gt"] is not None else None)
    hi = (f"{m['le']:g}]" if m["le"] is not None else f"{m['lt']:g})"
          if m["lt"] is not None else None)
    if lo and hi:
        return f"in {lo}, {hi}"
    if lo:
        return f">= {m['ge']:g}" if m["ge"] is not None else f"> {m['gt']:g}"
    return f"<= {m['le']:g}" if m["le"] is not None else f"< {m['lt']:g}"


def check_ranges(obj) -> None:
    """``ValueError`` ``"<field>: must be ..., got <value>"`` for the first field of ``obj``
    outside its declared bounds or choices (fields in declaration order)."""
    for f in dataclasses.fields(obj):
        m, value = f.metadata, getattr(obj, f.name)
        if not m or value is None:
            continue
        if m.get("choices") is not None and value not in m["choices"]:
            raise ValueError(f"{f.name}: must be one of {', '.join(m['choices'])}; got "
                             f"{value!r}")
        bounds = [m.get(k) for k in ("ge", "gt", "le", "lt")]
        if all(b is None for b in bounds):
            continue
        v = float(value)
        ok = (math.isfinite(v)
              and (m["ge"] is None or v >= m["ge"]) and (m["gt"] is None or v > m["gt"])
              and (m["le"] is None or v <= m["le"]) and (m["lt"] is None or v < m["lt"]))
        if not ok:
            raise ValueError(f"{f.name}: must be {_range_text(m)}, got {value}")
