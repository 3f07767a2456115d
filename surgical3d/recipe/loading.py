"""Strict loading of frozen dataclasses from TOML (recipes and option files), with ``--set`` overrides.

Unknown keys, wrong types and broken rules raise :class:`RecipeError` naming the file, the
dotted key, the value and the rule.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import tomllib

from ..errors import OptionError, RecipeError
from .dist import Dist, parse_dist
from .sections import Recipe

T = TypeVar("T")

#: Fields that are provenance, not TOML keys.
_NOT_FROM_TOML: dict[type, tuple[str, ...]] = {Recipe: ("text", "path", "overrides")}
#: ``--set`` keys: dotted TOML bare keys (``scene.camera.baseline_m``).
_OVERRIDE_KEY = re.compile(r"[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*")
#: The recipes shipped inside the package: ``--recipe NAME`` finds ``NAME.toml`` here.
SHIPPED_RECIPES_DIR = Path(__file__).resolve().parents[1] / "recipes"

# --------------------------------------------------------------------------------------------
# Strict loading of dataclasses from TOML tables.


def _build(cls: type, data: Any, key: str) -> Any:
    if not isinstance(data, dict):
        raise RecipeError(key or "<root>", data, "expected a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.name not in _NOT_FROM_TOML.get(cls, ())}
    kwargs: dict[str, Any] = {}
    for k, v in data.items():
        sub = f"{key}.{k}" if key else k
        if k not in names:
            raise RecipeError(sub, v, f"unknown key (known: {sorted(names)})")
        kwargs[k] = _convert(hints[k], v, sub)
    for f in dataclasses.fields(cls):
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if required and f.name not in kwargs and f.name in names:
            raise RecipeError(f"{key}.{f.name}" if key else f.name, None, "is required")
    return cls(**kwargs)


def _convert(tp: Any, v: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return v
    if tp is Dist:
        return parse_dist(key, v)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _build(tp, v, key)
    if tp is bool:
        if not isinstance(v, bool):
            raise RecipeError(key, v, "expected true or false")
        return v
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise RecipeError(key, v, "expected an integer")
        return v
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise RecipeError(key, v, "expected a number")
        if not math.isfinite(v):  # TOML has nan and inf; no field means anything with them
            raise RecipeError(key, v, "expected a finite number (no nan or inf)")
        return float(v)
    if tp is str:
        if not isinstance(v, str):
            raise RecipeError(key, v, "expected a string")
        return v
    if origin is dict:
        if not isinstance(v, dict):
            raise RecipeError(key, v, "expected a table")
        _, vt = typing.get_args(tp)
        return {k: _convert(vt, x, f"{key}.{k}") for k, x in v.items()}
    if origin is list:
        if not isinstance(v, list):
            raise RecipeError(key, v, "expected a list")
        (item,) = typing.get_args(tp)
        return [_convert(item, x, f"{key}[{i}]") for i, x in enumerate(v)]
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(v, list):
            raise RecipeError(key, v, "expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], x, f"{key}[{i}]") for i, x in enumerate(v))
        if len(v) != len(args):
            raise RecipeError(key, v, f"expected a list of {len(args)}")
        return tuple(_convert(a, x, f"{key}[{i}]") for i, (a, x) in enumerate(zip(args, v, strict=True)))
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(members) != 1:
            raise AssertionError(f"union fields unsupported: {key}")
        return _convert(members[0], v, key)  # X | None: TOML has no null, so a value is an X
    raise AssertionError(f"unsupported field type {tp!r} at {key}")


def parse_override(item: str) -> tuple[list[str], Any]:
    """``--set render.width=640`` → (["render", "width"], 640). Values are parsed as TOML."""
    if "=" not in item:
        raise RecipeError(item, item, "an override must look like key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not _OVERRIDE_KEY.fullmatch(key):
        raise RecipeError("--set", item, "an override key must be dotted names (e.g. render.width=640)")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word is a string
    return key.split("."), value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> None:
    """Set each ``key=value`` of ``overrides`` in the nested table ``data`` (in place)."""
    for item in overrides:
        parts, value = parse_override(item)
        node = data
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise RecipeError(".".join(parts), value, f"{p} is not a table")
        node[parts[-1]] = value


def shipped_recipes() -> dict[str, Path]:
    """Name → file of every recipe shipped with the package (``surgical3d recipes`` lists them)."""
    return {p.stem: p for p in sorted(SHIPPED_RECIPES_DIR.glob("*.toml"))}


def resolve_recipe(name_or_path: str | Path) -> Path:
    """A recipe file: ``name_or_path`` itself when it exists, else the shipped recipe of that
    name (``quickstart`` or ``quickstart.toml``); otherwise the path as given (reading it fails)."""
    path = Path(name_or_path)
    if path.exists() or len(path.parts) != 1:
        return path
    shipped = shipped_recipes().get(path.stem if path.suffix == ".toml" else path.name)
    return shipped if shipped is not None else path


def load_recipe(path: str | Path, overrides: list[str] | None = None) -> Recipe:
    """Read, type-check and validate a recipe TOML file (plus ``key=value`` overrides). ``path``
    may also name a shipped recipe (:func:`shipped_recipes`)."""
    given = Path(path)
    path = resolve_recipe(given)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        hint = ""
        if len(given.parts) == 1 and not given.suffix:
            hint = f" (shipped recipes: {sorted(shipped_recipes())})"
        raise RecipeError("<file>", str(path), f"cannot read recipe: {err.strerror}{hint}", path) from err
    except UnicodeDecodeError as err:  # TOML is UTF-8 text: this is some other file
        raise RecipeError("<file>", str(path), f"not a TOML recipe: byte {err.start} is not UTF-8 text", path) from err
    return loads_recipe(text, path=path, overrides=overrides)


def loads_recipe(text: str, path: str | Path = "<string>", overrides: list[str] | None = None) -> Recipe:
    """Parse a recipe from TOML text; errors name ``path``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise RecipeError("<toml>", str(err), "not valid TOML", path) from err
    if not data and not overrides:
        # All defaults: a scene with nothing in it. Say so rather than fail on the missing assets.
        raise RecipeError("<file>", str(path), "the recipe is empty (no [render] or [scene] settings)", path)
    try:
        apply_overrides(data, overrides or [])
        recipe = _build(Recipe, data, "")
        recipe.render.validate()
        recipe.scene.validate()
        if recipe.demo is not None:
            recipe.demo.validate()
    except RecipeError as err:
        raise err.with_path(path) from None
    return dataclasses.replace(recipe, text=text, path=str(path), overrides=tuple(overrides or ()))


