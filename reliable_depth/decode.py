"""Strict decoding of YAML mappings into the settings dataclasses (sweep configs, recipes).

Every key is checked against the dataclass's fields and every value against the field's type (Literal choices,
numbers that are not booleans, lists, nested dataclasses, Optional), and a problem is reported with the key's full
path (`configs/study.yaml.train.iters: True is not an integer`) before anything runs.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from pathlib import Path
from typing import Any, Dict, Literal, Union, get_args, get_origin

from reliable_depth.io import DataError


def _hints(cls) -> Dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=False)


def _strip_annotated(tp):
    while get_origin(tp) is typing.Annotated:
        tp = get_args(tp)[0]
    return tp


def decode_value(tp, value: Any, where: str):
    """`value` checked (and converted where needed) against type `tp`."""
    tp = _strip_annotated(tp)
    origin = get_origin(tp)
    if tp is Any or tp is object:
        return value
    if dataclasses.is_dataclass(tp):
        return decode(tp, value, where)
    if origin is Union:
        options = get_args(tp)
        if value is None:
            if type(None) in options:
                return None
            raise DataError(f"{where}: a value is required (got null)")
        errors = []
        for opt in options:
            if opt is type(None):
                continue
            try:
                return decode_value(opt, value, where)
            except DataError as err:
                errors.append(str(err).split(": ", 1)[-1])
        raise DataError(f"{where}: {value!r} fits none of the allowed types ({'; '.join(errors)})")
    if origin is Literal:
        choices = get_args(tp)
        if isinstance(value, bool) or value not in choices:
            raise DataError(f"{where}: {value!r} is not one of {', '.join(map(str, choices))}")
        return value
    if origin in (list, tuple, typing.List, typing.Tuple):
        if not isinstance(value, (list, tuple)):
            raise DataError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        args = get_args(tp)
        item = args[0] if args else Any
        items = [decode_value(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin in (tuple, typing.Tuple) else items
    if origin in (dict, typing.Dict):
        if not isinstance(value, dict):
            raise DataError(f"{where}: expected a mapping, got {type(value).__name__} {value!r}")
        args = get_args(tp)
        vt = args[1] if len(args) == 2 else Any
        return {str(k): decode_value(vt, v, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise DataError(f"{where}: {value!r} is not true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise DataError(f"{where}: {value!r} is not an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise DataError(f"{where}: {value!r} is not a finite number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise DataError(f"{where}: {value!r} is not a string")
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise DataError(f"{where}: {value!r} is not a path")
        return Path(value)
    raise DataError(f"{where}: cannot decode a value of type {tp}")


def decode(cls, data: Any, where: str):
    """Instantiate dataclass `cls` from a mapping, rejecting unknown keys and wrong values with the key's path."""
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise DataError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and not f.name.startswith("_")}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise DataError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(fields)})")
    hints = _hints(cls)
    kwargs = {}
    for name, f in fields.items():
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:  # type: ignore[misc]
                raise DataError(f"{where}: missing key {name!r}")
            continue
        kwargs[name] = decode_value(hints[name], data[name], f"{where}.{name}")
    try:
        obj = cls(**kwargs)
    except DataError as err:  # a dataclass that checks itself (__post_init__) does not know the key's path
        raise DataError(f"{where}: {err}") from err
    check = getattr(obj, "check", None)
    if callable(check):
        check(where)
    return obj


def decode_partial(cls, data: Any, where: str) -> Dict[str, Any]:
    """Some fields of dataclass `cls`, checked as `decode` checks them (known keys, values of the fields' types), kept
    as a mapping: a partial config laid over another (a sweep variant's depth settings over the defaults)."""
    if not isinstance(data, dict):
        raise DataError(f"{where}: expected a mapping, got {type(data).__name__}")
    types = field_types(cls)
    unknown = sorted(set(data) - set(types))
    if unknown:
        raise DataError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(types)})")
    return {name: decode_value(types[name], value, f"{where}.{name}") for name, value in data.items()}


def field_types(cls) -> Dict[str, Any]:
    """Field name -> type of a dataclass (resolved annotations)."""
    hints = _hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if not f.name.startswith("_")}


def to_plain(obj) -> Any:
    """A dataclass tree as JSON-able plain data (Paths as strings), for keys and records."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj) if not f.name.startswith("_")}
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj
