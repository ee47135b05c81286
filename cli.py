"""Command lines generated from dataclasses: one flag per field, its help the docstring under the field.

    @dataclass
    class Args:
        epochs: int = 10
        '''passes over the demonstrations'''

`parse(Args, argv)` accepts --epochs N. A field whose type is itself a dataclass contributes its own
fields as flags of the same level, their defaults those of the field's default instance (its default, or
its default_factory(): `arm: ArmConfig = field(default_factory=lambda: ArmConfig(max_velocity=0.5))` makes
--max-velocity default to 0.5). bool fields become --flag / --no-flag, tuple fields take several values; an
`X | None` field defaulting to None takes an X, and None means what its docstring says (for example "the
task's value").
`run(main)` runs a script's main and turns bad input into one clear line instead of a traceback.
"""
import argparse
import ast
import dataclasses
import inspect
import sys
import textwrap
import types
import typing


def field_docs(cls):
    """{field name: the docstring written under it} from the source of a dataclass."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body, docs = tree.body[0].body, {}
    for node, after in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _optional(kind):
    """X for an `X | None` (or Optional[X]) type, else None."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(rest) == 1 and len(typing.get_args(kind)) == 2:
            return rest[0]
    return None


def _add_fields(parser, cls, suppress=False, defaults=None):
    """A flag per field of cls, its default the field's, or the attribute of `defaults` (an instance of cls)."""
    docs, hints = field_docs(cls), typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if defaults is not None:
            default = getattr(defaults, f.name)
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        kind = _optional(kind) or kind
        if dataclasses.is_dataclass(kind):
            _add_fields(parser.add_argument_group(f.name), kind, suppress, default)
            continue
        if suppress:  # a flag left out leaves no attribute: given() reads which flags were typed
            default = argparse.SUPPRESS
        flag, doc = "--" + f.name.replace("_", "-"), docs.get(f.name, "")
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=doc)
        elif typing.get_origin(kind) is tuple:
            parser.add_argument(flag, type=typing.get_args(kind)[0], nargs="+", default=default,
                                metavar=f.name.upper(), help=f"{doc} (default: {' '.join(map(str, default))})")
        elif default is None or default is argparse.SUPPRESS:
            parser.add_argument(flag, type=kind, default=default, metavar=f.name.upper(), help=doc)
        else:
            parser.add_argument(flag, type=kind, default=default, metavar=f.name.upper(),
                                help=f"{doc} (default: {default})")


def _build(cls, values):
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        kind = _optional(hints[f.name]) or hints[f.name]
        if dataclasses.is_dataclass(kind):
            kwargs[f.name] = _build(kind, values)
        else:
            value = values[f.name]
            kwargs[f.name] = tuple(value) if typing.get_origin(kind) is tuple else value
    return cls(**kwargs)


def parse(cls, argv=None, description=None):
    """Parse argv (sys.argv[1:] when None) into an instance of the dataclass cls."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_fields(parser, cls)
    return _build(cls, vars(parser.parse_args(argv)))


def given(cls, argv=None):
    """The names of the fields (nested ones by their own name) whose flags argv sets."""
    parser = argparse.ArgumentParser(add_help=False)
    _add_fields(parser, cls, suppress=True)
    return set(vars(parser.parse_known_args(argv)[0]))


def from_dict(cls, data):
    """Rebuild a (nested) dataclass from dataclasses.asdict output, e.g. the config in a checkpoint."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kind, value = hints[f.name], data[f.name]
            if dataclasses.is_dataclass(kind):
                value = from_dict(kind, value)
            elif typing.get_origin(kind) is tuple:
                value = tuple(value)
            kwargs[f.name] = value
    return cls(**kwargs)


def run(main):
    """Call main(); a ValueError, FileNotFoundError or ModuleNotFoundError (bad input, a missing extra) ends the
    program with one clear line, and Ctrl-C with one line and status 130, not a traceback."""
    try:
        main()
    except (ValueError, FileNotFoundError, ModuleNotFoundError) as error:
        sys.exit(f"error: {error}")
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
