"""What every configuration file shares: the error type, strict models, field types, TOML reading and the
error messages that name the key.

pydantic does the typing and validation (``extra="forbid"`` turns a misspelt key into an error instead of
a silently ignored setting). A wrong key or value raises :class:`ConfigError` whose message names the file,
the dotted key, what was expected and what was given; the CLI prints it and exits with status 2.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError

__all__ = ["ConfigError", "StrictModel", "format_validation_error", "read_toml", "library_default", "PositiveFloat",
           "NonNegFloat", "FiniteFloat", "Vec3", "Gain", "spd_matrix"]


class ConfigError(ValueError):
    """A configuration file is unreadable or invalid; the message is meant for the user as it is."""


PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


def _three(v):
    if isinstance(v, (list, tuple)) and len(v) != 3:
        raise ValueError(f"expected a list of 3 numbers, got {len(v)}")
    return v


Vec3 = Annotated[tuple[FiniteFloat, FiniteFloat, FiniteFloat], BeforeValidator(_three)]
#: a gain: a number (isotropic), 3 diagonal values or a 3×3 SPD matrix
Gain = float | list[float] | list[list[float]]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


#: the strict model for configuration files defined outside this package (the sweep file)
StrictModel = _Strict


def library_default(cls, name: str):
    """The default of field ``name`` of the library dataclass ``cls``: the one place a knob's default is
    defined (the control and estimation parameters); the configs take theirs from there."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            return f.default_factory()  # type: ignore[misc]
    raise KeyError(f"{cls.__name__} has no field {name!r}")


def spd_matrix(value, name: str) -> np.ndarray:
    a = np.atleast_2d(np.asarray(value, dtype=float))
    if a.shape == (1, 1):
        a = a[0, 0] * np.eye(3)
    elif a.shape == (1, 3):
        a = np.diag(a[0])
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a positive number, 3 diagonal values or a 3×3 matrix")
    if not np.allclose(a, a.T) or np.linalg.eigvalsh(a).min() <= 0.0:
        raise ValueError(f"{name}: must be symmetric positive definite")
    return a


def format_validation_error(exc: ValidationError, source: str, tagged: tuple[str, ...] = ()) -> str:
    """One line per error: ``source: dotted.key: what was expected (got …)``. ``tagged``: dotted keys of
    tagged unions (a device section chosen by its ``kind``), whose tag pydantic adds to the path."""
    lines = []
    for err in exc.errors():
        parts: list[str] = []
        skip = False
        for p in err["loc"]:
            if skip:  # the union's tag (the section's kind): not a key of the file
                skip = False
                continue
            if isinstance(p, str) and p.startswith("function-"):
                continue
            parts.append(str(p))
            skip = ".".join(parts) in tagged
        key = ".".join(parts)
        if err["type"] == "extra_forbidden":
            lines.append(f"{source}: {key}: unknown key")
            continue
        if err["type"] in ("union_tag_not_found", "union_tag_invalid"):
            tags = err.get("ctx", {}).get("expected_tags", "")
            got = err.get("ctx", {}).get("tag")
            lines.append(f"{source}: {key}.kind: " + (f"expected one of {tags} (got {got!r})" if got is not None
                                                       else "missing: say which kind of device this is"))
            continue
        msg = err["msg"].removeprefix("Value error, ")
        given = err.get("input")
        shown = "" if isinstance(given, dict) else f" (got {given!r})"
        lines.append(f"{source}: {key or '<top level>'}: {msg}{shown}")
    return "\n".join(lines)


def read_toml(path: str | Path, what: str = "configuration") -> dict:
    """The TOML document at ``path`` as a dict; every failure is a :class:`ConfigError` naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what} file: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file (TOML must be UTF-8; byte {exc.start} is not): "
                          f"give a {what} .toml file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
