"""The zenoh key space of roadtwin: every key lives under ``roadtwin/<site>/``.

| kind         | key (below ``roadtwin/<site>/``) | message          |
|--------------|----------------------------------|------------------|
| ``tdoa``     | ``uwb/<tag>/tdoa``               | TdoaFrame        |
| ``fix``      | ``tag/<tag>/fix``                | TagFix           |
| ``pose``     | ``machine/<id>/pose``            | MachinePose      |
| ``plc``      | ``machine/<id>/plc``             | PlcSample        |
| ``cmd``      | ``machine/<id>/cmd``             | MachineCommand   |
| ``cmd_result`` | ``machine/<id>/cmd/result``    | CommandResult    |
| ``health``   | ``health/<service>/<instance>``  | Health           |

Liveliness tokens (not data) live at ``@live/<service>/<instance>`` (:func:`live_key`).

The simulator's truth (``roadtwin-sim/<site>/machine/<id>/truth``, a MachinePose flagged
"truth", see :func:`truth_key`) lives OUTSIDE ``roadtwin/<site>/**`` on purpose: the twin-store
and the archiver subscribe to that wildcard and must never take the truth for a measured pose.

Ids (site, tag, machine, service, instance) are single key chunks: non-empty, and free of the
characters zenoh gives a meaning to (``/`` separates chunks, ``*`` ``$`` are wildcards, ``?``
and ``#`` start a selector's parameters or fragment) and of whitespace.

This module knows message types only by their schema names, so ``messages`` can import it
without a cycle; :func:`type_for_kind` / :func:`kind_for_type` give the class mapping.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

from roadtwin.errors import InputError

if TYPE_CHECKING:  # pragma: no cover - typing only
    from roadtwin.messages import Message

#: First chunk of every roadtwin key.
ROOT = "roadtwin"

#: Characters an id may not contain (zenoh key-expression syntax); whitespace is refused too.
FORBIDDEN_ID_CHARS = frozenset("/*$?#")

KIND_TDOA = "tdoa"
KIND_FIX = "fix"
KIND_POSE = "pose"
KIND_PLC = "plc"
KIND_CMD = "cmd"
KIND_CMD_RESULT = "cmd_result"
KIND_HEALTH = "health"

#: Every key kind, in pipeline order.
KINDS = (KIND_TDOA, KIND_FIX, KIND_POSE, KIND_PLC, KIND_CMD, KIND_CMD_RESULT, KIND_HEALTH)

#: Key kind -> schema name of the message carried on it (see ``roadtwin.messages``).
SCHEMA_BY_KIND: dict[str, str] = {
    KIND_TDOA: "roadtwin.TdoaFrame",
    KIND_FIX: "roadtwin.TagFix",
    KIND_POSE: "roadtwin.MachinePose",
    KIND_PLC: "roadtwin.PlcSample",
    KIND_CMD: "roadtwin.MachineCommand",
    KIND_CMD_RESULT: "roadtwin.CommandResult",
    KIND_HEALTH: "roadtwin.Health",
}
#: Schema name -> key kind.
KIND_BY_SCHEMA: dict[str, str] = {schema: kind for kind, schema in SCHEMA_BY_KIND.items()}

#: Key template of each kind below ``roadtwin/<site>/`` ({id} and, for health, {instance}).
TEMPLATE_BY_KIND: dict[str, str] = {
    KIND_TDOA: "uwb/{id}/tdoa",
    KIND_FIX: "tag/{id}/fix",
    KIND_POSE: "machine/{id}/pose",
    KIND_PLC: "machine/{id}/plc",
    KIND_CMD: "machine/{id}/cmd",
    KIND_CMD_RESULT: "machine/{id}/cmd/result",
    KIND_HEALTH: "health/{id}/{instance}",
}


class KeyRef(NamedTuple):
    """What :func:`parse_key` returns: ``(kind, id)``.

    For ``health`` keys ``id`` is ``"<service>/<instance>"`` (use :func:`parse_key_full` to get
    them apart).
    """

    kind: str
    id: str


class KeyParts(NamedTuple):
    """A fully parsed key: site, kind, id and (health keys only, else "") instance."""

    site: str
    kind: str
    id: str
    instance: str


def validate_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a valid key chunk id, else raise InputError naming ``what``."""
    if not isinstance(value, str):
        raise InputError(what, f"expected a string id, got {type(value).__name__}")
    if not value:
        raise InputError(what, "id is empty")
    bad = sorted(c for c in set(value) if c in FORBIDDEN_ID_CHARS or c.isspace())
    if bad:
        raise InputError(what, f"id {value!r} contains forbidden character(s) {''.join(bad)!r}")
    return value


