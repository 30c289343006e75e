"""Who may say what on the bus: identities and the router's access-control policy of a site.

:func:`identities` lists every process that joins a site's bus, each with an identity
``<service>.<instance>`` (``locator.main``; clients ``viewer.<name>``) that is the common name
of its certificate (``roadtwin certs bus``) and its user name; :func:`grants` says, from the
site file, what each may publish and read; :func:`policy` turns that into the zenoh
``access_control`` object the router loads (``[bus.router] access_control = true``), and
``roadtwin acl`` prints it, so the policy cannot drift from the services.

The policy is default deny. Per identity:

- **publish** (ingress ``put``; ingress ``reply`` to a latest-value query): its own outputs,
  key by key (uwb-ingest the TDOA frames of the site's tags, locator their fixes, pose-fusion
  the poses of the site's machines, plc-collector the samples and command results of its
  machines, the command gateway ``dashboard`` the commands), and its own Health;
- **queryables** (ingress ``declare_queryable``): the key kinds of its outputs and its Health
  (a queryable may be declared on the kind's wildcard; its replies are still checked key by
  key), and the queries reaching it (egress ``query``, any key of the site: a ``get`` on
  ``health/*/*`` must reach every service);
- **liveliness** (ingress ``liveliness_token``): its own ``@live/<service>/<instance>``; a
  locator shard (``[locator] shards`` > 1: identities ``locator.shard<i>``, each publishing
  only its shard's fixes, and those of the shard it takes over) also its claim tokens
  ``claim/locator/<tag>/<instance>`` and may query the claims of the site
  (roadtwin.sharding); sharded ingest (``[ingest] processes`` > 1: ``uwb-ingest.shard<i>``)
  publishes only its shard's frames;
- **matching** (egress ``declare_subscriber``, any key of the site): a zenoh publisher sends
  only once it knows of a matching subscriber, so whoever publishes must be told of them;
- **read** (ingress ``declare_subscriber`` and ``query``; egress ``put`` and ``reply``): what
  it subscribes to; a replay (``[bus.router] replayers``) every recorded kind but commands;
  readers of the whole site (twin-store, archiver, foxglove, dashboard, up,
  viewers)
  may also query liveliness (ingress ``liveliness_query``, ``declare_liveliness_subscriber``;
  egress ``liveliness_token``) on ``@live/**`` (a verbatim chunk: ``**`` does not reach it).

- **recovery** (issue 22, zenoh advanced pub/sub, keys ``<key>/@adv/pub/...``, see
  roadtwin.bus): a publisher of outputs (not Health) may put heartbeats, declare its cache's
  queryable and its liveliness token under ``<output>/@adv/pub/**`` of each of its own
  outputs, and is told of queries and subscribers there; a recovering reader (twin-store,
  archiver; locator and pose-fusion, whose restart is warm) may subscribe, query and watch
  liveliness under ``<read>/@adv/pub/**`` of what it reads, and is told of heartbeats,
  queryables and tokens there. The history query a recovering reader sends when it starts
  (``<read>/@adv/**``) is allowed to it and to the publishers whose outputs it reads. Nothing
  else under ``@adv`` (subscriber tokens, other identities' keys) is allowed.

The router's own session (its Health) is not a transport face: the access control does not
apply to it.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

import zenoh

from roadtwin import keys, registry
from roadtwin.bus.session import ADV_CHUNK
from roadtwin.config import SiteConfig
from roadtwin.errors import ConfigError
from roadtwin.sharding import (
    claim_key,
    claim_wildcard,
    ingest_processes,
    locator_shards,
    machine_of,
    shard_instance,
    shard_tags,
    tag_shards,
)

#: The command gateway (the twin view's dashboard service): the only publisher of commands.
DASHBOARD = "dashboard"
#: The live Foxglove WebSocket server (reads the site).
FOXGLOVE = "foxglove"
#: `roadtwin up`'s own client (watches the site, publishes its Health).
UP = "up"
#: The simulated anchors (publish the simulator's truth outside roadtwin/<site>/**).
SIM_ANCHORS = "sim-anchors"
#: The router's identity (its certificate ``router.pem``, see roadtwin.security.bus_pki).
ROUTER = "router"
#: Read-only clients: ``viewer.<name>`` for each name of ``[bus.router] viewers``.
VIEWER = "viewer"
#: `roadtwin replay`: ``replay.<name>`` for each name of ``[bus.router] replayers``.
REPLAY = "replay"
#: What a replay may re-publish: every recorded kind but commands (a recorded command is never
#: sent to a machine again; the collector would refuse it as replayed anyway).
REPLAY_KINDS = tuple(k for k in keys.KINDS if k != keys.KIND_CMD)

#: The key of each output kind, per tag or machine.
_KEY = {
    keys.KIND_TDOA: keys.tdoa_key, keys.KIND_FIX: keys.fix_key, keys.KIND_POSE: keys.pose_key,
    keys.KIND_PLC: keys.plc_key, keys.KIND_CMD_RESULT: keys.cmd_result_key,
    keys.KIND_CMD: keys.cmd_key,
}  # fmt: skip

#: zenoh access-control message names (zenoh 1.x ``access_control.rules[].messages``).
PUT = "put"
DECLARE_SUBSCRIBER = "declare_subscriber"
QUERY = "query"
REPLY = "reply"
DECLARE_QUERYABLE = "declare_queryable"
LIVELINESS_TOKEN = "liveliness_token"
LIVELINESS_QUERY = "liveliness_query"
DECLARE_LIVELINESS_SUBSCRIBER = "declare_liveliness_subscriber"
INGRESS = "ingress"
EGRESS = "egress"


@dataclass(frozen=True)
class Grant:
    """What one identity may do (key expressions; see the module docstring)."""

    identity: str
    service: str
    instance: str
    publishes: tuple[str, ...] = ()
    queryables: tuple[str, ...] = ()
    reads: tuple[str, ...] = ()
    #: Its liveliness token ("" = none: clients).
    live: str = ""
    #: May query and watch the liveliness tokens of the site.
    reads_liveliness: bool = False
    #: Subscribes with recovery (zenoh advanced subscriber): may read the ``@adv`` keys of
    #: what it reads (issue 22).
    recovers: bool = False
    #: Extra liveliness tokens it may declare (a locator shard's claims) ...
    claims: tuple[str, ...] = ()
    #: ... and the claims it may query ("" = none).
    reads_claims: str = ""


def identity(service: str, instance: str) -> str:
    """``<service>.<instance>``: certificate common name and user name of a process."""
    return f"{keys.validate_id(service, 'service')}.{keys.validate_id(instance, 'instance')}"


def _service(site: str, service: str, instance: str, outputs: Iterable[str],
             output_kinds: Iterable[str], reads: Iterable[str] = (),
             reads_liveliness: bool = False, recovers: bool = False) -> Grant:  # fmt: skip
    health = keys.health_key(site, service, instance)
    return Grant(
        identity=identity(service, instance), service=service, instance=instance,
        publishes=(*outputs, health),
        queryables=(*(keys.kind_wildcard(site, k) for k in output_kinds), health),
        reads=tuple(reads), live=keys.live_key(site, service, instance),
        reads_liveliness=reads_liveliness, recovers=recovers,
    )  # fmt: skip


def _instance(site: SiteConfig, section: str) -> str:
    """The instance of a service whose site section ([dashboard], [foxglove]) may name one."""
    return str(getattr(getattr(site, section, None), "instance", "main") or "main")


def plc_machines(site: SiteConfig) -> tuple[str, ...]:
    """The machines whose PLC the collector serves (every machine when [plc] names none:
    ``roadtwin up`` then gives each one a simulated PLC)."""
    named = tuple(dict.fromkeys(m.machine for m in site.plc.machines))
    return named or tuple(m.id for m in site.machines)


def grants(site: SiteConfig) -> tuple[Grant, ...]:
    """Every identity of the site and what it may do, services in pipeline order."""
    name = site.name
    tags = site.tags
    machines = tuple(m.id for m in site.machines)
    plc = plc_machines(site)
    everything = (keys.site_wildcard(name),)
    ids = {registry.TAGS: tags, registry.MACHINES: machines, registry.PLC_MACHINES: plc}
    out = []
    for spec in registry.bus_services():  # roadtwin.registry: one home of the service list
        sharded = _sharded_grants(site, spec.name)  # issue 24: an identity per shard
        if sharded is not None:
            out += sharded
            continue
        own = ids[spec.per]
        out.append(_service(
            name, spec.name, _instance(site, spec.section) if spec.section else "main",
            [_KEY[k](name, e) for e in own for k in spec.publishes], spec.publishes,
            [*(keys.kind_wildcard(name, k) for k in spec.reads),
             *(_KEY[k](name, e) for k in spec.reads_own for e in own),
             *(everything if spec.reads_site else ())],
            spec.reads_site, spec.recovers,
        ))  # fmt: skip
    out += [
        _service(name, UP, "main", [], [], everything, True),
        # no Health, no token: the simulated anchors only publish the truth
        Grant(identity(SIM_ANCHORS, "main"), SIM_ANCHORS, "main",
              publishes=tuple(keys.truth_key(name, m) for m in machines)),
    ]  # fmt: skip
    truth = keys.truth_wildcard(name)
    for viewer in site.acl.viewers:
        out.append(Grant(identity(VIEWER, viewer), VIEWER, viewer, reads=(*everything, truth),
                         reads_liveliness=True))  # fmt: skip
    for replayer in site.acl.replayers:
        out.append(Grant(identity(REPLAY, replayer), REPLAY, replayer,
                         publishes=tuple(keys.kind_wildcard(name, k) for k in REPLAY_KINDS)))  # fmt: skip
    return tuple(out)


def _sharded_grants(site: SiteConfig, service: str) -> list[Grant] | None:
    """The grants of a sharded uwb-ingest or locator (None: not sharded, the registry's)."""
    if service == "uwb-ingest" and ingest_processes(site) > 1:
        return _ingest_grants(site)
    if (service == "locator" and locator_shards(site) > 1 and site.locator.shard_index < 0
            and not site.locator.shard_tags):  # fmt: skip
        return _locator_grants(site)
    return None


def _ingest_grants(site: SiteConfig) -> list[Grant]:
    """uwb-ingest: one identity, or one per process, each its shard's frames only."""
    name = site.name
    n = ingest_processes(site)
    if n <= 1:
        return [_service(name, "uwb-ingest", site.ingest.instance,
                         [keys.tdoa_key(name, t) for t in site.tags], [keys.KIND_TDOA])]  # fmt: skip
    shard = tag_shards(site, n)
    return [_service(name, "uwb-ingest", shard_instance(i),
                     [keys.tdoa_key(name, t) for t in site.tags if shard[t] == i],
                     [keys.KIND_TDOA]) for i in range(n)]  # fmt: skip


def _locator_grants(site: SiteConfig) -> list[Grant]:
    """The locator: one identity for every tag, or one per shard (its tags' fixes, and the
    next shard's when it takes over; its claim tokens; the claims of the site)."""
    name = site.name
    n = locator_shards(site)
    tdoa = [keys.kind_wildcard(name, keys.KIND_TDOA)]
    if n <= 1 or site.locator.shard_index >= 0 or site.locator.shard_tags:
        return [_service(name, "locator", site.locator.instance,
                         [keys.fix_key(name, t) for t in site.tags], [keys.KIND_FIX], tdoa)]  # fmt: skip
    mo = machine_of(site)
    out = []
    for i in range(n):
        inst = shard_instance(i)
        own = shard_tags(site.tags, mo, i, n)
        take = shard_tags(site.tags, mo, (i + 1) % n, n) if site.locator.takeover else frozenset()
        g = _service(name, "locator", inst, [keys.fix_key(name, t) for t in sorted(own | take)],
                     [keys.KIND_FIX], tdoa)  # fmt: skip
        out.append(replace(g, claims=tuple(claim_key(name, t, inst) for t in sorted(own)),
                           reads_claims=claim_wildcard(name)))  # fmt: skip
    return out


def identities(site: SiteConfig) -> tuple[str, ...]:
    """Every identity of the site (the certificates ``roadtwin certs bus`` issues)."""
    return tuple(g.identity for g in grants(site))


def _roots(site: str, g: Grant) -> tuple[str, ...]:
    """The key spaces an identity's publishers and queryables live in (for matching and
    queries reaching it)."""
    roots = []
    if any(not k.startswith(keys.SIM_ROOT + "/") for k in g.publishes):
        roots.append(keys.site_wildcard(site))
    if any(k.startswith(keys.SIM_ROOT + "/") for k in g.publishes):
        roots.append(f"{keys.SIM_ROOT}/{site}/**")
    return tuple(roots)


def adv_keys(key_exprs: Iterable[str]) -> tuple[str, ...]:
    """The advanced pub/sub keys (``<k>/@adv/pub/**``) under each key expression."""
    return tuple(f"{k}/{ADV_CHUNK}/pub/**" for k in key_exprs)


def history_queries(key_exprs: Iterable[str]) -> tuple[str, ...]:
    """The key of the history query a recovering subscriber of each key expression sends when
    it (re)starts (zenoh.ext: ``<k>/@adv/**``, one query to every publisher's cache)."""
    return tuple(f"{k}/{ADV_CHUNK}/**" for k in key_exprs)


def _history_queries_in(g: Grant, everyone: Iterable[Grant]) -> tuple[str, ...]:
    """The recovering readers' history queries (:func:`history_queries`) that may reach the
    caches of g's recovering outputs: those whose read intersects one of the outputs. The
    router checks a query's own key expression against a rule that includes it, so a
    publisher's rule on its own ``@adv`` keys does not let the readers' wider query reach it
    (without this, a restarted store's first query got no history; the history then came
    only per publisher, racing its live samples, and was lost when a live one came first)."""
    outs = [zenoh.KeyExpr(k) for k in _recovering_outputs(g)]
    found: list[str] = []
    for reader in everyone:
        if not reader.recovers:
            continue
        for read, query in zip(reader.reads, history_queries(reader.reads), strict=True):
            if query not in found and any(zenoh.KeyExpr(read).intersects(o) for o in outs):
                found.append(query)
    return tuple(found)


def _recovering_outputs(g: Grant) -> tuple[str, ...]:
    """The outputs an identity publishes on recovering publishers: all but its Health and the
    simulator's truth (roadtwin.services publishes those plainly)."""
    out = []
    for k in g.publishes:
        if k.startswith(keys.SIM_ROOT + "/") or "*" in k:
            continue
        if keys.parse_key(k).kind == keys.KIND_HEALTH:
            continue
        out.append(k)
    return tuple(out)


def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: Iterable[str]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow",
            "key_exprs": list(key_exprs)}  # fmt: skip


