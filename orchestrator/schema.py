"""The project's pydantic conventions: one strict base model and one way to report its errors.

`Strict` lives in `models.config` (the lowest layer: models/ imports nothing from the
orchestrator) and is re-exported here for the orchestrator's schemas (RunConfig, study files).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, get_args, get_origin

from pydantic import BaseModel, Tag, ValidationError

from models.config import Strict
from orchestrator.util import suggest

__all__ = ["Strict", "format_validation_error", "model_at"]


def format_validation_error(err: ValidationError, *, source: str, root: type[BaseModel]) -> str:
    """`source: key.path: what was expected, got what`, one clause per problem joined by '; '.

    An unknown key gets the closest field name of its section as a hint (else the list of fields).
    """
    parts = []
    for e in err.errors():
        raw = [str(p) for p in e["loc"]]
        loc = _without_union_tags(root, raw)
        path = ".".join(loc) or root.__name__
        if e["type"] == "union_tag_invalid":  # a discriminated section (model.family): name the key
            ctx = e.get("ctx", {})
            parts.append(f"{source}: {path}.family: unknown value {ctx.get('tag')!r} "
                         f"(expected one of: {ctx.get('expected_tags', '')})".replace("'", ""))
        elif e["type"] == "extra_forbidden":
            parent = model_at(root, raw[:-1])
            hint = suggest(loc[-1], parent.model_fields) if parent else ""
            expected = f" (expected one of: {', '.join(parent.model_fields)})" if parent and not hint else ""
            tag = next((t for t in raw[:-1] if t not in loc), None)  # the family whose keys these are
            which = f" (model.family {tag} does not read it)" if tag else ""
            parts.append(f"{source}: unknown key {path!r}{which}{hint}{expected}")
        elif e["type"] == "missing":
            parts.append(f"{source}: {path}: required key missing")
        else:
            msg = e["msg"].removeprefix("Value error, ")
            # a whole section's check names its values itself: the section's dict would be noise
            got = "" if isinstance(e.get("input"), dict) else f", got {e.get('input')!r}"
            parts.append(f"{source}: {path}: {msg}{got}")
    return "; ".join(parts)


def _without_union_tags(root: type[BaseModel], loc: list[str]) -> list[str]:
    """The location without the tag pydantic inserts after a discriminated union's field
    (`model.vxp.vxp_range` -> `model.vxp_range`): the user wrote no such key."""
    out, model = [], root
    i = 0
    while i < len(loc):
        out.append(loc[i])
        field = model.model_fields.get(loc[i]) if model is not None else None
        tags = _tagged_models(field.annotation) if field is not None else {}
        if tags and i + 1 < len(loc) and loc[i + 1] in tags:
            model, i = tags[loc[i + 1]], i + 2
            continue
        model = _inner_model(field.annotation)[0] if field is not None else None
        i += 1
    return out


def _tagged_models(annotation: Any) -> dict[str, type[BaseModel]]:
    """{tag: model} of a union of `Annotated[Model, Tag(tag)]` members (empty for anything else)."""
    out = {}
    for arg in get_args(annotation):
        meta = getattr(arg, "__metadata__", ())
        tag = next((m.tag for m in meta if isinstance(m, Tag)), None)
        if tag is not None:
            out[tag] = get_args(arg)[0]
    return out


def model_at(root: type[BaseModel], loc: Sequence[str]) -> type[BaseModel] | None:
    """The model a validation-error location points into (through Optional[...] and dict[str, Model])."""
    model: type[BaseModel] = root
    i = 0
    while i < len(loc):
        field = model.model_fields.get(loc[i])
        if field is None:
            return None
        tags = _tagged_models(field.annotation)
        if tags and i + 1 < len(loc) and loc[i + 1] in tags:  # a discriminated union: its member
            model, i = tags[loc[i + 1]], i + 2
            continue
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
