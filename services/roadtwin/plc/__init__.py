"""The PLC side: a roadheader PLC simulator (OPC UA server), the OPC UA collector, security.

- :mod:`roadtwin.plc_variables` (not in this folder: the twin view shows them too): the
  catalogue of a roadheader controller's variables (names, units, ranges).
- :mod:`roadtwin.sim.machine_dynamics` (not in this folder: the offline simulator writes its
  plc.csv from it too): the simulated working data as pure functions of time (no I/O).
- :mod:`security`: policies, users file (scrypt hashes), trust of certificates.
- :mod:`roadtwin.security.opcua_pki` (beside the bus's certificates, roadtwin.security): a
  site's OPC UA CA, server and client certificates (``roadtwin certs``).
- :mod:`sim_server`: ``roadtwin service plc-sim``, the asyncua server.
- :mod:`client`: :class:`~roadtwin.plc.client.PlcClient`, the OPC UA client (no bus).
- :mod:`collector`: ``roadtwin service plc-collector``, PlcClient -> PlcSample on the bus.
"""
