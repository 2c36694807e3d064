"""Write the section of a deployment file that a calibration determines — as a diff, never silently.

The section's table (``[camera]``, ``[tool]``) is updated in place: each calibrated key's line is replaced
(or added at the end of the table), every other line, comments included, is left as it is; a table the
file does not have is appended. The new text must parse and validate as a deployment before anything is written. Without
``write`` or ``output`` the diff is only shown; ``write`` updates the file itself, ``output`` writes a new
file (refused if it exists).
"""

from __future__ import annotations

import difflib
import json
import math
import os
import re
import tomllib
from pathlib import Path

from . import CalibrationError

__all__ = ["toml_value", "section_text", "replace_section", "apply_section"]


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"toml_value: {v} has no TOML form here")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"toml_value: cannot write a {type(v).__name__}")


def section_text(name: str, values: dict, comment: str = "") -> str:
    lines = [f"# {c}" for c in comment.splitlines() if c] + [f"[{name}]"]
    lines += [f"{k} = {toml_value(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


_HEADER = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\-\"' ]+?)\s*\]\s*(#.*)?$")
#: a table or array-of-tables header (not a line of a multi-line array: those hold commas or numbers' signs)
_ANY_TABLE = re.compile(r"^\s*\[\[?\s*[A-Za-z0-9_.\-\"' ]+\s*\]\]?\s*(#.*)?$")


def replace_section(text: str, name: str, values: dict, comment: str = "") -> str:
    """``text`` with table ``[name]`` holding ``values`` merged over the keys it had (see the module docstring)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"the deployment file is not valid TOML ({exc})") from None
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if (m := _HEADER.match(ln)) and m.group(1) == name), None)
    if start is None:
        if name in data:
            raise CalibrationError(f"the deployment file sets {name} without a [{name}] table (dotted keys or an "
                                   f"inline table): put the section below in it by hand\n{section_text(name, values)}")
        sep = "" if not text or text.endswith("\n\n") else ("\n" if text.endswith("\n") else "\n\n")
        return _checked(text + sep + section_text(name, values, comment), name, values, values)
    end = next((i for i in range(start + 1, len(lines)) if _ANY_TABLE.match(lines[i])), len(lines))
    # drop an earlier calibration's stamp directly above the header
    first = start
    while first > 0 and lines[first - 1].startswith("# written by pbvic calibrate"):
        first -= 1
    merged = {**data.get(name, {}), **values}
    body = lines[start + 1:end]
    trailing = []  # the blank line(s) separating the block from the next table
    while body and not body[-1].strip():
        trailing.insert(0, body.pop())
    new_body = _merge_lines(body, values)
    if new_body is None:  # a key to update spans several lines: rewrite the block
        block = section_text(name, merged, comment)
    else:
        stamp = "".join(f"# {c}\n" for c in comment.splitlines() if c)
        block = stamp + lines[start] + "".join(new_body)
    return _checked("".join(lines[:first]) + block + "".join(trailing) + "".join(lines[end:]), name, values, merged)


_KEY_LINE = re.compile(r"^\s*([A-Za-z0-9_\-]+)\s*=")


def _merge_lines(body: list[str], values: dict) -> list[str] | None:
    """The block's lines with each key of ``values`` set on its own line (other lines, comments included,
    kept; new keys appended), or None if a key to update does not sit on one line."""
    out, done = [], set()
    for ln in body:
        m = _KEY_LINE.match(ln)
        if m and m.group(1) in values:
            key = m.group(1)
            try:
                if key not in tomllib.loads(ln):
                    return None
            except tomllib.TOMLDecodeError:
                return None
            out.append(f"{key} = {toml_value(values[key])}\n")
            done.add(key)
        else:
            out.append(ln if ln.endswith("\n") else ln + "\n")
    out += [f"{k} = {toml_value(v)}\n" for k, v in values.items() if k not in done]
    return out


def _checked(new: str, name: str, values: dict, merged: dict) -> str:
    """``new`` if it parses with ``[name]`` holding ``values``, else an error with the section to paste."""
    try:
        got = tomllib.loads(new).get(name, {})
    except tomllib.TOMLDecodeError:
        got = {}
    if any(got.get(k) != (list(v) if isinstance(v, tuple) else v) for k, v in values.items()):
        raise CalibrationError(f"could not rewrite [{name}] of the deployment file safely: put the section below in "
                               f"it by hand\n{section_text(name, merged)}")
    return new


def _validate(text: str, source: str, base_dir: Path):
    from pbvic.config import ConfigError
    from pbvic.config.deployment import parse_deployment

    try:
        return parse_deployment(tomllib.loads(text), source, base_dir)
    except ConfigError as exc:
        raise CalibrationError(f"the updated deployment would not be valid:\n{exc}") from None


def apply_section(config: Path, section: str, values: dict, *, write: bool = False, output: Path | None = None,
                  comment: str = "") -> tuple[str, Path | None]:
    """Merge ``values`` into ``[section]`` of ``config``. Returns ``(diff text, path written or None)``."""
    config = Path(config)
    if write and output is not None:
        raise CalibrationError("give --write (update the config) or --output PATH (a new file), not both")
    try:
        old = config.read_text()
    except OSError as exc:
        raise CalibrationError(f"{config}: cannot read ({exc})") from None
    new = replace_section(old, section, values, comment)
    target = output if output is not None else config
    _validate(new, str(target), Path(target).resolve().parent)
    diff = "".join(difflib.unified_diff(old.splitlines(keepends=True), new.splitlines(keepends=True),
                                        fromfile=str(config), tofile=str(target)))
    if not write and output is None:
        return diff, None
    if output is not None:
        output = Path(output)
        if output.exists():
            raise CalibrationError(f"--output {output}: exists; choose a new path, or --write to update {config}")
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(new)
        return diff, output
    if config.read_text() != old:
        raise CalibrationError(f"{config} changed while the calibration ran: run it again")
    tmp = config.with_name(config.name + ".calibrate.tmp")
    tmp.write_text(new)
    os.replace(tmp, config)
    return diff, config
