"""The offline translator: a small deterministic parser of common pick-and-place instructions
("put the fruits on the plate", "stack the blocks", "place the small blue block in the big
red bowl") whose noun phrases are resolved against the scene's objects. No network, no model.

Grammar, per clause (clauses are split on '.', ';', 'then', 'after that', on 'and'/',' before
a verb, and before 'OBJECTS too/also/as well'):
    [politeness] VERB OBJECTS [PREP TARGET] [politeness]
A later clause may elide its VERB ("..., then the peach in the mug") and then its target too
("..., then the peach": the last clause's destination; "the yellow one" as a target borrows
the last target's noun).
VERB: put/place/move/... (place), stack/pile (a tower, biggest object at the bottom), pack
(into the only container when no target is named), pick up/grab/take (alone: Holding(x);
with 'out of'/'from'/'off': back onto the table; either gives way to a later clause that
places 'it'). OBJECTS: noun phrases joined by 'and'/',' with articles, quantifiers (all,
every, both, two...), colours, sizes (big/small by volume, tall/short by height, ranked among
the matching objects) and a head noun matched against each object's name tokens, asset,
category and a few synonyms. The predicate follows the target's vocabulary type: In for a
container, else On (onto a surface or a movable object; 'in'/'into' only for a dish-like
surface); 'next to'/'near'/'beside' give Near. An exact object name wins only where its words
do not also describe other objects. Anything the parser cannot read with
certainty (an unknown word, an ambiguous or missing referent, a negation, a spatial relation
such as 'left of') fails closed with a TaskSpecError naming the phrase.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path

from services.assets.colors import COLOR_RGBA
from services.core.scene import SceneDescription
from services.planner.taskspec.atoms import Atom, TaskSpecError
from services.planner.taskspec.translators.base import TaskSpecDraft
from services.planner.taskspec.vocabulary import describe_kinds, has_arg_type, object_types

# --- the lexicon ---------------------------------------------------------------------------

PLACE_VERBS = frozenset(
    [
        "put",
        "place",
        "move",
        "drop",
        "set",
        "bring",
        "transfer",
        "load",
        "lay",
        "deposit",
        "insert",
        "stick",
        "toss",
        "throw",
        "carry",
        "relocate",
        "get",
        "position",
        "slide",
    ]
)
STACK_VERBS = frozenset({"stack", "pile"})
PACK_VERBS = frozenset({"pack"})
PICK_VERBS = frozenset({"pick", "grab", "take", "lift", "grasp", "remove", "hold"})
VERBS = PLACE_VERBS | STACK_VERBS | PACK_VERBS | PICK_VERBS

# Each clause's first preposition (longest match first) splits its objects from its target.
PLACE_PREPS = (
    ("on", "top", "of"),
    ("inside", "of"),
    ("over", "to"),
    ("in", "to"),
    ("on", "to"),
    ("into",),
    ("onto",),
    ("inside",),
    ("within",),
    ("atop",),
    ("in",),
    ("on",),
    ("to",),
)
# Prepositions that put the object inside its target: a container, or a dish-like surface
# ("in the plate"); never a block or a fruit.
INSIDE_PREPS = frozenset(
    {("inside", "of"), ("in", "to"), ("into",), ("inside",), ("within",), ("in",)}
)
REMOVE_PREPS = (("out", "of"), ("off", "of"), ("away", "from"), ("from",), ("off",))
NEAR_PREPS = (("close", "to"), ("next", "to"), ("near",), ("beside",), ("by",))
SPATIAL_PREPS = (
    ("to", "the", "left", "of"),
    ("to", "the", "right", "of"),
    ("in", "front", "of"),
    ("left", "of"),
    ("right", "of"),
    ("behind",),
    ("under",),
    ("underneath",),
    ("below",),
    ("beneath",),
    ("between",),
    ("around",),
    ("above",),
    ("over",),
    ("against",),
    ("toward",),
    ("towards",),
)
_PREPS = sorted(
    [(p, "place") for p in PLACE_PREPS]
    + [(p, "remove") for p in REMOVE_PREPS]
    + [(p, "near") for p in NEAR_PREPS]
    + [(p, "spatial") for p in SPATIAL_PREPS],
    key=lambda item: -len(item[0]),
)

LEADING_FILLER = (
    ("i", "would", "like", "you", "to"),
    ("i", "want", "you", "to"),
    ("i", "need", "you", "to"),
    ("i'd", "like", "you", "to"),
    ("go", "ahead", "and"),
    ("could", "you"),
    ("can", "you"),
    ("would", "you"),
    ("will", "you"),
    ("please",),
    ("kindly",),
    ("now",),
    ("first",),
    ("next",),
    ("finally",),
    ("and",),
    ("robot",),
    ("hey",),
    ("ok",),
    ("okay",),
    ("just",),
    ("carefully",),
    ("gently",),
    ("also",),
    (",",),
)
TRAILING_FILLER = (
    ("one", "at", "a", "time"),
    ("one", "by", "one"),
    ("thank", "you"),
    ("for", "me"),
    ("and",),
    ("quickly",),
    ("slowly",),
    ("please",),
    ("thanks",),
    ("now",),
    ("carefully",),
    ("gently",),
    (",",),
)
# Words between two clauses that mean "and after that" (the second may omit its verb).
SEQUENCE_MARKERS = (
    ("after", "that"),
    ("after", "this"),
    ("afterwards",),
    ("afterward",),
    ("then",),
    (".",),
    (";",),
)
# A clause ending in these repeats the clause before with other objects ("and the peach too").
ELLIPSIS_MARKERS = (("as", "well"), ("too",), ("also",))
# Particles of phrasal verbs ("pick the block up", "put it back"), dropped from object phrases.
PARTICLES = frozenset({"up", "down", "back", "away"})
# Targets that mean "build a tower of the objects themselves".
TOWER_TARGETS = (
    ("top", "of", "each", "other"),
    ("top", "of", "one", "another"),
    ("each", "other"),
    ("one", "another"),
    ("a", "tower"),
    ("a", "pile"),
    ("a", "stack"),
)
TOWER_SUFFIXES = (("together",), ("up",), ("into", "a", "tower"), ("in", "a", "pile"))
# Words that change meaning in ways this parser does not model: refuse rather than guess.
REFUSED = {
    "not": "negation",
    "don't": "negation",
    "dont": "negation",
    "never": "negation",
    "without": "an exception",
    "except": "an exception",
    "but": "an exception",
    "unless": "a condition",
    "if": "a condition",
    "or": "a choice",
    "either": "a choice",
    "some": "an unspecified amount",
    "any": "an unspecified choice",
}

DETERMINERS = frozenset(["the", "a", "an", "this", "that", "these", "those", "my", "your", "our"])
ALL_WORDS = frozenset({"all", "every", "each"})
NUMBERS = {"two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7, "eight": 8}
SIZE_WORDS = {
    "big": ("volume", +1),
    "bigger": ("volume", +1),
    "biggest": ("volume", +1),
    "large": ("volume", +1),
    "larger": ("volume", +1),
    "largest": ("volume", +1),
    "small": ("volume", -1),
    "smaller": ("volume", -1),
    "smallest": ("volume", -1),
    "little": ("volume", -1),
    "tiny": ("volume", -1),
    "tall": ("height", +1),
    "taller": ("height", +1),
    "tallest": ("height", +1),
    "short": ("height", -1),
    "shorter": ("height", -1),
    "shortest": ("height", -1),
}
# Two objects count as the same size unless one is this much bigger (ratio of the measure).
SIZE_RATIO = 1.15
WILDCARD_NOUNS = frozenset(["one", "ones", "object", "objects", "item", "items", "thing", "things"])
# Singular nouns that name every match ("put the fruit on the plate" with two fruits).
COLLECTIVE_NOUNS = frozenset({"fruit", "everything", "food"})
SYNONYMS = {
    "block": ("cube", "brick"),
    "plate": ("dish",),
    "fruit": ("food",),
}
SUPPORT_WORDS = frozenset({"table", "tabletop", "surface", "counter", "desk", "workspace"})
_GREY = {"grey": "gray"}

_TOKEN = re.compile(r"[a-z0-9][a-z0-9_'\-]*|[,;.]")
_NAME_SPLIT = re.compile(r"[_\-.\s\d]+")


# --- the scene's objects as the parser sees them ------------------------------------------


@dataclass(frozen=True)
class _Referent:
    name: str
    words: frozenset[str]
    color: str | None
    volume: float
    height: float
    movable: bool
    is_support: bool = False


def _referents(scene: SceneDescription) -> list[_Referent]:
    out = []
    for obj in scene.objects:
        words = set(_split_name(obj.name)) | {obj.category}
        asset = Path(obj.asset).stem if ("/" in obj.asset or "." in obj.asset) else obj.asset
        words |= set(_split_name(asset))
        for word in list(words):
            words |= set(SYNONYMS.get(word, ()))
        sx, sy, sz = obj.size_m
        color = _GREY.get(obj.color or "", obj.color)
        out.append(
            _Referent(obj.name, frozenset(words), color, sx * sy * sz, sz, obj.movable, False)
        )
    support = scene.support
    out.append(
        _Referent(
            support.name,
            frozenset(SUPPORT_WORDS | set(_split_name(support.name))),
            None,
            float("inf"),
            0.0,
            False,
            True,
        )
    )
    return out


def _split_name(name: str) -> list[str]:
    return [t for t in _NAME_SPLIT.split(name.lower()) if t]


def _matches(ref: _Referent, word: str) -> bool:
    word = _GREY.get(word, word)
    if word in WILDCARD_NOUNS or word == "everything":
        return not ref.is_support
    if word in COLOR_RGBA:
        return ref.color == word or word in ref.words
    return word in ref.words


def _singular(word: str) -> str | None:
    for suffix, replacement in (
        ("ies", "y"),
        ("ches", "ch"),
        ("shes", "sh"),
        ("sses", "ss"),
        ("xes", "x"),
    ):
        if word.endswith(suffix):
            return word[: -len(suffix)] + replacement
    if word.endswith("s") and not word.endswith("ss") and len(word) > 2:
        return word[:-1]
    return None


# --- parsing -------------------------------------------------------------------------------


def _fail(message: str) -> TaskSpecError:
    return TaskSpecError.at("instruction", message)


def _text(tokens: list[str]) -> str:
    return " ".join(tokens).replace(" ,", ",")


def _starts_with(tokens: list[str], i: int, seq: tuple[str, ...]) -> bool:
    return tuple(tokens[i : i + len(seq)]) == seq


def _strip_filler(tokens: list[str]) -> list[str]:
    changed = True
    while changed and tokens:
        changed = False
        for seq in LEADING_FILLER:
            if _starts_with(tokens, 0, seq):
                tokens, changed = tokens[len(seq) :], True
                break
        for seq in TRAILING_FILLER:
            if len(tokens) >= len(seq) and tuple(tokens[-len(seq) :]) == seq:
                tokens, changed = tokens[: -len(seq)], True
                break
    return tokens


def _clauses(tokens: list[str]) -> list[list[str]]:
    """Splits on sentence breaks and 'then', then on 'and'/',' followed by a verb."""
    sentences: list[list[str]] = [[]]
    i = 0
    while i < len(tokens):
        marker = next((m for m in SEQUENCE_MARKERS if _starts_with(tokens, i, m)), None)
        if marker is not None:
            sentences.append([])
            i += len(marker)
            continue
        sentences[-1].append(tokens[i])
        i += 1
    clauses: list[list[str]] = []
    for sentence in (part for s in sentences for part in _split_elliptical_tail(s)):
        current: list[str] = []
        for i, token in enumerate(sentence):
            nxt = sentence[i + 1] if i + 1 < len(sentence) else ""
            if token in {"and", ","} and current and nxt in VERBS and _has_verb_start(current):
                clauses.append(current)
                current = []
                continue
            current.append(token)
        clauses.append(current)
    return [c for c in (_strip_filler(c) for c in clauses) if c]


def _split_elliptical_tail(sentence: list[str]) -> list[list[str]]:
    """'put A on B and C too' -> 'put A on B', 'C' (C goes where A went); 'too', 'also' or
    'as well' after an 'and'/',' that follows the destination and starts no destination of
    its own. Otherwise the sentence, less a final 'too'."""
    body = _strip_filler(list(sentence))
    for marker in ELLIPSIS_MARKERS:
        if len(body) > len(marker) and tuple(body[-len(marker) :]) == marker:
            body = body[: -len(marker)]
            prep = _find_prep(body)
            if prep is not None:
                for j in range(prep[0] + prep[1], len(body)):
                    tail = _strip_filler(body[j + 1 :])
                    if body[j] in {"and", ","} and tail and _find_prep(tail) is None:
                        return [body[:j], tail]
            return [body]
    return [sentence]


def _has_verb_start(tokens: list[str]) -> bool:
    stripped = _strip_filler(list(tokens))
    return bool(stripped) and stripped[0] in VERBS


def _find_prep(tokens: list[str], start: int = 0) -> tuple[int, int, str] | None:
    """(index, length, kind) of the first preposition at or after `start`."""
    for i in range(start, len(tokens)):
        for seq, kind in _PREPS:
            if _starts_with(tokens, i, seq):
                return i, len(seq), kind
    return None


def _split_list(tokens: list[str]) -> list[list[str]]:
    items: list[list[str]] = [[]]
    i = 0
    while i < len(tokens):
        if tokens[i] in {",", "and"}:
            items.append([])
        elif _starts_with(tokens, i, ("as", "well", "as")):
            items.append([])
            i += 2
        else:
            items[-1].append(tokens[i])
        i += 1
    return [item for item in items if item]


@dataclass
class _Goals:
    """Goal atoms in order; one destination per object. A tentative destination (from
    "take X out of Y") gives way to a later explicit one."""

    atoms: dict[str, Atom] = field(default_factory=dict)
    tentative: set[str] = field(default_factory=set)

    def add(self, atom: Atom, *, phrase: str, tentative: bool = False) -> None:
        mover = atom.args[0]
        old = self.atoms.get(mover)
        if old is not None and old != atom and mover not in self.tentative:
            raise _fail(f"{phrase!r} gives {mover} a second destination ({old} and {atom})")
        if old is not None and old == atom:
            return
        self.atoms[mover] = atom
        if tentative:
            self.tentative.add(mover)
        else:
            self.tentative.discard(mover)


class _Parser:
    def __init__(self, scene: SceneDescription) -> None:
        self.scene = scene
        self.referents = _referents(scene)
        self.by_name = {r.name: r for r in self.referents}
        self.types = object_types(scene)
        self.vocabulary_words = frozenset().union(*(r.words for r in self.referents))
        self.context: list[str] = []  # what 'it' / 'them' refer to
        self.last_target: str | None = None  # what 'the same bowl' / 'there' refer to
        self.last_target_noun: str | None = None  # what 'the yellow one' (a target) means
        self.last_verb: str | None = None  # the verb of an elided clause ("then the peach")
        # (kind, target, inside) of the last placement, for "... and the peach too".
        self.destination: tuple[str, str, bool] | None = None
        self.goals = _Goals()

    # -- clauses ---------------------------------------------------------------------------

    def parse(self, instruction: str) -> list[Atom]:
        tokens = _TOKEN.findall(instruction.lower().replace("\u2019", "'").replace("&", " and "))
        for token in tokens:
            if token in REFUSED:
                raise _fail(
                    f"{instruction.strip()!r} contains {REFUSED[token]} ({token!r}), which the "
                    "offline translator does not support"
                )
        clauses = _clauses(tokens)
        if not clauses:
            raise _fail(f"{instruction.strip()!r} holds no instruction")
        pending = list(clauses)
        while pending:
            pending = self.clause(pending[0]) + pending[1:]
        goals = list(self.goals.atoms.values())
        if not goals:
            raise _fail(f"{instruction.strip()!r} gives no destination for any object")
        held = [g.args[0] for g in goals if g.predicate == "Holding"]
        if len(held) > 1:
            raise _fail(f"{instruction.strip()!r} asks to hold {', '.join(held)} at once")
        return goals

    def clause(self, tokens: list[str]) -> list[list[str]]:
        """Adds the goals of one clause; returns clauses split off its tail (same verb)."""
        phrase = _text(tokens)
        verb, rest = tokens[0], tokens[1:]
        elided = verb not in VERBS and self.last_verb is not None and self.names_object(verb)
        if elided:
            # "put the banana on the plate, then the peach": the verb of the clause before.
            verb, rest = self.last_verb, tokens
            if verb in STACK_VERBS:
                raise _fail(
                    f"{phrase!r} has no verb of its own, and what to stack it on is not "
                    "clear: say 'stack ... on ...'"
                )
        elif verb not in VERBS:
            raise _fail(f"{phrase!r} does not start with a known action (put, place, stack, ...)")
        self.last_verb = verb
        prep = _find_prep(rest)
        tail: list[list[str]] = []
        if prep is not None:
            # "put A in B and C on D": the part after an 'and' that holds its own preposition
            # is a new clause with the same verb.
            after = prep[0] + prep[1]
            for j in range(after, len(rest)):
                if rest[j] in {"and", ","} and _find_prep(rest, j + 1) is not None:
                    tail = [[verb, *rest[j + 1 :]]]
                    rest = rest[:j]
                    break
        if verb in STACK_VERBS:
            self.stack(rest, phrase)
        else:
            self.place(verb, rest, prep, phrase, elided=elided)
        return tail

    def names_object(self, word: str) -> bool:
        """Whether a clause starting with `word` can be a noun phrase (an elided verb)."""
        return (
            word in DETERMINERS
            or word in ALL_WORDS
            or word in NUMBERS
            or word in {"both", "it", "them"}
            or word in COLOR_RGBA
            or word in SIZE_WORDS
            or word in self.vocabulary_words
            or word in {n.lower() for n in self.by_name}
        )

    def place(self, verb: str, rest: list[str], prep, phrase: str, *, elided: bool) -> None:
        there = prep is None and rest[-1:] == ["there"]
        if prep is None and (there or elided) and verb not in PICK_VERBS:
            # "..., then the peach" / "put the peach there": the last clause's destination.
            if self.destination is None:
                raise _fail(f"{phrase!r} names no destination, and none was named before")
            objects = rest[:-1] if there else rest
            self.destine(self.movers(objects, exclude=(self.destination[1],)), phrase)
            return
        if prep is None:
            movers = self.movers(rest, exclude=())
            self.context = movers
            if verb in PACK_VERBS:
                target = self.only_container(movers, phrase)
                for mover in movers:
                    self.goals.add(self.atom(mover, target, phrase), phrase=phrase)
            elif verb in PLACE_VERBS:
                raise _fail(f"{phrase!r} names no destination")
            else:
                # "pick up X" alone means holding it; "... and put it on Y" overrides.
                for mover in movers:
                    self.goals.add(Atom("Holding", (mover,)), phrase=phrase, tentative=True)
            return
        index, length, kind = prep
        object_tokens, target_tokens = rest[:index], rest[index + length :]
        if kind == "spatial":
            words = " ".join(rest[index : index + length])
            raise _fail(f"{phrase!r}: the relation {words!r} is not supported offline")
        if _is_tower_target(target_tokens):
            self.tower(self.movers(object_tokens, exclude=()), None, phrase)
            return
        if kind == "remove":
            nxt = _find_prep(target_tokens)
            if nxt is not None and nxt[2] == "place":
                # "move X from A to B": the source only says where X is now.
                target_tokens = target_tokens[nxt[0] + nxt[1] :]
            else:
                self.target(target_tokens, phrase)  # the source must still exist
                movers = self.movers(object_tokens, exclude=())
                self.context = movers
                for mover in movers:
                    atom = self.atom(mover, self.scene.support.name, phrase)
                    self.goals.add(atom, phrase=phrase, tentative=verb in PICK_VERBS)
                return
        target = self.target(target_tokens, phrase)
        inside = tuple(rest[index : index + length]) in INSIDE_PREPS
        self.destination = (kind, target, inside)
        self.destine(self.movers(object_tokens, exclude=(target,)), phrase)

    def destine(self, movers: list[str], phrase: str) -> None:
        """Sends `movers` to the current destination (kind, target, inside)."""
        assert self.destination is not None
        kind, target, inside = self.destination
        self.context = movers
        for mover in movers:
            atom = (
                Atom("Near", (mover, target))
                if kind == "near"
                else self.atom(mover, target, phrase, inside=inside)
            )
            self.goals.add(atom, phrase=phrase)

    def stack(self, rest: list[str], phrase: str) -> None:
        """'stack A on B on C' is a chain; 'stack the blocks [on T]' a tower, biggest first."""
        rest = _strip_tower_suffix(rest)
        segments: list[list[str]] = []
        start = 0
        while True:
            prep = _find_prep(rest, start)
            if prep is None:
                segments.append(rest[start:])
                break
            if prep[2] != "place":
                words = " ".join(rest[prep[0] : prep[0] + prep[1]])
                raise _fail(f"{phrase!r}: the relation {words!r} is not supported for stacking")
            segments.append(rest[start : prep[0]])
            start = prep[0] + prep[1]
        if len(segments) > 1 and _is_tower_target(segments[-1]):
            segments = segments[:-1]
        if len(segments) == 1:
            movers = self.movers(segments[0], exclude=())
            self.context = movers
            self.tower(movers, None, phrase)
            return
        targets = [self.target(seg, phrase) for seg in segments[1:]]
        movers = self.movers(segments[0], exclude=tuple(targets))
        self.context = movers
        # Bottom-up, the order a robot builds it: "A on B on C" is B onto C, then A onto B.
        for upper, lower in reversed(list(itertools.pairwise(targets))):
            if not self.by_name[upper].movable:
                raise _fail(f"{phrase!r}: {upper} is not movable")
            self.goals.add(self.atom(upper, lower, phrase), phrase=phrase)
        self.tower(movers, targets[0], phrase)

    def tower(self, movers: list[str], base: str | None, phrase: str) -> None:
        """Stacks movers biggest first (ties keep the order named) onto base, or, without a
        base, onto the biggest of them, which stays where it is."""
        order = sorted(movers, key=lambda name: -self.by_name[name].volume)
        if base is None:
            if len(order) < 2:
                raise _fail(f"{phrase!r}: stacking needs at least two objects")
            base, order = order[0], order[1:]
        for mover in order:
            self.goals.add(self.atom(mover, base, phrase), phrase=phrase)
            base = mover

    def atom(self, mover: str, target: str, phrase: str, *, inside: bool = False) -> Atom:
        """In(mover, target) for a container, else On; the target must have the type the
        predicate (and, with `inside`, the preposition 'in'/'into') asks for."""
        if mover == target:
            raise _fail(f"{phrase!r} puts {mover} onto itself")
        kinds = self.types.get(target, frozenset())
        if "container" in kinds:
            return Atom("In", (mover, target))
        if inside and "surface" not in kinds:
            raise _fail(
                f"{phrase!r}: {target} is not a container ({describe_kinds(kinds)}), so "
                "nothing can be put in it"
            )
        if not has_arg_type(kinds, "support"):
            raise _fail(
                f"{phrase!r}: nothing can be put on {target}: it is {describe_kinds(kinds)}, "
                "neither a surface, a container nor a movable object"
            )
        return Atom("On", (mover, target))

    def only_container(self, movers: list[str], phrase: str) -> str:
        containers = [
            r.name
            for r in self.referents
            if "container" in self.types.get(r.name, frozenset()) and r.name not in movers
        ]
        if len(containers) != 1:
            found = ", ".join(containers) or "none"
            raise _fail(
                f"{phrase!r} names no container, and the scene has not exactly one ({found})"
            )
        return containers[0]

    # -- noun phrases ----------------------------------------------------------------------

    def movers(self, tokens: list[str], *, exclude: tuple[str, ...]) -> list[str]:
        tokens = [t for t in tokens if t not in PARTICLES]
        phrase = _text(tokens)
        if not tokens:
            raise _fail("an instruction names no object to move")
        if tokens in (
            ["it"],
            ["them"],
            ["them", "all"],
            ["all", "of", "them"],
            ["both", "of", "them"],
        ):
            if not self.context:
                raise _fail(f"{phrase!r} refers to nothing named before")
            if tokens == ["it"] and len(self.context) != 1:
                raise _fail(f"'it' is ambiguous: it may mean {', '.join(self.context)}")
            return [m for m in self.context if m not in exclude]
        items = _coordinate(_split_list(tokens))
        both = items and items[0][:1] == ["both"] and len(items) == 2
        if both:
            items[0] = items[0][1:]
        names: list[str] = []
        for item in items:
            for name in self.resolve(item, mover=True, exclude=exclude):
                if name not in names:
                    names.append(name)
        return names

    def target(self, tokens: list[str], phrase: str) -> str:
        tokens = _strip_target_filler(tokens)
        if not tokens:
            raise _fail(f"{phrase!r} names no destination")
        if tokens == ["it"]:
            if len(self.context) != 1:
                raise _fail(f"{phrase!r}: 'it' does not refer to one object named before")
            return self.context[0]
        if "same" in tokens or tokens == ["there"]:
            if self.last_target is None:
                raise _fail(f"{phrase!r} refers to a destination not named before")
            self.resolve(
                [t for t in tokens if t != "same"],
                mover=False,
                exclude=(),
                among=(self.last_target,),
            )
            return self.last_target
        if _find_prep(tokens) is not None or len(_split_list(tokens)) > 1:
            raise _fail(f"{_text(tokens)!r} is not a single destination")
        if len(tokens) > 1 and tokens[-1] == "one" and self.last_target_noun is not None:
            tokens = [*tokens[:-1], self.last_target_noun]  # "the yellow one": yellow bowl
        names = self.resolve(tokens, mover=False, exclude=())
        if len(names) != 1:
            raise _fail(f"{_text(tokens)!r} names several destinations: {', '.join(names)}")
        noun = _fold_relative_clause(list(tokens))[-1]
        if noun in self.vocabulary_words and noun not in WILDCARD_NOUNS:
            self.last_target_noun = noun
        self.last_target = names[0]
        return names[0]

    def resolve(
        self,
        tokens: list[str],
        *,
        mover: bool,
        exclude: tuple[str, ...],
        among: tuple[str, ...] | None = None,
    ) -> list[str]:
        """The objects a noun phrase names, in scene order (only those in `among` when
        given); raises when none, or when a singular phrase matches more than one."""
        phrase = _text(tokens)
        words = _fold_relative_clause(list(tokens))
        count: int | None = None  # as the phrase states it ("both", "two", "one of")
        universal = False
        while words and (
            words[0] in DETERMINERS
            or words[0] in ALL_WORDS
            or words[0] in NUMBERS
            or words[0] in {"of", "both"}
            or (words[0] == "one" and len(words) > 1)
        ):
            word = words.pop(0)
            if word in ALL_WORDS:
                universal = True
            elif word in NUMBERS:
                count = NUMBERS[word]
            elif word == "both":
                count = 2
            elif word == "one":
                count = 1
        if not words:
            raise _fail(f"{phrase!r} names no object")
        pool = [
            r
            for r in self.referents
            if not (mover and r.is_support) and (among is None or r.name in among)
        ]
        joined = "_".join(words)
        exact = [r for r in pool if r.name.lower() in (joined, "-".join(words))]
        if not exact:
            return self.describe(words, phrase, count, universal, pool, mover, exclude)
        named = self.check_movable(self.without(exact, exclude, phrase), phrase, mover)
        if not self.describable(words):
            return named  # a literal name ("red_block_2"), no description
        # Words that are both a name and a description ("the bowl" beside bowl and
        # red_bowl) must pick the same objects either way; otherwise they are ambiguous.
        described = self.describe(words, phrase, count, universal, pool, mover, exclude)
        if set(described) != set(named):
            raise _fail(
                f"{phrase!r} is ambiguous: it is the name of {', '.join(named)} but "
                f"describes {', '.join(described)}"
            )
        return named

    def describable(self, words: list[str]) -> bool:
        """Whether every word is a colour, size, wildcard or a word of the scene's objects
        (so the phrase reads as a description, not only as a literal name)."""

        def known(word: str) -> bool:
            return (
                word in COLOR_RGBA
                or word in _GREY
                or word in SIZE_WORDS
                or word in WILDCARD_NOUNS
                or word == "everything"
                or word in self.vocabulary_words
            )

        return all(known(w) or known(_singular(w) or w) for w in words)

    def describe(
        self,
        words: list[str],
        phrase: str,
        count: int | None,
        universal: bool,
        pool: list[_Referent],
        mover: bool,
        exclude: tuple[str, ...],
    ) -> list[str]:
        """The objects of `pool` a description (colours, sizes, a head noun) names."""
        sizes = [SIZE_WORDS[w] for w in words if w in SIZE_WORDS]
        descriptors = [w for w in words if w not in SIZE_WORDS]
        if not descriptors:
            raise _fail(f"{phrase!r} names no kind of object")
        head, modifiers = descriptors[-1], descriptors[:-1]
        plural = False
        if head not in WILDCARD_NOUNS and not any(_matches(r, head) for r in self.referents):
            singular = _singular(head)
            if singular is not None and (
                singular in WILDCARD_NOUNS or any(_matches(r, singular) for r in self.referents)
            ):
                head, plural = singular, True
        if head in COLLECTIVE_NOUNS or head in {"ones", "objects", "items", "things"}:
            plural = True
        for word in [*modifiers, head]:
            if not (
                word in COLOR_RGBA
                or word in _GREY
                or word in WILDCARD_NOUNS
                or word == "everything"
                or word in self.vocabulary_words
            ):
                raise _fail(f"{phrase!r}: no object in the scene is called {word!r}")
        matching = [r for r in pool if all(_matches(r, w) for w in [*modifiers, head])]
        candidates = [self.by_name[n] for n in self.without(matching, exclude, phrase)]
        if count is None and not (plural or universal):
            count = 1
        if count != 1 and mover:
            movable = [r for r in candidates if r.movable]
            candidates = movable if movable or not candidates else candidates
        if not candidates:
            known = ", ".join(r.name for r in self.referents if not r.is_support)
            raise _fail(f"{phrase!r} matches no object in the scene (objects: {known})")
        if sizes:
            candidates = self.rank(candidates, sizes, count, phrase)
        if count is not None and len(candidates) != count:
            names = ", ".join(r.name for r in candidates)
            if count == 1:
                raise _fail(f"{phrase!r} is ambiguous: it matches {names}")
            raise _fail(f"{phrase!r} names {count} objects but matches {len(candidates)}: {names}")
        return self.check_movable([r.name for r in candidates], phrase, mover)

    def rank(self, candidates, sizes, count: int | None, phrase: str):
        if len(set(sizes)) > 1:
            raise _fail(f"{phrase!r} has conflicting size words")
        measure, sign = sizes[0]
        if count is None:
            raise _fail(f"{phrase!r}: a size word picks a counted number of objects")
        if len(candidates) <= count:
            return candidates
        ranked = sorted(candidates, key=lambda r: -sign * getattr(r, measure))
        inside, outside = getattr(ranked[count - 1], measure), getattr(ranked[count], measure)
        low, high = sorted((inside, outside))
        if high < SIZE_RATIO * low:
            names = ", ".join(r.name for r in candidates)
            raise _fail(f"{phrase!r} is ambiguous: {names} are about the same size")
        keep = {r.name for r in ranked[:count]}
        return [r for r in candidates if r.name in keep]

    def without(self, referents: list[_Referent], exclude: tuple[str, ...], phrase: str):
        """Names of `referents` other than the destination(s); fails when only those match
        ('put the banana on the banana')."""
        kept = [r.name for r in referents if r.name not in exclude]
        if referents and not kept:
            raise _fail(f"{phrase!r} names the destination itself ({referents[0].name})")
        return kept

    def check_movable(self, names: list[str], phrase: str, mover: bool) -> list[str]:
        if mover:
            fixed = [n for n in names if not self.by_name[n].movable]
            if fixed:
                raise _fail(f"{phrase!r}: {', '.join(fixed)} is not movable")
        return names


def _fold_relative_clause(words: list[str]) -> list[str]:
    """'the cube that is green' -> 'the green cube' (adjectives after 'that/which is')."""
    for i, word in enumerate(words):
        if word in {"that", "which"} and i + 1 < len(words) and words[i + 1] in {"is", "are"}:
            head, adjectives = words[:i], words[i + 2 :]
        elif word == "that's":
            head, adjectives = words[:i], words[i + 1 :]
        else:
            continue
        if head and adjectives:
            return [*head[:-1], *adjectives, head[-1]]
    return words


def _is_tower_target(tokens: list[str]) -> bool:
    return tuple(tokens) in TOWER_TARGETS


def _strip_tower_suffix(tokens: list[str]) -> list[str]:
    for seq in TOWER_SUFFIXES:
        if len(tokens) > len(seq) and tuple(tokens[-len(seq) :]) == seq:
            return tokens[: -len(seq)]
    return tokens


def _strip_target_filler(tokens: list[str]) -> list[str]:
    """'the middle of the plate' -> 'the plate'."""
    for i in range(len(tokens) - 1):
        if tokens[i] in {"middle", "center", "centre"} and tokens[i + 1] == "of":
            return tokens[i + 2 :]
    return tokens


def _coordinate(items: list[list[str]]) -> list[list[str]]:
    """'the red and blue blocks' -> 'the red block', 'blue block': an item that ends in a
    colour or size word borrows the noun of the next item that has one (made singular)."""

    def ends_in_adjective(item: list[str]) -> bool:
        return bool(item) and (item[-1] in COLOR_RGBA or item[-1] in SIZE_WORDS)

    out = [list(item) for item in items]
    for i, item in enumerate(out):
        if not ends_in_adjective(item):
            continue
        for later in out[i + 1 :]:
            if not ends_in_adjective(later):
                noun = later[-1]
                singular = _singular(noun) or noun
                item.append(singular)
                later[-1] = singular
                break
    return out


class OfflineTranslator:
    """Deterministic, network-free translation of common pick-and-place instructions."""

    name = "offline"

    def translate(self, instruction: str, scene: SceneDescription) -> TaskSpecDraft:
        goals = _Parser(scene).parse(instruction)
        return TaskSpecDraft(goals=[str(g) for g in goals], notes={"parser": "offline-grammar-1"})


def translate_offline(instruction: str, scene: SceneDescription) -> list[Atom]:
    """The goal atoms of `instruction` over `scene`'s objects; raises TaskSpecError naming the
    phrase that could not be read."""
    return _Parser(scene).parse(instruction)


__all__ = ["OfflineTranslator", "translate_offline"]
