"""Settings declared once: a dataclass whose fields make a service's flags and read its config file.

A field's metadata (`setting(...)`) carries what the flag needs: the help text, the valid choices, the
unit the flag is written in when it differs from the field's (`--tick-timeout-ms` for `tick_timeout_s`),
a parser for values that are not a plain type (a comma list). Precedence: the dataclass default, then the
config file (TOML, an optional table), then the flags the user gave. Fields without `setting` metadata get
a flag too, named after the field, with the type of its annotation.

    @dataclass
    class ArmSettings:
        alpha: float = setting(0.5, "null-space manipulability gain")
        tick_timeout_s: float = setting(0.05, "per-tick wait", flag="--tick-timeout-ms", scale=1e-3)

    add_settings_arguments(parser, ArmSettings)
    cfg = settings_from_args(ArmSettings, args)          # flags over the dataclass defaults
    cfg = settings_from_args(ArmSettings, args, base=load_settings(ArmSettings, "deploy/arm.toml"))

Errors (`SettingsError`) name the field and what would be valid: an unknown key in a file lists the valid
ones, a value of the wrong type names the type expected.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import tomllib
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from services.errors import ServicesError
from sim.errors import SimError
from sim.robot import Robot, load_robot

T = TypeVar("T")

_META = "irmpc_setting"


class SettingsError(ServicesError):
    """A setting given in a file or a flag is unknown or of the wrong type; the message says what is valid."""


@dataclasses.dataclass(frozen=True)
class _Meta:
    help: str
    flag: str | None
    choices: tuple[Any, ...] | None
    scale: float | None
    parse: Callable[[str], Any] | None


def setting(
    default: Any = dataclasses.MISSING,
    help: str = "",  # noqa: A002 - the argparse word
    *,
    flag: str | None = None,
    choices: tuple[Any, ...] | list[Any] | None = None,
    scale: float | None = None,
    parse: Callable[[str], Any] | None = None,
    default_factory: Callable[[], Any] | None = None,
) -> Any:
    """A dataclass field that is also a flag.

    Args:
        default: the field's default (or pass default_factory for a mutable one).
        help: the flag's help text; say the unit.
        flag: the flag's name when it is not `--field-name` (e.g. another unit).
        choices: the valid values.
        scale: field value = flag value × scale (e.g. 1e-3 for a flag in ms and a field in s).
        parse: turns the flag's string into the field's value (a comma list, say); overrides the type.
    """
    meta = {_META: _Meta(help, flag, tuple(choices) if choices is not None else None, scale, parse)}
    if default_factory is not None:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


ROBOT_HELP = "the robot: a shipped robot's NAME (`irmpc info --robots`) or a robot FILE.toml (default: the Panda on the Scout)"


def robot_setting() -> Any:
    """The `robot` field every service that touches the robot declares (`--robot NAME|FILE`)."""
    return setting(None, ROBOT_HELP)


def load_robot_setting(spec: str | None) -> Robot:
    """The robot a `robot` setting names (None: the default); SettingsError naming the flag, the robot
    file's field that is wrong and the shipped robots otherwise."""
    try:
        return load_robot(spec)
    except SimError as exc:
        raise SettingsError(f"--robot {spec}: {exc}") from None


def comma_list(text: str) -> list[str]:
    """`a,b,,c` -> ["a", "b", "c"]; an empty string gives []."""
    return [s for s in text.split(",") if s]


def _meta(f: dataclasses.Field) -> _Meta:
    return f.metadata.get(_META) or _Meta("", None, None, None, None)


def _flag_name(f: dataclasses.Field) -> str:
    return _meta(f).flag or "--" + f.name.replace("_", "-")


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    """typing.get_type_hints of a settings class, resolved once per class (each field of every settings
    file and flag asks: milliseconds a service's start-up spent evaluating the same annotations)."""
    return typing.get_type_hints(cls)


