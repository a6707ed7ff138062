"""Ground atoms over the fixed vocabulary (`On(banana, red_plate)`): the grammar that parses
one, and the check that it names a declared predicate with the right arity and argument
types over objects that exist in the scene. Malformed input fails closed (TaskSpecError)."""

from __future__ import annotations

import re
from dataclasses import dataclass

from services.core.errors import InvalidInput
from services.core.scene import SceneDescription
from services.planner.taskspec.vocabulary import (
    VOCABULARY,
    describe_kinds,
    has_arg_type,
    object_types,
)


class TaskSpecError(InvalidInput):
    """A task specification (atom, goal list, rubric) is malformed or does not fit the scene;
    `errors` hold one {path, message} per problem."""

    @staticmethod
    def at(path: str, message: str) -> TaskSpecError:
        """One problem at one JSON path."""
        return TaskSpecError(f"{path}: {message}", errors=[{"path": path, "message": message}])


IDENTIFIER = r"[A-Za-z_][A-Za-z0-9_-]*"
_IDENTIFIER = re.compile(rf"{IDENTIFIER}\Z")
# What a derived type accepts, said where a goal is refused for it.
ARG_TYPE_HINTS = {"support": " (a surface, a container or a movable object)"}
_ATOM = re.compile(rf"\s*({IDENTIFIER})\s*\((.*)\)\s*\Z", re.DOTALL)


@dataclass(frozen=True)
class Atom:
    """A predicate applied to object names: Atom("On", ("banana", "red_plate"))."""

    predicate: str
    args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "args", tuple(self.args))

    def __str__(self) -> str:
        return f"{self.predicate}({', '.join(self.args)})"

    @staticmethod
    def parse(text: str, *, path: str = "atom") -> Atom:
        """Parse `Name(arg, ...)`: identifiers [A-Za-z_][A-Za-z0-9_-]*, whitespace anywhere
        between tokens, `Name()` for no arguments. Syntax only: check_atom() checks the
        vocabulary and the scene. Raises TaskSpecError (at `path`) saying what is wrong."""
        if not isinstance(text, str):
            raise TaskSpecError.at(path, f"an atom must be a string, got {type(text).__name__}")
        match = _ATOM.match(text)
        if match is None:
            head = text.strip().split("(", 1)[0].strip()
            if "(" not in text or not text.rstrip().endswith(")"):
                reason = "expected Name(arg, ...) with parentheses"
            elif not _IDENTIFIER.match(head):
                reason = f"predicate name {head!r} is not an identifier"
            else:
                reason = "expected Name(arg, ...)"
            raise TaskSpecError.at(path, f"cannot parse {text!r}: {reason}")
        name, inner = match.group(1), match.group(2)
        if not inner.strip():
            return Atom(name, ())
        args = [a.strip() for a in inner.split(",")]
        for i, arg in enumerate(args):
            if not arg:
                raise TaskSpecError.at(path, f"cannot parse {text!r}: argument {i} is empty")
            if not _IDENTIFIER.match(arg):
                raise TaskSpecError.at(
                    path, f"cannot parse {text!r}: argument {arg!r} is not an identifier"
                )
        return Atom(name, tuple(args))


def check_atom(atom: Atom, scene: SceneDescription, *, path: str = "atom") -> None:
    """Raise TaskSpecError (at `path`, or `path`.args[i]) unless `atom` names a predicate of
    the vocabulary with its arity, over distinct bodies of `scene` (objects or the support)
    of the declared argument types."""
    pred = VOCABULARY.get(atom.predicate)
    if pred is None:
        known = ", ".join(VOCABULARY)
        raise TaskSpecError.at(path, f"unknown predicate {atom.predicate!r}; known: {known}")
    if len(atom.args) != pred.arity:
        raise TaskSpecError.at(
            path,
            f"{pred.signature()} takes {pred.arity} argument(s), {atom} gives {len(atom.args)}",
        )
    types = object_types(scene)
    for i, (arg, wanted) in enumerate(zip(atom.args, pred.arg_types, strict=True)):
        if arg not in types:
            known = ", ".join(types)
            raise TaskSpecError.at(f"{path}.args[{i}]", f"unknown object {arg!r}; known: {known}")
        if not has_arg_type(types[arg], wanted):
            have = describe_kinds(types[arg])
            raise TaskSpecError.at(
                f"{path}.args[{i}]",
                f"{atom}: argument {i} of {pred.signature()} must be {wanted}"
                f"{ARG_TYPE_HINTS.get(wanted, '')}; {arg!r} is {have}",
            )
    if len(set(atom.args)) != len(atom.args):
        raise TaskSpecError.at(path, f"{atom}: arguments must be distinct objects")


__all__ = ["IDENTIFIER", "Atom", "TaskSpecError", "check_atom"]
