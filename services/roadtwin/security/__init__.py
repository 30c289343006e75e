"""A site's secrets and certificates, whoever uses them (the bus, the PLC link, the twin view).

- :mod:`~roadtwin.security.passwords`: scrypt password hashes, users files, the one 0600
  secret writer (``write_secret``) and password files (standard library only);
- :mod:`~roadtwin.security.pki`: the one X.509 certificate builder (``issue``, a profile);
- :mod:`~roadtwin.security.bus_pki`: the bus's CA and identities (zenoh mutual TLS);
- :mod:`~roadtwin.security.opcua_pki`: the OPC UA CA, server and client certificates
  (``roadtwin certs``).

The twin view's own TLS certificate is made by roadtwin.dashboard.provision (with ``issue``);
the OPC UA policies and the trust of certificates are the PLC link's (roadtwin.plc.security).
"""
