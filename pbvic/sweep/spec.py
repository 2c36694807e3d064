"""The sweep file: a base scenario, fixed overrides and distributions over scenario keys, and the draw of
one run from them.

A run's draw depends only on the sweep's seed and the run's index (a ``SeedSequence`` keyed by the index),
so any run can be drawn again alone — by ``--resume``, by ``--replay`` or on another machine — and adding runs
to a sweep leaves the earlier ones as they were.

Keys are the scenario's dotted keys (``camera.calibration_error.translation_mm``); a number after a dot picks a
list's element (``object.rpy_deg.2``, ``faults.0.start_s``). A distribution over a vector key draws every
component (``low``/``high``/``mean``/``sigma`` a number for all or a list per component), ``ball`` draws a
vector uniformly in a ball (a calibration error "up to 25 mm" in any direction).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
from pydantic import Field, ValidationError, model_validator

from pbvic.config import ConfigError, Scenario, load_scenario, parse_scenario, scenario_dir
from pbvic.config.base import FiniteFloat, PositiveFloat, StrictModel, format_validation_error, read_toml

__all__ = ["Draw", "Sweep", "SweepSpec", "draw_run", "load_sweep", "sweep_from_dict"]

NumberOrList = Union[FiniteFloat, list[FiniteFloat]]


class _Param(StrictModel):
    key: str


class Uniform(_Param):
    dist: Literal["uniform"]
    low: NumberOrList
    high: NumberOrList
    integer: bool = False  # draw integers in [low, high]

    @model_validator(mode="after")
    def _ordered(self):
        for lo, hi in _pairs(self.low, self.high, "low", "high"):
            if lo > hi:
                raise ValueError(f"low ({lo:g}) is above high ({hi:g})")
        return self


class Normal(_Param):
    dist: Literal["normal"]
    mean: NumberOrList
    sigma: NumberOrList

    @model_validator(mode="after")
    def _sigma(self):
        for _, s in _pairs(self.mean, self.sigma, "mean", "sigma"):
            if s < 0:
                raise ValueError(f"sigma must not be negative (got {s:g})")
        return self


class Ball(_Param):
    """A vector uniform in the ball of ``radius`` about ``center`` (default the origin)."""

    dist: Literal["ball"]
    radius: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    center: list[FiniteFloat] | None = None


class Choice(_Param):
    dist: Literal["choice"]
    values: Annotated[list[Any], Field(min_length=1)]
    weights: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]] | None = None

    @model_validator(mode="after")
    def _weights(self):
        if self.weights is not None:
            if len(self.weights) != len(self.values):
                raise ValueError(f"weights has {len(self.weights)} entries for {len(self.values)} values")
            if sum(self.weights) <= 0:
                raise ValueError("weights must not all be zero")
        return self


class Grid(_Param):
    """Every value in turn: the runs cycle through the product of all grid parameters."""

    dist: Literal["grid"]
    values: Annotated[list[Any], Field(min_length=1)]


DISTRIBUTIONS = ("uniform", "normal", "ball", "choice", "grid")
ParamSpec = Annotated[Uniform | Normal | Ball | Choice | Grid, Field(discriminator="dist")]


class SweepSpec(StrictModel):
    """A sweep file's keys (see the module docstring and the README's ``pbvic sweep``)."""

    name: str = "sweep"
    #: the base scenario: a path relative to the sweep file, or the name of a shipped scenario (``paper``)
    base: str
    #: the experiment of the base to run (default: its only run; a base with several experiments needs it)
    experiment: str | None = None
    seed: Annotated[int, Field(ge=0)] = 0
    runs: Annotated[int, Field(ge=1)] = 100
    #: rendered images (as ``pbvic sim`` renders by default) instead of the feature-level camera
    render: bool = False
    #: a run succeeds when it is stable and its steady force is within this of the expected one
    force_error_bound_N: PositiveFloat = 1.0
    #: scenario keys set the same in every run
    set: dict[str, Any] = {}
    param: list[ParamSpec] = []

    @model_validator(mode="after")
    def _unique_keys(self):
        seen = set(self.set)
        for p in self.param:
            if p.key in seen:
                raise ValueError(f"{p.key} is given twice (in [set] or another [[param]])")
            seen.add(p.key)
        return self


def _pairs(a, b, na: str, nb: str):
    la, lb = isinstance(a, list), isinstance(b, list)
    if la and lb and len(a) != len(b):
        raise ValueError(f"{na} has {len(a)} components, {nb} {len(b)}")
    n = len(a) if la else len(b) if lb else 1
    return [(a[i] if la else a, b[i] if lb else b) for i in range(n)]


class Sweep:
    """A validated sweep: the spec, the base scenario's runnable data, and what it takes to draw a run."""

    def __init__(self, spec: SweepSpec, base: dict, source: str = "<sweep>"):
        self.spec = spec
        self.source = source
        self.base = base  # the chosen experiment of the base scenario as plain data (model_dump, JSON mode)
        self.params = list(spec.param)
        self.grid = [p for p in self.params if isinstance(p, Grid)]
        # shapes and key checks against the base, before any run: a typo costs nothing
        data = copy.deepcopy(base)
        for key, value in spec.set.items():
            _assign(data, key, value, f"set.{key}")
        self.shapes: dict[str, int | None] = {}
        for i, p in enumerate(self.params):
            where = f"param[{i}] ({p.key})"
            current = _lookup(data, p.key, where)
            n = len(current) if isinstance(current, list) else None
            self.shapes[p.key] = n
            _check_shape(p, n, where)
        self.fixed = data
        parse_scenario(_drop_none(copy.deepcopy(data)), f"{source} (base + [set])")  # the fixed part alone

    @property
    def hash(self) -> str:
        """What decides every run (not the run count): a resumed sweep must be the same sweep."""
        doc = {"spec": self.spec.model_dump(mode="json", exclude={"runs"}), "base": self.base}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        return {"source": self.source, "hash": self.hash, "spec": self.spec.model_dump(mode="json"), "base": self.base}

    @classmethod
    def from_dict(cls, doc: dict) -> Sweep:
        return cls(SweepSpec.model_validate(doc["spec"]), doc["base"], doc.get("source", "<sweep>"))

    def n_grid(self) -> int:
        return math.prod(len(g.values) for g in self.grid) if self.grid else 1


