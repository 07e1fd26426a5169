"""TOML configs decoded straight into msgspec Structs, with includes and `--set` overrides.

- `include = ["robot.toml", ...]` (paths relative to the including file) are merged first,
  in order; the including file's own tables override them key by key (tables merge deeply,
  other values replace).
- `--set servo.gain=0.5` overrides one value after all files; the value is read as a TOML
  value (`0.5`, `true`, `[1, 2]`, `"text"`) and, if that fails, taken as a bare string.
- Every problem is reported as one line naming the field path, what was expected and the file
  the offending value came from: `configs/x.toml: $.servo.gain: Expected `float`, got `str``.
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any, TypeVar

import msgspec

T = TypeVar("T")

_AT = re.compile(r"^(?P<msg>.*?)(?: - at `(?P<path>\$[^`]*)`)?$", re.S)


class ConfigError(Exception):
    """One or more problems in a config; `problems` holds one line each."""

    def __init__(self, problems: list[str]) -> None:
        super().__init__("\n".join(problems))
        self.problems = problems


class _Layered:
    """A merged dict plus, for every leaf path, the file (or `--set`) it came from."""

    def __init__(self) -> None:
        self.data: dict[str, Any] = {}
        self.origin: dict[tuple[str, ...], str] = {}

    def merge(self, other: dict[str, Any], origin: str, prefix: tuple[str, ...] = (),
              into: dict[str, Any] | None = None) -> None:
        target = self.data if into is None else into
        for key, value in other.items():
            path = (*prefix, key)
            if isinstance(value, dict) and isinstance(target.get(key), dict):
                self.merge(value, origin, path, target[key])
            elif isinstance(target.get(key), dict) and not isinstance(value, dict):
                # Replacing a whole table by a value would silently reset it to defaults.
                raise ConfigError([f"{origin}: $.{'.'.join(path)}: is a table (set its keys, "
                                   f"e.g. {'.'.join(path)}.KEY=VALUE), got {value!r}"])
            else:
                target[key] = _deepcopy(value)
                self._mark(path, value, origin)

    def _mark(self, path: tuple[str, ...], value: Any, origin: str) -> None:
        self.origin[path] = origin
        if isinstance(value, dict):
            for k, v in value.items():
                self._mark((*path, k), v, origin)

    def origin_of(self, path: tuple[str, ...]) -> str:
        while path:
            if path in self.origin:
                return self.origin[path]
            path = path[:-1]
        return next(iter(self.origin.values()), "<config>")


def _deepcopy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _deepcopy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_deepcopy(v) for v in value]
    return value


MAX_CONFIG_BYTES = 1 << 20


def _non_finite(value: Any, path: str = "") -> list[tuple[str, float]]:
    """Every inf/nan in a parsed TOML tree (TOML has literals for them), with its path: no
    timeout, limit or gain of a robot may be infinite."""
    if isinstance(value, float):
        return [] if math.isfinite(value) else [(path, value)]
    if isinstance(value, dict):
        return [b for k, v in value.items() for b in _non_finite(v, f"{path}.{k}" if path else k)]
    if isinstance(value, list):
        return [b for i, v in enumerate(value) for b in _non_finite(v, f"{path}[{i}]")]
    return []


def _read_toml(path: Path, chain: tuple[Path, ...]) -> list[tuple[dict[str, Any], str]]:
    """The layers of `path`: its includes (recursively, in order), then itself."""
    path = path.resolve()
    if path in chain:
        cycle = " -> ".join(str(p) for p in (*chain, path))
        raise ConfigError([f"{path}: include cycle: {cycle}"])
    where = f" (included from {chain[-1]})" if chain else ""
    try:
        if not path.is_file():
            raise ConfigError([f"{path}: config file not found{where}" if not path.exists()
                               else f"{path}: not a regular file{where}"])
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError([f"{path}: cannot read: {exc.strerror or exc}"]) from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError([f"{path}: over {MAX_CONFIG_BYTES} bytes: not a config file"])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{path}: not UTF-8 text (byte {exc.start}): not a config file"]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{path}: TOML syntax error: {exc}"]) from None
    bad = _non_finite(data)
    if bad:
        raise ConfigError([f"{path}: $.{p}: {v} is not a finite number" for p, v in bad])
    includes = data.pop("include", [])
    if isinstance(includes, str):
        includes = [includes]
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        raise ConfigError([f"{path}: $.include: Expected a file name or a list of file names"])
    layers: list[tuple[dict[str, Any], str]] = []
    for inc in includes:
        layers += _read_toml(path.parent / inc, (*chain, path))
    layers.append((data, str(path)))
    return layers


def _parse_override(item: str) -> tuple[tuple[str, ...], Any]:
    if "=" not in item:
        raise ConfigError([f"--set {item!r}: expected KEY=VALUE, e.g. servo.gain=0.5"])
    key, raw = item.split("=", 1)
    key = key.strip()
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", key):
        raise ConfigError([f"--set {item!r}: {key!r} is not a dotted field path"])
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    bad = _non_finite(value, key)
    if bad:
        raise ConfigError([f"--set {item!r}: {v} is not a finite number" for _, v in bad])
    return tuple(key.split(".")), value


def _nest(path: tuple[str, ...], value: Any) -> dict[str, Any]:
    out: Any = value
    for key in reversed(path):
        out = {key: out}
    return out


def _split_path(path: str) -> tuple[str, ...]:
    # `$.a.b[2].c` -> ("a", "b", "c"): list indices do not change the file a value came from.
    return tuple(p for p in re.sub(r"\[\d+\]", "", path).lstrip("$").split(".") if p)


def decode_layers(layers: _Layered, schema: type[T]) -> T:
    """Validate section by section so that several problems are reported at once."""
    problems: list[str] = []
    # A setting that moved to another table (the schema's `moved_settings`, "a.b" -> "c.d")
    # is named with where it went, rather than reported as an unknown field.
    for old, new in getattr(schema, "moved_settings", {}).items():
        *table, key = old.split(".")
        parent = layers.data
        for part in table:
            parent = parent.get(part) if isinstance(parent, dict) else None
        if isinstance(parent, dict) and key in parent:
            problems.append(f"{layers.origin_of(tuple(old.split('.')))}: $.{old}: this "
                            f"setting is now `{new}`; move it there")
            del parent[key]
    fields = {f.encode_name: f for f in msgspec.structs.fields(schema)}
    for key in layers.data:
        if key not in fields:
            problems.append(f"{layers.origin_of((key,))}: $.{key}: unknown field "
                            f"(expected one of: {', '.join(sorted(fields))})")
    for name, field in fields.items():
        if name not in layers.data:
            continue
        try:
            msgspec.convert(layers.data[name], field.type)
        except msgspec.ValidationError as exc:
            problems.append(_describe(exc, (name,), layers))
    if problems:
        raise ConfigError(problems)
    try:
        return msgspec.convert(layers.data, schema)
    except msgspec.ValidationError as exc:  # cross-section checks in __post_init__
        raise ConfigError([_describe(exc, (), layers)]) from None


def _describe(exc: msgspec.ValidationError, prefix: tuple[str, ...], layers: _Layered) -> str:
    match = _AT.match(str(exc))
    msg = match.group("msg") if match else str(exc)
    rel = match.group("path") if match and match.group("path") else "$"
    parts = (*prefix, *_split_path(rel))
    shown = "$" + "".join(f".{p}" for p in prefix) + rel[1:]
    # A table-level error (unknown field `x`, a __post_init__ check naming `listen[0]`) is
    # blamed on the file that set the field it names, not the one that opened the table.
    for name in re.findall(r"`(\w+)`|^(\w+)", msg):
        key = name[0] or name[1]
        if (*parts, key) in layers.origin:
            parts = (*parts, key)
            break
    return f"{layers.origin_of(parts)}: {shown}: {msg}"


def load_config(path: str | Path, schema: type[T], overrides: list[str] = ()) -> T:
    """Read `path` (with its includes), apply `--set` overrides, decode into `schema`.
    Raises ConfigError with one line per problem."""
    layered = _Layered()
    for data, origin in _read_toml(Path(path), ()):
        layered.merge(data, origin)
    for item in overrides:
        key, value = _parse_override(item)
        layered.merge(_nest(key, value), f"--set {item}")
    return decode_layers(layered, schema)


def load_config_data(data: dict, origin: str, schema: type[T], overrides: list[str] = ()) -> T:
    """As `load_config` for a config already read (a run's effective `config.json`)."""
    layered = _Layered()
    layered.merge(data, origin)
    for item in overrides:
        key, value = _parse_override(item)
        layered.merge(_nest(key, value), f"--set {item}")
    return decode_layers(layered, schema)
