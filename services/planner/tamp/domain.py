"""The PDDL-style planning domain (MoveFree, MoveHolding, Pick, Place, Push) over the
symbolic atoms of the task vocabulary, and breadth-first enumeration of plan skeletons:
operator sequences whose continuous parameters (grasps, placements, configurations) stay
free symbols for the particle optimiser to resolve."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from itertools import product
from typing import Literal

from services.planner.taskspec.atoms import Atom, TaskSpecError
from services.planner.taskspec.vocabulary import VOCABULARY

ParamKind = Literal["movable", "surface", "container", "conf", "grasp", "placement"]
CONTINUOUS_KINDS: frozenset[str] = frozenset({"conf", "grasp", "placement"})

# The configuration the robot starts every episode in (the fixed home configuration).
INITIAL_CONF = "q0"
# Goals the symbolic state cannot decide: they constrain an object's free placement.
POSE_PREDICATES: frozenset[str] = frozenset({"Near", "Upright"})
# Atoms derived from the others after every step (PDDL axioms), never added or deleted.
DERIVED_PREDICATES: frozenset[str] = frozenset({"Clear"})
# Domain-internal atoms beside the vocabulary: the current configuration, whether it is
# still unbound (reached by a motion and not yet tied to a pick, place or push), the grasp
# of the held object, and objects whose pose is a free placement of the skeleton.
INTERNAL_PREDICATES: frozenset[str] = frozenset({"AtConf", "Unbound", "AtGrasp", "Repositioned"})

WILDCARD = "*"
# Fresh symbols are named by kind and step number: ?q1, ?g2, ?p4.
_SYMBOL_PREFIX = {"conf": "q", "grasp": "g", "placement": "p"}


@dataclass(frozen=True)
class Param:
    """One typed operator parameter; continuous kinds become free symbols when grounded."""

    name: str
    kind: ParamKind

    @property
    def continuous(self) -> bool:
        return self.kind in CONTINUOUS_KINDS


@dataclass(frozen=True)
class Operator:
    """An operator schema: typed parameters, preconditions, add and delete effects over
    atoms whose arguments are parameter names. A delete argument WILDCARD matches any
    value (Pick deletes On(obj, *) whatever obj rested on). `distinct` lists parameter
    pairs that must be bound to different objects."""

    name: str
    params: tuple[Param, ...]
    preconditions: tuple[Atom, ...]
    add: tuple[Atom, ...]
    delete: tuple[Atom, ...]
    distinct: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        names = {p.name for p in self.params}
        for atom in (*self.preconditions, *self.add, *self.delete):
            for arg in atom.args:
                if arg != WILDCARD and arg not in names:
                    raise ValueError(f"{self.name}: {atom} uses undeclared parameter {arg!r}")
        for a, b in self.distinct:
            if a not in names or b not in names:
                raise ValueError(f"{self.name}: distinct({a}, {b}) names unknown parameters")

    def signature(self) -> str:
        return f"{self.name}({', '.join(f'{p.name}: {p.kind}' for p in self.params)})"


def _atom(predicate: str, *args: str) -> Atom:
    return Atom(predicate, args)


def _op(name, params, pre, add, delete, distinct=()) -> Operator:
    return Operator(
        name,
        tuple(Param(n, k) for n, k in params),
        tuple(_atom(*a) for a in pre),
        tuple(_atom(*a) for a in add),
        tuple(_atom(*a) for a in delete),
        tuple(distinct),
    )


# Place has one schema per kind of target: On for surfaces, In for containers.
OPERATORS: tuple[Operator, ...] = (
    _op(
        "MoveFree",
        [("q1", "conf"), ("q2", "conf")],
        pre=[("HandEmpty",), ("AtConf", "q1")],
        add=[("AtConf", "q2"), ("Unbound", "q2")],
        delete=[("AtConf", "q1"), ("Unbound", "q1")],
    ),
    _op(
        "MoveHolding",
        [("obj", "movable"), ("q1", "conf"), ("q2", "conf")],
        pre=[("Holding", "obj"), ("AtConf", "q1")],
        add=[("AtConf", "q2"), ("Unbound", "q2")],
        delete=[("AtConf", "q1"), ("Unbound", "q1")],
    ),
    _op(
        "Pick",
        [("obj", "movable"), ("grasp", "grasp"), ("q", "conf")],
        pre=[
            ("HandEmpty",),
            ("AtConf", "q"),
            ("Unbound", "q"),
            ("Movable", "obj"),
            ("Clear", "obj"),
        ],
        add=[("Holding", "obj"), ("AtGrasp", "obj", "grasp")],
        delete=[("HandEmpty",), ("Unbound", "q"), ("On", "obj", WILDCARD), ("In", "obj", WILDCARD)],
    ),
    _op(
        "Place",
        [
            ("obj", "movable"),
            ("grasp", "grasp"),
            ("placement", "placement"),
            ("target", "surface"),
            ("q", "conf"),
        ],
        pre=[("Holding", "obj"), ("AtGrasp", "obj", "grasp"), ("AtConf", "q"), ("Unbound", "q")],
        add=[("HandEmpty",), ("On", "obj", "target"), ("Repositioned", "obj")],
        delete=[("Holding", "obj"), ("AtGrasp", "obj", "grasp"), ("Unbound", "q")],
        distinct=[("obj", "target")],
    ),
    _op(
        "Place",
        [
            ("obj", "movable"),
            ("grasp", "grasp"),
            ("placement", "placement"),
            ("target", "container"),
            ("q", "conf"),
        ],
        pre=[("Holding", "obj"), ("AtGrasp", "obj", "grasp"), ("AtConf", "q"), ("Unbound", "q")],
        add=[("HandEmpty",), ("In", "obj", "target"), ("Repositioned", "obj")],
        delete=[("Holding", "obj"), ("AtGrasp", "obj", "grasp"), ("Unbound", "q")],
        distinct=[("obj", "target")],
    ),
    # Push slides obj over the surface it rests on to a new placement; the push ends at a
    # configuration bound by the push motion, so a move must follow before a pick.
    _op(
        "Push",
        [
            ("obj", "movable"),
            ("surface", "surface"),
            ("placement", "placement"),
            ("q1", "conf"),
            ("q2", "conf"),
        ],
        pre=[
            ("HandEmpty",),
            ("AtConf", "q1"),
            ("Unbound", "q1"),
            ("On", "obj", "surface"),
            ("Clear", "obj"),
        ],
        add=[("AtConf", "q2"), ("Repositioned", "obj")],
        delete=[("AtConf", "q1"), ("Unbound", "q1")],
        distinct=[("obj", "surface")],
    ),
)


@dataclass(frozen=True)
class SkeletonStep:
    """One grounded operator: object names for discrete parameters, free symbols
    (`?q1`, `?g2`, `?p4`: kind and step number) or INITIAL_CONF for continuous ones, in
    schema order."""

    operator: str
    args: tuple[str, ...]
    params: tuple[Param, ...]

    def __str__(self) -> str:
        return f"{self.operator}({', '.join(self.args)})"

    def arg(self, name: str) -> str:
        """The value bound to parameter `name`."""
        for p, value in zip(self.params, self.args, strict=True):
            if p.name == name:
                return value
        raise KeyError(f"{self.operator} has no parameter {name!r}")

    @property
    def objects(self) -> tuple[str, ...]:
        """The discrete (object) arguments, in schema order."""
        return tuple(v for p, v in zip(self.params, self.args, strict=True) if not p.continuous)


@dataclass(frozen=True)
class Skeleton:
    """A plan skeleton: the steps, the free continuous symbols with their kinds (conf,
    grasp, placement) in order of introduction, and the pose goals (Near, Upright) each
    attached to the index of the step that last repositions one of its objects."""

    steps: tuple[SkeletonStep, ...]
    free_symbols: Mapping[str, str]
    pose_constraints: tuple[tuple[int, Atom], ...] = ()

    def __len__(self) -> int:
        return len(self.steps)

    def __str__(self) -> str:
        return "[" + ", ".join(str(s) for s in self.steps) + "]"

    @property
    def operators(self) -> tuple[str, ...]:
        return tuple(s.operator for s in self.steps)


@dataclass(frozen=True)
class SkeletonSearchResult:
    """What enumerate_skeletons found: skeletons shortest first (possibly none), how many
    search nodes were expanded, and `reason` saying why none was found (None on success)."""

    skeletons: tuple[Skeleton, ...]
    expanded: int
    reason: str | None = None

    @property
    def success(self) -> bool:
        return bool(self.skeletons)


@dataclass(frozen=True)
class _Node:
    state: frozenset[Atom]
    steps: tuple[SkeletonStep, ...]
    symbols: tuple[tuple[str, str], ...]


def _derive(state: set[Atom], bodies: Iterable[str]) -> frozenset[Atom]:
    """Recompute Clear(b): nothing rests on or in b, and b is not held (a held object's top
    is not a free place in the plan's sense either, but it can be re-placed)."""
    occupied = {a.args[1] for a in state if a.predicate in ("On", "In")}
    base = {a for a in state if a.predicate not in DERIVED_PREDICATES}
    base |= {Atom("Clear", (b,)) for b in bodies if b not in occupied}
    return frozenset(base)


def _canonical(state: frozenset[Atom]) -> frozenset[Atom]:
    """The state with free symbols collapsed: two states that differ only in symbol names
    (which fresh ?q the robot is at) are the same search node."""
    return frozenset(
        Atom(a.predicate, tuple("?" if x.startswith("?") else x for x in a.args)) for a in state
    )


def _matches(pattern: Atom, atom: Atom, binding: Mapping[str, str]) -> bool:
    if pattern.predicate != atom.predicate or len(pattern.args) != len(atom.args):
        return False
    pairs = zip(pattern.args, atom.args, strict=True)
    return all(p == WILDCARD or binding.get(p, a) == a for p, a in pairs)


def _deletes(pattern: Atom, atom: Atom) -> bool:
    """Whether a ground delete effect (WILDCARD for any value) removes `atom`."""
    return (
        pattern.predicate == atom.predicate
        and len(pattern.args) == len(atom.args)
        and all(p in (WILDCARD, a) for p, a in zip(pattern.args, atom.args, strict=True))
    )


def _ground(a: Atom, binding: Mapping[str, str]) -> Atom:
    return Atom(a.predicate, tuple(binding.get(x, x) for x in a.args))


def _bind_continuous(
    op: Operator, binding: dict[str, str], state: frozenset[Atom], fresh_suffix: str
) -> dict[str, str] | None:
    """Bind continuous parameters that occur in preconditions to the unique state atom
    matching them (the current configuration, the held grasp); the rest become fresh
    symbols (returned second, in schema order). None when a precondition with a
    continuous parameter has no match."""
    binding = dict(binding)
    continuous = {p.name for p in op.params if p.continuous}
    for pre in op.preconditions:
        unbound = [x for x in pre.args if x in continuous and x not in binding]
        if not unbound:
            continue
        found = None
        for atom in state:
            if _matches(pre, atom, binding):
                found = atom
                break
        if found is None:
            return None
        for x, value in zip(pre.args, found.args, strict=True):
            if x in continuous:
                binding.setdefault(x, value)
    fresh = [p for p in op.params if p.continuous and p.name not in binding]
    for p in fresh:
        symbol = f"?{_SYMBOL_PREFIX[p.kind]}{fresh_suffix}"
        if symbol in binding.values():
            symbol = f"?{p.name}{fresh_suffix}"
        binding[p.name] = symbol
    return binding, [p.name for p in fresh]


def _successors(node: _Node, objects_of: Mapping[str, tuple[str, ...]], bodies: tuple[str, ...]):
    depth = len(node.steps) + 1
    for op in OPERATORS:
        discrete = [p for p in op.params if not p.continuous]
        for values in product(*(objects_of.get(p.kind, ()) for p in discrete)):
            binding = {p.name: v for p, v in zip(discrete, values, strict=True)}
            if any(binding[a] == binding[b] for a, b in op.distinct):
                continue
            bound = _bind_continuous(op, binding, node.state, str(depth))
            if bound is None:
                continue
            full, fresh = bound
            if not all(_ground(pre, full) in node.state for pre in op.preconditions):
                continue
            deletes = [_ground(d, full) for d in op.delete]
            state = {a for a in node.state if not any(_deletes(d, a) for d in deletes)}
            state |= {_ground(a, full) for a in op.add}
            kinds = {p.name: p.kind for p in op.params}
            new_symbols = tuple((full[name], kinds[name]) for name in fresh)
            step = SkeletonStep(op.name, tuple(full[p.name] for p in op.params), op.params)
            yield _Node(_derive(state, bodies), (*node.steps, step), node.symbols + new_symbols)


def _satisfied(state: frozenset[Atom], goals: Sequence[Atom]) -> bool:
    for goal in goals:
        if goal.predicate in POSE_PREDICATES:
            if not any(Atom("Repositioned", (x,)) in state for x in goal.args):
                return False
        elif goal not in state:
            return False
    return True


def _pose_constraints(steps: Sequence[SkeletonStep], goals: Sequence[Atom]):
    out = []
    for goal in goals:
        if goal.predicate not in POSE_PREDICATES:
            continue
        last = max(
            (
                i
                for i, s in enumerate(steps)
                if s.operator in ("Place", "Push") and s.arg("obj") in goal.args
            ),
            default=None,
        )
        if last is not None:
            out.append((last, goal))
    return tuple(out)


def _check_inputs(
    initial: Sequence[Atom],
    goals: Sequence[Atom],
    types: Mapping[str, frozenset[str]],
    max_length: int,
    limit: int,
    max_expansions: int,
) -> None:
    for name, value, low in (
        ("max_length", max_length, 1),
        ("limit", limit, 1),
        ("max_expansions", max_expansions, 1),
    ):
        if not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer >= {low} (got {value!r})")
    for label, atoms in (("initial", initial), ("goals", goals)):
        for i, atom in enumerate(atoms):
            path = f"{label}[{i}]"
            if not isinstance(atom, Atom):
                raise TaskSpecError.at(path, f"expected an Atom, got {type(atom).__name__}")
            if atom.predicate not in VOCABULARY and atom.predicate not in INTERNAL_PREDICATES:
                raise TaskSpecError.at(path, f"unknown predicate {atom.predicate!r}")
            if atom.predicate in VOCABULARY and len(atom.args) != VOCABULARY[atom.predicate].arity:
                raise TaskSpecError.at(path, f"{atom}: wrong number of arguments")
            for j, arg in enumerate(atom.args):
                if atom.predicate not in INTERNAL_PREDICATES and arg not in types:
                    raise TaskSpecError.at(f"{path}.args[{j}]", f"unknown object {arg!r}")


def enumerate_skeletons(
    initial: Sequence[Atom],
    goals: Sequence[Atom],
    types: Mapping[str, frozenset[str]],
    *,
    max_length: int = 12,
    limit: int = 5,
    max_expansions: int = 50_000,
) -> SkeletonSearchResult:
    """Breadth-first search over grounded operators from `initial` (initial_state(scene);
    AtConf(INITIAL_CONF) is added when absent) to a state satisfying every goal atom.

    types: object name -> argument types (object_types(scene)); discrete parameters range
    over the objects of their kind. Pose goals (Near, Upright) are satisfied by any skeleton
    that places or pushes one of their objects and are returned as pose constraints.
    Returns up to `limit` skeletons, shortest first (ties in generation order); a state is
    re-expanded only when reached again at the same depth, so equally short orderings are
    all found. Infeasibility (exhausted, too long, expansion cap) is a result with a reason;
    malformed atoms (TaskSpecError) or bad bounds (ValueError) raise."""
    _check_inputs(initial, goals, types, max_length, limit, max_expansions)
    bodies = tuple(types)
    objects_of = {
        kind: tuple(name for name, kinds in types.items() if kind in kinds)
        for kind in ("movable", "surface", "container")
    }
    state = set(initial)
    if not any(a.predicate == "AtConf" for a in state):
        state.add(Atom("AtConf", (INITIAL_CONF,)))
    root = _Node(_derive(state, bodies), (), ())
    goals = tuple(goals)
    if _satisfied(root.state, goals):
        return SkeletonSearchResult((Skeleton((), {}),), expanded=0)

    depth_of: dict[frozenset[Atom], int] = {_canonical(root.state): 0}
    queue: deque[_Node] = deque([root])
    found: list[Skeleton] = []
    expanded = 0
    truncated = False
    while queue and len(found) < limit:
        node = queue.popleft()
        if len(node.steps) >= max_length:
            truncated = True
            continue
        if expanded >= max_expansions:
            return SkeletonSearchResult(
                tuple(found),
                expanded,
                None if found else f"expansion limit reached ({max_expansions} nodes)",
            )
        expanded += 1
        for child in _successors(node, objects_of, bodies):
            depth = len(child.steps)
            if _satisfied(child.state, goals):
                found.append(
                    Skeleton(
                        child.steps, dict(child.symbols), _pose_constraints(child.steps, goals)
                    )
                )
                if len(found) >= limit:
                    break
                continue
            key = _canonical(child.state)
            seen = depth_of.get(key)
            if seen is not None and seen < depth:
                continue
            depth_of[key] = depth
            queue.append(child)
    if found:
        return SkeletonSearchResult(tuple(found), expanded)
    goal_text = ", ".join(str(g) for g in goals)
    if truncated:
        reason = f"no skeleton of at most {max_length} steps reaches {goal_text}"
    else:
        reason = (
            f"goal unreachable: {goal_text} holds in none of the {len(depth_of)} reachable "
            "symbolic states"
        )
    return SkeletonSearchResult((), expanded, reason)


__all__ = [
    "CONTINUOUS_KINDS",
    "INITIAL_CONF",
    "OPERATORS",
    "POSE_PREDICATES",
    "Operator",
    "Param",
    "Skeleton",
    "SkeletonSearchResult",
    "SkeletonStep",
    "enumerate_skeletons",
]