class Draw:
    """One run's draw: its index, the scenario seed, the parameter values and the scenario data."""

    def __init__(self, index: int, seed: int, values: dict[str, Any], scenario: dict):
        self.index, self.seed, self.values, self.scenario = index, seed, values, scenario


def draw_run(sweep: Sweep, index: int) -> Draw:
    """The ``index``-th run of ``sweep``: the same for the same sweep seed and index, wherever it is drawn."""
    rng = np.random.default_rng(np.random.SeedSequence(sweep.spec.seed, spawn_key=(index,)))
    seed = int(rng.integers(0, 2**31 - 1))
    grid_point = ()
    if sweep.grid:
        grid_point = next(itertools.islice(itertools.product(*(g.values for g in sweep.grid)),
                                           index % sweep.n_grid(), None))
    grid_values = dict(zip((g.key for g in sweep.grid), grid_point))
    data = copy.deepcopy(sweep.fixed)
    values: dict[str, Any] = {}
    for p in sweep.params:  # in file order, every distribution draws from the run's own generator
        v = grid_values[p.key] if isinstance(p, Grid) else _sample(p, sweep.shapes[p.key], rng)
        values[p.key] = v
        _assign(data, p.key, copy.deepcopy(v), p.key)
    data["seed"] = seed
    data["name"] = f"{sweep.spec.name}_{index:04d}"
    return Draw(index, seed, values, _drop_none(data))


def _sample(p, n: int | None, rng: np.random.Generator):
    if isinstance(p, Uniform):
        pairs = _broadcast(p.low, p.high, n)
        if p.integer:
            v = [int(rng.integers(math.ceil(lo), math.floor(hi) + 1)) for lo, hi in pairs]
        else:
            v = [float(rng.uniform(lo, hi)) for lo, hi in pairs]
    elif isinstance(p, Normal):
        v = [float(rng.normal(mu, s)) for mu, s in _broadcast(p.mean, p.sigma, n)]
    elif isinstance(p, Ball):
        d = rng.normal(size=n)
        norm = float(np.linalg.norm(d))
        u = d / norm if norm > 0 else np.eye(n)[0]
        r = p.radius * float(rng.uniform()) ** (1.0 / n)  # uniform in the volume
        c = np.asarray(p.center if p.center is not None else np.zeros(n))
        v = (c + r * u).tolist()
    else:  # Choice
        w = None if p.weights is None else np.asarray(p.weights) / sum(p.weights)
        return copy.deepcopy(p.values[int(rng.choice(len(p.values), p=w))])
    return v if n is not None else v[0]


def _broadcast(a, b, n: int | None) -> list[tuple[float, float]]:
    pairs = _pairs(a, b, "a", "b")
    if n is None:
        return pairs[:1]
    return pairs * n if len(pairs) == 1 else pairs