def is_valid_id(value: object) -> bool:
    """True when ``value`` is a valid id (see :func:`validate_id`)."""
    return (
        isinstance(value, str)
        and bool(value)
        and not any(c in FORBIDDEN_ID_CHARS or c.isspace() for c in value)
    )


def _key(site: str, kind: str, ident: str, instance: str = "") -> str:
    validate_id(site, "site")
    validate_id(ident, f"{kind} id")
    if kind == KIND_HEALTH:
        validate_id(instance, "health instance")
    return f"{ROOT}/{site}/" + TEMPLATE_BY_KIND[kind].format(id=ident, instance=instance)


def tdoa_key(site: str, tag: str) -> str:
    """``roadtwin/<site>/uwb/<tag>/tdoa``: TdoaFrame of one tag."""
    return _key(site, KIND_TDOA, tag)


def fix_key(site: str, tag: str) -> str:
    """``roadtwin/<site>/tag/<tag>/fix``: TagFix of one tag."""
    return _key(site, KIND_FIX, tag)


def pose_key(site: str, machine: str) -> str:
    """``roadtwin/<site>/machine/<id>/pose``: MachinePose."""
    return _key(site, KIND_POSE, machine)


def plc_key(site: str, machine: str) -> str:
    """``roadtwin/<site>/machine/<id>/plc``: PlcSample."""
    return _key(site, KIND_PLC, machine)


def cmd_key(site: str, machine: str) -> str:
    """``roadtwin/<site>/machine/<id>/cmd``: MachineCommand."""
    return _key(site, KIND_CMD, machine)


def cmd_result_key(site: str, machine: str) -> str:
    """``roadtwin/<site>/machine/<id>/cmd/result``: CommandResult."""
    return _key(site, KIND_CMD_RESULT, machine)


def health_key(site: str, service: str, instance: str) -> str:
    """``roadtwin/<site>/health/<service>/<instance>``: Health."""
    return _key(site, KIND_HEALTH, service, instance)


#: Chunk below ``roadtwin/<site>/`` of the liveliness tokens. A zenoh verbatim chunk (``@``):
#: no ``*`` or ``**`` matches it, so the data wildcards (``roadtwin/<site>/**``) never meet it.
LIVE_CHUNK = "@live"


def live_key(site: str, service: str, instance: str) -> str:
    """``roadtwin/<site>/@live/<service>/<instance>``: the liveliness token of one running
    service instance (declared by the service loop, gone when its session is)."""
    validate_id(site, "site")
    validate_id(service, "service")
    validate_id(instance, "instance")
    return f"{ROOT}/{site}/{LIVE_CHUNK}/{service}/{instance}"


def live_wildcard(site: str) -> str:
    """``roadtwin/<site>/@live/*/*``: the liveliness tokens of every service of a site."""
    return f"{ROOT}/{validate_id(site, 'site')}/{LIVE_CHUNK}/*/*"


def parse_live_key(key: str) -> tuple[str, str, str]:
    """(site, service, instance) of a :func:`live_key`; InputError if it is not one."""
    chunks = str(key).split("/")
    if len(chunks) != 5 or chunks[0] != ROOT or chunks[2] != LIVE_CHUNK:
        raise InputError("key", f"{key!r} is not a liveliness key (roadtwin/<site>/@live/...)")
    site, service, instance = chunks[1], chunks[3], chunks[4]
    for value, what in ((site, "site"), (service, "service"), (instance, "instance")):
        validate_id(value, f"{what} of key {key!r}")
    return site, service, instance


#: First chunk of the simulator's truth keys (outside ROOT: see the module docstring).
SIM_ROOT = "roadtwin-sim"


def truth_key(site: str, machine: str) -> str:
    """``roadtwin-sim/<site>/machine/<id>/truth``: the simulator's true MachinePose of a machine.

    Not a roadtwin key kind (parse_key refuses it) and not below ``site_wildcard(site)``, so
    no service stores or archives it as a measured pose.
    """
    return (
        f"{SIM_ROOT}/{validate_id(site, 'site')}/machine/{validate_id(machine, 'machine id')}/truth"
    )