def _plain_type(cls: type, f: dataclasses.Field) -> tuple[type, bool]:
    """(the value type, whether None is allowed) of a field's annotation."""
    tp = _type_hints(cls)[f.name]
    optional = False
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        optional = len(args) < len(typing.get_args(tp))
        tp = args[0] if len(args) == 1 else str
    origin = typing.get_origin(tp)
    if origin is not None:  # list[str] and the like
        tp = origin
    return tp, optional


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def add_settings_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, *, skip: tuple[str, ...] = ()
) -> None:
    """A flag for every field of dataclass `cls` (but `skip`). Flags the user does not give stay absent
    from the namespace, so `settings_from_args` can tell them from defaults."""
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        m = _meta(f)
        tp, _ = _plain_type(cls, f)
        default = _default(f)
        shown = default / m.scale if (m.scale and isinstance(default, int | float)) else default
        help_text = f"{m.help} (default: {shown})" if m.help else f"default: {shown}"
        kw: dict[str, Any] = {"dest": f.name, "default": argparse.SUPPRESS, "help": help_text}
        if tp is bool and m.parse is None:
            kw["action"] = argparse.BooleanOptionalAction
        else:
            if m.parse is not None:
                kw["type"] = m.parse
            elif tp in (int, float, str, Path):
                kw["type"] = tp
            elif tp is list:
                kw["type"] = comma_list
            if m.choices is not None:
                kw["choices"] = m.choices
            else:  # in the flag's own unit: --tick-timeout-ms TICK_TIMEOUT_MS, not the field's name
                kw["metavar"] = _flag_name(f)[2:].upper().replace("-", "_")
        parser.add_argument(_flag_name(f), **kw)


def _coerce(cls: type, f: dataclasses.Field, value: Any, where: str) -> Any:
    tp, optional = _plain_type(cls, f)
    if value is None:
        if optional:
            return None
        raise SettingsError(f"{where}: {f.name} may not be empty; expected {tp.__name__}")
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp is Path and isinstance(value, str):
        return Path(value)
    if tp is list and isinstance(value, str):
        return comma_list(value)
    if tp in (int, float, str, bool, list) and not (
        isinstance(value, tp) and not (tp is int and isinstance(value, bool))
    ):
        raise SettingsError(f"{where}: {f.name} = {value!r} is not a {tp.__name__}")
    m = _meta(f)
    if m.choices is not None and value not in m.choices:
        raise SettingsError(f"{where}: {f.name} = {value!r}; valid: {', '.join(map(str, m.choices))}")
    return value


def load_settings(cls: type[T], path: Path | str, table: str | None = None) -> T:
    """An instance of `cls` from a TOML file (its `[table]`, when given) over the dataclass defaults."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SettingsError(f"no settings file {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"{path}: not TOML: {exc}") from None
    if table is not None:
        if table not in data:
            raise SettingsError(f"{path}: no [{table}] table; tables: {', '.join(data) or 'none'}")
        data = data[table]
    return settings_from_mapping(cls, data, where=str(path))


def settings_from_mapping(cls: type[T], data: dict[str, Any], *, where: str, base: T | None = None) -> T:
    """`cls` with the keys of `data` set over `base` (or the defaults); unknown keys are an error."""
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise SettingsError(f"{where}: unknown setting(s) {', '.join(unknown)}; valid: {', '.join(fields)}")
    values = {n: _coerce(cls, fields[n], v, where) for n, v in data.items()}
    if base is not None:
        return dataclasses.replace(base, **values)
    return cls(**values)


def settings_from_args(
    cls: type[T], args: argparse.Namespace, *, base: T | None = None, **overrides: Any
) -> T:
    """`cls` from the flags the user gave (over `base`, else the defaults), then `overrides`."""
    given: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.init and hasattr(args, f.name):
            value = getattr(args, f.name)
            m = _meta(f)
            if m.scale is not None and isinstance(value, int | float) and not isinstance(value, bool):
                value = value * m.scale
            given[f.name] = value
    given.update(overrides)
    if base is not None:
        return dataclasses.replace(base, **given)
    return cls(**given)


def settings_to_argv(cfg: object, *, skip: tuple[str, ...] = ()) -> list[str]:
    """The flags that give `cfg`'s non-default values (to start a service with these settings)."""
    out: list[str] = []
    for f in dataclasses.fields(cfg):
        if not f.init or f.name in skip:
            continue
        value, default = getattr(cfg, f.name), _default(f)
        if value == default:
            continue
        m = _meta(f)
        name = _flag_name(f)
        if isinstance(value, bool):
            out.append(name if value else "--no-" + name[2:])
        elif value is None:
            continue
        elif isinstance(value, list | tuple):
            out += [name, ",".join(map(str, value))]
        elif m.scale is not None:
            out += [name, repr(value / m.scale)]
        else:
            out += [name, str(value)]
    return out
