"""The live Foxglove WebSocket service (`roadtwin service foxglove`): roadtwin.foxglove_live.service."""
