"""`roadtwin up`: the whole simulated site on one host, every service its own process.

``run_up(config, mysql_url, duration_s)``:

1. writes a resolved site file ``<var_dir>/up/site.toml`` (the given or embedded site, with
   ``[store] url`` set from ``--mysql`` and, when the site leaves it 0, ``[ingest]
   clock_epoch_unix_ns`` set to the start of the run, so the simulated anchors' clock gives
   frames Unix timestamps);
2. starts the router and waits until it accepts connections, then the pose path at once:
   twin-store, archiver, pose-fusion, locator, uwb-ingest and the simulated anchors
   (``python -m roadtwin.sim.live``), each service as ``python -m roadtwin.cli service NAME
   --config <resolved site>``; none waits for another (issue 22: every output is on a
   recovering publisher, what a late subscriber missed it gets from the caches). Once the
   first pose is on the bus (or PRIORITY_START_S passed) the DEFERRED ones: plc-sim,
   foxglove (when ``[foxglove] enabled``), the dashboard (when three.js is installed), and
   plc-collector once plc-sim listens. Their start-up (asyncua's import alone is 1.5 s of CPU
   per process) no longer competes with the pose path's for the cores. When the site has no
   PLC, the resolved site gets a simulated one per machine, secured as a real one
   (roadtwin.plc.local: site PKI and users under ``<var_dir>/opcua``, Basic256Sha256
   SignAndEncrypt, a username with a fresh random password in a 0600 file, anonymous
   refused); a site with a PLC of its own gets plc-collector only, pointed at that PLC. The
   start runs inside the supervision loop (:class:`Starter`): a child that exits meanwhile is
   restarted, and a SIGINT stops the stack at once, however far the start got;
3. once everything is started, prints what runs where, and while running prints a status line
   every few seconds when stdout is a terminal;
4. supervises (issue 10): a child that exits on its own is reported and started again after
   a backoff (RestartPolicy: RESTART_BACKOFF_S doubling up to RESTART_BACKOFF_MAX_S); a child
   that exits more than RESTART_LIMIT times within RESTART_WINDOW_S "keeps failing": the stack
   is stopped and the exit code is 1. A service whose Health turns "failed" or "degraded" is
   reported with the last ERROR of its log (a store that cannot write its database is loud).
   ``up`` publishes its own Health (service "up": ``restarts``, ``restarts.<service>``,
   ``children_alive``) every STATUS_INTERVAL_S;
5. on SIGINT/SIGTERM or after ``duration_s`` stops everything in reverse order with SIGINT,
   and kills what is still alive after a grace period, so that all is gone within
   STOP_BUDGET_S.

Exit code: 0 when every process stopped by itself with code 0 and no service reported "failed"
during the run; 1 otherwise (a child kept failing, a service reported "failed", e.g. the store
cannot use its database, or a child did not stop cleanly). Restarts that worked are not a
failure: they are in the output and in up's Health. A "failed" store does not stop the stack:
its rows are spooled (nothing lost, and fixing the database is enough), but the run is not a
success, so the exit code says so.

Children run in their own process group (a Ctrl-C in the terminal reaches only this process,
which then stops them in order) and get SIGTERM if this process dies (Linux PR_SET_PDEATHSIG).
Their output goes to ``<var_dir>/up/logs/<service>.log``.

:class:`Stack` is the reusable part (tests and benchmarks start a stack without the CLI).
"""

from __future__ import annotations

from roadtwin.up.provision import (  # noqa: F401 (the package's API)
    ANCHOR_KEYS,
    BUS_PKI,
    provision_local,
    secure_local_bus,
)
from roadtwin.up.site import (  # noqa: F401 (the package's API)
    DASHBOARD,
    FOXGLOVE,
    INSTANCE_SEP,
    PLC_COLLECTOR,
    RESOLVED_SITE,
    SERVICES,
    SIM_ANCHORS,
    SIM_PLC,
    _raw_site,
    _three_installed,
    _toml_value,
    check_plc_alarms,
    dump_toml,
    endpoint_of,
    free_port,
    instance_site_file,
    redact_url,
    resolve_site,
    service_instances,
    site_services,
    write_local_site,
)
from roadtwin.up.supervisor import (  # noqa: F401 (the package's API)
    BAD_STATUS,
    CLEAN_EXIT,
    DEFERRED,
    DRAIN_S,
    ERROR_LINE_CHARS,
    HEALTH_NAME,
    LOG_DIR,
    LOG_TAIL_BYTES,
    POLL_S,
    PR_SET_PDEATHSIG,
    PRIORITY_START_S,
    RECORDERS,
    RECOVERING_START,
    RESTART_BACKOFF_MAX_S,
    RESTART_BACKOFF_S,
    RESTART_LIMIT,
    RESTART_WINDOW_S,
    ROUTER_READY_S,
    SERVICE_READY_S,
    SIM_PLC_READY_S,
    STATUS_INTERVAL_S,
    STOP_BUDGET_S,
    STOP_STEP_S,
    STORE_RESERVE_S,
    TELLING_COUNTERS,
    UP_HEALTH_NAME,
    BusWatch,
    Managed,
    RestartPolicy,
    Stack,
    Starter,
    Supervisor,
    _child_setup,
    _opc_tcp_target,
    _status_line,
    _tcp_endpoints,
    describe_exit,
    last_error_line,
    listening,
    run_up,
    service_argv,
)
