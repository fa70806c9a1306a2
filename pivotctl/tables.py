"""The one validator of pivotctl's TOML files (scene, robot, tune) and of the run files that hold their tables.

A file's shape is declared where the data lives, as frozen dataclasses whose fields carry their type and
range (``Annotated[float, Interval(gt=0, le=caps.GAIN_MAX)]``, from ``annotated_types``) and take
:data:`TABLE` as their ``__pydantic_config__``. :func:`validated` checks a file's tables against such a
declaration with pydantic and words the first value that does not fit in one line that names its key,
the file and the value.

Validation runs pydantic's strict JSON mode on the tables as JSON: a TOML file's numbers, strings, lists and
tables are JSON's, a whole number is taken for a float (``kp = 30``) but no string or boolean for a number,
a list for a tuple; a TOML date (which JSON has not) arrives as its text and is refused as one. Declaring a
shape needs no pydantic: a plain dict is a pydantic config, and the bounds are ``annotated_types``'s; this
module imports pydantic at the first validation (a declaration that uses one of pydantic's own validators
imports it itself).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import reprlib
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import annotated_types

from pivotctl import caps, files
from pivotctl.errors import InputError

T = TypeVar("T")

TABLE: dict[str, Any] = {"strict": True, "extra": "forbid", "allow_inf_nan": False}
"""The ``__pydantic_config__`` of every table (a pydantic ``ConfigDict``, which is a dict): values of the declared
type only, no key but the fields', and no infinity or NaN."""

_PHRASES = {
    "int_type": "must be a whole number", "float_type": "must be a finite number", "finite_number": "must be a finite number",
    "bool_type": "must be true or false", "string_type": "must be a string", "tuple_type": "must be a list",
    "list_type": "must be a list", "too_short": "must list at least {min_length}",
    "too_long": "must list at most {max_length}", "literal_error": "must be one of {expected}",
    "string_too_short": "must be {min_length} or more characters long",
}
"""How a refusal words each kind of pydantic error (its context filled in); any other keeps pydantic's words."""
_BOUNDS = ("greater_than_equal", "greater_than", "less_than_equal", "less_than")


def read_toml(path: Path, what: str, error: type[ValueError]) -> dict[str, Any]:
    """The tables of the TOML file at ``path``; ``error`` naming ``what`` the file is if it cannot be read.

    Only a regular file of at most :data:`pivotctl.caps.TOML_BYTES_MAX` is read (:mod:`pivotctl.files`). A
    leading byte-order mark (as some Windows editors save UTF-8) is dropped: TOML itself does not allow one.
    """
    text = files.read_text(path, caps.TOML_BYTES_MAX, what, error).removeprefix("\ufeff")
    try:
        return tomllib.loads(text)
    except (ValueError, RecursionError) as exc:  # TOMLDecodeError, and the parser's integer and nesting limits
        raise error(f"malformed TOML in {path}: {exc}") from None


def validated(kind: Any, tables: Any, source: str, error: type[InputError], where: str = "") -> Any:
    """``tables`` as ``kind`` (a dataclass declared as the module says, or a field's annotation), every value
    checked against its declared type and range; ``error`` names the first that does not fit, its key
    prefixed by ``where`` and followed by ``in {source}`` (where ``source`` is given), in one line."""
    from pydantic import ValidationError

    try:
        return _adapter(kind).validate_json(json.dumps(tables, default=str))
    except ValidationError as exc:
        problem = exc.errors(include_url=False)[0]
    except (ValueError, RecursionError):  # an integer beyond JSON's reach, or nesting beyond the parser's
        raise error(f"{where or 'a value'}{f' in {source}' if source else ''} is too large or too deep to read") from None
    loc = problem["loc"]
    key = where + "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in loc)
    key = key.lstrip(".")
    at = f" in {source}" if source else ""
    if problem["type"] in ("unexpected_keyword_argument", "extra_forbidden"):
        table = _annotation_at(kind, loc[:-1])
        known = f" (known: {', '.join(f.name for f in dataclasses.fields(table))})" if dataclasses.is_dataclass(table) else ""
        raise error(f"unknown key {key}{at}{known}")
    if problem["type"] in ("dataclass_type", "dataclass_args_type", "dict_type"):
        raise error(f"[{key}]{at} must be a table" if key else f"{source or 'the value'} must be a table of tables")
    if (size := _fixed_size(kind, loc, problem["type"])) is not None:
        parent = key.rsplit("[", 1)[0] if problem["type"] == "missing" else key
        raise error(f"{parent}{at} must be a list of {size} numbers, got {reprlib.repr(problem['input'])}")
    if problem["type"] == "missing":
        raise error(f"{key}{at} is missing: give it")
    if problem["type"] in _BOUNDS:
        words = range_words(_bounds(_annotation_at(kind, loc)) or problem.get("ctx", {}))
    elif phrase := _PHRASES.get(problem["type"]):
        words = phrase.format(**problem.get("ctx", {}))
    else:
        words = problem["msg"].removeprefix("Value error, ")
    raise error(f"{key or 'the value'}{at} {words}, got {reprlib.repr(problem['input'])}")