def _subject(site: SiteConfig, ident: str) -> dict[str, Any]:
    """A subject by certificate common name (mutual TLS) and/or user name (the router's
    users_file); a site with neither (a router without access control) gets the common name,
    the deployment the policy is meant for (``[bus.router] access_control`` refuses to load
    without one of them)."""
    tls = site.bus.tls
    router = site.router
    subject: dict[str, Any] = {"id": ident}
    users = router is not None and router.auth is not None and bool(router.auth.users_file)
    if (tls is not None and tls.enable_mtls) or not users:
        subject["cert_common_names"] = [ident]
    if users:
        subject["usernames"] = [ident]
    return subject


def policy(site: SiteConfig) -> dict[str, Any]:
    """The zenoh ``access_control`` object of the site (see the module docstring)."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    every = grants(site)
    for g in every:
        ids: list[str] = []

        def add(suffix: str, messages: list[str], flows: list[str], key_exprs: Iterable[str],
                g: Grant = g, ids: list[str] = ids) -> None:  # fmt: skip
            exprs = list(key_exprs)
            if exprs:
                rules.append(_rule(f"{g.identity}/{suffix}", messages, flows, exprs))
                ids.append(f"{g.identity}/{suffix}")

        add("publish", [PUT, REPLY], [INGRESS], g.publishes)
        add("queryable", [DECLARE_QUERYABLE], [INGRESS], g.queryables)
        add("queries-in", [QUERY], [EGRESS], _roots(site.name, g) if g.queryables else ())
        add("matching", [DECLARE_SUBSCRIBER], [EGRESS], _roots(site.name, g))
        add("liveliness", [LIVELINESS_TOKEN], [INGRESS],
            ([g.live] if g.live else []) + list(g.claims))  # fmt: skip
        add("read-claims", [LIVELINESS_QUERY, DECLARE_LIVELINESS_SUBSCRIBER], [INGRESS],
            [g.reads_claims] if g.reads_claims else [])  # fmt: skip
        add("read-claim-tokens", [LIVELINESS_TOKEN], [EGRESS],
            [g.reads_claims] if g.reads_claims else [])  # fmt: skip
        add("read", [DECLARE_SUBSCRIBER, QUERY], [INGRESS], g.reads)
        add("read-data", [PUT, REPLY, DECLARE_QUERYABLE], [EGRESS], g.reads)
        live = f"{keys.ROOT}/{site.name}/{keys.LIVE_CHUNK}/**"
        add("read-liveliness", [LIVELINESS_QUERY, DECLARE_LIVELINESS_SUBSCRIBER], [INGRESS],
            [live] if g.reads_liveliness else [])  # fmt: skip
        add("read-liveliness-tokens", [LIVELINESS_TOKEN], [EGRESS],
            [live] if g.reads_liveliness else [])  # fmt: skip
        adv_out = adv_keys(_recovering_outputs(g))
        add("recovery-publish", [PUT, DECLARE_QUERYABLE, LIVELINESS_TOKEN], [INGRESS], adv_out)
        add("recovery-publish-in", [QUERY, DECLARE_SUBSCRIBER], [EGRESS], adv_out)
        add("recovery-history-in", [QUERY], [EGRESS], _history_queries_in(g, every))
        adv_in = adv_keys(g.reads) if g.recovers else ()
        add("recovery-read", [DECLARE_SUBSCRIBER, QUERY, LIVELINESS_QUERY,
                              DECLARE_LIVELINESS_SUBSCRIBER], [INGRESS], adv_in)  # fmt: skip
        add("recovery-history", [QUERY], [INGRESS],
            history_queries(g.reads) if g.recovers else ())  # fmt: skip
        add("recovery-read-data", [PUT, REPLY, DECLARE_QUERYABLE, LIVELINESS_TOKEN], [EGRESS],
            adv_in)  # fmt: skip
        subjects.append(_subject(site, g.identity))
        policies.append({"id": g.identity, "rules": ids, "subjects": [g.identity]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}  # fmt: skip


def policy_json5(site: SiteConfig) -> str:
    """:func:`policy` as the text of a zenoh config file (``{access_control: {...}}``; JSON is
    JSON5): one rule, subject or policy a line, with a header saying where it came from."""
    acl = policy(site)
    lines = [f"// zenoh access control of site {site.name!r}, generated by `roadtwin acl` from",
             f"// {site.source}. Do not edit: regenerate it from the site file.",
             "{", '  "access_control": {',
             f'    "enabled": {json.dumps(acl["enabled"])},',
             f'    "default_permission": {json.dumps(acl["default_permission"])},']  # fmt: skip
    for i, part in enumerate(("rules", "subjects", "policies")):
        lines.append(f'    "{part}": [')
        lines.extend(f"      {json.dumps(item)}," for item in acl[part])
        lines.append("    ]," if i < 2 else "    ]")
    lines += ["  }", "}"]
    return "\n".join(lines) + "\n"


def router_config(site: SiteConfig) -> Any:
    """The router's BusConfig: [bus.router] as identity ``router`` with, when
    ``access_control`` is on, the generated policy on top of everything else (ConfigError when
    no router is configured)."""
    import dataclasses

    if site.router is None:
        raise ConfigError(f"{site.source}: no [bus.router] listen endpoints configured")
    router = site.router.for_identity(ROUTER)
    if not site.acl.enabled:
        return router
    extra = (*router.extra_json5, ("access_control", json.dumps(policy(site))))
    return dataclasses.replace(router, extra_json5=extra)
