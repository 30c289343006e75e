"""The command path's shared half (docs/commands.md): what the operators' tools, the twin
view, plc-collector and twin-store must agree on, in no service's folder.

- :mod:`signing`: the canonical encoding of a MachineCommand, key ids, sign / verify, the
  operators' keys file (plc-collector verifies, twin-store marks what authenticated);
- :mod:`client`: the operator's side: build, sign, send a command, await its result
  (``roadtwin command send``, the twin view's command gateway).

The checks of a command (authorisation, limits, freshness, interlocks) are plc-collector's
own: roadtwin.plc.commands.
"""