def _check_shape(p, n: int | None, where: str) -> None:
    if isinstance(p, (Uniform, Normal)):
        fields = (p.low, p.high) if isinstance(p, Uniform) else (p.mean, p.sigma)
        for f in fields:
            if isinstance(f, list) and (n is None or len(f) != n):
                raise ConfigError(f"{where}: {p.key} is {'a number' if n is None else f'{n} numbers'}, the "
                                  f"distribution gives {len(f)} components")
    elif isinstance(p, Ball):
        if n is None:
            raise ConfigError(f"{where}: dist = \"ball\" draws a vector, {p.key} is a number")
        if p.center is not None and len(p.center) != n:
            raise ConfigError(f"{where}: center has {len(p.center)} components, {p.key} has {n}")


def _path(key: str) -> list[str | int]:
    return [int(s) if s.isdigit() else s for s in key.split(".")]


def _lookup(data: dict, key: str, where: str):
    node: Any = data
    walked = []
    for part in _path(key):
        walked.append(str(part))
        if isinstance(part, int):
            if not isinstance(node, list) or part >= len(node):
                raise ConfigError(f"{where}: {'.'.join(walked)}: no element {part} in the base scenario")
            node = node[part]
        else:
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"{where}: {'.'.join(walked)}: unknown scenario key")
            node = node[part]
    return node


def _assign(data: dict, key: str, value, where: str) -> None:
    parts = _path(key)
    parent = _lookup(data, ".".join(map(str, parts[:-1])), where) if len(parts) > 1 else data
    last = parts[-1]
    if isinstance(last, int):
        if not isinstance(parent, list) or last >= len(parent):
            raise ConfigError(f"{where}: {key}: no element {last} in the base scenario")
    elif not isinstance(parent, dict) or last not in parent:
        raise ConfigError(f"{where}: {key}: unknown scenario key")
    parent[last] = value


def _drop_none(data):
    """Scenario data without its unset (None) keys: TOML has no null, and an unset key takes its default."""
    if isinstance(data, dict):
        return {k: _drop_none(v) for k, v in data.items() if v is not None}
    if isinstance(data, list):
        return [_drop_none(v) for v in data]
    return data


def _base_scenario(spec: SweepSpec, sweep_path: Path | None) -> Scenario:
    candidates = []
    if sweep_path is not None:
        candidates.append(sweep_path.parent / spec.base)
    candidates += [Path(spec.base), scenario_dir() / spec.base, scenario_dir() / f"{spec.base}.toml"]
    for c in candidates:
        if c.is_file():
            return load_scenario(c)
    raise ConfigError(f"base: no scenario file {spec.base!r} (relative to the sweep file, or a shipped scenario: "
                      f"{', '.join(sorted(p.stem for p in scenario_dir().glob('*.toml')))})")


def sweep_from_dict(doc: dict, source: str = "<sweep>", sweep_path: Path | None = None) -> Sweep:
    for i, p in enumerate(doc.get("param", []) if isinstance(doc, dict) and isinstance(doc.get("param"), list) else []):
        dist = p.get("dist") if isinstance(p, dict) else None
        if dist not in DISTRIBUTIONS:
            raise ConfigError(f"{source}: param.{i}.dist: expected one of {', '.join(DISTRIBUTIONS)} (got {dist!r})")
    try:
        spec = SweepSpec.model_validate(doc)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source, tagged=_tagged(doc))) from None
    try:
        scn = _base_scenario(spec, sweep_path)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    runs = dict(scn.experiment_list())
    if spec.experiment is None:
        if len(runs) != 1:
            raise ConfigError(f"{source}: experiment: the base has {len(runs)} experiments ({', '.join(runs)}): "
                              f"name the one to sweep")
        name = next(iter(runs))
    elif spec.experiment not in runs:
        raise ConfigError(f"{source}: experiment: {spec.experiment!r} is not an experiment of the base "
                          f"(it has {', '.join(runs)})")
    else:
        name = spec.experiment
    base = runs[name].model_dump(mode="json")
    base["camera"]["render"] = bool(spec.render)  # the written scenario runs in the sweep's mode under pbvic sim
    return Sweep(spec, base, source)


def _tagged(doc: dict) -> tuple[str, ...]:
    params = doc.get("param") if isinstance(doc, dict) else None
    return tuple(f"param.{i}" for i in range(len(params))) if isinstance(params, list) else ()


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    return sweep_from_dict(read_toml(path, "sweep"), str(path), path)
