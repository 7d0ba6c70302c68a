"""One command line for every recipe, derived from its ``Config`` dataclasses (jsonargparse).

Each field becomes a flag with its type and its doc (the class's ``Attributes:`` section or
the string under the field): ``batch_size`` is ``--batch-size``; a bool is ``--x`` / ``--no-x``;
a list or tuple takes ``a,b,c`` (whole numbers also as ranges, ``0-9``) or YAML ``[a, b, c]``.
``--config run.yaml`` reads values from a file (the command line after it wins), and
:meth:`CLI.save` writes the resolved values, in the same keys, beside a run's results, so
``--config <out>/config.yaml`` reruns it::

    cli = CLI(__doc__)
    cli.add(Config, axes={"seed": "seeds"})  # a grid: ``--seeds 0,1,2`` instead of ``--seed``
    cli.add(GridOptions)
    args = cli.parse(argv)
    base, opts, seeds = args.make(Config), args.make(GridOptions), args.axis("seeds")
    cli.save(Path(opts.out) / "config.yaml", args)

``presets=True`` makes every flag of a class default to "unset" (``None``), for recipes whose
defaults depend on another flag (the data set, the suite): :meth:`Parsed.given` returns the
fields the user set, to apply over the right preset.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from collections.abc import Sequence
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Any

import yaml
from jsonargparse import ActionConfigFile, ActionYesNo, ArgumentParser, DefaultHelpFormatter, Namespace

__all__ = ["CLI", "GridOptions", "Parsed"]


@dataclass
class GridOptions:
    """How a grid runs (none of it changes a result).

    Attributes:
        out: output folder: per-run results, ``results.csv``, ``results.md``, ``config.yaml``, logs.
        jobs: runs at a time, one process each (1: in this process).
        progress: one progress bar over the grid's runs, showing how the last one ended (``--no-progress``,
            or output that is not a terminal: a line per finished run instead).
        verbose: Lightning's own output for every run (its progress bar, banners and tips).
        logger: where every run's metrics go: ``csv``, ``tensorboard``, ``wandb`` (offline) or ``none``;
            under ``<out>/logs``.
    """

    out: str = ""
    jobs: int = 1
    progress: bool = True
    verbose: bool = False
    logger: typing.Literal["csv", "tensorboard", "wandb", "none"] = "csv"


def field_docs(cls: type) -> dict[str, str]:
    """``{field: doc}`` from the class's Google-style ``Attributes:`` and its attribute docstrings."""
    import docstring_parser

    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__[:-1]):
        try:
            parsed = docstring_parser.parse_from_object(klass)
        except Exception:  # a class whose source cannot be read: no docs, still a command line
            continue
        for p in parsed.params:
            for name in p.arg_name.split(","):
                docs[name.strip()] = " ".join((p.description or "").split())
    return docs


def _sequence_elem(hint: Any) -> type | None:
    """The element type of a ``list[X]`` / ``tuple[X, ...]`` hint (optional or not), else ``None``."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _sequence_elem(inner[0]) if len(inner) == 1 else None
    if typing.get_origin(hint) in (list, tuple) and args and (len(args) == 1 or args[1] is Ellipsis):
        return args[0] if args[0] in (int, float, str) else None
    return None


def _expand(text: str, elem: type) -> list[Any]:
    """One item of a ``a,b,c`` list: ``elem(text)``, or for whole numbers a range ``0-9`` (both ends in)."""
    lo, sep, hi = text.partition("-")
    if elem is int and sep and lo.isdigit() and hi.isdigit():
        if int(hi) < int(lo):
            raise ValueError(f"the range {text!r} runs backwards")
        return list(range(int(lo), int(hi) + 1))
    return [elem(text)]


def _is_bool(hint: Any) -> bool:
    return hint is bool or set(typing.get_args(hint)) == {bool, type(None)}


def _plain(value: Any) -> Any:
    """YAML-ready: tuples as lists, paths as strings, dataclasses as mappings."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    return value


@dataclass
class _Flag:
    cls: type
    field: str  # the dataclass field this flag sets (for an axis: the single field it varies)
    key: str  # the parser's key, the config file's key
    hint: Any
    elem: type | None  # element type where the flag takes ``a,b,c``
    axis: bool = False


class Parsed:
    """The parsed command line: build each class from it, read the grid's axes."""

    def __init__(self, namespace: Namespace, flags: list[_Flag]) -> None:
        self.namespace, self._flags = namespace, flags

    def given(self, cls: type) -> dict[str, Any]:
        """The fields of ``cls`` the command line (or ``--config``) set, by field name."""
        return {f.field: self.namespace[f.key] for f in self._flags
                if f.cls is cls and not f.axis and self.namespace[f.key] is not None}  # fmt: skip

    def make(self, cls: type, **overrides: Any) -> Any:
        """``cls`` from its flags (and ``overrides``); an axis field keeps its dataclass default."""
        values = {f.field: self.namespace[f.key] for f in self._flags if f.cls is cls and not f.axis}
        return cls(**{**values, **overrides})

    def axis(self, key: str, default: Sequence[Any] = ()) -> list[Any]:
        """The values of a grid axis, e.g. ``axis("seeds") == [0, 1, 2]`` (``default`` where unset)."""
        values = self.namespace[key]
        return list(default if values is None else values)


