"""MCAP archive of the bus: rotating crash-safe writer, tolerant reader, replay, services."""
