"""The project's pydantic conventions: one strict base model and one way to report its errors.

`Strict` lives in `models.config` (the lowest layer: models/ imports nothing from the
orchestrator) and is re-exported here for the orchestrator's schemas (RunConfig, study files).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, get_args, get_origin

from pydantic import BaseModel, ValidationError

from models.config import Strict
from orchestrator.util import suggest

__all__ = ["Strict", "format_validation_error", "model_at"]


def format_validation_error(err: ValidationError, *, source: str, root: type[BaseModel]) -> str:
    """`source: key.path: what was expected, got what`, one clause per problem joined by '; '.

    An unknown key gets the closest field name of its section as a hint (else the list of fields).
    """
    parts = []
    for e in err.errors():
        loc = [str(p) for p in e["loc"]]
        path = ".".join(loc) or root.__name__
        if e["type"] == "extra_forbidden":
            parent = model_at(root, loc[:-1])
            hint = suggest(loc[-1], parent.model_fields) if parent else ""
            expected = f" (expected one of: {', '.join(parent.model_fields)})" if parent and not hint else ""
            parts.append(f"{source}: unknown key {path!r}{hint}{expected}")
        elif e["type"] == "missing":
            parts.append(f"{source}: {path}: required key missing")
        else:
            msg = e["msg"].removeprefix("Value error, ")
            parts.append(f"{source}: {path}: {msg}, got {e.get('input')!r}")
    return "; ".join(parts)


def model_at(root: type[BaseModel], loc: Sequence[str]) -> type[BaseModel] | None:
    """The model a validation-error location points into (through Optional[...] and dict[str, Model])."""
    model: type[BaseModel] = root
    i = 0
    while i < len(loc):
        field = model.model_fields.get(loc[i])
        if field is None:
            return None
        inner, keyed = _inner_model(field.annotation)
        if inner is None:
            return None
        # a dict-valued field puts the user's key (e.g. a parameter name) in the path: skip it
        model, i = inner, i + (2 if keyed else 1)
    return model


def _inner_model(annotation: Any) -> tuple[type[BaseModel] | None, bool]:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation, False
    args = get_args(annotation)
    if get_origin(annotation) is dict and len(args) == 2:
        inner, _ = _inner_model(args[1])
        return (inner, True) if inner is not None else (None, False)
    for arg in args:  # Optional / Union
        inner, keyed = _inner_model(arg)
        if inner is not None:
            return inner, keyed
    return None, False
