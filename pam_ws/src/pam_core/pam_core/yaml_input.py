"""The one YAML loader of every user file and value the project reads: experiment configs,
trajectory sets, studies, ``--set`` and command-line message values, a bag's metadata.

Safe YAML (no tags, no objects), ``1e-3`` read as a float, and nothing that can expand: an alias
(``*name``) is refused where the composer meets it, before any node is built from it; a document
nested deeper than MAX_DEPTH or holding more than MAX_NODES nodes is refused while it is composed;
an input of more than MAX_CHARS characters is refused before it is parsed; an integer of more than
MAX_INT_CHARS characters is refused before it is converted.  So what a document costs is bounded by
its own size.  Every refusal is one line naming the input and the line: ``f"{where}: line N: ..."``.
The events come from libyaml when PyYAML has it, else from PyYAML's own parser; the composing and
the counting are the same either way.  A node's own ``--params-file`` is parsed by rcl, not here.
"""
from __future__ import annotations

import functools
import re

MAX_DEPTH = 32                # nesting of collections, the document itself at depth 1
MAX_NODES = 100_000           # scalars, sequences and mappings (keys included)
MAX_CHARS = 16 << 20          # characters of one input
MAX_INT_CHARS = 4300          # characters of one integer (Python's own limit of int(str))
PROBLEM_CHARS = 120           # of a parser's own description of a syntax error

# YAML 1.1 (PyYAML) reads 1e-3 (no dot) as a string; this reads it as a float.  Written without
# nested optional repeats, so that matching a long run of digits takes linear time.
FLOAT_WITHOUT_DOT = re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$")


class YamlInputError(ValueError):
    """A YAML input that cannot be read: where, the line, why (one line)."""


class YamlRefused(YamlInputError):
    """A YAML input refused for what it would cost (an alias, its depth, its size), not its syntax."""


@functools.cache
def _loader_class(libyaml: bool):
    """(the Loader class, its refusal error): events from libyaml's parser or PyYAML's own."""
    from yaml.composer import Composer
    from yaml.constructor import SafeConstructor
    from yaml.error import MarkedYAMLError
    from yaml.events import AliasEvent
    from yaml.resolver import Resolver

    class Refused(MarkedYAMLError):
        pass

    if libyaml:
        from yaml._yaml import CParser
        event_source = (CParser,)
    else:
        from yaml.parser import Parser
        from yaml.reader import Reader
        from yaml.scanner import Scanner
        event_source = (Reader, Scanner, Parser)

    class Loader(Composer, *event_source, SafeConstructor, Resolver):
        """Events of the parser, composed here (counted, aliases refused), then constructed."""

        def __init__(self, text, max_depth: int, max_nodes: int):
            if libyaml:
                CParser.__init__(self, text)
            else:
                Reader.__init__(self, text)
                Scanner.__init__(self)
                Parser.__init__(self)
            Composer.__init__(self)
            SafeConstructor.__init__(self)
            Resolver.__init__(self)
            self.max_depth, self.max_nodes = max_depth, max_nodes
            self.depth = self.nodes = 0

        def compose_node(self, parent, index):
            event = self.peek_event()
            if isinstance(event, AliasEvent):
                raise Refused(None, None, f"YAML aliases are refused (anchor {_short(event.anchor)})",
                              event.start_mark)
            self.nodes += 1
            if self.nodes > self.max_nodes:
                raise Refused(None, None, f"more than {self.max_nodes} YAML nodes; refused", event.start_mark)
            self.depth += 1
            if self.depth > self.max_depth:
                raise Refused(None, None, f"nested deeper than {self.max_depth} levels; refused",
                              event.start_mark)
            try:
                return super().compose_node(parent, index)
            finally:
                self.depth -= 1

        def construct_object(self, node, deep=False):
            try:
                return super().construct_object(node, deep)
            except (ValueError, OverflowError) as exc:     # a date out of range, an int over the limit
                shown = f"{_short(node.value)} " if isinstance(node.value, str) else "a value "
                raise Refused(None, None, f"cannot read {shown}as {node.tag.rsplit(':', 1)[-1]} "
                              f"({type(exc).__name__})", node.start_mark) from None

        def construct_yaml_int(self, node):
            if isinstance(node.value, str) and len(node.value) > MAX_INT_CHARS:
                raise Refused(None, None, f"an integer of {len(node.value)} characters "
                              f"(at most {MAX_INT_CHARS}); refused", node.start_mark)
            return super().construct_yaml_int(node)

    Loader.add_constructor("tag:yaml.org,2002:int", Loader.construct_yaml_int)
    Loader.add_implicit_resolver("tag:yaml.org,2002:float", FLOAT_WITHOUT_DOT, list("-+0123456789"))
    return Loader, Refused


def _short(text, limit: int = 40) -> str:
    from pam_core.params import quote
    return quote(text, limit)


def load(source, where: str = "YAML", error: type = YamlInputError, *, max_depth: int = MAX_DEPTH,
         max_nodes: int = MAX_NODES, max_chars: int = MAX_CHARS, libyaml: bool | None = None):
    """The value of the single YAML document in ``source`` (a string, bytes or a text stream, of
    which at most ``max_chars`` + 1 characters are read); ``error`` (a ValueError) naming ``where``
    and the line otherwise: a syntax error, an alias, a document deeper than ``max_depth`` or of
    more than ``max_nodes`` nodes, an input over ``max_chars`` characters.  ``libyaml``: the
    parser the events come from (default: libyaml where PyYAML has it)."""
    import yaml

    text = source if isinstance(source, (str, bytes)) else source.read(max_chars + 1)
    if isinstance(text, bytes):
        text = text[:max_chars + 1].decode("utf-8", errors="replace")
    if len(text) > max_chars:
        raise error(f"{where}: more than {max_chars} characters of YAML; refused")
    try:
        if libyaml is None:
            libyaml = bool(getattr(yaml, "__with_libyaml__", False))
        loader_class, refused = _loader_class(libyaml)
        loader = loader_class(text, max_depth, max_nodes)
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" line {mark.line + 1}:" if mark is not None else ""
        problem = str(getattr(exc, "problem", None) or exc)
        if len(problem) > PROBLEM_CHARS:
            problem = problem[:PROBLEM_CHARS] + "..."
        if isinstance(exc, refused):
            raise (YamlRefused if error is YamlInputError else error)(f"{where}:{at} {problem}") from None
        raise error(f"{where}:{at} not valid YAML ({' '.join(problem.split())})") from None
    except (UnicodeError, RecursionError) as exc:
        raise error(f"{where}: not readable as YAML ({type(exc).__name__})") from None