def truth_wildcard(site: str) -> str:
    """``roadtwin-sim/<site>/machine/*/truth``: the truth of every machine of a site."""
    return f"{SIM_ROOT}/{validate_id(site, 'site')}/machine/*/truth"


def key_for(kind: str, site: str, ident: str, instance: str = "") -> str:
    """Key of any kind: ``key_for("fix", "lab", "E") == "roadtwin/lab/tag/E/fix"``."""
    if kind not in TEMPLATE_BY_KIND:
        raise InputError("key kind", f"unknown kind {kind!r}; known: {', '.join(KINDS)}")
    return _key(site, kind, ident, instance)


def site_wildcard(site: str) -> str:
    """``roadtwin/<site>/**``: everything of a site (what a generic client subscribes to)."""
    return f"{ROOT}/{validate_id(site, 'site')}/**"


def kind_wildcard(site: str, kind: str) -> str:
    """Every key of one kind at a site, e.g. ``roadtwin/<site>/tag/*/fix``.

    ``health`` gives ``roadtwin/<site>/health/*/*``.
    """
    if kind not in TEMPLATE_BY_KIND:
        raise InputError("key kind", f"unknown kind {kind!r}; known: {', '.join(KINDS)}")
    validate_id(site, "site")
    return f"{ROOT}/{site}/" + TEMPLATE_BY_KIND[kind].format(id="*", instance="*")


def parse_key_full(key: str) -> KeyParts:
    """Split a concrete roadtwin key into :class:`KeyParts`; InputError if it is not one."""
    chunks = str(key).split("/")
    if len(chunks) < 4 or chunks[0] != ROOT:
        raise InputError("key", f"{key!r} is not a roadtwin key (roadtwin/<site>/...)")
    site, rest = chunks[1], chunks[2:]
    kind: str | None = None
    instance = ""
    if len(rest) == 3 and rest[0] == "uwb" and rest[2] == "tdoa":
        kind = KIND_TDOA
    elif len(rest) == 3 and rest[0] == "tag" and rest[2] == "fix":
        kind = KIND_FIX
    elif len(rest) == 3 and rest[0] == "machine" and rest[2] in ("pose", "plc", "cmd"):
        kind = {"pose": KIND_POSE, "plc": KIND_PLC, "cmd": KIND_CMD}[rest[2]]
    elif len(rest) == 4 and rest[0] == "machine" and rest[2:] == ["cmd", "result"]:
        kind = KIND_CMD_RESULT
    elif len(rest) == 3 and rest[0] == "health":
        kind = KIND_HEALTH
        instance = rest[2]
    if kind is None:
        raise InputError("key", f"{key!r} matches no roadtwin key kind")
    validate_id(site, f"site of key {key!r}")
    validate_id(rest[1], f"id of key {key!r}")
    if kind == KIND_HEALTH:
        validate_id(instance, f"instance of key {key!r}")
    return KeyParts(site, kind, rest[1], instance)


def parse_key(key: str) -> KeyRef:
    """``parse_key("roadtwin/lab/tag/E/fix") == ("fix", "E")``; InputError if not a roadtwin key.

    Health keys give ``("health", "<service>/<instance>")``.
    """
    parts = parse_key_full(key)
    ident = f"{parts.id}/{parts.instance}" if parts.kind == KIND_HEALTH else parts.id
    return KeyRef(parts.kind, ident)


def kind_for_type(msg_type: type[Message]) -> str:
    """Key kind carrying a message class (``kind_for_type(TagFix) == "fix"``)."""
    name = getattr(msg_type, "SCHEMA_NAME", None)
    if name not in KIND_BY_SCHEMA:
        raise InputError("message type", f"{msg_type!r} is not a roadtwin message type")
    return KIND_BY_SCHEMA[name]


def type_for_kind(kind: str) -> type[Message]:
    """Message class carried on a key kind (``type_for_kind("fix") is TagFix``)."""
    from roadtwin.messages import REGISTRY  # local: messages imports this module

    if kind not in SCHEMA_BY_KIND:
        raise InputError("key kind", f"unknown kind {kind!r}; known: {', '.join(KINDS)}")
    return REGISTRY[SCHEMA_BY_KIND[kind]]