class _Formatter(DefaultHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """The recipe's docstring as written (its command examples intact), the fields' docs wrapped."""


class CLI:
    """A jsonargparse parser built from dataclasses; see the module docstring."""

    def __init__(self, description: str | None = None) -> None:
        self.parser = ArgumentParser(description=description, formatter_class=_Formatter)
        self.parser.add_argument("--config", action=ActionConfigFile, help="read the arguments from a YAML file "
                                 "(a run's config.yaml reruns it); flags after it win")  # fmt: skip
        self.flags: list[_Flag] = []

    def add(self, cls: type, *, skip: Sequence[str] = (), axes: dict[str, str] | None = None,
            defaults: dict[str, Any] | None = None, rename: dict[str, str] | None = None,
            aliases: dict[str, Sequence[str]] | None = None, presets: bool = False,
            helps: dict[str, str] | None = None) -> None:  # fmt: skip
        """Add a flag for every field of the dataclass ``cls``.

        Args:
            cls: the dataclass.
            skip: fields with no flag (they keep their default).
            axes: ``{field: flag}``: a grid axis; the flag takes a list of the field's values.
            defaults: defaults other than the dataclass's, by field name (or axis name).
            rename: ``{field: key}``: a flag named otherwise than its field.
            aliases: ``{field: ["--old-name"]}``: more option strings for a flag.
            presets: every flag defaults to ``None`` ("the preset's"); see :meth:`Parsed.given`.
            helps: help text beyond the field's doc, by field name.
        """
        axes, defaults, rename, aliases, helps = axes or {}, defaults or {}, rename or {}, aliases or {}, helps or {}
        docs = field_docs(cls)
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name in skip or not f.init:
                continue
            hint, is_axis = hints[f.name], f.name in axes
            key = axes.get(f.name) or rename.get(f.name, f.name)
            if is_axis:
                hint = tuple[hint, ...]  # type: ignore[valid-type]
            if key in defaults:
                default = defaults[key]
            elif f.name in defaults:
                default = defaults[f.name]
            elif presets:
                default = None
            elif f.default is not MISSING:
                default = f.default
            elif f.default_factory is not MISSING:
                default = f.default_factory()
            else:
                default = None
            if is_axis and default is not None and not isinstance(default, (list, tuple)):
                default = (default,)
            if presets and not _is_bool(hint):
                hint = hint | None
            doc = " ".join(s for s in (docs.get(f.name, ""), helps.get(f.name, "")) if s)
            names = [f"--{key.replace('_', '-')}", *aliases.get(f.name, ())]
            if _is_bool(hint) and not is_axis:
                self.parser.add_argument(*names[:1], dest=key, action=ActionYesNo(yes_prefix="", no_prefix="no-"),
                                         default=default, help=doc or None)  # fmt: skip
            else:
                self.parser.add_argument(*names, dest=key, type=hint, default=default, help=doc or None)
            self.flags.append(_Flag(cls, f.name, key, hint, _sequence_elem(hint), is_axis))

    def parse(self, argv: Sequence[str] | None = None) -> Parsed:
        """Parse ``argv`` (``sys.argv[1:]`` when ``None``); exits with status 2 on a bad flag."""
        import sys

        args = list(sys.argv[1:] if argv is None else argv)
        return Parsed(self.parser.parse_args(self._lists(args)), self.flags)

    def error(self, message: str) -> typing.NoReturn:
        """Stop with the usage and ``message`` (status 2), as argparse does."""
        self.parser.error(message)

    def _lists(self, argv: list[str]) -> list[str]:
        """``--seeds 0,1,2`` → ``--seeds [0, 1, 2]`` (as JSON) for the list-valued flags."""
        elems = {f"--{f.key.replace('_', '-')}": f.elem for f in self.flags if f.elem is not None}
        out: list[str] = []
        i = 0
        while i < len(argv):
            arg, value = argv[i], None
            if "=" in arg and arg.split("=", 1)[0] in elems:
                arg, value = arg.split("=", 1)
            elif arg in elems and i + 1 < len(argv):
                value, i = argv[i + 1], i + 1
            if value is not None:
                elem = elems[arg]
                if not value.lstrip().startswith("[") and value.strip() not in ("null", "None"):
                    parts = [v.strip() for v in value.split(",") if v.strip()]
                    try:
                        value = json.dumps([x for v in parts for x in _expand(v, elem)])  # type: ignore[arg-type]
                    except ValueError:
                        ranges = " (ranges as 0-9)" if elem is int else ""
                        self.parser.error(f"{arg} takes a comma-separated list of {elem.__name__}{ranges}, got {value!r}")
                out += [arg, value]
            else:
                out.append(arg)
            i += 1
        return out

    def resolved(self, parsed: Parsed, *objects: Any) -> dict[str, Any]:
        """The flags' values: from each of ``objects`` (the configs as the recipe resolved them)
        for the fields of its class, from ``parsed`` for the rest (the axes included)."""
        made = {type(o): o for o in objects}
        values: dict[str, Any] = {}
        for f in self.flags:
            obj = made.get(f.cls)
            values[f.key] = getattr(obj, f.field) if obj is not None and not f.axis else parsed.namespace[f.key]
        return values

    def save(self, path: str | Path, parsed: Parsed, *objects: Any) -> Path:
        """Write :meth:`resolved` as YAML to ``path``: ``--config path`` gives the same run."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(_plain(self.resolved(parsed, *objects)), sort_keys=False))
        return path