def field_docs(cls: type) -> dict[str, str]:
    """Field name → the comment after it in the class source (each field's comment is its
    documentation; the command line shows it as the option's help)."""
    import inspect
    import io
    import tokenize

    docs: dict[str, str] = {}
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return docs
    names = {f.name for f in dataclasses.fields(cls)}
    line_field: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.NAME and tok.start[1] == 4 and tok.string in names and tok.start[0] not in line_field:
            line_field[tok.start[0]] = tok.string
        elif tok.type == tokenize.COMMENT and tok.start[0] in line_field:
            docs[line_field[tok.start[0]]] = tok.string.lstrip("#").strip()
    return docs


def build_config(cls: type[T], data: dict[str, Any], key: str = "") -> T:
    """A dataclass from a (TOML) table with the recipe rules: unknown keys and wrong types
    raise RecipeError naming the dotted key."""
    return _build(cls, data, key)


def load_config(
    cls: type[T],
    path: str | Path | None = None,
    overrides: list[str] | None = None,
    values: dict[str, Any] | None = None,
) -> T:
    """An option dataclass: its defaults, under a TOML file (``path``), under ``key=value``
    ``overrides`` (``--set``), under ``values`` (explicit command-line flags), checked with the
    recipe rules. Errors are OptionError naming the key (and the file, when one is given)."""
    data: dict[str, Any] = {}
    try:
        if path is not None:
            try:
                data = tomllib.loads(Path(path).read_text())
            except OSError as err:
                raise RecipeError("<file>", str(path), f"cannot read options: {err.strerror}") from err
            except tomllib.TOMLDecodeError as err:
                raise RecipeError("<toml>", str(err), "not valid TOML") from err
        apply_overrides(data, overrides or [])
        for k, v in (values or {}).items():
            data[k] = list(v) if isinstance(v, tuple) else v
        return _build(cls, data, "")
    except RecipeError as err:
        raise OptionError(err.key, err.value, err.reason, path) from None