def _fixed_size(kind: Any, loc: tuple[Any, ...], problem: str) -> int | None:
    """The length of the fixed-length tuple that a list of the wrong length was given for (None if that is not the
    problem)."""
    if problem == "missing" and loc and isinstance(loc[-1], int):
        loc = loc[:-1]
    elif problem not in ("too_long", "too_short", "tuple_type"):
        return None
    args = typing.get_args(_annotation_at(kind, loc))
    return len(args) if typing.get_origin(_annotation_at(kind, loc)) is tuple and Ellipsis not in args else None


def range_words(bounds: dict[str, float]) -> str:
    """A range as a refusal states it: "must be between 1 and 10", "must be above 0 and at most 1e+07"..."""
    low = next(((name, bounds[name]) for name in ("ge", "gt") if name in bounds), None)
    high = next(((name, bounds[name]) for name in ("le", "lt") if name in bounds), None)
    if low and high and low[0] == "ge" and high[0] == "le":
        return f"must be between {_number(low[1])} and {_number(high[1])}"
    words = {"ge": "at least", "gt": "above", "le": "at most", "lt": "below"}
    return "must be " + " and ".join(f"{words[name]} {_number(value)}" for name, value in (low, high) if name)


def _number(bound: float) -> str:
    """A bound as a message writes it: a large count in full with its thousands marked, any other number in few
    digits."""
    return f"{bound:,}" if isinstance(bound, int) and abs(bound) >= 100_000 else f"{bound:g}"


def _annotation_at(kind: Any, loc: tuple[Any, ...]) -> Any:
    """The annotation of the value at ``loc`` (field names of nested dataclasses, keys of dicts, indices of
    tuples) under ``kind``, with ``| None`` taken off; None where ``loc`` leads where no annotation is."""
    kind = _unoptional(kind)
    for part in loc:
        if dataclasses.is_dataclass(kind):
            kind = typing.get_type_hints(kind, include_extras=True).get(part)
        else:
            args = typing.get_args(typing.get_args(kind)[0] if typing.get_origin(kind) is typing.Annotated else kind)
            origin = typing.get_origin(kind)
            if origin is dict and len(args) == 2:
                kind = args[1]
            elif args and isinstance(part, int):
                kind = args[0] if len(args) == 2 and args[1] is Ellipsis else (args[part] if part < len(args) else None)
            else:
                return None
        if kind is None:
            return None
        kind = _unoptional(kind)
    return kind


def _unoptional(kind: Any) -> Any:
    """``kind`` without ``| None``."""
    options = [arg for arg in typing.get_args(kind) if arg is not type(None)]
    if typing.get_origin(kind) in (typing.Union, types.UnionType) and len(options) == 1:
        return options[0]
    return kind


def _bounds(annotation: Any) -> dict[str, float]:
    """The bounds (``ge``, ``gt``, ``le``, ``lt``) an ``Annotated`` value declares, as annotated_types or
    pydantic's ``Field`` give them."""
    found: dict[str, float] = {}
    for meta in getattr(annotation, "__metadata__", ()):
        if isinstance(meta, annotated_types.GroupedMetadata):
            constraints = list(meta)
        else:
            constraints = getattr(meta, "metadata", [meta])
        for constraint in constraints:
            for name in ("ge", "gt", "le", "lt"):
                if getattr(constraint, name, None) is not None:
                    found[name] = getattr(constraint, name)
    return found


@functools.cache
def _adapter(kind: Any) -> Any:
    """pydantic's validator of ``kind`` (built once: building one takes milliseconds); a field's annotation
    takes :data:`TABLE` as a dataclass does (pydantic refuses a config for a type that has its own)."""
    from pydantic import TypeAdapter

    return TypeAdapter(kind) if dataclasses.is_dataclass(kind) else TypeAdapter(kind, config=TABLE)
